"""Checks shared by the point-cloud readers (:mod:`pdmssd.utils.point_io`, :mod:`pdmssd.utils.pcd_io`): the reader's
error type, the non-finite rule, the plausibility of headerless ``.bin`` values, the file signature and the
input-size / intensity-range warnings of the predict API.

One rule for non-finite values (every format): rows with NaN/inf in any column are dropped with a logged warning
naming the file (``nonfinite='drop'``, the default; organised PCD clouds store missing returns as NaN) or raise
(``'error'``); see ``NONFINITE_POINTS`` in docs/data.md.
"""
import functools
import logging
import os
import struct
import warnings

import numpy as np

__all__ = ['PointFileError', 'MissingPointFileError', 'NONFINITE_POLICIES', 'MAX_ABS_COORD', 'LARGE_CLOUD_POINTS',
           'filter_nonfinite_points', 'check_points_plausible', 'check_exists', 'check_signature', 'names_the_file',
           'check_input_cloud']

logger = logging.getLogger('pdmssd.points')

NONFINITE_POLICIES = ('drop', 'error')
MAX_ABS_COORD = 1e4        # metres: no LiDAR return is 10 km away; beyond it the bytes are not float32 x/y/z
IMPLAUSIBLE_FRACTION = 0.01
# One LiDAR sweep has a few hundred thousand points (KITTI's 64-beam sensor about 120 000); an input above this
# is an aggregated map or a wrong file, and every copy the pipeline makes of it costs memory in proportion.
LARGE_CLOUD_POINTS = 2_000_000
# First bytes of the formats a point file may turn out to be (a .npz saved under a .npy name, a .npy named .bin).
_SIGNATURES = ((b'\x93NUMPY', '.npy', 'a NumPy .npy array'),
               (b'PK\x03\x04', '.npz', 'a zip archive (a NumPy .npz saved by np.savez, or a torch checkpoint)'),
               (b'PK\x05\x06', '.npz', 'an empty zip archive'),
               (b'# .PCD', '.pcd', 'a PCD file'), (b'VERSION', '.pcd', 'a PCD file'), (b'FIELDS', '.pcd', 'a PCD file'))


class PointFileError(ValueError):
    """A point-cloud file cannot be read; the message names the file and the problem."""


class MissingPointFileError(PointFileError, FileNotFoundError):
    """The point-cloud file does not exist (also a FileNotFoundError)."""


def check_exists(path):
    if not os.path.isfile(path):
        raise MissingPointFileError(f'{path}: no such file')


def check_signature(path, ext):
    """Raise :class:`PointFileError` when the first bytes of ``path`` announce another format than ``ext``.

    ``.npy`` files must start with the NumPy signature; ``.bin`` has no signature, but one starting like a
    ``.npy``, zip or PCD file is one of those under the wrong name (its header would be read as points).
    """
    with open(path, 'rb') as f:
        head = f.read(16)
    found = next(((e, what) for sig, e, what in _SIGNATURES if head.startswith(sig)), None)
    if found is not None and found[0] != ext:
        raise PointFileError(f'{path}: the file is {found[1]}, not a {ext} point file; '
                             + ('pdmssd reads single arrays saved by np.save (.npy), not .npz archives'
                                if found[0] == '.npz' else f'rename it to {found[0]}'))
    if ext == '.npy' and found is None:
        raise PointFileError(f'{path}: ' + ('empty file (0 bytes)' if not head else
                                            f'not a .npy file (it does not start with the NumPy signature; '
                                            f'first bytes {head[:8]!r})'))


def names_the_file(reader):
    """Decorator for ``reader(path, ...)``: any failure while reading becomes a :class:`PointFileError` naming the
    file, so that a loop over a folder can skip the file and go on (the reader's own checks give the clearer
    messages; this is the net under them)."""
    @functools.wraps(reader)
    def read(path, *args, **kwargs):
        try:
            return reader(path, *args, **kwargs)
        except PointFileError:
            raise
        except (OSError, ValueError, TypeError, AttributeError, IndexError, KeyError, EOFError, struct.error,
                MemoryError) as err:
            raise PointFileError(f'{os.fspath(path)}: cannot be read ({type(err).__name__}: {err})') from err
    return read


def filter_nonfinite_points(points, source, policy='drop'):
    """Remove rows with NaN/inf (policy 'drop': logged warning naming ``source``) or raise ('error').

    Args:
        points: (N, C) float array.
        source: file/frame name for the message.
    Returns (N', C) with only finite rows.
    """
    if policy not in NONFINITE_POLICIES:
        raise ValueError(f'non-finite point policy must be one of {NONFINITE_POLICIES}, got {policy!r}')
    finite = np.isfinite(points)
    if finite.all():   # the common case: one flat pass (a per-row reduction over few columns is ~20x slower)
        return points
    finite = finite.all(axis=1)
    bad = int((~finite).sum())
    if policy == 'error':
        raise PointFileError(f'{source}: {bad} of {len(points)} points contain NaN/inf '
                             f'(first bad row {int(np.flatnonzero(~finite)[0])})')
    logger.warning('%s: dropped %d of %d points containing NaN/inf', source, bad, len(points))
    return points[finite]


def check_points_plausible(points, source, num_features, dtype='float32'):
    """Catch a ``.bin`` read with the wrong layout (more columns than ``num_features``, float64 as float32).

    Raises :class:`PointFileError` when more than 1 % of the x/y/z values are beyond 10 km (or most are NaN/inf);
    warns (logged) when more than 1 % of the points have a negative 4th column, which is reflectance in KITTI-style
    files and then never negative (the typical sign of a 5-column file read as 4 columns). Returns ``points``.
    """
    if len(points) == 0:
        return points
    # element counts (no per-row reductions: those cost more than reading the file); NaN compares False
    n = len(points)
    xyz = points[:, :3]
    # NaN propagates, so a clean cloud passes with a few reductions and no copies: first over every value (a flat
    # pass, ~20x faster than one over the strided x/y/z columns), which bounds x/y/z; the x/y/z alone only when
    # another column is out of that range
    in_range = lambda a: bool(-MAX_ABS_COORD <= a.min() and a.max() <= MAX_ABS_COORD)  # noqa: E731
    if ((in_range(points) or in_range(xyz)) and (num_features < 4 or points[:, 3].min() >= 0)):
        return points
    huge = np.count_nonzero(np.abs(xyz) > MAX_ABS_COORD) / (3 * n)
    nonfinite = 1 - np.count_nonzero(np.isfinite(xyz)) / (3 * n)
    hint = (f'check the layout: this reader took {num_features} {dtype} values per point (pass num_features / '
            f'NUM_SRC_FEATURES for more columns, dtype=\'float64\' for double values)')
    if huge > IMPLAUSIBLE_FRACTION or (n >= 100 and nonfinite > 0.5):
        raise PointFileError(f'{source}: implausible points: {huge:.0%} of the x/y/z values are beyond '
                             f'{MAX_ABS_COORD:g} m and {nonfinite:.0%} are NaN/inf; {hint}')
    if num_features >= 4:
        negative = np.count_nonzero(points[:, 3] < 0) / n
        if negative > IMPLAUSIBLE_FRACTION:
            logger.warning('%s: %.0f%% of the points have a negative 4th value (reflectance is >= 0); %s',
                           source, 100 * negative, hint)
    return points


def check_input_cloud(points, source, feature_names, intensity_range=None):
    """Warn (``UserWarning``, naming ``source``) about an input the model was not made for.

    Args:
        points: (N, len(feature_names)) float array, the columns the model reads.
        feature_names: column names (``src_feature_list``); the ``intensity`` column is range-checked.
        intensity_range: (lo, hi) of the intensity the model was trained on (KITTI: reflectance in [0, 1]);
            None: not known, not checked.
    Warns when N > :data:`LARGE_CLOUD_POINTS`, and when more than 1 % of the intensities lie outside
    ``intensity_range`` (0-255 values of an 8-bit sensor given to a model trained on 0-1). Returns ``points``.
    """
    n = len(points)
    if n > LARGE_CLOUD_POINTS:
        warnings.warn(f'{source}: {n} points, more than {LARGE_CLOUD_POINTS} (one LiDAR sweep has a few hundred '
                      f'thousand); memory grows with the point count: crop or subsample the cloud, or check that '
                      f'it is a single sweep', stacklevel=3)
    if intensity_range is None or 'intensity' not in feature_names or n == 0:
        return points
    col = points[:, list(feature_names).index('intensity')]
    lo, hi = intensity_range
    outside = np.count_nonzero((col < lo) | (col > hi))
    if outside > IMPLAUSIBLE_FRACTION * n:
        top = float(col.max())
        warnings.warn(f'{source}: {outside} of {n} intensity values are outside [{lo:g}, {hi:g}], the range the '
                      f'model was trained on (min {float(col.min()):g}, max {top:g})'
                      + ('; an 8-bit 0-255 intensity must be divided by 255 first' if top > hi else ''), stacklevel=3)
    return points
