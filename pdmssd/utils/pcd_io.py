"""PCD files (``DATA ascii``, ``binary`` and ``binary_compressed``) and structured arrays -> points.

Fields of any ``SIZE``/``TYPE``/``COUNT`` are read. By default the output keeps ``x y z`` plus the intensity field
if there is one (``intensity``, ``i``, ``reflectance`` or ``reflectivity``); ``fields=[...]`` picks other columns.
A corrupt or inconsistent header (``WIDTH x HEIGHT`` other than ``POINTS``, duplicated field names, a data section
shorter than the header says) raises :class:`~pdmssd.utils.point_checks.PointFileError` naming the file.
"""
import os
import struct

import numpy as np

from .point_checks import PointFileError, check_exists, check_signature, filter_nonfinite_points, names_the_file

__all__ = ['INTENSITY_NAMES', 'parse_pcd_header', 'read_pcd', 'write_pcd', 'structured_to_points', 'lzf_decompress',
           'lzf_compress']

INTENSITY_NAMES = ('intensity', 'i', 'reflectance', 'reflectivity')
_PCD_TYPES = {('F', 4): np.float32, ('F', 8): np.float64,
              ('I', 1): np.int8, ('I', 2): np.int16, ('I', 4): np.int32, ('I', 8): np.int64,
              ('U', 1): np.uint8, ('U', 2): np.uint16, ('U', 4): np.uint32, ('U', 8): np.uint64}
# An LZF back reference writes at most 264 bytes from 3 input bytes: no valid stream expands more than 88 times.
_LZF_MAX_RATIO = 88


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
    elif out['width'] is not None and out['width'] * out['height'] != out['points']:
        raise PointFileError(f'{path}: PCD header is inconsistent: WIDTH {out["width"]} x HEIGHT {out["height"]} = '
                             f'{out["width"] * out["height"]} but POINTS {out["points"]}')
    dup = sorted({f for f in out['fields'] if out['fields'].count(f) > 1})
    if dup:
        raise PointFileError(f'{path}: PCD header lists field(s) {dup} more than once')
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


@names_the_file
def read_pcd(path, fields=None, nonfinite='drop'):
    """Read a PCD file (ascii, binary or binary_compressed).

    Args:
        fields: names of the fields to return, in order (default ``x, y, z`` + intensity if present).
        nonfinite: rows with NaN/inf, see :func:`filter_nonfinite_points`.
    Returns:
        (N, len(fields)) float32 array.
    """
    path = os.fspath(path)
    check_exists(path)
    check_signature(path, '.pcd')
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
    return structured_to_points(table, path, fields, nonfinite)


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
    if usize > _LZF_MAX_RATIO * csize:     # checked before the output buffer is allocated
        raise PointFileError(f'{path}: binary_compressed PCD declares {usize} uncompressed bytes for {csize} '
                             f'compressed ones, more than LZF can expand to (corrupt header)')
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


def structured_to_points(table, path, fields=None, nonfinite='drop'):
    """Structured array (N,) with x, y, z fields (PCD table or structured .npy) -> (N, len(fields)) float32.

    ``fields`` None: x, y, z and the intensity field if there is one. Each field must be a real numeric scalar.
    """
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
    for f in fields:
        dt = table.dtype[f]
        if dt.shape != () or not np.issubdtype(dt, np.number) or np.issubdtype(dt, np.complexfloating):
            raise PointFileError(f'{path}: field {f!r} is {dt}, not a real number per point')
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

