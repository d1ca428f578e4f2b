"""Point-cloud file readers (``.bin``, ``.npy``, ``.pcd``) and a folder/sequence iterator: the one implementation
used by the datasets (KITTI, custom, GT database, validator) and by the API / demo.

Every reader returns a float32 array of shape (N, 3 + C): x, y, z in the LiDAR frame, then the
extra per-point features (for KITTI: reflectance). Readers never return a silently wrong cloud: a
missing, truncated or corrupt file, a file of another format under the extension (a ``.npz`` named ``.npy``),
an unknown PCD encoding or a corrupt header raises :class:`PointFileError` naming the file and the problem, and
so does any other failure while reading, so that a loop over a folder can skip the file and go on.

One rule for non-finite values (every format): rows with NaN/inf in any column are dropped with a logged warning
naming the file (``nonfinite='drop'``, the default) or raise (``'error'``); see ``NONFINITE_POINTS`` in docs/data.md.

``.bin`` files have no header, so a file of another layout (5 columns, float64) would be read as valid-looking
floats; :func:`check_points_plausible` catches that: coordinates beyond 10 km are an error, a negative 4th
column (reflectance) on many rows a warning; both name the file and say what to pass instead.

The checks live in :mod:`pdmssd.utils.point_checks`, the PCD format in :mod:`pdmssd.utils.pcd_io`; both are
re-exported here, the import path of every reader name.
"""
import glob
import os

import numpy as np

from .pcd_io import INTENSITY_NAMES, lzf_compress, lzf_decompress, parse_pcd_header, read_pcd, structured_to_points, \
    write_pcd
from .point_checks import (LARGE_CLOUD_POINTS, NONFINITE_POLICIES, MissingPointFileError, PointFileError,
                           check_exists, check_input_cloud, check_points_plausible, check_signature,
                           filter_nonfinite_points, names_the_file)

__all__ = ['PointFileError', 'MissingPointFileError', 'NONFINITE_POLICIES', 'LARGE_CLOUD_POINTS',
           'filter_nonfinite_points', 'check_points_plausible', 'check_input_cloud', 'read_points', 'read_points_bin',
           'read_points_npy', 'read_pcd', 'write_pcd', 'parse_pcd_header', 'lzf_decompress', 'lzf_compress',
           'list_point_files', 'iter_point_clouds', 'SUPPORTED_EXTENSIONS', 'INTENSITY_NAMES']

SUPPORTED_EXTENSIONS = ('.bin', '.npy', '.pcd')
BIN_DTYPES = ('float32', 'float64')


# ----------------------------------------------------------------------------------------- dispatch
def read_points(path, num_features=None, fields=None, nonfinite='drop', dtype='float32'):
    """Read one point-cloud file, choosing the reader from the extension.

    Args:
        path: ``.bin`` (rows of ``num_features`` values, default 4, of ``dtype``), ``.npy`` or ``.pcd`` file.
        num_features: values per point of a ``.bin`` file (ignored for the other formats).
        fields: ``.pcd`` field names to return (default: x, y, z and intensity if present).
        nonfinite: ``'drop'`` or ``'error'`` for rows with NaN/inf.
        dtype: value type of a ``.bin`` file, ``'float32'`` (KITTI) or ``'float64'``.
    Returns:
        (N, 3 + C) float32 array.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == '.bin':
        return read_points_bin(path, num_features or 4, nonfinite=nonfinite, dtype=dtype)
    if ext == '.npy':
        return read_points_npy(path, nonfinite=nonfinite)
    if ext == '.pcd':
        return read_pcd(path, fields=fields, nonfinite=nonfinite)
    raise PointFileError(f'{path}: unsupported point-cloud extension {ext!r}; '
                         f'supported: {", ".join(SUPPORTED_EXTENSIONS)}')


# ----------------------------------------------------------------------------------------- .bin / .npy
@names_the_file
def read_points_bin(path, num_features=4, nonfinite='drop', dtype='float32', check=True):
    """Read a KITTI-style ``.bin``: little-endian values of ``dtype``, ``num_features`` per point, no header.

    Returns float32 (N, num_features). Raises :class:`PointFileError` (naming the file) when the file is missing,
    starts with the signature of another format (.npy, .npz, .pcd), its byte size is not a multiple of the row
    size (truncated/corrupt or another feature count), or the values are implausible
    (:func:`check_points_plausible`, unless ``check=False``). Non-finite rows: see :func:`filter_nonfinite_points`.
    """
    path = os.fspath(path)
    check_exists(path)
    check_signature(path, '.bin')
    if int(num_features) < 3:
        raise PointFileError(f'{path}: num_features must be >= 3 (x, y, z), got {num_features}')
    if dtype not in BIN_DTYPES:
        raise PointFileError(f'{path}: dtype must be one of {BIN_DTYPES}, got {dtype!r}')
    num_features = int(num_features)
    itemsize = np.dtype(dtype).itemsize
    size = os.path.getsize(path)
    row = itemsize * num_features
    if size % row != 0:
        raise PointFileError(f'{path}: size {size} bytes is not a multiple of {row} ({num_features} {dtype} per '
                             f'point); the file is truncated, corrupt or has another number of features')
    pts = np.fromfile(path, dtype=np.dtype(dtype).newbyteorder('<')).reshape(-1, num_features)
    with np.errstate(over='ignore'):
        pts = pts.astype(np.float32, copy=False)
    if check:
        check_points_plausible(pts, path, num_features, dtype)
    return filter_nonfinite_points(pts, path, nonfinite)


@names_the_file
def read_points_npy(path, nonfinite='drop'):
    """NumPy ``.npy`` file (``np.save``) holding an (N, 3 + C) real numeric array (or a structured one with x, y, z
    fields). Returns float32; non-finite rows: see :func:`filter_nonfinite_points`. A file without the ``.npy``
    signature (an ``.npz`` archive, a pickle), an object array or a truncated file raise :class:`PointFileError`."""
    path = os.fspath(path)
    check_exists(path)
    check_signature(path, '.npy')
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise PointFileError(f'{path}: not a readable .npy array file ({err})') from None
    if arr.dtype.names is not None:      # structured array: take x, y, z (+ intensity) by name
        return structured_to_points(arr.reshape(-1), path, None, nonfinite)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointFileError(f'{path}: expected an (N, 3+C) array, got shape {arr.shape}')
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise PointFileError(f'{path}: expected a real numeric array, got dtype {arr.dtype}')
    with np.errstate(over='ignore'):    # float64 beyond the float32 range becomes inf: dropped by the NaN/inf rule
        pts = np.ascontiguousarray(arr, dtype=np.float32)
    return filter_nonfinite_points(pts, path, nonfinite)


# ----------------------------------------------------------------------------------------- folders
def list_point_files(path, ext=None):
    """Files to run on: ``path`` itself if it is a file, else the sorted files in it with ``ext``.

    Args:
        ext: extension such as ``'.bin'``; None takes every supported extension in the folder.
    """
    path = os.fspath(path)
    if os.path.isfile(path):
        return [path]
    if not os.path.isdir(path):
        raise PointFileError(f'{path}: no such file or folder')
    exts = [ext if ext.startswith('.') else '.' + ext] if ext else list(SUPPORTED_EXTENSIONS)
    files = sorted(f for e in exts for f in glob.glob(os.path.join(glob.escape(path), '*' + e)))
    if not files:
        raise PointFileError(f'{path}: folder has no {"/".join(exts)} files')
    return files


def iter_point_clouds(source, ext=None, num_features=None):
    """Iterate over a file, a folder of files or a sequence of arrays.

    Yields:
        (name, points (N, 3 + C) float32): the file stem for files, ``'{index:06d}'`` for arrays.
    """
    if isinstance(source, (str, os.PathLike)):
        for f in list_point_files(source, ext):
            yield os.path.splitext(os.path.basename(f))[0], read_points(f, num_features=num_features)
        return
    for i, pts in enumerate(source):
        if isinstance(pts, (str, os.PathLike)):
            yield os.path.splitext(os.path.basename(os.fspath(pts)))[0], read_points(pts, num_features)
        else:
            yield f'{i:06d}', np.asarray(pts, dtype=np.float32)
