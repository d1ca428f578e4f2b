"""Inputs of benchmarks/model_bench.py: deterministic synthetic frames (box-shaped objects on a ground plane,
KITTI-like extent, with GT boxes for training) and the models of the shipped configs with random weights and
non-trivial BatchNorm statistics."""
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from pdmssd.config import load_config  # noqa: E402
import pdmssd.models as M  # noqa: E402


def cfg_path(name):
    return name if name.endswith('.yaml') else os.path.join(ROOT, f'cfgs/kitti_models/{name}.yaml')


# ------------------------------------------------------------------------------------------------ inputs
def synthetic_scene(n_points, seed=0):
    """(n, 5) points [0, x, y, z, intensity] and (n_obj, 8) GT boxes [x, y, z, dx, dy, dz, heading, class]."""
    rng = np.random.default_rng(seed)
    n_obj = 30
    per = n_points // 3 // n_obj
    parts, boxes = [], []
    for _ in range(n_obj):
        c = rng.uniform([3, -30, -1.0], [65, 30, -0.6])
        size = rng.uniform([0.6, 0.5, 1.4], [4.5, 1.9, 1.8])
        u = rng.uniform(-0.5, 0.5, (per, 3))
        face = rng.integers(0, 5, per)
        for f, (axis, v) in enumerate([(0, 0.5), (0, -0.5), (1, 0.5), (1, -0.5), (2, 0.5)]):
            u[face == f, axis] = v
        parts.append(c + u * size)
        label = 1 if size[0] > 2.5 else (2 if size[0] < 1.2 else 3)
        boxes.append([*c, *size, 0.0, label])
    n_ground = n_points - per * n_obj
    parts.append(rng.uniform([0, -40, -1.75], [70.4, 40, -1.6], (n_ground, 3)))
    xyz = np.concatenate(parts)[rng.permutation(n_points)]
    inten = rng.uniform(0, 1, (n_points, 1))
    points = np.concatenate([np.zeros((n_points, 1)), xyz, inten], 1).astype(np.float32)
    return points, np.array(boxes, dtype=np.float32)


def num_point_features(cfg):
    enc = cfg.get('DATA_CONFIG', {}).get('POINT_FEATURE_ENCODING', {})
    used = enc.get('used_feature_list', None) if isinstance(enc, dict) else None
    return len(used) if used else 4


def make_batch(n_points, batch_size, n_feat, with_boxes=False):
    """batch_dict of ``batch_size`` synthetic frames (seeds 0..B-1)."""
    pts, gts = [], []
    for b in range(batch_size):
        p, g = synthetic_scene(n_points, seed=b)
        p[:, 0] = b
        pts.append(p[:, :1 + n_feat])
        gts.append(g)
    batch = {'points': torch.from_numpy(np.concatenate(pts)), 'batch_size': batch_size,
             'frame_id': np.array([f'bench{b}' for b in range(batch_size)])}
    if with_boxes:
        batch['gt_boxes'] = torch.from_numpy(np.stack(gts))
    return batch


REAL_FRAME = os.path.join(ROOT, 'tests', 'data', 'kitti', 'training')   # the bundled real KITTI frame 000008
POINT_CLOUD_RANGE = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)                  # the shipped configs' range


def real_frame_batch(n_points, n_feat, frame='000008', seed=0):
    """batch_dict of one real KITTI scan as the test pipeline sees it: the points in the camera field of view and
    the point cloud range, ``n_points`` of them drawn at random (with replacement only where there are fewer).

    Real scans are much denser near the sensor than :func:`synthetic_scene`'s uniform ground, so the SA layers'
    balls hold more distinct neighbours: the latency of this input is the one to compare with a real frame's."""
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_readers import read_image_shape
    from pdmssd.utils.box_utils import mask_points_in_range
    from pdmssd.utils.point_io import read_points_bin
    pts = read_points_bin(os.path.join(REAL_FRAME, 'velodyne', f'{frame}.bin'))
    calib = Calibration.from_file(os.path.join(REAL_FRAME, 'calib', f'{frame}.txt'))
    shape = read_image_shape(os.path.join(REAL_FRAME, 'image_2', f'{frame}.png'))
    pts = pts[calib.fov_flag(pts[:, :3], shape) & mask_points_in_range(pts, POINT_CLOUD_RANGE, use_z=True)]
    rng = np.random.default_rng(seed)
    pts = pts[rng.choice(len(pts), n_points, replace=len(pts) < n_points)]
    points = np.concatenate([np.zeros((n_points, 1), np.float32), pts[:, :n_feat]], 1).astype(np.float32)
    return {'points': torch.from_numpy(points), 'batch_size': 1, 'frame_id': np.array([frame])}


def build(name, seed=0):
    """Model of config ``name`` with random weights and non-trivial BatchNorm statistics (so that folding them
    is exercised), in eval mode. Returns (model, cfg, n_feat)."""
    cfg = load_config(cfg_path(name))
    n_feat = num_point_features(cfg)
    torch.manual_seed(seed)
    model = M.build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), num_point_features=n_feat,
                             class_names=list(cfg.CLASS_NAMES),
                             point_cloud_range=cfg.DATA_CONFIG.get('POINT_CLOUD_RANGE', None))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
        # At the default init the class logits sit within +-0.1, where sigmoid scores are packed a float32 ulp
        # apart: any change of summation order then reorders the ctr-aware top-k and the NMS. Spread them over a
        # few units, as a trained model's are.
        for name, m in model.named_modules():
            if isinstance(m, torch.nn.Sequential) and name.endswith(('confidence_layers', 'cls_center_layers')):
                m[-1].weight.mul_(100.0)
    return model.eval(), cfg, n_feat
