"""KITTI ``label_2`` text IO (ground truth and result/submission files).

One object per line, single spaces between fields::

    type trunc occ alpha x1 y1 x2 y2 h w l x y z ry [score]

The in-memory form is an OpenPCDet-style *annos* dict of numpy arrays (K = number of rows,
DontCare included):

==============  =========  ===================================================================
key             shape      meaning
==============  =========  ===================================================================
``name``        (K,) str   class name as written in the file
``truncated``   (K,) f8    fraction outside the image (-1 for DontCare)
``occluded``    (K,) f8    0..3 (-1 for DontCare); float, as OpenPCDet infos keep it
``alpha``       (K,) f8    observation angle in rad (-10 for DontCare)
``bbox``        (K,4) f8   image_2 box x1, y1, x2, y2 in px
``dimensions``  (K,3) f8   **l, h, w** (OpenPCDet infos order; the file stores h, w, l)
``location``    (K,3) f8   bottom-face centre, rectified camera frame, metres
``rotation_y``  (K,) f8    yaw about camera Y in rad
``score``       (K,) f8    column 16 when present, otherwise -1.0
==============  =========  ===================================================================
"""
import math
import os

import numpy as np

__all__ = ['KITTI_TYPES', 'LABEL_KEYS', 'empty_annos', 'annos_from_lines', 'read_label', 'write_label',
           'annos_to_lines', 'check_annos']

# the object types of the KITTI label files (case-sensitive, as the devkit writes them)
KITTI_TYPES = ('Car', 'Pedestrian', 'Cyclist', 'Van', 'Person_sitting', 'Truck', 'Tram', 'Misc', 'DontCare')
LABEL_KEYS = ('name', 'truncated', 'occluded', 'alpha', 'bbox', 'dimensions', 'location',
              'rotation_y', 'score')
_VEC_WIDTH = {'bbox': 4, 'dimensions': 3, 'location': 3}


def empty_annos():
    """Annos dict with zero rows and the right shapes/dtypes (bbox (0,4), dimensions (0,3), ...)."""
    return {
        'name': np.zeros(0, dtype='<U10'),
        'truncated': np.zeros(0, dtype=np.float64),
        'occluded': np.zeros(0, dtype=np.float64),
        'alpha': np.zeros(0, dtype=np.float64),
        'bbox': np.zeros((0, 4), dtype=np.float64),
        'dimensions': np.zeros((0, 3), dtype=np.float64),
        'location': np.zeros((0, 3), dtype=np.float64),
        'rotation_y': np.zeros(0, dtype=np.float64),
        'score': np.zeros(0, dtype=np.float64),
    }


def annos_from_lines(lines, source='<lines>'):
    """Parse label lines into an annos dict.

    Args:
        lines: iterable of str (trailing newlines allowed; blank lines are skipped).
        source: name used in error messages (usually the file path).
    Returns:
        annos dict (see module docstring); ``score`` is -1 for 15-column rows.
    Raises:
        ValueError: naming ``source`` and the 1-based line number for a row with a wrong number
            of fields, a non-numeric or non-finite value, a numeric class name, or a negative box size (h, w or l
            below 0 outside a DontCare row).
    """
    rows = []
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        fields = line.split()
        if len(fields) not in (15, 16):
            raise ValueError(f'{source}:{lineno}: a KITTI label line has 15 fields (16 with a score), '
                             f'got {len(fields)}: {line!r}')
        name = fields[0]
        if _is_float(name):
            raise ValueError(f'{source}:{lineno}: the first field must be a class name, got number {name!r}')
        try:
            vals = [float(v) for v in fields[1:]]
        except ValueError:
            bad = next(v for v in fields[1:] if not _is_float(v))
            raise ValueError(f'{source}:{lineno}: non-numeric field {bad!r} in {line!r}') from None
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f'{source}:{lineno}: non-finite value in {line!r}')
        if name != 'DontCare' and min(vals[7:10]) < 0:     # fields 8-10: h w l; DontCare rows carry -1
            raise ValueError(f'{source}:{lineno}: negative box size (h w l = {" ".join(fields[8:11])}) in {line!r}')
        rows.append((name, vals))

    annos = empty_annos()
    if not rows:
        return annos
    names = [r[0] for r in rows]
    v = np.array([r[1][:14] for r in rows], dtype=np.float64)  # (K,14): fields 1..14
    annos['name'] = np.array(names)
    annos['truncated'] = v[:, 0]
    annos['occluded'] = v[:, 1]
    annos['alpha'] = v[:, 2]
    annos['bbox'] = v[:, 3:7]
    annos['dimensions'] = v[:, [9, 7, 8]]  # file h w l -> l h w
    annos['location'] = v[:, 10:13]
    annos['rotation_y'] = v[:, 13]
    annos['score'] = np.array([r[1][14] if len(r[1]) == 15 else -1.0 for r in rows], dtype=np.float64)
    return annos


def _is_float(s):
    try:
        float(s)
        return True
    except ValueError:
        return False


def read_label(path):
    """Read a KITTI label / result txt into an annos dict (empty file -> zero-length arrays).

    Raises FileNotFoundError for a missing file and ValueError naming the file for one that is not text (a binary
    file) and (with the line number) for bad lines.
    """
    path = os.fspath(path)
    try:
        with open(path, 'r', encoding='utf-8') as f:
            lines = f.readlines()
    except UnicodeDecodeError as err:
        raise ValueError(f'{path}: not a KITTI label text file (byte {err.start} is not UTF-8 text: a binary file '
                         f'such as a .bin point cloud or a pickle?)') from None
    return annos_from_lines(lines, source=path)


def check_annos(annos, where='annos', require_score=False):
    """Validate an annos dict: required keys present, consistent lengths and widths.

    Returns the row count K. Raises ValueError naming ``where`` and the offending key.
    """
    if not isinstance(annos, dict):
        raise ValueError(f'{where}: expected a dict of arrays, got {type(annos).__name__}')
    keys = [k for k in LABEL_KEYS if k != 'score'] + (['score'] if require_score else [])
    missing = [k for k in keys if k not in annos]
    if missing:
        raise ValueError(f'{where}: missing key(s) {missing}; an annos dict needs {list(keys)}')
    k = len(np.asarray(annos['name']).reshape(-1))
    for key in keys + (['score'] if 'score' in annos and not require_score else []):
        arr = np.asarray(annos[key])
        if key in _VEC_WIDTH:
            if arr.size == 0 and k == 0:
                continue
            if arr.ndim != 2 or arr.shape != (k, _VEC_WIDTH[key]):
                raise ValueError(f'{where}: {key!r} must have shape ({k}, {_VEC_WIDTH[key]}) to match '
                                 f'{k} names, got {arr.shape}')
        elif arr.reshape(-1).shape[0] != k:
            raise ValueError(f'{where}: {key!r} has {arr.reshape(-1).shape[0]} entries but there are {k} names')
    return k


def annos_to_lines(annos, with_score=None, decimals=None):
    """Format an annos dict as label lines (no trailing newline).

    Args:
        with_score: True -> 16 columns, False -> 15. None (default): 16 iff ``annos`` has a
            ``score`` array with any value other than -1 (GT read by read_label has score -1).
        decimals: digits after the point for the float fields; default 2 (the GT style) for
            15-column output and 4 for 16-column output (results files; the score always gets 4).
    DontCare rows whose sentinel values are integral are written the way the KITTI files spell
    them (``DontCare -1 -1 -10 x1 y1 x2 y2 -1 -1 -1 -1000 -1000 -1000 -10``); a truncation of
    exactly -1 (result files) is written as ``-1`` too.
    """
    k = check_annos(annos, where='write_label')
    score = np.asarray(annos['score'], dtype=np.float64).reshape(-1) if 'score' in annos else None
    if with_score is None:
        with_score = score is not None and k > 0 and bool(np.any(score != -1.0))
    if with_score and score is None:
        raise ValueError('write_label: with_score=True but annos has no "score" key')
    if decimals is None:
        decimals = 4 if with_score else 2
    fmt = '%.{}f'.format(int(decimals))
    if k == 0:
        return []
    names = np.asarray(annos['name']).reshape(-1)
    trunc = np.asarray(annos['truncated'], np.float64).reshape(-1)
    occ = np.asarray(annos['occluded'], np.float64).reshape(-1)
    alpha = np.asarray(annos['alpha'], np.float64).reshape(-1)
    bbox = np.asarray(annos['bbox'], np.float64).reshape(k, 4)
    dims = np.asarray(annos['dimensions'], np.float64).reshape(k, 3)
    loc = np.asarray(annos['location'], np.float64).reshape(k, 3)
    ry = np.asarray(annos['rotation_y'], np.float64).reshape(k)
    lines = []
    for i in range(k):
        name = str(names[i])
        if not name or any(c.isspace() for c in name):
            raise ValueError(f'write_label: row {i} has an empty name or one containing whitespace: {name!r}')
        dontcare = name == 'DontCare'

        def f(x, sentinel=False):
            if sentinel and dontcare and float(x).is_integer():
                return '%d' % int(x)
            return fmt % x

        h, w, l = dims[i, 1], dims[i, 2], dims[i, 0]
        # truncated -1 is a sentinel (DontCare rows, result files) and is written as "-1"
        parts = [name, '-1' if trunc[i] == -1 else f(trunc[i], True), '%d' % int(round(occ[i])),
                 f(alpha[i], True)]
        parts += [f(x) for x in bbox[i]]
        parts += [f(h, True), f(w, True), f(l, True)]
        parts += [f(x, True) for x in loc[i]]
        parts.append(f(ry[i], True))
        if with_score:
            parts.append('%.4f' % score[i])
        lines.append(' '.join(parts))
    return lines


def write_label(path, annos, with_score=None, decimals=None):
    """Write an annos dict as a KITTI label / result txt (parent folders are created).

    Column count and precision as in :func:`annos_to_lines`; an empty annos writes an empty file.
    """
    lines = annos_to_lines(annos, with_score=with_score, decimals=decimals)
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    with open(path, 'w') as f:
        if lines:
            f.write('\n'.join(lines) + '\n')
