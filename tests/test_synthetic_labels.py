"""Synthetic KITTI labels: visibility rules, truncation, occlusion, 2D boxes, DontCare, round trip."""
import numpy as np
import pytest

from pdmssd.datasets.kitti.calibration import Calibration
from pdmssd.datasets.kitti.kitti_label import read_label
from pdmssd.datasets.synthetic import shapes
from pdmssd.datasets.synthetic.camera import render_image, sample_camera
from pdmssd.datasets.synthetic.generate import generate_frame
from pdmssd.datasets.synthetic.labels import compute_labels, occlusion_level
from pdmssd.datasets.synthetic.scene import Scene, flat_ground
from pdmssd.datasets.synthetic.sensor import LidarModel
from pdmssd.datasets.synthetic.writer import write_frame
from pdmssd.utils.box_utils import (boxes3d_kitti_camera_to_imageboxes, boxes3d_kitti_camera_to_lidar,
                                    limit_period)

CAR = (3.9, 1.6, 1.5)
CALIB, SHAPE = sample_camera(None, jitter=False)   # exactly frame 000008's calibration


def _label(objs, seed=0):
    """objs = [(name, (x, y), yaw, (l, w, h))] on flat ground -> (annos, boxes_lidar, obj_index, scan)."""
    scene = Scene(ground=flat_ground())
    for name, xy, yaw, size in objs:
        scene.add(name, shapes.CLASS_BUILDERS[name](*size, np.random.default_rng(7)), xy, yaw, size)
    scan = LidarModel().scan(scene, np.random.default_rng(seed), az_offset=0.0)
    annos, boxes, idx = compute_labels(scene, scan, CALIB, SHAPE)
    return annos, boxes, idx, scan


def _cam_boxes(annos):
    m = annos['name'] != 'DontCare'
    return np.concatenate([annos['location'][m], annos['dimensions'][m], annos['rotation_y'][m, None]], axis=1)


def test_only_objects_in_the_image_are_labelled():
    annos, boxes, idx, scan = _label([('Car', (12, 0), 0.3, CAR), ('Car', (5, 20), 0.0, CAR),
                                      ('Car', (-15, 0), 0.0, CAR), ('Pedestrian', (8, -2), 1.0, (0.8, 0.6, 1.75))])
    assert list(annos['name']) == ['Car', 'Pedestrian']
    assert list(idx) == [0, 3]
    # the unlabelled cars beside and behind the sensor still produce points (360 deg scan)
    assert (scan.group == 1).sum() > 100 and (scan.group == 2).sum() > 100
    assert np.all(annos['truncated'] == 0) and np.all(annos['occluded'] == 0)


def test_bbox_matches_projected_corners_and_alpha():
    annos, boxes, _, _ = _label([('Car', (12, 1), 0.3, CAR), ('Cyclist', (20, -3), 2.0, (1.8, 0.6, 1.75))])
    ref = boxes3d_kitti_camera_to_imageboxes(_cam_boxes(annos), CALIB, SHAPE)
    np.testing.assert_allclose(annos['bbox'], ref, atol=1e-6)
    loc = annos['location']
    expect = limit_period(annos['rotation_y'] - np.arctan2(loc[:, 0], loc[:, 2]))
    np.testing.assert_allclose(annos['alpha'], expect, atol=1e-9)
    assert np.all(np.abs(annos['rotation_y']) <= np.pi)


def test_truncation_grows_towards_the_image_edge():
    truncs = []
    for y in (4.0, 7.0, 8.0, 9.0):
        annos = _label([('Car', (10, y), 0.0, CAR)])[0]
        assert list(annos['name']) == ['Car']
        truncs.append(annos['truncated'][0])
        if y >= 7.0:
            assert annos['bbox'][0, 0] == 0.0       # clipped at the left image border
    assert truncs[0] == 0.0
    assert 0.0 < truncs[1] < truncs[2] < truncs[3] < 0.95
    assert 0.55 < truncs[3] < 0.9       # centre near the 40.7 deg FOV edge: most of it outside
    assert len(_label([('Car', (10, 11.0), 0.0, CAR)])[0]['name']) == 0  # > 95 % outside: no label


def test_truncated_object_crossing_the_camera_plane():
    """A car beside the camera that extends behind it gets a clipped box and high truncation."""
    annos = _label([('Car', (2.0, 2.5), 0.0, CAR)])[0]   # spans x = 0.05 .. 3.95 m, camera at x = 0.27
    assert list(annos['name']) == ['Car']
    x1, y1, x2, y2 = annos['bbox'][0]
    assert x1 == 0.0 and 0 < x2 < SHAPE[1] - 1 and y2 == SHAPE[0] - 1
    assert annos['truncated'][0] > 0.5


def test_occlusion_levels_follow_the_visible_fraction():
    levels, fracs = [], []
    for off in (4.0, 1.5, 0.5, 0.0):   # visible fractions ~1.0, 0.6, 0.17, 0.17
        annos, _, idx, scan = _label([('Car', (12, 0), 0.0, CAR), ('Car', (25, off), 0.0, CAR)])
        assert list(idx) == [0, 1]
        assert annos['occluded'][0] == 0
        levels.append(annos['occluded'][1])
        fracs.append(scan.visible[1] / scan.alone[1])
    assert levels == [0, 1, 2, 2]
    assert fracs[0] > fracs[1] > fracs[2] >= fracs[3] - 0.02


def test_occlusion_thresholds():
    assert [occlusion_level(v, 100) for v in (100, 75, 74, 35, 34, 10, 9, 0)] == [0, 0, 1, 1, 2, 2, 3, 3]


def test_hidden_object_is_not_labelled():
    annos, _, idx, scan = _label([('Truck', (10, 0), 0.0, (10.0, 2.6, 3.4)), ('Car', (22, 0), 0.0, CAR)])
    # the car can only be glimpsed under the truck body: unlabelled or occlusion >= 2
    if 1 in idx:
        assert annos['occluded'][list(idx).index(1)] >= 2
    assert scan.visible[1] < 0.35 * scan.alone[1]


def test_far_objects_become_dontcare_rows_after_the_others():
    annos, boxes, idx, _ = _label([('Car', (85, 0), 0.0, CAR), ('Car', (12, 0), 0.0, CAR)])
    assert list(annos['name']) == ['Car', 'DontCare']
    assert list(idx) == [1] and len(boxes) == 1
    assert annos['truncated'][1] == -1 and annos['occluded'][1] == -1 and annos['alpha'][1] == -10
    assert np.all(annos['location'][1] == -1000) and np.all(annos['dimensions'][1] == -1)
    h = annos['bbox'][1, 3] - annos['bbox'][1, 1]
    assert 5 < h < 15


@pytest.mark.parametrize('index', [0, 1, 2])
def test_label_round_trip_through_files(tmp_path, index):
    """label_2 + calib files converted back with box_utils give the generator's LiDAR boxes."""
    fr = generate_frame(21, index)
    img = render_image(fr.scan.points, fr.calib, fr.image_shape)
    write_frame(str(tmp_path), '000000', fr.scan.points, fr.calib, img, fr.plane, fr.annos)
    annos = read_label(tmp_path / 'label_2' / '000000.txt')
    calib = Calibration.from_file(tmp_path / 'calib' / '000000.txt')
    assert len(annos['name']) == len(fr.annos['name'])
    assert (annos['name'] != 'DontCare').sum() == len(fr.boxes_lidar) > 0
    back = boxes3d_kitti_camera_to_lidar(_cam_boxes(annos), calib)
    np.testing.assert_allclose(back[:, :6], fr.boxes_lidar[:, :6], atol=1e-2)
    dyaw = limit_period(back[:, 6] - fr.boxes_lidar[:, 6])
    assert np.abs(dyaw).max() < 1e-2
    # DontCare rows only at the end
    names = list(annos['name'])
    if 'DontCare' in names:
        first = names.index('DontCare')
        assert all(n == 'DontCare' for n in names[first:])
