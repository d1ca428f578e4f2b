"""Point file readers shared by the datasets: KITTI-style ``.bin`` and ``.npy`` clouds.

Non-finite rows (NaN/inf) are dropped with a warning naming the file (policy ``'drop'``, the default)
or rejected with ValueError (``'error'``); see ``NONFINITE_POINTS`` in docs/data.md.
"""
import logging
import os

import numpy as np

__all__ = ['NONFINITE_POLICIES', 'filter_nonfinite_points', 'read_points_bin', 'read_points_npy']

logger = logging.getLogger('pdmssd.datasets')

NONFINITE_POLICIES = ('drop', 'error')


def filter_nonfinite_points(points, source, policy='drop'):
    """Remove rows with NaN/inf (policy 'drop': logged warning naming ``source``) or raise ('error').

    Args:
        points: (N, C) float array.
        source: file/frame name for the message.
    Returns (N', C) with only finite rows.
    """
    if policy not in NONFINITE_POLICIES:
        raise ValueError(f'non-finite point policy must be one of {NONFINITE_POLICIES}, got {policy!r}')
    finite = np.isfinite(points).all(axis=1)
    bad = int((~finite).sum())
    if bad == 0:
        return points
    if policy == 'error':
        raise ValueError(f'{source}: {bad} of {len(points)} points contain NaN/inf '
                         f'(first bad row {int(np.flatnonzero(~finite)[0])})')
    logger.warning('%s: dropped %d of %d points containing NaN/inf', source, bad, len(points))
    return points[finite]


def read_points_bin(path, num_features=4, nonfinite='drop'):
    """Read a KITTI velodyne ``.bin``: little-endian float32, ``num_features`` per point, no header.

    Returns float32 (N, num_features). Raises FileNotFoundError for a missing file and ValueError when
    the byte size is not a multiple of ``4 * num_features`` (a truncated/corrupt file or a wrong
    feature count). Non-finite rows: see :func:`filter_nonfinite_points`.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'point cloud file not found: {path}')
    size = os.path.getsize(path)
    row = 4 * num_features
    if size % row != 0:
        raise ValueError(f'{path}: size {size} bytes is not a multiple of {row} '
                         f'({num_features} float32 per point); the file is truncated, corrupt or has '
                         f'another number of features')
    pts = np.fromfile(path, dtype='<f4').reshape(-1, num_features).astype(np.float32, copy=False)
    return filter_nonfinite_points(pts, path, nonfinite)


def read_points_npy(path, nonfinite='drop'):
    """Read an ``.npy`` cloud of shape (N, 3+C) (any float dtype) -> float32 (N, 3+C); errors name the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'point cloud file not found: {path}')
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as err:
        raise ValueError(f'{path}: cannot read as .npy: {err}') from None
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f'{path}: expected an (N, 3+C) array, got shape {arr.shape}')
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f'{path}: expected a numeric array, got dtype {arr.dtype}')
    return filter_nonfinite_points(arr.astype(np.float32), path, nonfinite)
