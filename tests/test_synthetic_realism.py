"""Synthetic frames against the real KITTI frame 000008 (tests/data/kitti): calibration template,
point counts in the camera FOV, reflectance, points on cars at similar ranges."""
import os

import numpy as np
import pytest

from pdmssd.datasets.kitti.calibration import Calibration
from pdmssd.datasets.kitti.kitti_label import read_label
from pdmssd.datasets.synthetic import shapes
from pdmssd.datasets.synthetic.camera import sample_camera
from pdmssd.datasets.synthetic.generate import generate_frame
from pdmssd.datasets.synthetic.scene import Scene, flat_ground
from pdmssd.datasets.synthetic.sensor import LidarModel
from pdmssd.utils.box_utils import boxes3d_kitti_camera_to_lidar, points_in_boxes_mask

REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data', 'kitti', 'training')


@pytest.fixture(scope='module')
def real():
    pts = np.fromfile(os.path.join(REAL, 'velodyne', '000008.bin'), dtype=np.float32).reshape(-1, 4)
    calib = Calibration.from_file(os.path.join(REAL, 'calib', '000008.txt'))
    annos = read_label(os.path.join(REAL, 'label_2', '000008.txt'))
    return pts, calib, annos


def _file_matrices(path):
    with open(path) as f:
        return {ln.split(':')[0]: np.array([float(v) for v in ln.split(':')[1].split()]) for ln in f if ':' in ln}


def test_unjittered_calibration_is_frame_000008(tmp_path):
    calib, shape = sample_camera(None, jitter=False)
    calib.to_file(tmp_path / 'c.txt')
    ours, ref = _file_matrices(tmp_path / 'c.txt'), _file_matrices(os.path.join(REAL, 'calib', '000008.txt'))
    assert list(ours) == list(ref)
    for k in ref:
        np.testing.assert_allclose(ours[k], ref[k], rtol=1e-9, atol=1e-12, err_msg=k)
    assert shape == (375, 1242)


def test_jittered_calibration_stays_close(real):
    _, ref, _ = real
    for i in range(5):
        calib, _ = sample_camera(np.random.default_rng(i))
        assert abs(calib.P2[0, 0] / ref.P2[0, 0] - 1) < 0.02
        r = calib.V2C[:, :3] @ ref.V2C[:, :3].T                 # relative rotation
        angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
        assert angle < 1.0
        np.testing.assert_allclose(calib.V2C[:, :3] @ calib.V2C[:, :3].T, np.eye(3), atol=1e-5)


def test_fov_points_and_reflectance_like_the_real_frame(real):
    pts, _, _ = real
    n_fov, refl = [], []
    for i in range(4):
        fr = generate_frame(0, i)
        m = fr.calib.fov_flag(fr.scan.points, fr.image_shape)
        n_fov.append(m.sum())
        refl.append(fr.scan.points[m, 3])
        # the full scan is about 7x the camera-FOV part, as in KITTI (about 120k vs 17-20k)
        assert 80_000 < len(fr.scan.points) < 140_000
    assert 0.6 * len(pts) < np.mean(n_fov) < 1.4 * len(pts)
    refl = np.concatenate(refl)
    assert abs(np.median(refl) - np.median(pts[:, 3])) < 0.1
    assert refl.max() > 0.9 and (refl == 0).mean() > 0.01


def test_points_on_cars_like_the_real_frame(real):
    """The unoccluded real cars of 000008 at 21.9 m (173 points) and 34.3 m (55 points) against
    the same car alone in a synthetic scan at the same position and heading (about 175 and 100): within a
    factor 2."""
    pts, calib, annos = real
    m = annos['name'] == 'Car'
    cam = np.concatenate([annos['location'][m], annos['dimensions'][m], annos['rotation_y'][m, None]], axis=1)
    boxes = boxes3d_kitti_camera_to_lidar(cam, calib)
    inside = points_in_boxes_mask(pts[:, :3], boxes)
    checked = 0
    for k in np.flatnonzero(annos['occluded'][m] == 0):
        b = boxes[k]
        n_real = inside[k].sum()
        counts = []
        for seed in range(6):
            rng = np.random.default_rng(seed)
            scene = Scene(ground=flat_ground())
            scene.add('Car', shapes.make_car(b[3], b[4], b[5], rng), b[:2], b[6], b[3:6])
            counts.append((LidarModel().scan(scene, rng).group == 0).sum())
        assert n_real / 2 < np.median(counts) < 2 * n_real, (np.hypot(*b[:2]), n_real, counts)
        checked += 1
    assert checked == 2
