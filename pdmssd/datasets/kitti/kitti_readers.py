"""Readers for the KITTI on-disk files that are not label text (labels: :mod:`.kitti_label`), and the atomic pkl
writer that the infos and the GT database share.

Every reader raises an error naming the file and the problem; none needs an image library.
"""
import os
import pickle
import struct

import numpy as np

from pdmssd.utils.point_io import filter_nonfinite_points, read_points_bin  # noqa: F401 (re-export)

__all__ = ['read_points_bin', 'filter_nonfinite_points', 'read_image_shape', 'read_road_plane', 'read_split',
           'save_pickle']


def save_pickle(obj, path):
    """Write ``obj`` to ``path`` atomically (a crash leaves no half-written pkl)."""
    tmp = path + '.tmp'
    with open(tmp, 'wb') as f:
        pickle.dump(obj, f)
    os.replace(tmp, path)


def read_image_shape(path):
    """(H, W) int32 of a PNG from its IHDR header (bytes 16..23, big-endian); no image library.

    Raises FileNotFoundError / ValueError (not a PNG) naming the file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'image file not found: {path}')
    with open(path, 'rb') as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b'\x89PNG\r\n\x1a\n' or head[12:16] != b'IHDR':
        raise ValueError(f'{path}: not a PNG file (bad signature/IHDR); cannot read the image shape')
    w, h = struct.unpack('>II', head[16:24])
    if w == 0 or h == 0:
        raise ValueError(f'{path}: PNG header gives an empty image ({w}x{h})')
    return np.array([h, w], dtype=np.int32)


def read_road_plane(path):
    """Road plane ``(a, b, c, d)`` float32 in rect camera coordinates from ``planes/NNNNNN.txt`` (4th line).

    The plane is flipped so that its normal points up (b <= 0) and normalised by ||(a,b,c)||.
    Returns None when the file does not exist; ValueError naming the file when it is malformed.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        lines = f.readlines()
    try:
        plane = np.array([float(v) for v in lines[3].split()], dtype=np.float64)
    except (IndexError, ValueError):
        raise ValueError(f'{path}: a road plane file needs "a b c d" on its 4th line') from None
    if plane.shape != (4,) or not np.all(np.isfinite(plane)):
        raise ValueError(f'{path}: 4th line must hold 4 finite numbers, got {lines[3].strip()!r}')
    if plane[1] > 0:
        plane = -plane
    norm = np.linalg.norm(plane[:3])
    if norm == 0:
        raise ValueError(f'{path}: road plane normal is zero')
    return (plane / norm).astype(np.float32)


def read_split(path):
    """Frame ids of an ``ImageSets/<split>.txt`` (one per line, blank lines ignored). FileNotFoundError if missing."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'split file not found: {path}')
    with open(path) as f:
        return [ln.strip() for ln in f if ln.strip()]
