"""Augmentation and processor invariants: world transforms, GT sampling, range mask, point sampling."""
import os
import pickle

import numpy as np
import pytest

from pdmssd.config import resolve_module
from pdmssd.datasets.augmentor import DataAugmentor
from pdmssd.datasets.augmentor.world_transforms import flip_along_x, flip_along_y, rotate_scene, scale_scene
from pdmssd.datasets.kitti.eval import bev_box_iou
from pdmssd.datasets.processor import sample_point_indices
from pdmssd.registry import AUGMENTORS, PROCESSORS
from pdmssd.utils import box_utils


def random_boxes(rng, n, spread=30.0):
    xy = rng.uniform(-spread, spread, (n, 2))
    z = rng.uniform(-1.5, 0.5, (n, 1))
    dims = rng.uniform(0.5, 4.5, (n, 3))
    h = rng.uniform(-np.pi, np.pi, (n, 1))
    return np.concatenate([xy, z, dims, h], 1).astype(np.float64)


def points_in(rng, box, n, shrink=0.98):
    """n points uniformly inside ``box`` (shrunk so that rounding cannot move them out)."""
    local = rng.uniform(-0.5, 0.5, (n, 3)) * box[3:6] * shrink
    c, s = np.cos(box[6]), np.sin(box[6])
    x = local[:, 0] * c - local[:, 1] * s + box[0]
    y = local[:, 0] * s + local[:, 1] * c + box[1]
    return np.stack([x, y, local[:, 2] + box[2]], 1)


def lidar_bev_iou(a, b):
    """Independent rotated BEV IoU (EVAL's clipping code); LiDAR (x, y, dx, dy, heading) maps to its
    (x, z, l, w, ry) with ry = -heading, which gives the same rectangle."""
    return bev_box_iou(np.c_[a[:, 0], a[:, 1], a[:, 3], a[:, 4], -a[:, 6]],
                       np.c_[b[:, 0], b[:, 1], b[:, 3], b[:, 4], -b[:, 6]])


def test_bev_overlap_agrees_with_rotated_iou():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 60, 8), random_boxes(rng, 50, 8)
    iou = lidar_bev_iou(a, b)
    ov = box_utils.boxes_bev_overlap(a, b)
    clear = (iou > 1e-6) | (iou == 0)
    assert clear.mean() > 0.99 and ov.any() and (~ov).any()
    np.testing.assert_array_equal(ov[clear], iou[clear] > 0)
    np.testing.assert_allclose(np.diag(lidar_bev_iou(a, a)), 1.0)
    touching = np.array([[0, 0, 0, 2, 2, 1, 0], [2, 0, 0, 2, 2, 1, 0]], float)
    assert not box_utils.boxes_bev_overlap(touching[:1], touching[1:])[0, 0]


def test_bev_overlap_of_a_nan_box_is_every_near_box():
    boxes = np.array([[0, 0, 0, 2, 2, 1, 0], [1, 0, 0, 2, 2, 1, 0], [30, 0, 0, 2, 2, 1, 0]], float)
    for col in (0, 3, 4, 6):     # a NaN in what the footprint reads: kept as overlapping every box it may reach
        bad = boxes[:1].copy()
        bad[0, col] = np.nan     # a NaN centre or size reaches every box; a NaN heading only those near it
        assert box_utils.boxes_bev_overlap(bad, boxes)[0].tolist() == [True, True, col != 6]
    bad = boxes[:1].copy()
    bad[0, 2] = np.nan                       # z is not part of the footprint
    assert box_utils.boxes_bev_overlap(bad, boxes)[0].tolist() == [True, True, False]


def test_points_in_boxes_mask_equals_the_brute_force_rule():
    rng = np.random.default_rng(5)
    boxes = random_boxes(rng, 30, 8)
    pts = np.c_[rng.uniform(-12, 12, (20000, 2)), rng.uniform(-3, 3, 20000)]
    pts[:2000] = np.concatenate([points_in(rng, b, 67) for b in boxes])[:2000]
    # points exactly on faces, edges and at the margin: the strict / non-strict comparisons decide
    b0, c, s = boxes[0], np.cos(boxes[0, 6]), np.sin(boxes[0, 6])
    local = np.array([[b0[3] / 2, 0, 0], [0, b0[4] / 2 + 0.01, 0], [0, 0, b0[5] / 2], [b0[3] / 2 + 0.01, 0, 0]])
    pts[2000:2004] = np.c_[local[:, 0] * c - local[:, 1] * s + b0[0], local[:, 0] * s + local[:, 1] * c + b0[1],
                           local[:, 2] + b0[2]]
    for margin in (0.01, 0.0, 0.3):
        d = pts[None, :, :] - boxes[:, None, :3]
        c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
        lx, ly = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
        ref = ((np.abs(d[..., 2]) <= boxes[:, 5:6] / 2) & (np.abs(lx) < boxes[:, 3:4] / 2 + margin)
               & (np.abs(ly) < boxes[:, 4:5] / 2 + margin))
        got = box_utils.points_in_boxes_mask(pts, boxes, margin=margin)
        assert got.shape == (30, 20000) and got[:, :2000].any(0).all() and (got.sum(0) > 1).any()
        np.testing.assert_array_equal(got, ref)
        np.testing.assert_array_equal(box_utils.points_in_boxes_owner(pts, boxes, margin=margin),
                                      np.where(ref.any(0), ref.argmax(0), -1))
    assert box_utils.points_in_boxes_mask(pts[:0], boxes).shape == (30, 0)
    assert box_utils.points_in_boxes_mask(pts, boxes[:0]).shape == (0, 20000)
    assert (box_utils.points_in_boxes_owner(pts, boxes[:0]) == -1).all()


@pytest.mark.parametrize('flip', [flip_along_x, flip_along_y])
def test_flip_twice_is_identity(flip):
    rng = np.random.default_rng(1)
    boxes = random_boxes(rng, 10).astype(np.float32)
    pts = rng.normal(size=(100, 4)).astype(np.float32)
    p1, b1 = flip(pts, boxes)
    assert not np.allclose(p1, pts)
    p2, b2 = flip(p1, b1)
    np.testing.assert_array_equal(p2, pts)
    np.testing.assert_allclose(b2[:, :6], boxes[:, :6])
    np.testing.assert_allclose(box_utils.limit_period(b2[:, 6] - boxes[:, 6]), 0, atol=1e-6)


def test_transforms_keep_points_inside_their_boxes():
    rng = np.random.default_rng(2)
    boxes = random_boxes(rng, 8)
    boxes[:, :2] = np.arange(8)[:, None] * np.array([[10.0, 0.0]]) + np.array([[-40.0, 5.0]])   # disjoint
    inside = np.concatenate([points_in(rng, b, 50) for b in boxes])
    owner = np.repeat(np.arange(8), 50)
    outside = rng.uniform(-60, 60, (400, 3))
    outside = outside[~box_utils.points_in_boxes_mask(outside, box_utils.enlarge_box3d(boxes, [0.2] * 3)).any(0)]
    pts = np.concatenate([inside, outside]).astype(np.float32)
    cases = [lambda p, b: flip_along_x(p, b), lambda p, b: flip_along_y(p, b),
             lambda p, b: rotate_scene(p, b, 0.7), lambda p, b: rotate_scene(p, b, -2.9),
             lambda p, b: scale_scene(p, b, 0.95), lambda p, b: scale_scene(p, b, 1.05)]
    for fn in cases:
        p, b = fn(pts.copy(), boxes.astype(np.float32).copy())
        m = box_utils.points_in_boxes_mask(p, b, margin=0.0)
        assert np.all(m[owner, np.arange(len(inside))])
        assert m.sum() == len(inside)                    # outside points stay outside


def test_world_augmentors_use_given_rng_and_ranges():
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 5).astype(np.float32)
    pts = rng.normal(size=(50, 4)).astype(np.float32)
    rot = AUGMENTORS.build(resolve_module({'NAME': 'random_world_rotation', 'WORLD_ROT_ANGLE': [-0.3, 0.3]},
                                          'AUGMENTORS', 'aug'))
    scl = AUGMENTORS.build(resolve_module({'NAME': 'random_world_scaling'}, 'AUGMENTORS', 'aug'))
    for seed in range(20):
        d = rot({'points': pts.copy(), 'gt_boxes': boxes.copy()}, np.random.default_rng(seed))
        angle = d['gt_boxes'][:, 6] - boxes[:, 6]
        assert np.all(np.abs(angle) <= 0.3 + 1e-6) and np.allclose(angle, angle[0], atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(d['points'][:, :2], axis=1),
                                   np.linalg.norm(pts[:, :2], axis=1), rtol=1e-5)
        d = scl({'points': pts.copy(), 'gt_boxes': boxes.copy()}, np.random.default_rng(seed))
        s = d['gt_boxes'][:, 3] / boxes[:, 3]
        assert 0.95 <= s[0] <= 1.05 and np.allclose(d['points'][:, :3], pts[:, :3] * s[0], rtol=1e-5)
        np.testing.assert_array_equal(d['points'][:, 3], pts[:, 3])
    a = rot({'points': pts.copy(), 'gt_boxes': boxes.copy()}, np.random.default_rng(5))
    b = rot({'points': pts.copy(), 'gt_boxes': boxes.copy()}, np.random.default_rng(5))
    np.testing.assert_array_equal(a['points'], b['points'])


def _make_db(root, rng, n_per_class=40):
    """A database of random objects with marked points (intensity 0.9) spread over a 80 m square."""
    os.makedirs(os.path.join(root, 'gt_database'), exist_ok=True)
    db = {}
    for cls, (l, w, h) in {'Car': (3.9, 1.6, 1.5), 'Pedestrian': (0.8, 0.6, 1.7)}.items():
        for i in range(n_per_class):
            box = np.array([rng.uniform(0, 60), rng.uniform(-30, 30), -0.8, l, w, h, rng.uniform(-3, 3)], np.float32)
            n = int(rng.integers(0, 30))
            pts = np.c_[points_in(rng, box.astype(np.float64), n) - box[:3], np.full(n, 0.9)].astype(np.float32)
            rel = os.path.join('gt_database', f'x_{cls}_{i}.bin')
            pts.tofile(os.path.join(root, rel))
            db.setdefault(cls, []).append({'name': cls, 'path': rel, 'image_idx': 'x', 'gt_idx': i, 'box3d_lidar': box,
                                           'num_points_in_gt': n, 'difficulty': int(i % 4 == 0) - 1 if cls == 'Car'
                                           else 0, 'bbox': np.zeros(4), 'score': -1.0})
    with open(os.path.join(root, 'db.pkl'), 'wb') as f:
        pickle.dump(db, f)
    return db


def test_gt_sampling_invariants(tmp_path):
    rng = np.random.default_rng(4)
    db = _make_db(str(tmp_path), rng)
    cfg = resolve_module({'NAME': 'gt_sampling', 'DB_INFO_PATH': ['db.pkl'],
                          'PREPARE': {'filter_by_min_points': ['Car:5', 'Pedestrian:5'], 'filter_by_difficulty': [-1]},
                          'SAMPLE_GROUPS': ['Car:15', 'Pedestrian:10']}, 'AUGMENTORS', 'aug')
    sampler = AUGMENTORS.build(cfg, root_path=str(tmp_path), class_names=['Car', 'Pedestrian'])
    usable = {(e['name'], e['gt_idx']) for c in db.values() for e in c if e['num_points_in_gt'] >= 5
              and not (e['name'] == 'Car' and e['difficulty'] == -1)}
    assert len(sampler.db_infos['Car']) + len(sampler.db_infos['Pedestrian']) == len(usable)
    scene_boxes = np.array([[10, 0, -0.8, 3.9, 1.6, 1.5, 0.2], [20, 5, -0.8, 4.5, 1.8, 1.6, 1.0],
                            [30, -5, -0.5, 6.0, 2.5, 2.5, 0.0]], np.float32)
    scene_names = np.array(['Car', 'Car', 'Van'])
    total_pasted = 0
    for seed in range(15):
        srng = np.random.default_rng(seed)
        scene_pts = np.c_[srng.uniform([0, -30, -2], [60, 30, 1], (3000, 3)), np.full(3000, 0.1)].astype(np.float32)
        d = {'points': scene_pts, 'gt_boxes': scene_boxes.copy(), 'gt_names': scene_names.copy(),
             'gt_boxes_mask': np.isin(scene_names, ['Car', 'Pedestrian']), 'frame_id': 's'}
        d = sampler(d, srng)
        boxes, names = d['gt_boxes'], d['gt_names']
        assert len(boxes) == len(names) == len(d['gt_boxes_mask'])
        assert 'Van' not in names                                       # non-target boxes dropped ...
        pasted = boxes[2:]
        total_pasted += len(pasted)
        # ... but they were collision partners: no pasted box overlaps any scene box (Van included) or another
        all_boxes = np.concatenate([scene_boxes, pasted]).astype(np.float64)
        iou = lidar_bev_iou(all_boxes, all_boxes)
        np.fill_diagonal(iou, 0)
        assert iou.max() == 0
        assert (names == 'Car').sum() <= 15 and (names == 'Pedestrian').sum() <= 10   # LIMIT_WHOLE_SCENE
        # scene points inside pasted boxes were removed; pasted points (0.9) come first and lie in their boxes
        n_obj = int((d['points'][:, 3] == 0.9).sum())
        assert np.all(d['points'][:n_obj, 3] == 0.9) and np.all(d['points'][n_obj:, 3] == 0.1)
        if len(pasted):
            m = box_utils.points_in_boxes_mask(d['points'][n_obj:], pasted)
            assert not m.any()
            assert box_utils.points_in_boxes_mask(d['points'][:n_obj], pasted).any(0).all()
        for b in pasted:
            match = [e for c in db.values() for e in c if np.allclose(e['box3d_lidar'], b)]
            assert match and (match[0]['name'], match[0]['gt_idx']) in usable
    assert total_pasted > 20


def test_augmentor_pipeline_wraps_heading_and_respects_disable(tmp_path):
    cfg = resolve_module({'DATASET': 'KittiDataset', 'DATA_AUGMENTOR': {
        'DISABLE_AUG_LIST': ['random_world_scaling'],
        'AUG_CONFIG_LIST': [{'NAME': 'random_world_rotation', 'WORLD_ROT_ANGLE': [3.0, 3.1]},
                            {'NAME': 'random_world_scaling'}]}}, 'DATASETS', 'DATA_CONFIG').DATA_AUGMENTOR
    aug = DataAugmentor(cfg, str(tmp_path), ['Car'])
    assert aug.names == ['random_world_rotation']
    boxes = np.array([[5, 0, 0, 4, 2, 1.5, 3.0], [8, 1, 0, 4, 2, 1.5, 0.0]], np.float32)
    d = aug({'points': np.zeros((4, 4), np.float32), 'gt_boxes': boxes, 'gt_names': np.array(['Car', 'Van']),
             'gt_boxes_mask': np.array([True, False])}, np.random.default_rng(0))
    assert d['gt_boxes'].shape == (1, 7) and -np.pi <= d['gt_boxes'][0, 6] < np.pi
    assert 'gt_boxes_mask' not in d


def test_range_mask_rules():
    pcr = [0, -40, -3, 70.4, 40, 1]
    boxes = np.array([[70.0, 0, 0, 2, 2, 2, 0],       # centre in, some corners out
                      [71.0, 0, 0, 4, 2, 2, 0],       # centre out, corners in
                      [10.0, 0, 3.5, 2, 2, 2, 0],     # above the z range: corners in BEV but not in 3-D
                      [80.0, 0, 0, 2, 2, 2, 0]], np.float32)
    center = box_utils.mask_boxes_outside_range(boxes, pcr, use_center_to_filter=True)
    bev = box_utils.mask_boxes_outside_range(boxes, pcr, use_z=False)
    full = box_utils.mask_boxes_outside_range(boxes, pcr, use_z=True)
    assert center.tolist() == [True, False, False, False]
    assert bev.tolist() == [True, True, True, False]
    assert full.tolist() == [True, True, False, False]
    proc = PROCESSORS.build(resolve_module({'NAME': 'mask_points_and_boxes_outside_range', 'USE_CENTER_TO_FILTER': False,
                                            'CORNERS_USE_Z': True}, 'PROCESSORS', 'p'),
                            point_cloud_range=np.array(pcr, np.float32), training=True)
    pts = np.array([[0, 0, 5, 1], [70.4, 40, -9, 1], [70.5, 0, 0, 1], [1, -40.1, 0, 1]], np.float32)
    d = proc({'points': pts, 'gt_boxes': np.c_[boxes, np.ones(4)], 'frame_id': 'f'})
    assert d['points'].tolist() == pts[:2].tolist()            # inclusive bounds, z not filtered
    assert len(d['gt_boxes']) == 2


def test_sample_points_rule():
    rng = np.random.default_rng(0)
    near = rng.uniform(-20, 20, (500, 3))
    far = np.c_[rng.uniform(45, 60, (30, 1)), rng.uniform(-5, 5, (30, 2))]
    pts = np.concatenate([near, far])
    idx = sample_point_indices(pts, 100, np.random.default_rng(1))
    assert len(idx) == 100 and len(set(idx)) == 100
    assert set(range(500, 530)) <= set(idx)                    # all far points kept
    idx = sample_point_indices(pts[:50], 20, np.random.default_rng(1))
    assert len(set(idx)) == 20                                 # all near: plain subsample without replacement
    few = sample_point_indices(pts[:7], 64, np.random.default_rng(2))
    assert len(few) == 64 and set(few) == set(range(7))        # padding with replacement keeps every point
    one = sample_point_indices(pts[:1], 16, np.random.default_rng(2))
    assert one.tolist() == [0] * 16
    np.testing.assert_array_equal(sample_point_indices(pts, 100, np.random.default_rng(9)),
                                  sample_point_indices(pts, 100, np.random.default_rng(9)))
    with pytest.raises(ValueError, match='no points'):
        sample_point_indices(pts[:0], 16, rng)


def test_gt_sampling_road_plane(tmp_path):
    from pdmssd.datasets.kitti.calibration import Calibration
    calib = Calibration.from_file(os.path.join(os.path.dirname(__file__), 'data', 'kitti', 'training', 'calib',
                                               '000008.txt'))
    rng = np.random.default_rng(6)
    _make_db(str(tmp_path), rng)
    cfg = resolve_module({'NAME': 'gt_sampling', 'DB_INFO_PATH': ['db.pkl'], 'USE_ROAD_PLANE': True,
                          'SAMPLE_GROUPS': ['Car:6']}, 'AUGMENTORS', 'aug')
    sampler = AUGMENTORS.build(cfg, root_path=str(tmp_path), class_names=['Car'])
    plane = np.array([0.0, -1.0, 0.0, 1.65], np.float32)        # rect y = 1.65 m: the ground, normal up
    d = {'points': np.zeros((0, 4), np.float32), 'gt_boxes': np.zeros((0, 7), np.float32),
         'gt_names': np.zeros(0, str), 'road_plane': plane, 'calib': calib, 'frame_id': 'p'}
    d = sampler(d, np.random.default_rng(0))
    boxes = d['gt_boxes']
    assert len(boxes) > 0
    bottom = boxes[:, :3].astype(np.float64).copy()
    bottom[:, 2] -= boxes[:, 5] / 2
    # bottom centres lie on the plane up to the small rect/LiDAR tilt over the box height
    np.testing.assert_allclose(calib.lidar_to_rect(bottom)[:, 1], 1.65, atol=0.03)
    # object points moved with their box: still inside
    assert box_utils.points_in_boxes_mask(d['points'], boxes).any(0).all()
    d['road_plane'] = None
    with pytest.raises(ValueError, match='USE_ROAD_PLANE'):
        sampler({**d, 'gt_boxes': np.zeros((0, 7), np.float32), 'gt_names': np.zeros(0, str)},
                np.random.default_rng(1))


def test_gt_sampling_stateless_mode_depends_on_seed_only(tmp_path):
    rng = np.random.default_rng(7)
    _make_db(str(tmp_path), rng)
    cfg = resolve_module({'NAME': 'gt_sampling', 'DB_INFO_PATH': ['db.pkl'], 'SAMPLE_GROUPS': ['Car:8']},
                         'AUGMENTORS', 'aug')
    sampler = AUGMENTORS.build(cfg, root_path=str(tmp_path), class_names=['Car'])

    def frame():
        return {'points': np.zeros((0, 4), np.float32), 'gt_boxes': np.zeros((0, 7), np.float32),
                'gt_names': np.zeros(0, str), 'frame_id': 'f'}
    stateful = [sampler(frame(), np.random.default_rng(1))['gt_boxes'] for _ in range(2)]
    assert not np.array_equal(stateful[0], stateful[1])          # OpenPCDet: the permutation pointer moved on
    sampler.stateless = True
    a = sampler(frame(), np.random.default_rng(1))['gt_boxes']
    sampler(frame(), np.random.default_rng(2))
    b = sampler(frame(), np.random.default_rng(1))['gt_boxes']
    np.testing.assert_array_equal(a, b)
    assert len(a) > 0


def test_gt_sampling_point_cache_changes_no_frame_and_keeps_its_limit(tmp_path):
    """The in-memory database cache changes no frame (the same frames with it off, on and nearly full over three
    passes), holds read-only arrays (a paste copies them) and stays within POINT_CACHE_MB."""
    _make_db(str(tmp_path), np.random.default_rng(3))
    samplers = {}
    for mb in (0, 256, 0.0005):   # off, on, room for a few objects (524 bytes; an object is up to 29 x 16 bytes)
        cfg = resolve_module({'NAME': 'gt_sampling', 'DB_INFO_PATH': ['db.pkl'], 'SAMPLE_GROUPS': ['Car:10'],
                              'POINT_CACHE_MB': mb}, 'AUGMENTORS', 'aug')
        samplers[mb] = AUGMENTORS.build(cfg, root_path=str(tmp_path), class_names=['Car'])
        samplers[mb].stateless = True
    scene = np.c_[np.random.default_rng(0).uniform([0, -30, -2], [60, 30, 1], (2000, 3)), np.full(2000, 0.1)]
    for epoch in range(3):
        for seed in range(6):
            out = [samplers[mb]({'points': scene.astype(np.float32), 'gt_boxes': np.zeros((0, 7), np.float32),
                                 'gt_names': np.zeros(0, str), 'frame_id': 'f'}, np.random.default_rng(seed))
                   for mb in samplers]
            for d in out[1:]:
                np.testing.assert_array_equal(d['points'], out[0]['points'])
                np.testing.assert_array_equal(d['gt_boxes'], out[0]['gt_boxes'])
    on, tiny, off = samplers[256], samplers[0.0005], samplers[0]
    assert len(on._cache) > 10 and not off._cache
    assert tiny._cache_bytes <= 0.0005 * 2 ** 20 and len(tiny._cache) < len(on._cache)
    cached = next(iter(on._cache.values()))
    assert not cached.flags.writeable
