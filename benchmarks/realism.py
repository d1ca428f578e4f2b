"""Realism of the synthetic world: scene statistics of the real KITTI split against a synthetic split.

    python benchmarks/realism.py [--synthetic-frames 50] [--seed 0] [--data SYNTH_ROOT] [--quick] \
        [--doc docs/synthetic.md] [--out output/realism]

Every statistic is measured on the camera-FOV points (what the KITTI pipeline keeps) of each real frame of
``tests/data/kitti_real`` (``ImageSets/val.txt``) and of each frame of a synthetic split made with the project's
generator (``tools/make_synthetic_kitti.py``, via ``generate_dataset``), unless ``--data`` names one. The table
gives the median over the real frames next to the synthetic 10 / 50 / 90 % points; the target is every real
median inside the synthetic 10-90 % band. The table is written between ``TABLE_BEGIN`` and ``TABLE_END`` in
``--doc`` (the text around it is kept). ``--quick`` (6 synthetic frames, 3 real frames) is what the test suite
runs; it writes the doc only when ``--doc`` is given.
"""
import argparse
import json
import os
import sys
import tempfile

import numpy as np

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
sys.path.insert(0, BENCH)
sys.path.insert(0, REPO)

import sim_to_real  # noqa: E402

REAL_SPLIT = os.path.join(REPO, 'tests', 'data', 'kitti_real')
DOC = os.path.join(REPO, 'docs', 'synthetic.md')
TABLE_BEGIN = '<!-- realism table: written by benchmarks/realism.py, do not edit by hand -->'
TABLE_END = '<!-- end of realism table -->'
GROUND_BAND = 0.25           # metres from the fitted ground plane that still count as ground
MAX_GROUND_TILT_DEG = 10.0   # a plane steeper than this is a wall or a ramp, not the road
RANSAC_TRIALS = 200
RANSAC_SCORE_POINTS = 5000   # random subset that scores each RANSAC plane (the final inliers use every point)
FAR_RANGE = 30.0             # metres (BEV range of a point)
CAR_BAND = (10.0, 25.0)      # metres (BEV distance of a Car box centre) of the points-per-car statistic
QUICK = {'synthetic_frames': 6, 'real_frames': 3}

STATS = [   # (key, meaning, per: 'frame' = one value per frame, 'box' = one value per Car box, pooled)
    ('fov_points', 'points in the FOV', 'frame'),
    ('reflectance_zero', 'share with reflectance exactly 0', 'frame'),
    ('reflectance_median', 'median reflectance', 'frame'),
    ('ground_share', f'ground share (within {GROUND_BAND:g} m of a fitted plane)', 'frame'),
    ('object_share', 'share inside labelled boxes', 'frame'),
    ('clutter_share', 'clutter share (neither ground nor labelled)', 'frame'),
    ('beyond_30m', f'share beyond {FAR_RANGE:g} m', 'frame'),
    ('car_points_10_25m', f'points per Car box at {CAR_BAND[0]:g}–{CAR_BAND[1]:g} m (per box)', 'box'),
    ('label_rows', 'labelled objects per frame (DontCare excluded)', 'frame'),
    ('cars', 'Cars per frame', 'frame'),
    ('pedestrians', 'Pedestrians per frame', 'frame'),
    ('cyclists', 'Cyclists per frame', 'frame'),
    ('range_median', 'median BEV range of the points (m)', 'frame'),
]


def fit_ground_plane(points, band=GROUND_BAND, seed=0):
    """Road plane ``(a, b, c)`` of ``z = a x + b y + c`` fitted to (N, 3+) LiDAR points: RANSAC over planes at most
    ``MAX_GROUND_TILT_DEG`` from horizontal (most points within ``band``), then least squares on its inliers.
    Deterministic for a given ``seed``. ValueError for fewer than 3 points."""
    p = np.asarray(points, np.float64)[:, :3]
    if len(p) < 3:
        raise ValueError(f'fit_ground_plane: need at least 3 points, got {len(p)}')
    rng = np.random.default_rng(seed)
    score = p[rng.choice(len(p), min(len(p), RANSAC_SCORE_POINTS), replace=False)]
    cos_max = np.cos(np.radians(MAX_GROUND_TILT_DEG))
    best, best_n = None, -1
    for _ in range(RANSAC_TRIALS):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9 or abs(n[2]) / norm < cos_max:
            continue
        n = n / norm
        inl = int((np.abs((score - a) @ n) < band).sum())
        if inl > best_n:
            best, best_n = (n, a), inl
    if best is None:
        raise ValueError('fit_ground_plane: no near-horizontal plane through the points')
    n, a = best
    plane = np.array([-n[0] / n[2], -n[1] / n[2], a @ n / n[2]])
    for _ in range(2):                  # refine: least squares on the points near the current plane
        inl = plane_distance(p, plane) < band
        if inl.sum() < 3:
            break
        plane = np.linalg.lstsq(np.c_[p[inl, :2], np.ones(inl.sum())], p[inl, 2], rcond=None)[0]
    return plane


def plane_distance(points, plane):
    """(N,) perpendicular distance of points (N, 3+) from the plane ``z = a x + b y + c``."""
    a, b, c = plane
    p = np.asarray(points, np.float64)
    return np.abs(p[:, 2] - a * p[:, 0] - b * p[:, 1] - c) / np.sqrt(a * a + b * b + 1.0)


def frame_stats(points, annos):
    """Statistics of one frame (see ``STATS``) from its FOV points (N, 4) and annos (``name``,
    ``gt_boxes_lidar`` of the non-DontCare rows, ``num_points_in_gt``). Per-box values are lists."""
    from pdmssd.utils.box_utils import points_in_boxes_mask
    if len(points) < 3:
        raise ValueError(f'{len(points)} points in the camera field of view, too few for the statistics')
    base = sim_to_real.scene_stats(points, annos)
    names, boxes, _ = sim_to_real._objects(annos)
    inside = points_in_boxes_mask(points[:, :3], boxes) if len(boxes) else np.zeros((0, len(points)), bool)
    in_box = inside.any(axis=0)
    ground = plane_distance(points, fit_ground_plane(points)) < GROUND_BAND
    dist = np.linalg.norm(boxes[:, :2], axis=1) if len(boxes) else np.zeros(0)
    car = (names == 'Car') & (dist >= CAR_BAND[0]) & (dist < CAR_BAND[1])
    return {
        'fov_points': base['fov_points'],
        'reflectance_zero': float((points[:, 3] == 0).mean()),
        'reflectance_median': float(np.median(points[:, 3])),
        'ground_share': float(ground.mean()),
        'object_share': float(in_box.mean()),
        'clutter_share': float((~ground & ~in_box).mean()),
        'beyond_30m': float((np.linalg.norm(points[:, :2], axis=1) > FAR_RANGE).mean()),
        'car_points_10_25m': [int(n) for n in inside[car].sum(axis=1)],
        'label_rows': int(len(names)),
        'cars': base['cars'], 'pedestrians': base['pedestrians'], 'cyclists': base['cyclists'],
        'range_median': base['range_median'],
    }


def split_stats(root, split='val', frames=None):
    """``[frame_stats]`` of the first ``frames`` (None: all) frames of ``root``'s ``ImageSets/<split>.txt``."""
    from pdmssd.datasets.kitti.kitti_readers import read_split
    ids = read_split(os.path.join(root, 'ImageSets', f'{split}.txt'))[:frames]
    out = []
    for idx in ids:
        pts, info, _, _ = sim_to_real.load_frame(root, idx)
        try:
            out.append(frame_stats(pts, info['annos']))
        except ValueError as err:          # too few points, or no ground plane: name the frame
            raise ValueError(f'{root} frame {idx}: {err}') from None
    return out


def values(stats, key, per):
    """All values of ``key`` over a list of frame statistics (per-box lists pooled)."""
    if per == 'box':
        return np.array([v for s in stats for v in s[key]], float)
    return np.array([s[key] for s in stats if s[key] is not None], float)


def compare(real, synth):
    """Rows ``{key, meaning, real_median, synthetic_p10, synthetic_p50, synthetic_p90, inside}`` (None where a
    side has no value; inside: p10 <= real median <= p90)."""
    rows = []
    for key, meaning, per in STATS:
        r, s = values(real, key, per), values(synth, key, per)
        med = float(np.median(r)) if len(r) else None
        p10, p50, p90 = (float(v) for v in np.percentile(s, [10, 50, 90])) if len(s) else (None,) * 3
        inside = None if med is None or p10 is None else bool(p10 <= med <= p90)
        rows.append({'key': key, 'meaning': meaning, 'real_median': med, 'synthetic_p10': p10,
                     'synthetic_p50': p50, 'synthetic_p90': p90, 'inside': inside,
                     'real_n': int(len(r)), 'synthetic_n': int(len(s))})
    return rows


def _fmt(v):
    if v is None:
        return '–'
    if abs(v) >= 100 or float(v).is_integer():
        return f'{v:,.0f}'.replace(',', ' ')
    return f'{v:.3g}'


def table_lines(rows, meta):
    """Markdown lines of the comparison table and the "k of n inside" line."""
    L = [f"Generator version {meta['generator_version']}, seed {meta['seed']}: {meta['synthetic_frames']} "
         f"synthetic frames (`{meta['synthetic_split']}`) against {meta['real_frames']} real frames "
         f"(`tests/data/kitti_real`), camera-FOV points. Per-box rows pool the boxes of all frames.", '',
         '| statistic (FOV points) | real median | synthetic p10 / p50 / p90 | inside band |', '|---|---|---|---|']
    for r in rows:
        band = ' / '.join(_fmt(r[k]) for k in ('synthetic_p10', 'synthetic_p50', 'synthetic_p90'))
        inside = 'n/a' if r['inside'] is None else ('yes' if r['inside'] else 'no')
        L.append(f"| {r['meaning']} | {_fmt(r['real_median'])} | {band} | {inside} |")
    judged = [r for r in rows if r['inside'] is not None]
    L += ['', f"**{sum(r['inside'] for r in judged)} of {len(judged)} inside** the synthetic 10–90 % band "
              f"(target: all)."]
    return L


def write_table(doc, lines):
    """Replace the text between ``TABLE_BEGIN`` and ``TABLE_END`` in ``doc`` by ``lines``; ValueError naming the
    file when a marker is missing or out of order."""
    with open(doc) as f:
        text = f.read()
    i, j = text.find(TABLE_BEGIN), text.find(TABLE_END)
    if i < 0 or j < 0 or j < i or text.count(TABLE_BEGIN) != 1 or text.count(TABLE_END) != 1:
        raise ValueError(f'{doc}: needs exactly one line {TABLE_BEGIN!r} followed by one line {TABLE_END!r} '
                         f'to write the realism table between them')
    new = text[:i + len(TABLE_BEGIN)] + '\n' + '\n'.join(lines) + '\n' + text[j:]
    with open(doc, 'w') as f:
        f.write(new)


def generator_version():
    """The synthetic generator's version (1 before the generator carried one)."""
    from pdmssd.datasets.synthetic import generate
    return getattr(generate, 'GENERATOR_VERSION', 1)


def run(synthetic_frames=50, seed=0, data=None, real_root=REAL_SPLIT, real_frames=None, doc=None, out=None,
        log=print):
    """Measure both splits and compare; write the table into ``doc`` and JSON into ``out`` when given.
    ``data``: an existing synthetic KITTI folder (its ``val`` split) instead of generating one.
    Returns ``{'meta', 'rows', 'lines'}``."""
    with tempfile.TemporaryDirectory() as tmp:
        if data is None:
            from pdmssd.datasets.synthetic.generate import generate_dataset
            data = os.path.join(tmp, 'synthetic')
            generate_dataset(data, 0, synthetic_frames, seed=seed, workers=1)
            split_name = f'generated, seed {seed}'
        else:
            from pdmssd.datasets.synthetic.generate import check_generator_version
            check_generator_version(data)      # an old generator's folder would measure the old world
            split_name = os.path.relpath(os.path.abspath(data), REPO)
        synth = split_stats(data, 'val', synthetic_frames)
    real = split_stats(real_root, 'val', real_frames)
    meta = {'generator_version': generator_version(), 'seed': seed, 'synthetic_frames': len(synth),
            'synthetic_split': split_name, 'real_frames': len(real)}
    rows = compare(real, synth)
    lines = table_lines(rows, meta)
    if doc:
        write_table(doc, lines)
        log(f'wrote the table into {doc}')
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, 'realism.json'), 'w') as f:
            json.dump({'meta': meta, 'rows': rows, 'real': real, 'synthetic': synth}, f, indent=1)
    log('\n'.join(lines))
    return {'meta': meta, 'rows': rows, 'lines': lines}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--synthetic-frames', type=int, default=50, help='synthetic frames (generated or read)')
    p.add_argument('--seed', type=int, default=0, help='generator seed')
    p.add_argument('--data', default=None, help='existing synthetic KITTI folder to read (its val split)')
    p.add_argument('--quick', action='store_true', help='6 synthetic and 3 real frames; no doc unless --doc')
    p.add_argument('--doc', default=None, help=f'markdown file with the table markers (default: {DOC}; none '
                                               f'with --quick)')
    p.add_argument('--out', default=os.path.join(REPO, 'output', 'realism'), help='folder for realism.json')
    args = p.parse_args(argv)
    if args.synthetic_frames < 1:
        p.error('--synthetic-frames must be >= 1')
    os.environ.setdefault('OMP_NUM_THREADS', '1')
    if args.quick:
        return run(QUICK['synthetic_frames'], args.seed, args.data, real_frames=QUICK['real_frames'],
                   doc=args.doc, out=args.out)
    return run(args.synthetic_frames, args.seed, args.data, doc=args.doc or DOC, out=args.out)


if __name__ == '__main__':
    main()
