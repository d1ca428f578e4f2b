"""File format of the LiDAR-only custom dataset (docs/custom_dataset.md).

::

    DATA_PATH/
      ImageSets/train.txt, val.txt (, test.txt)   frame ids, one per line
      points/<id>.bin | <id>.npy | <id>.pcd       .bin: float32 (N, len(src_feature_list)); .npy: (N, 3+C);
                                                  .pcd: x y z (+ intensity) fields
      labels/<id>.txt                             one box per line: x y z dx dy dz heading class

Labels are in the LiDAR frame: (x, y, z) is the box's geometric centre, dx/dy/dz its length/width/
height, heading the yaw about +z from +x (rad). Blank lines and lines starting with ``#`` are ignored.
"""
import math
import os

import numpy as np

from pdmssd.utils.point_io import read_pcd, read_points_bin, read_points_npy

__all__ = ['read_custom_label', 'write_custom_label', 'find_point_file', 'read_custom_points']


def _is_number(text):
    try:
        float(text)
        return True
    except ValueError:
        return False


def read_custom_label(path):
    """-> (boxes float32 (M,7), names (M,) str). Errors name the file and line. Empty file -> M = 0."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'label file not found: {path}')
    boxes, names = [], []
    with open(path) as f:
        for lineno, raw in enumerate(f, 1):
            line = raw.strip()
            if not line or line.startswith('#'):
                continue
            fields = line.split()
            if len(fields) != 8:
                raise ValueError(f'{path}:{lineno}: expected 8 fields "x y z dx dy dz heading class", '
                                 f'got {len(fields)}: {line!r}')
            try:
                vals = [float(v) for v in fields[:7]]
            except ValueError:
                raise ValueError(f'{path}:{lineno}: non-numeric box value in {line!r}') from None
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f'{path}:{lineno}: non-finite value in {line!r}')
            if min(vals[3:6]) <= 0:
                raise ValueError(f'{path}:{lineno}: box sizes dx dy dz must be > 0, got {vals[3:6]}')
            if _is_number(fields[7]):
                raise ValueError(f'{path}:{lineno}: the 8th field must be a class name, got number {fields[7]!r}')
            boxes.append(vals)
            names.append(fields[7])
    return (np.asarray(boxes, dtype=np.float32).reshape(-1, 7), np.asarray(names, dtype=str))


def write_custom_label(path, boxes, names):
    """Write boxes (M,7) and names (M,) in the custom label format (parent folders created)."""
    path = os.fspath(path)
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    with open(path, 'w') as f:
        for b, n in zip(boxes, names):
            f.write(' '.join('%.4f' % v for v in b) + f' {n}\n')


def find_point_file(root, frame_id):
    """Path of ``points/<id>.npy``, ``.bin`` or ``.pcd`` (first found in that order); FileNotFoundError."""
    for ext in ('.npy', '.bin', '.pcd'):
        p = os.path.join(root, 'points', f'{frame_id}{ext}')
        if os.path.isfile(p):
            return p
    raise FileNotFoundError(f'frame {frame_id}: no point file {os.path.join(root, "points", frame_id)}.npy/.bin/.pcd')


def read_custom_points(path, num_features, nonfinite='drop'):
    """float32 (N, num_features) from a .bin (``num_features`` float32 per point), .npy or .pcd (checked)."""
    if path.endswith('.npy'):
        pts = read_points_npy(path, nonfinite=nonfinite)
    elif path.endswith('.pcd'):
        pts = read_pcd(path, nonfinite=nonfinite)
    else:
        return read_points_bin(path, num_features, nonfinite=nonfinite)
    if pts.shape[1] != num_features:
        raise ValueError(f'{path}: has {pts.shape[1]} columns but src_feature_list names {num_features}')
    return pts
