"""The real validation split (tools/make_real_split.py, tests/data/kitti_real) and the realism statistics
(benchmarks/realism.py): statistics against a hand-made scene with known counts, the table and its markers,
the quick run, and that the FOV-cropped copy gives the KITTI loader the same points as the original files."""
import os
import shutil
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT, TEST_DATA, load_tool

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import realism  # noqa: E402

REAL = os.path.join(TEST_DATA, 'kitti_real')
KITTI = os.path.join(TEST_DATA, 'kitti')
SHARED_REAL, SHARED_SAMPLE = '/work/shared/data/kitti_real', '/work/shared/data/kitti_sample'
FRAMES = [f'{i:06d}' for i in range(11)]
CLASSES = ['Car', 'Pedestrian', 'Cyclist']


# ---------------------------------------------------------------------------------------------- statistics
def _plane_z(x, y):
    return 0.02 * x - 0.01 * y - 1.73          # a gentle tilt: 1.1 and 0.6 degrees


def _hand_made_scene():
    """FOV-like points with known membership: ground grid on a tilted plane (holes under the boxes), a wall,
    a near Car (300 points), a far Car (50), a Pedestrian (40). Returns (points (N, 4), annos, truth)."""
    rng = np.random.default_rng(1)
    gx, gy = np.meshgrid(np.arange(2.0, 50.0, 0.5), np.arange(-12.0, 12.0, 0.5))
    gx, gy = gx.ravel(), gy.ravel()
    boxes = np.array([[15.0, 3.0, 0.0, 4.0, 1.8, 1.5, 0.2],       # Car at 15.3 m: counted
                      [40.0, -5.0, 0.0, 4.0, 1.8, 1.5, 0.0],      # Car at 40.3 m: too far for the band
                      [12.0, -2.0, 0.0, 0.8, 0.8, 1.8, 0.0]])     # Pedestrian at 12.2 m: not a Car
    boxes[:, 2] = _plane_z(boxes[:, 0], boxes[:, 1]) + boxes[:, 5] / 2
    hole = np.zeros(len(gx), bool)
    for b in boxes:                              # no ground point under a box footprint (+0.3 m)
        hole |= (np.abs(gx - b[0]) < b[3] / 2 + 1.3) & (np.abs(gy - b[1]) < b[3] / 2 + 1.3)
    gx, gy = gx[~hole], gy[~hole]
    ground = np.c_[gx, gy, _plane_z(gx, gy) + rng.uniform(-0.05, 0.05, len(gx))]
    wall = np.c_[rng.uniform(5, 45, 700), np.full(700, 11.0), np.zeros(700)]
    wall[:, 2] = _plane_z(wall[:, 0], wall[:, 1]) + rng.uniform(0.5, 6.0, 700)   # >= 0.5 m above the road
    objs = []
    for b, n in zip(boxes, (300, 50, 40)):       # inside the box, at least 0.4 m above its floor
        local = np.c_[rng.uniform(-0.45, 0.45, (n, 2)) * b[3:5], rng.uniform(-0.5, 0.45, n) * b[5]]
        local[:, 2] = np.maximum(local[:, 2], -b[5] / 2 + 0.4)
        c, s = np.cos(b[6]), np.sin(b[6])
        objs.append(np.c_[b[0] + c * local[:, 0] - s * local[:, 1], b[1] + s * local[:, 0] + c * local[:, 1],
                          b[2] + local[:, 2]])
    xyz = np.r_[ground, wall, *objs]
    refl = np.round(rng.uniform(0.05, 0.9, len(xyz)), 2)
    refl[::7] = 0.0
    points = np.c_[xyz, refl].astype(np.float32)
    annos = {'name': np.array(['Car', 'Car', 'Pedestrian', 'DontCare']), 'gt_boxes_lidar': boxes,
             'num_points_in_gt': np.array([300, 50, 40, -1], np.int32)}
    n = len(points)
    truth = {'n': n, 'ground': len(ground), 'wall': len(wall), 'objects': 390, 'zeros': len(refl[::7]),
             'far': int((np.hypot(xyz[:, 0], xyz[:, 1]) > 30).sum()), 'median': float(np.median(points[:, 3]))}
    return points, annos, truth


def test_ground_plane_fit_recovers_the_tilted_road_beside_a_wall_and_objects():
    points, _, truth = _hand_made_scene()
    a, b, c = realism.fit_ground_plane(points)
    assert abs(a - 0.02) < 2e-3 and abs(b + 0.01) < 2e-3 and abs(c + 1.73) < 0.02
    d = realism.plane_distance(points, (a, b, c))
    assert (d[:truth['ground']] < 0.1).all() and (d[truth['ground']:] > 0.3).all()
    with pytest.raises(ValueError, match='at least 3 points'):
        realism.fit_ground_plane(np.zeros((2, 4)))
    rng = np.random.default_rng(0)
    wall_only = np.c_[np.full(50, 5.0), rng.uniform(0, 5, 50), rng.uniform(0, 3, 50)]
    with pytest.raises(ValueError, match='near-horizontal'):
        realism.fit_ground_plane(wall_only)


def test_frame_stats_equal_the_counts_the_scene_was_built_with():
    points, annos, t = _hand_made_scene()
    st = realism.frame_stats(points, annos)
    assert set(st) == {k for k, _, _ in realism.STATS} | set(realism.SIDE_KEYS)
    assert st['fov_points'] == t['n']
    assert np.isclose(st['reflectance_zero'], t['zeros'] / t['n'])
    assert np.isclose(st['reflectance_median'], t['median'])
    assert np.isclose(st['ground_share'], t['ground'] / t['n'])
    assert np.isclose(st['object_share'], t['objects'] / t['n'])
    assert np.isclose(st['clutter_share'], t['wall'] / t['n'])
    assert np.isclose(st['beyond_30m'], t['far'] / t['n'])
    assert st['car_points_10_25m'] == [300]
    assert (st['label_rows'], st['cars'], st['pedestrians'], st['cyclists']) == (3, 2, 1, 0)


def test_compare_band_and_table_lines():
    real = [{'a': 5.0, 'b': [1, 2]}, {'a': 7.0, 'b': [3]}, {'a': None, 'b': []}]
    synth = [{'a': float(v), 'b': []} for v in range(11)]       # p10 1, p50 5, p90 9
    stats = realism.STATS
    try:
        realism.STATS = [('a', 'stat a', 'frame'), ('b', 'stat b', 'box')]
        rows = realism.compare(real, synth)
    finally:
        realism.STATS = stats
    a, b = rows
    assert (a['real_median'], a['synthetic_p10'], a['synthetic_p50'], a['synthetic_p90']) == (6.0, 1.0, 5.0, 9.0)
    assert a['inside'] is True and a['real_n'] == 2
    assert b['real_median'] == 2.0 and b['synthetic_p50'] is None and b['inside'] is None
    meta = {'generator_version': 1, 'seed': 0, 'synthetic_frames': 11, 'synthetic_split': 'x', 'real_frames': 3}
    lines = realism.table_lines(rows, meta)
    assert '| stat a | 6 | 1 / 5 / 9 | yes |' in lines and '| stat b | 2 | – / – / – | n/a |' in lines
    assert lines[-1].startswith('**1 of 1 inside**')


def test_write_table_keeps_the_text_around_and_names_a_file_without_markers(tmp_path):
    doc = tmp_path / 'doc.md'
    doc.write_text(f'head\n{realism.TABLE_BEGIN}\nold\n{realism.TABLE_END}\ntail\n')
    realism.write_table(str(doc), ['new 1', 'new 2'])
    realism.write_table(str(doc), ['new 1', 'new 2'])             # idempotent
    assert doc.read_text() == f'head\n{realism.TABLE_BEGIN}\nnew 1\nnew 2\n{realism.TABLE_END}\ntail\n'
    doc.write_text('no markers\n')
    with pytest.raises(ValueError, match='doc.md: needs exactly one line'):
        realism.write_table(str(doc), ['x'])
    assert doc.read_text() == 'no markers\n'


def test_quick_run_writes_the_table_between_the_markers(tmp_path):
    doc = tmp_path / 'synthetic.md'
    shutil.copyfile(realism.DOC, doc)
    text = doc.read_text()
    res = realism.main(['--quick', '--doc', str(doc), '--out', str(tmp_path / 'out')])
    assert res['meta']['synthetic_frames'] == 6 and res['meta']['real_frames'] == 3
    assert [r['key'] for r in res['rows']] == [k for k, _, _ in realism.STATS]
    new = doc.read_text()
    head, tail = text.split(realism.TABLE_BEGIN)[0], text.split(realism.TABLE_END)[1]
    assert new.startswith(head + realism.TABLE_BEGIN) and new.endswith(realism.TABLE_END + tail)
    body = new.split(realism.TABLE_BEGIN)[1].split(realism.TABLE_END)[0].strip().splitlines()
    rows = [ln for ln in body if ln.startswith('| ') and not ln.startswith('| statistic')]
    assert len(rows) == len(realism.STATS) and all(ln.count('|') == 5 for ln in rows)
    judged = [r for r in res['rows'] if r['inside'] is not None]
    assert body[-1].startswith(f"**{sum(r['inside'] for r in judged)} of {len(judged)} inside**")
    fov = {r['key']: r for r in res['rows']}['fov_points']       # the median of the first 3 real frames
    assert fov['real_median'] == 20192.0 and fov['synthetic_n'] == 6
    assert os.path.isfile(tmp_path / 'out' / 'realism.json')


# ---------------------------------------------------------------------------------------------- the split
def _loader_points(root, tmp_path, name):
    from pdmssd.config import load_yaml
    from pdmssd.datasets import KittiDataset
    from pdmssd.datasets.kitti.kitti_infos import create_kitti_infos
    copy = tmp_path / name
    shutil.copytree(root, copy)
    create_kitti_infos(str(copy), workers=1, splits=('val',), with_gt_database=False)
    cfg = load_yaml(os.path.join(REPO_ROOT, 'cfgs', 'dataset_configs', 'kitti_dataset.yaml'))
    ds = KittiDataset(cfg, CLASSES, training=False, root_path=str(copy))
    return {ds.infos[i]['point_cloud']['lidar_idx']: ds.get_input_dict(i) for i in range(len(ds))}


def test_the_fov_cropped_000008_gives_the_loader_the_same_points_as_the_test_copy(tmp_path):
    split = _loader_points(REAL, tmp_path, 'real')
    fixture = _loader_points(KITTI, tmp_path, 'kitti')
    assert sorted(split) == FRAMES
    np.testing.assert_array_equal(split['000008']['points'], fixture['000008']['points'])
    np.testing.assert_array_equal(split['000008']['gt_boxes'], fixture['000008']['gt_boxes'])
    assert len(split['000008']['points']) == 17221 < 17238   # the source file held 17 points outside the image
    for f in FRAMES:                                          # the crop is exact: the filter drops nothing more
        raw = np.fromfile(os.path.join(REAL, 'training', 'velodyne', f'{f}.bin'), np.float32).reshape(-1, 4)
        np.testing.assert_array_equal(split[f]['points'], raw)
    assert sum(int((d['gt_names'] == 'Car').sum()) for d in split.values()) == 29


@pytest.mark.skipif(not os.path.isdir(SHARED_REAL) or not os.path.isdir(SHARED_SAMPLE),
                    reason='the shared KITTI frames are not on this machine')
def test_make_real_split_reproduces_the_committed_copy_from_the_full_scans(tmp_path):
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_readers import read_image_shape
    tool = load_tool('make_real_split')
    out = tmp_path / 'split'
    tool.make_split(str(out), SHARED_REAL, SHARED_SAMPLE, log=lambda *_: None)
    from pdmssd.vis.image import read_image
    for d, _, names in os.walk(REAL):       # byte-identical, except what depends on Pillow's palette encoder
        for n in names:
            rel = os.path.relpath(os.path.join(d, n), REAL)
            if not rel.endswith('.png') and n != 'README.md':
                assert (out / rel).read_bytes() == open(os.path.join(REAL, rel), 'rb').read(), rel
    for f in FRAMES:                        # the full scan through the loader's FOV rule = the cropped file
        src = SHARED_SAMPLE if f == '000008' else SHARED_REAL
        full = np.fromfile(os.path.join(src, 'training', 'velodyne', f'{f}.bin'), np.float32).reshape(-1, 4)
        calib = Calibration.from_file(os.path.join(REAL, 'training', 'calib', f'{f}.txt'))
        shape = read_image_shape(os.path.join(REAL, 'training', 'image_2', f'{f}.png'))
        orig = os.path.join(src, 'training', 'image_2', f'{f}.png')
        assert np.array_equal(read_image_shape(orig), shape)
        kept = os.path.join(REAL, 'training', 'image_2', f'{f}.png')
        assert np.abs(read_image(orig) - read_image(kept)).mean() < 0.02        # the palette changes little
        crop = np.fromfile(os.path.join(REAL, 'training', 'velodyne', f'{f}.bin'), np.float32).reshape(-1, 4)
        np.testing.assert_array_equal(full[calib.fov_flag(full, shape)], crop)


def test_make_real_split_refuses_to_replace_a_folder_it_did_not_write(tmp_path):
    tool = load_tool('make_real_split')
    (tmp_path / 'mine.txt').write_text('precious')
    with pytest.raises(ValueError, match='not a split written by this script'):
        tool.make_split(str(tmp_path), SHARED_REAL, SHARED_SAMPLE)
    assert (tmp_path / 'mine.txt').read_text() == 'precious'
    with pytest.raises(FileNotFoundError, match='no training/ folder'):
        tool.make_split(str(tmp_path / 'new'), str(tmp_path / 'missing'), SHARED_SAMPLE)


def test_split_size_and_provenance():
    total = sum(os.path.getsize(os.path.join(d, n)) for d, _, names in os.walk(REAL) for n in names)
    assert total < 10e6
    with open(os.path.join(REAL, 'ImageSets', 'val.txt')) as f:
        assert f.read().split() == FRAMES
    readme = open(os.path.join(REAL, 'README.md')).read()
    assert 'CC BY-NC-SA 3.0' in readme and 'Are we ready for Autonomous Driving' in readme
    prov = open(os.path.join(REAL, 'PROVENANCE.tsv')).read().splitlines()
    assert [ln.split('\t')[0] for ln in prov[1:]] == FRAMES


def test_a_frame_without_points_in_the_fov_is_an_error_naming_it(tmp_path):
    root = tmp_path / 'k'
    shutil.copytree(KITTI, root)
    behind = np.array([[-10.0, 0.0, -1.7, 0.3], [-12.0, 1.0, -1.7, 0.2]], np.float32)   # behind the camera
    behind.tofile(root / 'training' / 'velodyne' / '000008.bin')
    with pytest.raises(ValueError, match=r'k frame 000008: 0 points in the camera field of view'):
        realism.split_stats(str(root))


# ---------------------------------------------------------------------------------------------- z conventions
def _sloped_scene(slope=0.015, height=1.70, bottom=0.05, noise=0.02, body_z=(0.3, 1.5)):
    """Road ``z = slope x - height`` with range noise, a car box whose bottom is ``bottom`` above the road under
    its centre, points on its sides from ``body_z`` above its bottom, a wall beside it. Returns (points (N, 3),
    box (7,))."""
    rng = np.random.default_rng(4)
    gx, gy = np.meshgrid(np.arange(3.0, 40.0, 0.2), np.arange(-8.0, 8.0, 0.2))
    road = np.c_[gx.ravel(), gy.ravel(), slope * gx.ravel() - height + rng.normal(0, noise, gx.size)]
    box = np.array([20.0, 3.0, 0.0, 4.0, 1.7, 1.5, 0.3])
    box[2] = slope * 20.0 - height + bottom + box[5] / 2
    from pdmssd.utils.box_utils import points_in_boxes_mask
    road = road[~points_in_boxes_mask(road, box[None], margin=0.0)[0] | (road[:, 2] < box[2] - box[5] / 2)]
    body = np.c_[rng.uniform(-2, 2, 500), rng.uniform(-0.85, 0.85, 500), rng.uniform(*body_z, 500)]
    c, s = np.cos(box[6]), np.sin(box[6])
    body = np.c_[box[0] + body[:, 0] * c - body[:, 1] * s, box[1] + body[:, 0] * s + body[:, 1] * c,
                 box[2] - box[5] / 2 + body[:, 2]]
    wall = np.c_[rng.uniform(15, 25, 400), np.full(400, 5.2), rng.uniform(-1.5, 2.0, 400)]
    return np.r_[road, body, wall], box


def test_local_ground_and_the_bottom_offset_are_not_biased_by_noise_or_slope():
    points, box = _sloped_scene()
    bottom = realism.bottom_above_ground(points, box[None])
    assert abs(bottom[0] - 0.05) < 0.01                    # the lowest ring points would say ~0.05 + 2-4 cm
    z, slope = realism.ground_at_sensor(points)
    assert abs(z + 1.70) < 0.01 and abs(slope - 0.015) < 1e-3
    assert np.isnan(realism.bottom_above_ground(points[:3], box[None])[0])   # too few points around the box


def test_car_fit_reads_the_top_gap_and_the_low_share_of_the_car_points_only():
    points, box = _sloped_scene(bottom=0.0, body_z=(0.12, 1.43))
    body = points[-900:-400]                               # the car's 500 points (the wall's 400 come last)
    z = body[:, 2] - (box[2] - box[5] / 2)
    top_gap, low_share, n = realism.car_fit(points, box[None])[:, 0]
    assert n == 500 and top_gap == pytest.approx(box[5] - z.max(), abs=1e-6)   # the road under it is left out
    assert low_share == pytest.approx((z < realism.LOW_BAND).mean(), abs=1e-6) and 0.05 < low_share < 0.1
    few = np.r_[points[:-900], body[:realism.MIN_CAR_POINTS - 1]]
    assert np.isnan(realism.car_fit(few, box[None])).all()


@pytest.mark.slow
def test_the_generator_uses_the_z_conventions_the_calibration_frames_measure():
    """A fresh measurement on the calibration frames: the generator's mean road slope is the measured mean, the
    published 1.73 m mounting height lies within the measurement's few centimetres, the label bottoms sit on
    the ground within twice the standard error of their median (so the generator adds no offset), the Car
    labels' top margin above the roof and the intensity floor are the measured ones."""
    from pdmssd.datasets.synthetic import scene, shapes
    from pdmssd.datasets.synthetic.sensor import LidarModel
    cal = realism.calibrate()
    assert cal['frames'] == list(realism.CALIBRATION_FRAMES) == ['000008', '000010']
    assert scene.ROAD_SLOPE == pytest.approx(cal['slope_mean'], abs=5e-4)
    assert abs(LidarModel().mount_height - cal['mount_height']) < 0.05
    se = cal['bottom_spread'] / np.sqrt(len(cal['bottoms']))
    assert abs(cal['bottom_median']) < 2 * se
    # the Car labels' top margin above the roof: the generator's is the measured one, and the real top gap grows
    # with distance as the crowned roof's does (the beams cross it ever farther from its peak)
    assert shapes.CAR_TOP_MARGIN[0] == pytest.approx(cal['top_margin'], abs=1e-9) and 0.02 <= cal['top_margin'] <= 0.06
    assert [n for _, n in cal['top_gap_real']] == [4, 3, 2] and min(n for _, n in cal['top_gap_crown']) >= 20
    # the intensity floor: the generator's is the measured one, and at it the synthetic road's zero share follows
    # the real one in every range band, not only in the band that was matched
    assert LidarModel().zero_threshold == pytest.approx(cal['zero_threshold'], abs=1e-9)
    np.testing.assert_allclose(cal['zero_synthetic'][0], cal['zero_real'][0], atol=0.06)
    for key in ('top_gap_real', 'top_gap_crown'):
        gaps = [g for g, _ in cal[key]]
        assert gaps == sorted(gaps)
    doc = open(realism.DOC).read()                          # the doc's table is this measurement
    assert '\n'.join(realism.calibration_lines(cal)) in doc
