"""tools/make_synthetic_kitti.py: KITTI on-disk layout, file formats, determinism, worker independence."""
import filecmp
import os

import numpy as np
import pytest
from PIL import Image

from pdmssd.datasets.kitti.calibration import Calibration
from pdmssd.datasets.kitti.kitti_label import read_label
from pdmssd.datasets.synthetic.camera import IMAGE_SHAPES
from pdmssd.datasets.synthetic.generate import generate_dataset, generate_frame
from conftest import load_tool

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CALIB_KEYS = ['P0', 'P1', 'P2', 'P3', 'R0_rect', 'Tr_velo_to_cam', 'Tr_imu_to_velo']


def _tool():
    return load_tool('make_synthetic_kitti')


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp('synth') / 'kitti'
    assert _tool().main(['--out', str(out), '--num-train', '3', '--num-val', '2', '--num-test', '1',
                         '--seed', '7', '--quiet']) == 0
    return out


def _all_files(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def test_layout_and_image_sets(dataset):
    ids = ['%06d' % i for i in range(5)]
    expect = ['ImageSets/test.txt', 'ImageSets/train.txt', 'ImageSets/val.txt', 'synthetic_generator.json']
    for sub, ext in (('calib', 'txt'), ('image_2', 'png'), ('label_2', 'txt'), ('planes', 'txt'), ('velodyne', 'bin')):
        expect += [f'training/{sub}/{i}.{ext}' for i in ids]
        if sub != 'label_2':
            expect.append(f'testing/{sub}/000000.{ext}')
    assert _all_files(dataset) == sorted(expect)
    read = lambda n: (dataset / 'ImageSets' / n).read_text().split()  # noqa: E731
    assert read('train.txt') == ids[:3] and read('val.txt') == ids[3:] and read('test.txt') == ['000000']


def test_file_formats(dataset):
    for split, fid in (('training', '000000'), ('training', '000004'), ('testing', '000000')):
        d = dataset / split
        raw = (d / 'velodyne' / f'{fid}.bin').read_bytes()
        assert len(raw) % 16 == 0 and len(raw) > 16 * 50000
        pts = np.frombuffer(raw, dtype='<f4').reshape(-1, 4)
        assert np.isfinite(pts).all() and pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1
        assert np.linalg.norm(pts[:, :3], axis=1).max() <= 120.2

        lines = (d / 'calib' / f'{fid}.txt').read_text().split('\n')
        assert lines[7:] == ['', ''] and [ln.split(':')[0] for ln in lines[:7]] == CALIB_KEYS
        for ln in lines[:7]:
            vals = ln.split(': ')[1].split(' ')
            assert len(vals) == (9 if ln.startswith('R0') else 12)
            assert all(len(v.split('e')[0].lstrip('-')) == 14 for v in vals)   # %.12e
        calib = Calibration.from_file(d / 'calib' / f'{fid}.txt')

        with Image.open(d / 'image_2' / f'{fid}.png') as im:
            assert im.format == 'PNG' and im.mode == 'RGB'
            shape = (im.size[1], im.size[0])
            assert shape in IMAGE_SHAPES
            np.asarray(im)   # decodes

        plane_lines = (d / 'planes' / f'{fid}.txt').read_text().splitlines()
        assert plane_lines[:3] == ['# Plane', 'Width 4', 'Height 1']
        plane = np.array([float(v) for v in plane_lines[3].split()])
        assert plane.shape == (4,) and plane[1] < -0.99 and abs(np.linalg.norm(plane[:3]) - 1) < 1e-5
        assert 1.4 < plane[3] < 1.9   # camera height above the road
        # the road plane fits the road returns near the car (bumps are centimetres); about half of the low points
        # within 15 m are sidewalk behind a 10-15 cm kerb, so the median would sit between the two surfaces
        rect = calib.lidar_to_rect(pts[:, :3])
        near = (np.hypot(pts[:, 0], pts[:, 1]) < 15) & (pts[:, 2] < -1.4)
        dist = rect[near] @ plane[:3] + plane[3]
        assert (np.abs(dist) < 0.05).mean() > 0.4

        if split == 'training':
            annos = read_label(d / 'label_2' / f'{fid}.txt')
            for ln in (d / 'label_2' / f'{fid}.txt').read_text().splitlines():
                assert len(ln.split(' ')) == 15
            m = annos['name'] != 'DontCare'
            assert set(annos['name']) <= {'Car', 'Van', 'Truck', 'Pedestrian', 'Cyclist', 'Misc', 'DontCare'}
            assert np.all((annos['truncated'][m] >= 0) & (annos['truncated'][m] <= 0.95))
            assert set(annos['occluded'][m]) <= {0, 1, 2, 3}
            b = annos['bbox']
            assert np.all((b[:, 0] >= 0) & (b[:, 2] <= shape[1] - 1) & (b[:, 1] >= 0) & (b[:, 3] <= shape[0] - 1))
            assert np.all(b[:, 2] >= b[:, 0]) and np.all(b[:, 3] >= b[:, 1])
            assert np.all(annos['location'][m, 2] > 0)   # in front of the camera
        else:
            assert not (d / 'label_2').exists()


def test_deterministic_and_independent_of_workers(dataset, tmp_path):
    a, b = tmp_path / 'a', tmp_path / 'b'
    generate_dataset(str(a), 3, 2, seed=7, num_test=1, workers=1)
    generate_dataset(str(b), 3, 2, seed=7, num_test=1, workers=2)
    files = _all_files(dataset)
    assert _all_files(a) == files == _all_files(b)
    for f in files:
        assert filecmp.cmp(dataset / f, a / f, shallow=False), f
        assert filecmp.cmp(dataset / f, b / f, shallow=False), f


def test_frames_depend_on_seed_and_index():
    p0 = generate_frame(7, 0).scan.points
    assert np.array_equal(p0, generate_frame(7, 0).scan.points)
    assert not np.array_equal(p0[:1000], generate_frame(8, 0).scan.points[:1000])
    assert not np.array_equal(p0[:1000], generate_frame(7, 1).scan.points[:1000])
    assert not np.array_equal(p0[:1000], generate_frame(7, 0, split='testing').scan.points[:1000])


def test_labels_over_many_frames_look_like_kitti():
    """Class mix and per-class geometry of 12 frames: every class appears, sizes match the
    KITTI-like priors, objects are spread over distance and occlusion levels."""
    names, dims, depth, occ = [], [], [], []
    for i in range(12):
        a = generate_frame(3, i).annos
        m = a['name'] != 'DontCare'
        names += list(a['name'][m])
        dims.append(a['dimensions'][m])
        depth.append(a['location'][m, 2])
        occ.append(a['occluded'][m])
    names, dims, depth, occ = np.array(names), np.concatenate(dims), np.concatenate(depth), np.concatenate(occ)
    assert {'Car', 'Pedestrian', 'Cyclist'} <= set(names)
    assert (names == 'Car').sum() >= 40
    car = dims[names == 'Car']           # l, h, w
    assert 3.5 < np.median(car[:, 0]) < 4.3 and 1.35 < np.median(car[:, 1]) < 1.7
    ped = dims[names == 'Pedestrian']
    assert 1.6 < np.median(ped[:, 1]) < 1.9 and np.median(ped[:, 0]) < 1.2
    assert depth.min() < 15 and depth.max() > 40
    assert (occ == 0).sum() > 0 and (occ >= 1).sum() > 0


def test_bad_arguments(tmp_path):
    tool = _tool()
    with pytest.raises(SystemExit):
        tool.main(['--out', str(tmp_path), '--num-train', '-1', '--num-val', '1'])
    with pytest.raises(SystemExit):
        tool.main(['--out', str(tmp_path), '--num-train', '1', '--num-val', '1', '--workers', '0'])
    with pytest.raises(ValueError, match='num_val'):
        generate_dataset(str(tmp_path), 1, -2)
    with pytest.raises(ValueError, match='split'):
        generate_frame(0, 0, split='val')
    blocker = tmp_path / 'blocked'
    (blocker / 'training').mkdir(parents=True)
    (blocker / 'training' / 'velodyne').write_text('a file where the velodyne folder should be')
    with pytest.raises(RuntimeError, match='training/000000'):
        generate_dataset(str(blocker), 1, 0)


def test_writer_rejects_bad_frames(tmp_path):
    from pdmssd.datasets.synthetic.writer import frame_id, write_frame
    fr = generate_frame(0, 0)
    img = np.zeros((375, 1242, 3), np.uint8)
    with pytest.raises(ValueError, match='000001.*points'):
        write_frame(str(tmp_path), '000001', fr.scan.points[:, :3], fr.calib, img, fr.plane, fr.annos)
    with pytest.raises(ValueError, match='000001.*image'):
        write_frame(str(tmp_path), '000001', fr.scan.points, fr.calib, img[..., 0], fr.plane, fr.annos)
    with pytest.raises(ValueError, match='6-digit'):
        frame_id(10 ** 6)
    assert frame_id(42) == '000042'
