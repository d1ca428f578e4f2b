"""The domain-robustness augmentors (random_object_scaling, object_size_normalization, random_world_translation,
random_intensity_drop): hand-computed geometry, the hidden-point and overlap rules, determinism, and bad keys."""
import numpy as np
import pytest

from pdmssd.config import load_config, resolve_module
from pdmssd.datasets.augmentor import DataAugmentor
from pdmssd.datasets.augmentor.object_transforms import resize_objects
from pdmssd.registry import AUGMENTORS
from conftest import REPO_ROOT


def _build(name, **keys):
    cfg = resolve_module({'NAME': name, **keys}, 'AUGMENTORS', 'aug')
    return AUGMENTORS.build(cfg, root_path=None, class_names=['Car', 'Pedestrian', 'Cyclist'])


def _car_scene():
    """A car box rotated by 30 deg with its bottom at z = -1.7, four points inside it, one ground point beside it
    that a 20 % larger box covers, and one far point."""
    box = np.array([[10.0, 2.0, -1.7 + 0.75, 4.0, 1.6, 1.5, np.pi / 6]], np.float32)
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    local = np.array([[1.5, 0.5, 0.2], [-1.0, -0.6, 1.4], [0.0, 0.0, 0.75], [1.9, 0.7, 0.05]])
    world = np.c_[10 + local[:, 0] * c - local[:, 1] * s, 2 + local[:, 0] * s + local[:, 1] * c, -1.7 + local[:, 2]]
    beside = [10 + 2.2 * c, 2 + 2.2 * s, -1.6]          # 0.2 m beyond the front face, 10 cm above the bottom
    pts = np.c_[np.r_[world, [beside], [[30.0, -5.0, -1.7]]], np.full(6, 0.5)].astype(np.float32)
    return pts, box, local


def test_resize_scales_points_in_the_box_frame_about_the_bottom_centre():
    pts, box, local = _car_scene()
    out, new = resize_objects(pts, box, [[1.2, 1.1, 0.9]])
    np.testing.assert_allclose(new[0, 3:6], [4.8, 1.76, 1.35], rtol=1e-6)
    assert new[0, 2] - new[0, 5] / 2 == pytest.approx(-1.7, abs=1e-6)       # the bottom stays on the road
    np.testing.assert_allclose(new[0, [0, 1, 6]], box[0, [0, 1, 6]])
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    exp = local * [1.2, 1.1, 0.9]
    exp_world = np.c_[10 + exp[:, 0] * c - exp[:, 1] * s, 2 + exp[:, 0] * s + exp[:, 1] * c, -1.7 + exp[:, 2]]
    np.testing.assert_allclose(out[:4, :3], exp_world, atol=1e-5)
    assert len(out) == 5                                   # the ground point the grown car now covers is removed
    np.testing.assert_allclose(out[4], pts[5])             # the far point is untouched
    np.testing.assert_allclose(out[:, 3], 0.5)             # features unchanged


def test_resize_keeps_the_size_of_an_object_that_would_overlap_its_neighbour():
    boxes = np.array([[10.0, 0.0, -0.95, 4.0, 1.6, 1.5, 0.0], [14.3, 0.0, -0.95, 4.0, 1.6, 1.5, 0.0]], np.float32)
    pts = np.array([[11.9, 0.0, -1.0, 0.3], [12.4, 0.0, -1.0, 0.3]], np.float32)  # one point in each car
    out, new = resize_objects(pts, boxes, [[1.2, 1.0, 1.0], [1.0, 1.0, 1.0]])
    np.testing.assert_allclose(new, boxes)                 # 0.3 m apart: 0.4 m longer would reach the neighbour
    np.testing.assert_allclose(out, pts)
    out, new = resize_objects(pts, boxes, [[1.05, 1.0, 1.0], [1.0, 1.0, 1.0]])   # 10 cm longer: fits
    assert new[0, 3] == pytest.approx(4.2)


def test_random_object_scaling_draws_one_factor_per_object_and_is_seeded():
    pts, box, _ = _car_scene()
    aug = _build('random_object_scaling', SCALE_UNIFORM_NOISE=[0.8, 1.2])
    d1 = aug({'points': pts.copy(), 'gt_boxes': box.copy(), 'gt_names': np.array(['Car'])}, np.random.default_rng(3))
    d2 = aug({'points': pts.copy(), 'gt_boxes': box.copy(), 'gt_names': np.array(['Car'])}, np.random.default_rng(3))
    np.testing.assert_array_equal(d1['gt_boxes'], d2['gt_boxes'])
    f = d1['gt_boxes'][0, 3:6] / box[0, 3:6]
    assert 0.8 <= f[0] <= 1.2 and np.allclose(f, f[0], rtol=1e-5)       # the same factor on l, w, h
    with pytest.raises(ValueError, match='SCALE_UNIFORM_NOISE'):
        _build('random_object_scaling', SCALE_UNIFORM_NOISE=[1.2, 0.8])


def test_object_size_normalization_adds_the_class_delta():
    pts, box, _ = _car_scene()
    boxes = np.r_[box, [[20.0, -3.0, -0.8, 0.8, 0.6, 1.8, 0.0]]].astype(np.float32)
    aug = _build('object_size_normalization', SIZE_DELTA={'Car': [-0.4, 0.1, 0.0]})
    d = aug({'points': pts, 'gt_boxes': boxes, 'gt_names': np.array(['Car', 'Pedestrian'])}, None)
    np.testing.assert_allclose(d['gt_boxes'][0, 3:6], [3.6, 1.7, 1.5], rtol=1e-6)
    np.testing.assert_allclose(d['gt_boxes'][1], boxes[1])                # Pedestrian not listed: unchanged
    with pytest.raises(ValueError, match=r"SIZE_DELTA\['Car'\]"):
        _build('object_size_normalization', SIZE_DELTA={'Car': [0.1, 0.2]})
    bad = _build('object_size_normalization', SIZE_DELTA={'Car': [-4.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match='at or below 5 cm'):
        bad({'points': pts, 'gt_boxes': box, 'gt_names': np.array(['Car'])}, None)


def test_random_world_translation_moves_points_and_boxes_by_one_offset():
    pts, box, _ = _car_scene()
    aug = _build('random_world_translation', NOISE_TRANSLATE_STD=[0.0, 0.0, 0.05])
    d = aug({'points': pts.copy(), 'gt_boxes': box.copy()}, np.random.default_rng(0))
    dz = np.random.default_rng(0).normal(0.0, 1.0, 3)[2] * 0.05
    np.testing.assert_allclose(d['points'][:, 2] - pts[:, 2], dz, atol=1e-6)
    np.testing.assert_allclose(d['points'][:, :2], pts[:, :2])
    np.testing.assert_allclose(d['gt_boxes'][0, 2] - box[0, 2], dz, atol=1e-6)
    np.testing.assert_allclose(d['gt_boxes'][0, 3:], box[0, 3:])
    with pytest.raises(ValueError, match='NOISE_TRANSLATE_STD'):
        _build('random_world_translation', NOISE_TRANSLATE_STD=[0.0, -1.0, 0.1])


def test_random_intensity_drop_zeroes_a_share_of_the_reflectance_only():
    rng = np.random.default_rng(1)
    pts = np.c_[rng.normal(size=(20000, 3)), rng.uniform(0.1, 1.0, 20000)].astype(np.float32)
    aug = _build('random_intensity_drop', DROP_SHARE=[0.3, 0.3])
    d = aug({'points': pts.copy()}, np.random.default_rng(2))
    assert 0.28 < (d['points'][:, 3] == 0).mean() < 0.32
    np.testing.assert_array_equal(d['points'][:, :3], pts[:, :3])
    with pytest.raises(ValueError, match='FEATURE_INDEX'):
        _build('random_intensity_drop', FEATURE_INDEX=2)
    with pytest.raises(ValueError, match='no column'):
        _build('random_intensity_drop')({'points': pts[:, :3]}, np.random.default_rng(0))


def test_the_synthetic_training_recipe_lists_the_domain_augmentors_in_order():
    cfg = load_config(f'{REPO_ROOT}/cfgs/kitti_models/pdm_ssd_cpu.yaml')
    names = [a['NAME'] for a in cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST]
    assert names == ['gt_sampling', 'object_size_normalization', 'random_object_scaling', 'random_world_flip',
                     'random_world_rotation', 'random_world_scaling', 'random_world_translation',
                     'random_intensity_drop']
    aug_cfg = dict(cfg.DATA_CONFIG.DATA_AUGMENTOR)
    aug_cfg['AUG_CONFIG_LIST'] = aug_cfg['AUG_CONFIG_LIST'][1:]           # no GT database here
    aug = DataAugmentor(aug_cfg, None, cfg.CLASS_NAMES)
    pts, box, _ = _car_scene()
    d = aug({'points': pts, 'gt_boxes': box, 'gt_names': np.array(['Car']),
             'gt_boxes_mask': np.array([True])}, np.random.default_rng(0))
    assert d['gt_boxes'].shape == (1, 7) and d['points'].shape[1] == 4
