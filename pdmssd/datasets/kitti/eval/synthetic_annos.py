"""Synthetic but KITTI-like GT / prediction annos for evaluator tests and benchmarks.

Objects are placed in front of a KITTI-like camera (f = 721 px, 1242 x 375 image) without BEV
overlap; their 2D boxes come from projecting the 3D box, so height in pixels, truncation and
hence difficulty vary with depth and position like in real labels. Predictions are jittered
copies of most GT plus some false positives. Deterministic for a given seed.
"""
import math

import numpy as np

from pdmssd.utils.box_utils import boxes3d_to_corners3d_kitti_camera

from ..kitti_label import empty_annos

_F, _CU, _CV, _W, _H = 721.5, 609.6, 172.9, 1242, 375
# class: (probability, mean l, h, w)
_CLASSES = {'Car': (0.68, 3.9, 1.53, 1.63), 'Pedestrian': (0.14, 0.8, 1.76, 0.66),
            'Cyclist': (0.08, 1.76, 1.74, 0.6), 'Van': (0.06, 5.1, 2.2, 1.9),
            'Person_sitting': (0.01, 0.8, 1.3, 0.6), 'Truck': (0.03, 10.0, 3.2, 2.6)}


def project_bbox(loc, dims, ry):
    """Image box of a camera box, clipped to the image. Returns (bbox (4,), truncation, visible)."""
    corners = boxes3d_to_corners3d_kitti_camera(np.array([[*loc, *dims, ry]], np.float64))[0]
    x, y = corners[:, 0], corners[:, 1]
    z = np.maximum(corners[:, 2], 0.1)
    u = _F * x / z + _CU
    v = _F * y / z + _CV
    raw = np.array([u.min(), v.min(), u.max(), v.max()])
    box = np.array([np.clip(raw[0], 0, _W - 1), np.clip(raw[1], 0, _H - 1),
                    np.clip(raw[2], 0, _W - 1), np.clip(raw[3], 0, _H - 1)])
    area_raw = (raw[2] - raw[0]) * (raw[3] - raw[1])
    area = max(box[2] - box[0], 0) * max(box[3] - box[1], 0)
    trunc = 1.0 - area / area_raw if area_raw > 0 else 1.0
    return box, float(np.clip(trunc, 0, 1)), area > 4.0


def _annos(rows, with_score):
    a = empty_annos()
    if not with_score:
        a['num_points_in_gt'] = np.zeros(0, np.int64)
    if not rows:
        return a
    a['name'] = np.array([r['name'] for r in rows])
    for k in ('truncated', 'occluded', 'alpha', 'rotation_y'):
        a[k] = np.array([r[k] for r in rows], np.float64)
    for k in ('bbox', 'dimensions', 'location'):
        a[k] = np.array([r[k] for r in rows], np.float64).reshape(-1, 4 if k == 'bbox' else 3)
    a['score'] = np.array([r['score'] for r in rows], np.float64) if with_score else -np.ones(len(rows))
    if not with_score:
        a['num_points_in_gt'] = np.array([r['num_points_in_gt'] for r in rows], np.int64)
    return a


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def make_frame(rng, max_objects=12, num_fp=2, detect_prob=0.85):
    """One frame: (gt annos with DontCare rows and num_points_in_gt, prediction annos)."""
    names = list(_CLASSES)
    probs = np.array([v[0] for v in _CLASSES.values()])
    gts, placed = [], []
    for _ in range(int(rng.integers(0, max_objects + 1))):
        name = names[rng.choice(len(names), p=probs / probs.sum())]
        _, l, h, w = _CLASSES[name]
        dims = np.array([l, h, w]) * rng.uniform(0.9, 1.1, 3)
        for _try in range(10):
            loc = np.array([rng.uniform(-20, 20), rng.uniform(1.4, 1.9), rng.uniform(4, 70)])
            r = 0.5 * math.hypot(dims[0], dims[2])
            if all(math.hypot(loc[0] - p[0], loc[2] - p[1]) > r + p[2] + 0.1 for p in placed):
                break
        else:
            continue
        ry = float(rng.uniform(-np.pi, np.pi))
        box, trunc, vis = project_bbox(loc, dims, ry)
        if not vis:
            continue
        placed.append((loc[0], loc[2], r))
        pts = int(rng.poisson(max(1.0, 60000.0 * dims[0] * dims[1] / (loc[2] ** 2 + 1.0)) * (1 - trunc)))
        gts.append({'name': name, 'truncated': round(trunc, 2), 'occluded': int(rng.choice(4, p=[.5, .3, .15, .05])),
                    'alpha': _wrap(ry - math.atan2(loc[0], loc[2])), 'bbox': box, 'dimensions': dims,
                    'location': loc, 'rotation_y': ry, 'score': -1.0, 'num_points_in_gt': pts})
    dets = []
    for g in gts:
        if rng.random() > detect_prob:
            continue
        name = 'Car' if g['name'] == 'Van' and rng.random() < 0.5 else g['name']
        if name in ('Person_sitting', 'Truck'):
            continue
        loc = g['location'] + rng.normal(0, 0.12, 3) * [1, 0.3, 1]
        dims = g['dimensions'] * rng.normal(1, 0.04, 3)
        ry = float(g['rotation_y'] + rng.normal(0, 0.08) + (np.pi if rng.random() < 0.05 else 0.0))
        box, _, _ = project_bbox(loc, dims, ry)
        dets.append({'name': name, 'truncated': -1.0, 'occluded': -1.0, 'alpha': _wrap(ry - math.atan2(loc[0], loc[2])),
                     'bbox': box, 'dimensions': dims, 'location': loc, 'rotation_y': ry,
                     'score': float(rng.beta(5, 2))})
    for _ in range(num_fp):
        name = ('Car', 'Pedestrian', 'Cyclist')[int(rng.choice(3, p=[.7, .2, .1]))]
        _, l, h, w = _CLASSES[name]
        loc = np.array([rng.uniform(-20, 20), rng.uniform(1.4, 1.9), rng.uniform(4, 70)])
        dims = np.array([l, h, w])
        ry = float(rng.uniform(-np.pi, np.pi))
        box, _, vis = project_bbox(loc, dims, ry)
        if vis:
            dets.append({'name': name, 'truncated': -1.0, 'occluded': -1.0,
                         'alpha': _wrap(ry - math.atan2(loc[0], loc[2])), 'bbox': box, 'dimensions': dims,
                         'location': loc, 'rotation_y': ry, 'score': float(rng.beta(2, 5))})
    for _ in range(int(rng.integers(0, 3))):
        u, v = rng.uniform(0, _W - 60), rng.uniform(140, 200)
        gts.append({'name': 'DontCare', 'truncated': -1.0, 'occluded': -1, 'alpha': -10.0,
                    'bbox': np.array([u, v, u + rng.uniform(10, 50), v + rng.uniform(8, 25)]),
                    'dimensions': np.array([-1.0, -1.0, -1.0]), 'location': np.array([-1000.0] * 3),
                    'rotation_y': -10.0, 'score': -1.0, 'num_points_in_gt': -1})
    return _annos(gts, False), _annos(dets, True)


def make_dataset(num_frames, seed=0, **kwargs):
    """Lists (gt_annos, dt_annos) of ``num_frames`` synthetic frames with ``frame_id`` keys."""
    rng = np.random.default_rng(seed)
    gt, dt = [], []
    for k in range(num_frames):
        g, d = make_frame(rng, **kwargs)
        g['frame_id'] = d['frame_id'] = '%06d' % k
        gt.append(g)
        dt.append(d)
    return gt, dt
