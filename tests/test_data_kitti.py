"""KITTI readers, calibration, box conversion, infos and GT database on the real frame 000008."""
import os
import pickle
import shutil

import numpy as np
import pytest
from scipy.spatial import Delaunay

from pdmssd.datasets.kitti import kitti_readers
from pdmssd.datasets.kitti.calibration import Calibration, _fov_candidates
from pdmssd.datasets.kitti.kitti_infos import (create_kitti_infos, get_frame_info, get_kitti_obj_level,
                                               load_infos)
from pdmssd.datasets.kitti.kitti_label import read_label
from pdmssd.utils import box_utils
from conftest import load_tool

KITTI = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data', 'kitti')
TRAIN = os.path.join(KITTI, 'training')


@pytest.fixture(scope='module')
def frame():
    calib = Calibration.from_file(os.path.join(TRAIN, 'calib', '000008.txt'))
    annos = read_label(os.path.join(TRAIN, 'label_2', '000008.txt'))
    pts = kitti_readers.read_points_bin(os.path.join(TRAIN, 'velodyne', '000008.bin'))
    return calib, annos, pts


@pytest.fixture(scope='module')
def kitti_root(tmp_path_factory):
    root = tmp_path_factory.mktemp('kitti')
    shutil.copytree(KITTI, root, dirs_exist_ok=True)
    written = create_kitti_infos(str(root), workers=1)
    assert set(written) == {'train', 'val', 'trainval', 'dbinfos_train'}
    return str(root)


def _camera_boxes(annos):
    keep = annos['name'] != 'DontCare'
    return np.concatenate([annos['location'][keep], annos['dimensions'][keep], annos['rotation_y'][keep, None]], 1)


# ------------------------------------------------------------------ calibration
def test_calibration_matches_matrix_product(frame):
    calib, _, pts = frame
    r0 = np.eye(4)
    r0[:3, :3] = calib.R0
    v2c = np.vstack([calib.V2C, [0, 0, 0, 1]])
    expect = (r0 @ v2c @ np.c_[pts[:, :3], np.ones(len(pts))].T).T[:, :3]
    np.testing.assert_allclose(calib.lidar_to_rect(pts.astype(np.float64)), expect, atol=1e-9)
    np.testing.assert_allclose(calib.rect_to_lidar(expect), pts[:, :3], atol=1e-5)
    # P2 4th column of 000008 carries the stereo baseline (P2[0, 3] = -f * baseline)
    np.testing.assert_allclose(calib.P2[:, 3], [44.85728, 0.2163791, 0.002745884], rtol=1e-6)


def test_calibration_file_round_trip_and_keyless(frame, tmp_path):
    calib, _, pts = frame
    p = tmp_path / 'c.txt'
    calib.to_file(p)
    again = Calibration.from_file(p)
    for a in ('P2', 'R0', 'V2C'):
        np.testing.assert_array_equal(getattr(again, a), getattr(calib, a))
    np.testing.assert_array_equal(again.extra['P3'], calib.extra['P3'])
    # key-less files are read by OpenPCDet's line positions
    lines = [ln.partition(':')[2].strip() for ln in open(p) if ln.strip()]
    (tmp_path / 'k.txt').write_text('\n'.join(lines) + '\n')
    np.testing.assert_array_equal(Calibration.from_file(tmp_path / 'k.txt').P2, calib.P2)
    info = Calibration.from_info(calib.to_info())
    np.testing.assert_allclose(info.lidar_to_rect(pts), calib.lidar_to_rect(pts), atol=1e-6)


def test_calibration_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match='nope.txt'):
        Calibration.from_file(tmp_path / 'nope.txt')
    bad = tmp_path / 'bad.txt'
    bad.write_text('P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 0 0 0 0 0 0 0 0 0 0 0\n')
    with pytest.raises(ValueError, match=r'bad.txt: P2 has 3 values'):
        Calibration.from_file(bad)
    bad.write_text('P2: ' + ' '.join(['1'] * 12) + '\nR0_rect: 1 0 0 0 1 0 0 0 1\n')
    with pytest.raises(ValueError, match='missing Tr_velo_to_cam'):
        Calibration.from_file(bad)


def test_rect_to_img_divides_by_depth(frame):
    calib, _, pts = frame
    rect = calib.lidar_to_rect(pts[:100].astype(np.float64))
    uv, depth = calib.rect_to_img(rect)
    q = rect @ calib.P2[:, :3].T + calib.P2[:, 3]
    np.testing.assert_allclose(uv, q[:, :2] / rect[:, 2:3], rtol=1e-10)
    np.testing.assert_allclose(depth, rect[:, 2], atol=1e-9)


def test_fov_filter_count(frame):
    """As verified against OpenPCDet: its test keeps 17221 of the 17238 reduced-cloud points."""
    calib, _, pts = frame
    assert len(pts) == 17238
    fov = calib.fov_flag(pts, (375, 1242))
    assert int(fov.sum()) == 17221
    uv, depth = calib.lidar_to_img(pts[~fov])
    assert np.all((uv[:, 0] >= 1241) | (uv[:, 1] >= 374) | (uv[:, 0] < 0) | (depth < 0))


def _fov_all_points(calib, pts, shape):
    """The FOV rule evaluated by the exact projection of every point (what fov_flag must equal)."""
    uv, depth = calib.lidar_to_img(pts)
    with np.errstate(invalid='ignore'):
        return (uv[:, 0] >= 0) & (uv[:, 0] < shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < shape[0]) & (depth >= 0)


def test_fov_flag_equals_the_exact_rule_at_the_borders(frame):
    """fov_flag projects exactly only the points its float32 pre-test cannot rule out: the mask must equal the
    exact rule everywhere, including points within float rounding of the image border and of depth 0."""
    calib, _, pts = frame
    h, w = 375, 1242
    rng = np.random.default_rng(0)
    n = 4000
    u = rng.choice([0.0, w, rng.uniform(0, w)], n) + rng.choice([0, 1e-9, -1e-9, 1e-4, -1e-4, 0.5, -0.5, -2], n)
    v = rng.choice([0.0, h, rng.uniform(0, h)], n) + rng.choice([0, 1e-9, -1e-9, 1e-4, -1e-4, 0.5, -0.5, -2], n)
    depth = rng.choice([1e-6, 1e-3, 0.1, 1.0, 5.0, 40.0, 79.9], n)
    border = calib.rect_to_lidar(calib.img_to_rect(u, v, depth))
    behind = border.copy()
    behind[:, 0] = -np.abs(behind[:, 0]) + rng.uniform(-0.3, 0.3, n)           # around the camera plane
    cloud = np.concatenate([pts[:, :3], border, behind, [[0, 0, 0]]]).astype(np.float32)
    odd = np.array([[np.nan, 1, 1], [np.inf, 0, 0], [-np.inf, 0, 0], [1e9, 0, 0]], dtype=np.float32)
    with np.errstate(invalid='ignore'):
        for case in (cloud, cloud.astype(np.float64), np.concatenate([cloud, odd]), cloud[:0]):
            expect = _fov_all_points(calib, case, (h, w))
            got = calib.fov_flag(case, (h, w))
            assert got.dtype == bool and got.shape == expect.shape
            assert np.array_equal(got, expect)
    in_fov = _fov_all_points(calib, cloud, (h, w))[len(pts):len(pts) + n]
    assert 0.1 < in_fov.mean() < 0.9                                           # the border cases straddle it
    pruned = ~_fov_candidates(cloud, h, w, calib)
    assert pruned[len(pts) + n:len(pts) + 2 * n].mean() > 0.5                 # the pre-test does rule points out


# ------------------------------------------------------------------ boxes
def test_label_lidar_label_round_trip(frame):
    calib, annos, _ = frame
    cam = _camera_boxes(annos)
    lidar = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    np.testing.assert_allclose(lidar[:, 3:6], cam[:, [3, 5, 4]])               # dx dy dz = l w h
    np.testing.assert_allclose(lidar[:, 6], -(cam[:, 6] + np.pi / 2))
    bottom = calib.rect_to_lidar(cam[:, :3])
    np.testing.assert_allclose(lidar[:, 2], bottom[:, 2] + cam[:, 4] / 2, atol=1e-9)
    back = box_utils.boxes3d_lidar_to_kitti_camera(lidar, calib)
    np.testing.assert_allclose(back, cam, atol=1e-9)
    # OpenPCDet adds h/2 along LiDAR z, not along camera -y: the LiDAR box centre differs from the true
    # camera-box centre by the small rect/LiDAR tilt (< 2 cm here), never by more
    corners_cam = box_utils.boxes3d_to_corners3d_kitti_camera(cam)
    true_centre = calib.rect_to_lidar(corners_cam.reshape(-1, 3)).reshape(-1, 8, 3).mean(1)
    gap = np.linalg.norm(true_centre - lidar[:, :3], axis=1)
    assert np.all(gap < 0.02) and np.all(gap > 1e-4)


def test_projected_boxes_match_labels(frame):
    calib, annos, _ = frame
    cam = _camera_boxes(annos)
    img = box_utils.boxes3d_kitti_camera_to_imageboxes(cam, calib, image_shape=(375, 1242))
    assert img.min() >= 0 and img[:, [0, 2]].max() <= 1241 and img[:, [1, 3]].max() <= 374
    # labels are hand-drawn 2D boxes; the projection of the 3D box agrees to a few pixels
    assert np.abs(img - annos['bbox'][:6]).max() < 4.0


def test_corner_order():
    c = box_utils.boxes3d_to_corners3d(np.array([[0, 0, 0, 4, 2, 1, 0]], np.float64))[0]
    np.testing.assert_allclose(c[:4], [[2, 1, -0.5], [2, -1, -0.5], [-2, -1, -0.5], [-2, 1, -0.5]])
    np.testing.assert_allclose(c[4:, 2], 0.5)
    r = box_utils.boxes3d_to_corners3d(np.array([[1, 2, 3, 4, 2, 1, np.pi / 2]]))[0]
    np.testing.assert_allclose(r[0], [1 - 1, 2 + 2, 2.5], atol=1e-12)


def test_limit_period():
    v = np.array([-np.pi, np.pi, 3 * np.pi / 2, -7.0])
    w = box_utils.limit_period(v)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(v), atol=1e-12)


# ------------------------------------------------------------------ readers
def test_image_shape_from_png_header(tmp_path):
    assert kitti_readers.read_image_shape(os.path.join(TRAIN, 'image_2', '000008.png')).tolist() == [375, 1242]
    fake = tmp_path / 'x.png'
    fake.write_bytes(b'GIF89a' + bytes(30))
    with pytest.raises(ValueError, match='x.png: not a PNG'):
        kitti_readers.read_image_shape(fake)


def test_bin_reader_errors(tmp_path, caplog):
    bad = tmp_path / 'bad.bin'
    bad.write_bytes(np.arange(10, dtype=np.float32).tobytes())          # 40 bytes: not a multiple of 16
    with pytest.raises(ValueError, match=r'bad.bin: size 40 bytes is not a multiple of 16'):
        kitti_readers.read_points_bin(bad)
    with pytest.raises(FileNotFoundError, match='missing.bin'):
        kitti_readers.read_points_bin(tmp_path / 'missing.bin')
    pts = np.ones((5, 4), np.float32)
    pts[1, 0] = np.nan
    pts[3, 3] = np.inf
    pts.tofile(tmp_path / 'nan.bin')
    with caplog.at_level('WARNING', logger='pdmssd.datasets'):
        out = kitti_readers.read_points_bin(tmp_path / 'nan.bin')
    assert out.shape == (3, 4) and np.isfinite(out).all()
    assert 'nan.bin' in caplog.text and 'dropped 2 of 5' in caplog.text
    with pytest.raises(ValueError, match='nan.bin: 2 of 5 points contain NaN/inf'):
        kitti_readers.read_points_bin(tmp_path / 'nan.bin', nonfinite='error')


def test_road_plane_reader(tmp_path):
    p = tmp_path / 'p.txt'
    p.write_text('# Matrix\nWIDTH 4\nHEIGHT 1\n0.0 2.0 0.0 -3.4\n')
    np.testing.assert_allclose(kitti_readers.read_road_plane(p), [0, -1, 0, 1.7], rtol=1e-6)   # flipped, normalised
    assert kitti_readers.read_road_plane(tmp_path / 'none.txt') is None
    p.write_text('x\n')
    with pytest.raises(ValueError, match='4th line'):
        kitti_readers.read_road_plane(p)


# ------------------------------------------------------------------ infos
def test_difficulty_rule():
    """PCDet infos rule uses H + 1: object 4 of 000008 (H = 39.60) is easy."""
    annos = read_label(os.path.join(TRAIN, 'label_2', '000008.txt'))
    lvl = get_kitti_obj_level(annos['bbox'], annos['truncated'], annos['occluded'])
    assert lvl[:6].tolist() == [-1, 1, -1, 1, 0, 0]
    assert get_kitti_obj_level([[0, 0, 10, 24]], [0.0], [0]).tolist() == [1]      # H = 25 -> moderate
    assert get_kitti_obj_level([[0, 0, 10, 23]], [0.0], [0]).tolist() == [-1]


def test_info_structure_and_point_counts(kitti_root, frame):
    calib, annos, pts = frame
    infos = load_infos(os.path.join(kitti_root, 'kitti_infos_train.pkl'))
    assert len(infos) == 1
    info = infos[0]
    assert info['point_cloud'] == {'num_features': 4, 'lidar_idx': '000008'}
    assert info['image']['image_idx'] == '000008'
    assert info['image']['image_shape'].tolist() == [375, 1242] and info['image']['image_shape'].dtype == np.int32
    assert all(info['calib'][k].shape == (4, 4) for k in ('P2', 'R0_rect', 'Tr_velo_to_cam'))
    a = info['annos']
    assert len(a['name']) == 10 and a['gt_boxes_lidar'].shape == (6, 7)
    assert a['index'].tolist() == [0, 1, 2, 3, 4, 5, -1, -1, -1, -1]
    assert a['bbox'].dtype == np.float32 and a['location'].dtype == np.float32
    assert a['difficulty'].dtype == np.int32 and a['num_points_in_gt'].dtype == np.int32
    # num_points_in_gt = FOV points in the closed hull of the 8 corners (independent Delaunay count)
    fov = pts[calib.fov_flag(pts, (375, 1242))]
    corners = box_utils.boxes3d_to_corners3d(a['gt_boxes_lidar'].astype(np.float64))
    expect = [int((Delaunay(c).find_simplex(fov[:, :3]) >= 0).sum()) for c in corners]
    assert a['num_points_in_gt'][:6].tolist() == expect
    assert a['num_points_in_gt'][6:].tolist() == [-1] * 4
    assert min(expect) > 0
    trainval = load_infos(os.path.join(kitti_root, 'kitti_infos_trainval.pkl'))
    assert len(trainval) == 2


def test_gt_database_entries(kitti_root, frame):
    _, annos, pts = frame
    with open(os.path.join(kitti_root, 'kitti_dbinfos_train.pkl'), 'rb') as f:
        db = pickle.load(f)
    assert list(db) == ['Car'] and len(db['Car']) == 6
    info = load_infos(os.path.join(kitti_root, 'kitti_infos_train.pkl'))[0]
    for i, e in enumerate(db['Car']):
        assert e['path'] == os.path.join('gt_database', f'000008_Car_{i}.bin')
        assert e['gt_idx'] == i and e['image_idx'] == '000008' and e['score'] == -1.0
        assert e['difficulty'] == info['annos']['difficulty'][i]
        obj = np.fromfile(os.path.join(kitti_root, e['path']), dtype=np.float32).reshape(-1, 4)
        assert len(obj) == e['num_points_in_gt']
        box = e['box3d_lidar'].astype(np.float64)
        # independent check of the points_in_boxes_cpu rule (all points, 1 cm BEV margin, closed z)
        d = pts[:, :3].astype(np.float64) - box[:3]
        c, s = np.cos(box[6]), np.sin(box[6])
        lx, ly = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        inside = (np.abs(d[:, 2]) <= box[5] / 2) & (np.abs(lx) < box[3] / 2 + 0.01) & (np.abs(ly) < box[4] / 2 + 0.01)
        assert int(inside.sum()) == len(obj)
        np.testing.assert_allclose(obj[:, :3] + box[:3].astype(np.float32), pts[inside, :3], atol=1e-5)
        np.testing.assert_array_equal(obj[:, 3], pts[inside, 3])
        # the margin rule on all points counts at least the FOV hull count
        assert len(obj) >= info['annos']['num_points_in_gt'][i]


def test_info_errors(tmp_path):
    root = tmp_path / 'k'
    shutil.copytree(KITTI, root)
    os.remove(root / 'training' / 'calib' / '000008.txt')
    with pytest.raises(FileNotFoundError, match='calib/000008.txt'):
        get_frame_info(str(root), 'training', '000008')
    bad = tmp_path / 'mm.pkl'
    with open(bad, 'wb') as f:
        pickle.dump({'metainfo': {}, 'data_list': []}, f)
    with pytest.raises(ValueError, match='mmdetection3d'):
        load_infos(str(bad))
    with pytest.raises(FileNotFoundError, match='create_kitti_infos'):
        load_infos(str(tmp_path / 'none.pkl'))


def test_dontcare_only_and_empty_labels(tmp_path):
    root = tmp_path / 'k'
    shutil.copytree(KITTI, root)
    label = root / 'training' / 'label_2' / '000008.txt'
    label.write_text('DontCare -1 -1 -10 800.38 163.67 825.45 184.07 -1 -1 -1 -1000 -1000 -1000 -10\n')
    info = get_frame_info(str(root), 'training', '000008')
    assert info['annos']['gt_boxes_lidar'].shape == (0, 7)
    assert info['annos']['num_points_in_gt'].tolist() == [-1] and info['annos']['index'].tolist() == [-1]
    label.write_text('')
    info = get_frame_info(str(root), 'training', '000008')
    assert len(info['annos']['name']) == 0 and info['annos']['gt_boxes_lidar'].shape == (0, 7)
    label.write_text('DontCare -1 -1 -10 1 2 3 4 -1 -1 -1 -1000 -1000 -1000 -10\n'
                     'Car 0.00 0 1.74 741.18 168.83 792.25 208.43 1.70 1.63 4.08 7.24 1.55 33.20 1.95\n')
    with pytest.raises(ValueError, match='DontCare rows must come after'):
        get_frame_info(str(root), 'training', '000008')


def test_create_kitti_infos_cli(tmp_path, capsys):
    tool = load_tool('create_kitti_infos')
    root = tmp_path / 'k'
    shutil.copytree(KITTI, root)
    assert tool.main(['--data-path', str(root), '--workers', '2']) == 0
    out = capsys.readouterr().out
    for name in ('kitti_infos_train.pkl', 'kitti_infos_val.pkl', 'kitti_infos_trainval.pkl', 'kitti_dbinfos_train.pkl'):
        assert (root / name).is_file() and name in out
    assert len(os.listdir(root / 'gt_database')) == 6
    (root / 'training' / 'label_2' / '000008.txt').write_text('Car 0 0 0 1 2 3\n')
    assert tool.main(['--data-path', str(root), '--workers', '1']) == 1
    err = capsys.readouterr().err
    assert 'label_2/000008.txt:1' in err and '15 fields' in err
