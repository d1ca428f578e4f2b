"""Point-cloud file readers (``.bin``, ``.npy``, ``.pcd``) and a folder/sequence iterator: the one implementation
used by the datasets (KITTI, custom, GT database, validator) and by the API / demo.

Every reader returns a float32 array of shape (N, 3 + C): x, y, z in the LiDAR frame, then the
extra per-point features (for KITTI: reflectance). Readers never return a silently wrong cloud: a
missing, truncated or corrupt file, an unknown PCD encoding or a corrupt header raises :class:`PointFileError`
naming the file and the problem.

One rule for non-finite values (every format): rows with NaN/inf in any column are dropped with a logged warning
naming the file (``nonfinite='drop'``, the default; organised PCD clouds store missing returns as NaN) or raise
(``'error'``); see ``NONFINITE_POINTS`` in docs/data.md.

``.bin`` files have no header, so a file of another layout (5 columns, float64) would be read as valid-looking
floats; :func:`check_points_plausible` catches that: coordinates beyond 10 km are an error, a negative 4th
column (reflectance) on many rows a warning; both name the file and say what to pass instead.

``.pcd`` support: ``DATA ascii``, ``DATA binary`` and ``DATA binary_compressed`` (LZF, column
layout), fields of any ``SIZE``/``TYPE``/``COUNT``. By default the output keeps ``x y z`` plus the
intensity field if there is one (``intensity``, ``i``, ``reflectance`` or ``reflectivity``);
``fields=[...]`` picks other columns.
"""
import glob
import logging
import os
import struct

import numpy as np

__all__ = ['PointFileError', 'MissingPointFileError', 'NONFINITE_POLICIES', 'filter_nonfinite_points',
           'check_points_plausible', 'read_points', 'read_points_bin', 'read_points_npy', 'read_pcd', 'write_pcd',
           'parse_pcd_header', 'lzf_decompress', 'lzf_compress', 'list_point_files', 'iter_point_clouds',
           'SUPPORTED_EXTENSIONS', 'INTENSITY_NAMES']

logger = logging.getLogger('pdmssd.points')

SUPPORTED_EXTENSIONS = ('.bin', '.npy', '.pcd')
INTENSITY_NAMES = ('intensity', 'i', 'reflectance', 'reflectivity')
NONFINITE_POLICIES = ('drop', 'error')
BIN_DTYPES = ('float32', 'float64')
MAX_ABS_COORD = 1e4        # metres: no LiDAR return is 10 km away; beyond it the bytes are not float32 x/y/z
IMPLAUSIBLE_FRACTION = 0.01
_PCD_TYPES = {('F', 4): np.float32, ('F', 8): np.float64,
              ('I', 1): np.int8, ('I', 2): np.int16, ('I', 4): np.int32, ('I', 8): np.int64,
              ('U', 1): np.uint8, ('U', 2): np.uint16, ('U', 4): np.uint32, ('U', 8): np.uint64}


class PointFileError(ValueError):
    """A point-cloud file cannot be read; the message names the file and the problem."""


class MissingPointFileError(PointFileError, FileNotFoundError):
    """The point-cloud file does not exist (also a FileNotFoundError)."""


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


def _check_exists(path):
    if not os.path.isfile(path):
        raise MissingPointFileError(f'{path}: no such file')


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
    warns (logged) when more than 1 % of the points have a negative 4th column, which is reflectance in KITTI-style files and then
    never negative (the typical sign of a 5-column file read as 4 columns). Returns ``points``.
    """
    if len(points) == 0:
        return points
    # element counts (no per-row reductions: those cost more than reading the file); NaN compares False
    n = len(points)
    xyz = points[:, :3]
    lo, hi = xyz.min(), xyz.max()   # NaN propagates, so a clean cloud passes with two reductions and no copies
    if -MAX_ABS_COORD <= lo and hi <= MAX_ABS_COORD and (num_features < 4 or points[:, 3].min() >= 0):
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


# ----------------------------------------------------------------------------------------- .bin / .npy
def read_points_bin(path, num_features=4, nonfinite='drop', dtype='float32', check=True):
    """Read a KITTI-style ``.bin``: little-endian values of ``dtype``, ``num_features`` per point, no header.

    Returns float32 (N, num_features). Raises :class:`PointFileError` (naming the file) when the file is missing,
    its byte size is not a multiple of the row size (truncated/corrupt or another feature count), or the values
    are implausible (:func:`check_points_plausible`, unless ``check=False``). Non-finite rows: see
    :func:`filter_nonfinite_points`.
    """
    path = os.fspath(path)
    _check_exists(path)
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


def read_points_npy(path, nonfinite='drop'):
    """NumPy ``.npy`` file holding an (N, 3 + C) real numeric array (or a structured one with x, y, z fields).
    Returns float32; non-finite rows: see :func:`filter_nonfinite_points`."""
    path = os.fspath(path)
    _check_exists(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise PointFileError(f'{path}: not a readable .npy array file ({err})') from None
    if arr.dtype.names is not None:      # structured array: take x, y, z (+ intensity) by name
        return _structured_to_points(arr.reshape(-1), path, None, nonfinite)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointFileError(f'{path}: expected an (N, 3+C) array, got shape {arr.shape}')
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise PointFileError(f'{path}: expected a real numeric array, got dtype {arr.dtype}')
    return filter_nonfinite_points(np.ascontiguousarray(arr, dtype=np.float32), path, nonfinite)


# ----------------------------------------------------------------------------------------- .pcd
def parse_pcd_header(raw, path='<pcd>'):
    """Parse a PCD header.

    Args:
        raw: bytes of the whole file (or at least the header).
    Returns:
        (header dict with lower-case keys: fields (list of str), size/count (list of int), type (list of
        str), width, height, points (int), data (str)), byte offset where the data starts).
    """
    header, offset = {}, 0
    order = []
    while True:
        end = raw.find(b'\n', offset)
        if end < 0:
            raise PointFileError(f'{path}: PCD header ends before its DATA line (not a PCD file, or truncated)')
        line = raw[offset:end].decode('ascii', errors='replace').strip()
        offset = end + 1
        if not line or line.startswith('#'):
            continue
        key, _, value = line.partition(' ')
        key = key.upper()
        order.append(key)
        header[key.lower()] = value.split()
        if key == 'DATA':
            break
        if len(order) > 64:
            raise PointFileError(f'{path}: no DATA line in the first 64 header entries (not a PCD file?)')
    for need in ('fields', 'size', 'type', 'data'):
        if need not in header:
            raise PointFileError(f'{path}: PCD header has no {need.upper()} line')
    out = {'fields': header['fields'], 'type': [t.upper() for t in header['type']]}
    n = len(out['fields'])
    try:
        out['size'] = [int(s) for s in header['size']]
        out['count'] = [int(c) for c in header.get('count', ['1'] * n)]
        out['width'] = int(header['width'][0]) if 'width' in header else None
        out['height'] = int(header.get('height', ['1'])[0])
        points = header.get('points')
        out['points'] = int(points[0]) if points else None
    except (ValueError, IndexError):
        raise PointFileError(f'{path}: PCD header has a non-integer SIZE/COUNT/WIDTH/HEIGHT/POINTS value') from None
    if out['points'] is None:
        if out['width'] is None:
            raise PointFileError(f'{path}: PCD header has neither POINTS nor WIDTH')
        out['points'] = out['width'] * out['height']
    for key in ('size', 'type', 'count'):
        if len(out[key]) != n:
            raise PointFileError(f'{path}: PCD header lists {n} FIELDS but {len(out[key])} {key.upper()} values')
    for name, t, s in zip(out['fields'], out['type'], out['size']):
        if (t, s) not in _PCD_TYPES:
            raise PointFileError(f'{path}: field {name!r} has unsupported TYPE {t} with SIZE {s}; '
                                 f'supported: F 4/8, I 1/2/4/8, U 1/2/4/8')
    if any(c < 1 for c in out['count']) or out['points'] < 0:
        raise PointFileError(f'{path}: PCD header has a COUNT < 1 or a negative POINTS')
    out['data'] = header['data'][0].lower() if header['data'] else ''
    if out['data'] not in ('ascii', 'binary', 'binary_compressed'):
        raise PointFileError(f'{path}: unsupported PCD DATA encoding {out["data"]!r}; '
                             f'supported: ascii, binary, binary_compressed')
    return out, offset


def _pcd_columns(header):
    """Names and numpy dtypes of the scalar columns a PCD row expands to (COUNT > 1 -> name_0, name_1...)."""
    cols = []
    for name, t, s, c in zip(header['fields'], header['type'], header['size'], header['count']):
        dt = np.dtype(_PCD_TYPES[(t, s)]).newbyteorder('<')
        cols += [(name, dt)] if c == 1 else [(f'{name}_{k}', dt) for k in range(c)]
    return cols


def read_pcd(path, fields=None, nonfinite='drop'):
    """Read a PCD file (ascii, binary or binary_compressed).

    Args:
        fields: names of the fields to return, in order (default ``x, y, z`` + intensity if present).
        nonfinite: rows with NaN/inf, see :func:`filter_nonfinite_points`.
    Returns:
        (N, len(fields)) float32 array.
    """
    path = os.fspath(path)
    _check_exists(path)
    with open(path, 'rb') as f:
        raw = f.read()
    header, offset = parse_pcd_header(raw, path)
    cols = _pcd_columns(header)
    dtype = np.dtype(cols)
    n = header['points']
    body = raw[offset:]
    if header['data'] == 'ascii':
        table = _read_pcd_ascii(body, n, cols, path)
    elif header['data'] == 'binary':
        need = n * dtype.itemsize
        if len(body) < need:
            raise PointFileError(f'{path}: binary PCD data is {len(body)} bytes, {need} expected for '
                                 f'{n} points of {dtype.itemsize} bytes (truncated file?)')
        table = np.frombuffer(body, dtype=dtype, count=n)
    else:
        table = _read_pcd_compressed(body, n, cols, header['count'], path)
    return _structured_to_points(table, path, fields, nonfinite)


def _read_pcd_ascii(body, n, cols, path):
    lines = [ln for ln in body.decode('ascii', errors='replace').splitlines() if ln.strip()]
    if len(lines) < n:
        raise PointFileError(f'{path}: ASCII PCD has {len(lines)} data lines, header says POINTS {n}')
    table = np.zeros(n, dtype=np.dtype(cols))
    names = [c[0] for c in cols]
    try:
        values = np.array([ln.split() for ln in lines[:n]], dtype=np.float64) if n else np.zeros((0, len(cols)))
    except ValueError:
        bad = next(i for i, ln in enumerate(lines[:n]) if len(ln.split()) != len(cols) or not _all_float(ln))
        raise PointFileError(f'{path}: ASCII PCD data line {bad + 1} has {len(lines[bad].split())} values '
                             f'(expected {len(cols)}) or a non-numeric value: {lines[bad][:80]!r}') from None
    if values.ndim != 2 or values.shape[1] != len(cols):
        raise PointFileError(f'{path}: ASCII PCD rows have {values.shape[-1] if values.ndim == 2 else "?"} '
                             f'values, the header declares {len(cols)} ({names})')
    for k, name in enumerate(names):
        table[name] = values[:, k]
    return table


def _all_float(line):
    try:
        [float(v) for v in line.split()]
        return True
    except ValueError:
        return False


def _read_pcd_compressed(body, n, cols, counts, path):
    if len(body) < 8:
        raise PointFileError(f'{path}: binary_compressed PCD has no size words after the header')
    csize, usize = struct.unpack('<II', body[:8])
    dtype = np.dtype(cols)
    if usize != n * dtype.itemsize:
        raise PointFileError(f'{path}: binary_compressed PCD declares {usize} uncompressed bytes, '
                             f'{n * dtype.itemsize} expected for {n} points')
    if len(body) < 8 + csize:
        raise PointFileError(f'{path}: binary_compressed PCD is truncated ({len(body) - 8} of {csize} bytes)')
    try:
        data = lzf_decompress(body[8:8 + csize], usize)
    except ValueError as err:
        raise PointFileError(f'{path}: corrupt LZF data in binary_compressed PCD ({err})') from None
    # The payload is stored field by field (all x, then all y, ...; a COUNT > 1 field keeps its
    # COUNT values per point together), not row by row.
    table = np.zeros(n, dtype=dtype)
    pos, k = 0, 0
    for count in counts:
        dt = cols[k][1]
        block = np.frombuffer(data, dtype=dt, count=n * count, offset=pos).reshape(n, count)
        for j in range(count):
            table[cols[k + j][0]] = block[:, j]
        pos += n * count * dt.itemsize
        k += count
    return table


def _structured_to_points(table, path, fields, nonfinite='drop'):
    names = list(table.dtype.names)
    if fields is None:
        missing = [c for c in 'xyz' if c not in names]
        if missing:
            raise PointFileError(f'{path}: point file has no {"/".join(missing)} field; fields are {names}')
        lower = {nm.lower(): nm for nm in names}
        inten = next((lower[k] for k in INTENSITY_NAMES if k in lower), None)
        fields = ['x', 'y', 'z'] + ([inten] if inten else [])
    else:
        unknown = [f for f in fields if f not in names]
        if unknown:
            raise PointFileError(f'{path}: requested field(s) {unknown} not in the file; fields are {names}')
    pts = np.stack([np.asarray(table[f], dtype=np.float32) for f in fields], axis=1) if len(table) \
        else np.zeros((0, len(fields)), dtype=np.float32)
    return np.ascontiguousarray(filter_nonfinite_points(pts, path, nonfinite))


# ----------------------------------------------------------------------------------------- LZF
def lzf_decompress(data, out_size):
    """Decompress an LZF stream (the format PCL uses for ``binary_compressed``).

    Control byte ``c``: ``c < 32`` -> ``c + 1`` literal bytes follow; otherwise a back reference of
    length ``(c >> 5) + 2`` (``+ next byte`` when ``c >> 5 == 7``) at distance ``((c & 31) << 8) + next + 1``.
    """
    src = memoryview(bytes(data))
    out = bytearray(out_size)
    ip, op, n = 0, 0, len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n or op + length > out_size:
                raise ValueError('literal run past the end of the input or output')
            out[op:op + length] = src[ip:ip + length]
            ip += length
            op += length
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= n:
                raise ValueError('stream ends inside a back reference')
            length += src[ip]
            ip += 1
        if ip >= n:
            raise ValueError('stream ends inside a back reference')
        ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
        ip += 1
        length += 2
        if ref < 0:
            raise ValueError('back reference before the start of the output')
        if op + length > out_size:
            raise ValueError('back reference past the end of the output')
        if ref + length <= op:           # no overlap: one slice copy
            out[op:op + length] = out[ref:ref + length]
        else:                            # overlapping copy repeats the pattern byte by byte
            for k in range(length):
                out[op + k] = out[ref + k]
        op += length
    if op != out_size:
        raise ValueError(f'decompressed {op} bytes, {out_size} expected')
    return bytes(out)


def lzf_compress(data):
    """Greedy LZF compressor (hash of 3 bytes, distance < 8192, length <= 264); used to write PCD files."""
    data = bytes(data)
    n = len(data)
    out = bytearray()
    lit = bytearray()
    table = {}
    ip = 0

    def flush():
        for s in range(0, len(lit), 32):
            chunk = lit[s:s + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        lit.clear()

    while ip < n:
        ref = -1
        if ip + 2 < n:
            key = data[ip:ip + 3]
            cand = table.get(key, -1)
            table[key] = ip
            if cand >= 0 and ip - cand - 1 < 8192:
                ref = cand
        if ref < 0:
            lit.append(data[ip])
            ip += 1
            continue
        length = 3
        maxlen = min(264, n - ip)
        while length < maxlen and data[ref + length] == data[ip + length]:
            length += 1
        flush()
        off = ip - ref - 1
        enc = length - 2
        if enc < 7:
            out.append((enc << 5) | (off >> 8))
        else:
            out.append((7 << 5) | (off >> 8))
            out.append(enc - 7)
        out.append(off & 0xFF)
        for k in range(ip + 1, min(ip + length, n - 2)):
            table[data[k:k + 3]] = k
        ip += length
    flush()
    return bytes(out)


# ----------------------------------------------------------------------------------------- writer
def write_pcd(path, points, fields=('x', 'y', 'z', 'intensity'), encoding='binary'):
    """Write an (N, len(fields)) array as a PCD v0.7 file with float32 fields.

    Args:
        encoding: ``'ascii'``, ``'binary'`` or ``'binary_compressed'``.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != len(fields):
        raise ValueError(f'write_pcd: points must be (N, {len(fields)}) for fields {list(fields)}, got {points.shape}')
    if encoding not in ('ascii', 'binary', 'binary_compressed'):
        raise ValueError(f'write_pcd: unknown encoding {encoding!r}')
    n, c = points.shape
    header = ('# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n'
              f'FIELDS {" ".join(fields)}\nSIZE {" ".join(["4"] * c)}\nTYPE {" ".join(["F"] * c)}\n'
              f'COUNT {" ".join(["1"] * c)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n'
              f'DATA {encoding}\n').encode('ascii')
    if encoding == 'ascii':
        body = ''.join(' '.join(repr(float(v)) for v in row) + '\n' for row in points).encode('ascii')
    elif encoding == 'binary':
        body = points.astype('<f4').tobytes()
    else:
        plain = np.ascontiguousarray(points.astype('<f4').T).tobytes()   # column layout, as PCL writes it
        comp = lzf_compress(plain)
        body = struct.pack('<II', len(comp), len(plain)) + comp
    with open(path, 'wb') as f:
        f.write(header + body)
    return path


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
