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
from doc_tables import write_between_markers  # noqa: E402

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
CALIBRATION_FRAMES = sim_to_real.CALIBRATION_FRAMES   # the z conventions are measured on these real frames only
RING = (0.3, 1.5)            # metres around a box footprint (BEV) whose ground points give the local ground
LOCAL_BAND = 0.08            # metres from a local ground plane that a point may lie to count as ground
SENSOR_CORRIDOR = ((4.0, 15.0), 4.0)   # (x range, |y| limit) in metres of the road patch that gives the sensor height
BOTTOM_RANGE = 30.0          # metres: Cars farther away have too few ground points around them
TOP_BANDS = ((0.0, 12.0), (12.0, 20.0), (20.0, 30.0))   # metres (BEV distance of a Car) of the top-gap bands
MIN_CAR_POINTS = 60          # points above its local ground inside a Car's footprint for the top gap and low share
LOW_BAND = 0.20              # metres above a Car label's bottom of the low-share statistic
CROWN_FRAMES = 60            # synthetic frames (seed 0) of the crown-only split that the top margin is read against
ZERO_BANDS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 45.0), (45.0, 80.0))   # metres (BEV range)
ZERO_MATCH_BAND = 3          # the band (30-45 m) in which the real road's reflectance turns to 0: the one matched
ZERO_FRAMES = 8              # synthetic frames (seed 0) per intensity floor tried
CALIBRATION_BEGIN = '<!-- z conventions: written by benchmarks/realism.py --calibrate, do not edit by hand -->'
CALIBRATION_END = '<!-- end of z conventions -->'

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
    ('ground_at_sensor', 'road height under the sensor (m, LiDAR z; road 4–15 m ahead)', 'frame'),
    ('road_slope', 'road slope along x (the same fit; rising ahead > 0)', 'frame'),
    ('car_bottom_above_ground', f'Car label bottom above the local ground (m, Cars within {BOTTOM_RANGE:g} m, '
                                f'per box)', 'box'),
    ('car_top_gap', f'Car label top above its highest point (m, Cars within {BOTTOM_RANGE:g} m, per box)', 'box'),
    ('car_low_share', f'share of a Car\'s points in its lowest {LOW_BAND * 100:g} cm (Cars within '
                      f'{BOTTOM_RANGE:g} m, per box)', 'box'),
]

SIDE_KEYS = ('car_top_gap_dist',)   # per-box values that ride beside a row (the top gaps' distances), not rows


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


def local_ground(points, xy, min_points=10):
    """Ground height at ``xy`` from the points (M, 3) around it: a least-squares plane through the points within
    0.3 m of their 5th percentile in z (the lowest surface: road or sidewalk, not a car or a wall), refitted twice
    on the points within ``LOCAL_BAND`` of it; a plane through points on both sides of the surface is not biased
    by the range noise, as the lowest points alone would be. NaN with fewer than ``min_points`` points."""
    p = np.asarray(points, np.float64)
    if len(p) < min_points:
        return float('nan')
    sel = p[:, 2] < np.percentile(p[:, 2], 5) + 0.3
    A = np.c_[p[:, :2] - xy, np.ones(len(p))]
    for _ in range(3):
        if sel.sum() < min_points:
            return float('nan')
        coef = np.linalg.lstsq(A[sel], p[sel, 2], rcond=None)[0]
        sel = np.abs(A @ coef - p[:, 2]) < LOCAL_BAND
    return float(coef[2])


def ring_points(points, box, ring=RING):
    """(N,) bool: points that lie ``ring`` = (inner, outer) metres (BEV) outside the footprint of ``box`` (7,)."""
    c, s = np.cos(box[6]), np.sin(box[6])
    dx, dy = points[:, 0] - box[0], points[:, 1] - box[1]
    ox = np.maximum(np.abs(dx * c + dy * s) - box[3] / 2, 0.0)
    oy = np.maximum(np.abs(-dx * s + dy * c) - box[4] / 2, 0.0)
    d = np.hypot(ox, oy)
    return (d >= ring[0]) & (d <= ring[1])


def bottom_above_ground(points, boxes):
    """(K,) height of each LiDAR box's (K, 7) bottom (z - dz / 2) above the :func:`local_ground` under its centre,
    fitted to the points (N, 3+) of its ``RING``; NaN where too few points surround it."""
    p = np.asarray(points, np.float64)[:, :3]
    return np.array([(b[2] - b[5] / 2) - local_ground(p[ring_points(p, b)], b[:2])
                     for b in np.asarray(boxes, np.float64)])


def car_fit(points, boxes):
    """How each Car box (K, 7) sits on its points (N, 3+): ``(top_gap, low_share, n)``, each (K,): the label top
    minus the highest point, and the share of the points within ``LOW_BAND`` of the label bottom, of the points
    inside the box's footprint, below its top + 0.5 m and more than 5 cm above the :func:`local_ground` of its
    ``RING`` (the car, not the road under it); NaN where fewer than ``MIN_CAR_POINTS`` remain. Read on a roof,
    which the beams cross at a grazing angle, the 2 cm range noise moves a point's z by millimetres."""
    p = np.asarray(points, np.float64)[:, :3]
    out = np.full((3, len(boxes)), np.nan)
    for k, b in enumerate(np.asarray(boxes, np.float64)):
        c, s = np.cos(b[6]), np.sin(b[6])
        d = p - b[:3]
        lx, ly, lz = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2] + b[5] / 2
        ground = local_ground(p[ring_points(p, b)], b[:2]) - (b[2] - b[5] / 2)
        m = (np.abs(lx) <= b[3] / 2) & (np.abs(ly) <= b[4] / 2) & (lz > ground + 0.05) & (lz < b[5] + 0.5)
        if m.sum() >= MIN_CAR_POINTS:      # NaN ground: no point passes, so the box gets NaN
            out[:, k] = b[5] - lz[m].max(), float((lz[m] < LOW_BAND).mean()), m.sum()
    return out


def ground_at_sensor(points):
    """(height under the sensor (m, LiDAR z), slope along x) of the road in ``SENSOR_CORRIDOR`` ahead of the
    sensor (the ego lane: road, seldom anything else), from :func:`local_ground`-style robust plane fits."""
    p = np.asarray(points, np.float64)[:, :3]
    (x0, x1), half = SENSOR_CORRIDOR
    m = (p[:, 0] > x0) & (p[:, 0] < x1) & (np.abs(p[:, 1]) < half)
    plane = fit_ground_plane(p[m], band=LOCAL_BAND) if m.sum() >= 3 else (np.nan, np.nan, np.nan)
    return float(plane[2]), float(plane[0])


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
    plane = fit_ground_plane(points)
    ground = plane_distance(points, plane) < GROUND_BAND
    dist = np.linalg.norm(boxes[:, :2], axis=1) if len(boxes) else np.zeros(0)
    car = (names == 'Car') & (dist >= CAR_BAND[0]) & (dist < CAR_BAND[1])
    near_car = (names == 'Car') & (dist < BOTTOM_RANGE)
    bottoms = bottom_above_ground(points, boxes[near_car]) if near_car.any() else np.zeros(0)
    top_gap, low_share, _ = car_fit(points, boxes[near_car])
    sensor_z, slope = ground_at_sensor(points)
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
        'ground_at_sensor': sensor_z,
        'road_slope': slope,
        'car_bottom_above_ground': [round(float(v), 4) for v in bottoms if np.isfinite(v)],
        'car_top_gap': [round(float(v), 4) for v in top_gap if np.isfinite(v)],
        'car_top_gap_dist': [round(float(v), 2) for v, g in zip(dist[near_car], top_gap) if np.isfinite(g)],
        'car_low_share': [round(float(v), 4) for v in low_share if np.isfinite(v)],
    }


def split_stats(root, split='val', frames=None, ids=None):
    """``[frame_stats]`` of the first ``frames`` (None: all) frames of ``root``'s ``ImageSets/<split>.txt``, or of
    the frame ``ids`` given."""
    from pdmssd.datasets.kitti.kitti_readers import read_split
    if ids is None:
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


def write_table(doc, lines, begin=TABLE_BEGIN, end=TABLE_END):
    """Replace the text between the marker lines ``begin`` and ``end`` in ``doc`` by ``lines``; ValueError naming
    the file when a marker is missing or out of order."""
    write_between_markers(doc, begin, end, lines)


def top_gap_bands(stats):
    """[(median car_top_gap, Cars)] per ``TOP_BANDS`` band of frame statistics (NaN for an empty band)."""
    gaps, dist = values(stats, 'car_top_gap', 'box'), values(stats, 'car_top_gap_dist', 'box')
    out = []
    for lo, hi in TOP_BANDS:
        g = gaps[(dist >= lo) & (dist < hi)]
        out.append((float(np.median(g)) if len(g) else float('nan'), int(len(g))))
    return out


def crown_only_stats(frames=CROWN_FRAMES, seed=0):
    """Frame statistics of a fresh synthetic val split whose Car labels touch their roofs' peaks
    (``shapes.CAR_TOP_MARGIN`` set to 0 while it is generated): the top gap the roof's shape and the beams alone
    leave, against which the real one gives the labels' margin."""
    from pdmssd.datasets.synthetic import shapes
    from pdmssd.datasets.synthetic.generate import generate_dataset
    saved = shapes.CAR_TOP_MARGIN
    shapes.CAR_TOP_MARGIN = (0.0, 0.0)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            generate_dataset(tmp, 0, frames, seed=seed, workers=1, log=lambda *a: None)
            return split_stats(tmp, 'val')
    finally:
        shapes.CAR_TOP_MARGIN = saved


def zero_counts(points, boxes):
    """(2, len(ZERO_BANDS), 2) [zeros, points] per ``ZERO_BANDS`` range band of the road (within ``GROUND_BAND``
    of the :func:`fit_ground_plane` plane) and of the rest of the (N, 4) points, the points inside the (K, 7)
    labelled boxes left out."""
    from pdmssd.utils.box_utils import points_in_boxes_owner
    p = np.asarray(points, np.float64)
    free = points_in_boxes_owner(p, boxes) < 0 if len(boxes) else np.ones(len(p), bool)
    road = plane_distance(p, fit_ground_plane(p)) < GROUND_BAND
    r, zero = np.hypot(p[:, 0], p[:, 1]), p[:, 3] == 0
    out = np.zeros((2, len(ZERO_BANDS), 2), np.int64)
    for k, m in enumerate((free & road, free & ~road)):
        for b, (lo, hi) in enumerate(ZERO_BANDS):
            sel = m & (r >= lo) & (r < hi)
            out[k, b] = zero[sel].sum(), sel.sum()
    return out


def shares(counts):
    """Zero shares (2, bands) of :func:`zero_counts` totals (NaN for an empty band)."""
    with np.errstate(invalid='ignore', divide='ignore'):
        return counts[..., 0] / counts[..., 1]


def synthetic_zero_counts(threshold, frames=ZERO_FRAMES, seed=0):
    """:func:`zero_counts` summed over ``frames`` fresh synthetic frames (camera-FOV points) whose sensor reads 0
    below the intensity floor ``threshold`` (``LidarModel.zero_threshold``)."""
    from pdmssd.datasets.synthetic.generate import generate_frame
    from pdmssd.datasets.synthetic.sensor import LidarModel
    total = 0
    for i in range(frames):
        fr = generate_frame(seed, i, lidar=LidarModel(zero_threshold=threshold))
        pts = fr.scan.points[fr.calib.fov_flag(fr.scan.points, fr.image_shape)]
        total = total + zero_counts(pts, fr.boxes_lidar)
    return total


def calibrate_zero_threshold(real, lo=0.05, hi=2.0, steps=8):
    """The intensity floor whose synthetic road turns to 0 with range as the real one does: bisection (``steps``
    halvings of [lo, hi]) on the road's zero share in band ``ZERO_MATCH_BAND``, which grows with the floor, to match
    ``real`` (:func:`zero_counts` totals). Returns (floor rounded to 0.01, the synthetic counts at it)."""
    target = shares(real)[0, ZERO_MATCH_BAND]
    for _ in range(steps):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if shares(synthetic_zero_counts(mid))[0, ZERO_MATCH_BAND] < target else (lo, mid)
    floor = round((lo + hi) / 2, 2)
    return floor, synthetic_zero_counts(floor)


def calibrate(real_root=REAL_SPLIT, frames=CALIBRATION_FRAMES):
    """The z conventions measured on the calibration frames, metres: per frame ``ground_at_sensor`` and
    ``road_slope`` (:func:`ground_at_sensor`), per Car within ``BOTTOM_RANGE`` ``bottoms``
    (:func:`bottom_above_ground`); ``mount_height`` (minus the median road height under the sensor),
    ``slope_mean`` (the generator's mean road slope), ``bottom_median`` and ``bottom_spread`` (1.4826 x the median
    absolute deviation: the standard deviation of a normal law of the same spread), rounded to 1 mm / 0.001;
    ``top_gap_real`` and ``top_gap_crown``, [(median, Cars)] per ``TOP_BANDS`` band (:func:`top_gap_bands`) of the
    calibration frames and of :func:`crown_only_stats`, and ``top_margin``, their mean difference to 5 mm: how far
    above the roof's peak KITTI's annotators put a Car's top; ``zero_real`` / ``zero_synthetic``, the zero shares
    (road, rest) x ``ZERO_BANDS`` (:func:`zero_counts`) of the calibration frames and of synthetic frames at
    ``zero_threshold``, the intensity floor :func:`calibrate_zero_threshold` finds."""
    stats = split_stats(real_root, ids=list(frames))
    real_zero = 0
    for idx in frames:
        pts, info, _, _ = sim_to_real.load_frame(real_root, idx)
        real_zero = real_zero + zero_counts(pts, sim_to_real._objects(info['annos'])[1])
    zero_threshold, synth_zero = calibrate_zero_threshold(real_zero)
    ground = [s['ground_at_sensor'] for s in stats]
    slope = [s['road_slope'] for s in stats]
    bottoms = np.array([v for s in stats for v in s['car_bottom_above_ground']])
    med = float(np.median(bottoms))
    real_top, crown_top = top_gap_bands(stats), top_gap_bands(crown_only_stats())
    diff = [r - c for (r, _), (c, _) in zip(real_top, crown_top) if np.isfinite(r) and np.isfinite(c)]
    return {'frames': list(frames), 'ground_at_sensor': [round(g, 4) for g in ground],
            'road_slope': [round(v, 4) for v in slope], 'bottoms': [round(float(v), 4) for v in bottoms],
            'mount_height': round(-float(np.median(ground)), 3), 'slope_mean': round(float(np.mean(slope)), 3),
            'bottom_median': round(med, 3), 'bottom_spread': round(1.4826 * float(np.median(np.abs(bottoms - med))), 3),
            'top_gap_real': [(round(g, 4), n) for g, n in real_top],
            'top_gap_crown': [(round(g, 4), n) for g, n in crown_top],
            'top_margin': round(float(np.mean(diff)) * 200) / 200,     # to 5 mm
            'zero_real': np.round(shares(real_zero), 3).tolist(), 'zero_points': real_zero[..., 1].tolist(),
            'zero_synthetic': np.round(shares(synth_zero), 3).tolist(), 'zero_threshold': zero_threshold}


def calibration_lines(cal):
    """Markdown lines of :func:`calibrate`'s result."""
    per = lambda key, fmt: ', '.join(f'{f}: {v:{fmt}}' for f, v in zip(cal['frames'], cal[key]))  # noqa: E731
    top = lambda key: ' · '.join(f'{g:+.3f} ({n})' for g, n in cal[key])  # noqa: E731
    top_bands = ' · '.join(f'{lo:g}–{hi:g}' for lo, hi in TOP_BANDS)
    L = [f"Measured on the calibration frames {', '.join(cal['frames'])} of `tests/data/kitti_real`, camera-FOV "
         f"points (`python benchmarks/realism.py --calibrate`), metres:", '',
         '| quantity | measured | summary |', '|---|---|---|',
         f"| road height under the sensor (LiDAR z) | {per('ground_at_sensor', '+.3f')} | the origin "
         f"{cal['mount_height']:.3f} above the road (median) |",
         f"| road slope along x (rising ahead > 0) | {per('road_slope', '+.4f')} | mean {cal['slope_mean']:+.3f} |",
         f"| Car label bottom above the local ground ({len(cal['bottoms'])} Cars within {BOTTOM_RANGE:g} m) | "
         f"{' '.join(f'{v:+.3f}' for v in sorted(cal['bottoms']))} | median {cal['bottom_median']:+.3f}, spread "
         f"(1.4826 MAD) {cal['bottom_spread']:.3f} |",
         f"| Car label top above its highest point, Cars {top_bands} m: calibration frames / a synthetic split "
         f"whose labels touch the roof ({CROWN_FRAMES} frames, seed 0) | {top('top_gap_real')} / "
         f"{top('top_gap_crown')} | the labels' top margin: {cal['top_margin']:.3f} (mean difference) |"]
    bands = ' · '.join(f'{lo:g}–{hi:g}' for lo, hi in ZERO_BANDS)
    match = '{:g}–{:g}'.format(*ZERO_BANDS[ZERO_MATCH_BAND])
    summary = (f"intensity floor {cal['zero_threshold']:.2f} (matches the road's {match} m share)", 'not fitted')
    for k, what in enumerate(('the road', 'the rest (neither road nor labelled)')):
        real, synth = (' · '.join(f'{v:.3f}' for v in cal[key][k]) for key in ('zero_real', 'zero_synthetic'))
        points = ' · '.join(str(n) for n in cal['zero_points'][k])
        L.append(f"| share of reflectance 0 on {what}, {bands} m (points: {points}): calibration frames / "
                 f"{ZERO_FRAMES} synthetic frames at that floor | {real} / {synth} | {summary[k]} |")
    return L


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
    p.add_argument('--calibrate', action='store_true', help='measure the z conventions on the calibration frames '
                                                           f'{", ".join(CALIBRATION_FRAMES)} and write them into '
                                                           'the doc')
    p.add_argument('--doc', default=None, help=f'markdown file with the table markers (default: {DOC}; none '
                                               f'with --quick)')
    p.add_argument('--out', default=os.path.join(REPO, 'output', 'realism'), help='folder for realism.json')
    args = p.parse_args(argv)
    if args.synthetic_frames < 1:
        p.error('--synthetic-frames must be >= 1')
    os.environ.setdefault('OMP_NUM_THREADS', '1')
    if args.calibrate:
        cal = calibrate()
        lines = calibration_lines(cal)
        write_table(args.doc or DOC, lines, CALIBRATION_BEGIN, CALIBRATION_END)
        print('\n'.join(lines))
        return cal
    if args.quick:
        return run(QUICK['synthetic_frames'], args.seed, args.data, real_frames=QUICK['real_frames'],
                   doc=args.doc, out=args.out)
    return run(args.synthetic_frames, args.seed, args.data, doc=args.doc or DOC, out=args.out)


if __name__ == '__main__':
    main()
