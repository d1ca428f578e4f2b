"""AP and recall per class broken down by distance and by number of LiDAR points in the GT box.

Semantics (also in docs/evaluation.md), for one bin B, at one difficulty level (default moderate)
and one IoU set (default strict):

* A GT that is a positive at that level counts as a positive of B only if its own value lies in
  B; a positive outside B becomes *neutral* (like a harder-difficulty GT: not a FN, and a
  detection matched to it is not a FP). Neutral / irrelevant GT and DontCare keep their flags.
* Matching is therefore exactly the official one (neutral and positive GT are matched alike), so
  at every score threshold the TPs and FNs of the bins add up to the overall ones.
* An unmatched detection is a FP only in the bin of its own value (distance of its centre;
  ``num_points_in_det`` if the predictions carry it). Without a per-detection point count an
  unmatched detection is a FP in *every* points bin (marked ``*``), so those AP values are a
  conservative lower bound and the FP column does not add up.

Distance is the BEV range sqrt(x^2 + z^2) of the box location in the rectified camera frame
(the camera, not the LiDAR, is the origin; the two differ by about 0.3 m). Distance bins are
lower-inclusive ([0, 20), [20, 40), [40, inf)); point bins are upper-inclusive (<= 50, 51-200, > 200).
"""
from dataclasses import dataclass

import numpy as np

from .matching import CLASS_NAMES, DIFFICULTIES, IOU_SETS, MIN_OVERLAPS, ap_r40


@dataclass
class BreakdownConfig:
    """Breakdown options.

    distance_cuts: metres; bins [0, c0), [c0, c1), ..., [c_last, inf).
    points_cuts: point counts; bins n <= c0, c0 < n <= c1, ..., n > c_last.
    points: None = only when every GT annos carries ``num_points_in_gt``; True = required
        (error if missing); False = off.
    difficulty: 'easy' | 'moderate' | 'hard' (official filters applied before binning).
    iou_set: 'strict' (0.7/0.5/0.5) or 'loose' (0.5/0.25/0.25 for BEV and 3D).
    """
    distance_cuts: tuple = (20.0, 40.0)
    points_cuts: tuple = (50, 200)
    points: object = None
    difficulty: str = 'moderate'
    iou_set: str = 'strict'

    def __post_init__(self):
        for name in ('distance_cuts', 'points_cuts'):
            cuts = tuple(float(c) for c in getattr(self, name))
            if any(b <= a for a, b in zip(cuts, cuts[1:])) or any(c <= 0 for c in cuts):
                raise ValueError(f'BreakdownConfig.{name} must be positive and strictly increasing, got {cuts}')
            setattr(self, name, cuts)
        if self.difficulty not in DIFFICULTIES:
            raise ValueError(f'BreakdownConfig.difficulty must be one of {DIFFICULTIES}, got {self.difficulty!r}')
        if self.iou_set not in IOU_SETS:
            raise ValueError(f'BreakdownConfig.iou_set must be one of {IOU_SETS}, got {self.iou_set!r}')


def _num(c):
    return f'{c:g}'


def distance_bins(cuts):
    """[(label, lo, hi)] with lo <= d < hi."""
    edges = [0.0] + list(cuts) + [np.inf]
    return [(f'{_num(lo)}-{_num(hi)}' if np.isfinite(hi) else f'{_num(lo)}+', lo, hi)
            for lo, hi in zip(edges[:-1], edges[1:])]


def points_bins(cuts):
    """[(label, lo, hi)] with lo < n <= hi (the first bin starts at -inf)."""
    edges = [-np.inf] + list(cuts) + [np.inf]
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        if not np.isfinite(lo):
            out.append((f'0-{_num(hi)}', lo, hi))
        elif not np.isfinite(hi):
            out.append((f'{_num(lo + 1)}+', lo, hi))
        else:
            out.append((f'{_num(lo + 1)}-{_num(hi)}', lo, hi))
    return out


def _bev_range(annos_list):
    parts = [np.asarray(a['location'], np.float64).reshape(-1, 3) for a in annos_list]
    loc = np.concatenate(parts) if parts else np.zeros((0, 3))
    return np.hypot(loc[:, 0], loc[:, 2])


def _points(annos_list, key, names, required, side):
    vals = []
    for a, n in zip(annos_list, names):
        if key not in a:
            if required:
                raise ValueError(f'points breakdown needs {key!r} in the {side} annos; frame {n} has none '
                                 '(OpenPCDet infos carry num_points_in_gt; or set BreakdownConfig(points=False))')
            return None
        v = np.asarray(a[key], np.float64).reshape(-1)
        if len(v) != len(a['name']):
            raise ValueError(f'frame {n}: {key!r} has {len(v)} entries for {len(a["name"])} {side} boxes')
        vals.append(v)
    return np.concatenate(vals) if vals else np.zeros(0)


def compute_breakdown(data, gt_annos, dt_annos, class_idx, cfg, names):
    """Breakdown tables. Returns a list of dicts (one per kind and class) with rows and metric keys."""
    diff = DIFFICULTIES.index(cfg.difficulty)
    s = IOU_SETS.index(cfg.iou_set)
    kinds = [('dist', 'distance (camera BEV range, m)', _bev_range(gt_annos), _bev_range(dt_annos),
              distance_bins(cfg.distance_cuts), False)]
    if cfg.points is not False:
        gt_pts = _points(gt_annos, 'num_points_in_gt', names, cfg.points is True, 'ground-truth')
        if gt_pts is not None:
            dt_pts = _points(dt_annos, 'num_points_in_det', names, False, 'prediction')
            kinds.append(('pts', 'LiDAR points in the GT box', gt_pts, dt_pts,
                          points_bins(cfg.points_cuts), True))
    suffix = '_loose' if s == 1 else ''
    tables = []
    for key, title, gt_val, dt_val, bins, upper_incl in kinds:
        for ci in class_idx:
            cname = CLASS_NAMES[ci]
            ign_gt, ign_dt, _ = data.ignore_flags(cname.lower(), diff)
            rows, metrics = [], {}
            for label, lo, hi in bins + [('all', -np.inf, np.inf)]:
                if upper_incl:
                    g_in = (gt_val > lo) & (gt_val <= hi)
                    d_in = None if dt_val is None else (dt_val > lo) & (dt_val <= hi)
                else:
                    g_in = (gt_val >= lo) & (gt_val < hi)
                    d_in = (dt_val >= lo) & (dt_val < hi)
                g = ign_gt.copy()
                g[(g == 0) & ~g_in] = 1  # positives of other bins become neutral
                nvalid = int(np.sum(g == 0))
                fp_ok = np.ones(len(ign_dt), np.bool_) if d_in is None else d_in.astype(np.bool_)
                row = {'bin': label, 'lo': float(lo), 'hi': float(hi), 'num_gt': nvalid,
                       'fp_in_every_bin': d_in is None and label != 'all'}
                for m, mi in (('3d', 2), ('bev', 1)):
                    c = data.curve(g, ign_dt, nvalid, mi, MIN_OVERLAPS[s, mi, ci], fp_ok=fp_ok)
                    # a bin without positives has no AP or recall: NaN (JSON null), printed as "-"
                    row[f'ap_{m}'] = ap_r40(c['precision']) if nvalid else float('nan')
                    row[f'tp_{m}'], row[f'fn_{m}'], row[f'fp_{m}'] = c['tp'], c['fn'], c['fp']
                    row[f'recall_{m}'] = (c['tp'] / (c['tp'] + c['fn']) if c['tp'] + c['fn'] else 0.0) \
                        if nvalid else float('nan')
                rows.append(row)
                if label != 'all':
                    tag = f'{cfg.difficulty}_R40_{key}_{label}{suffix}'
                    rtag = f'{cfg.difficulty}_{key}_{label}{suffix}'  # recall with all detections
                    metrics[f'{cname}_3d/{tag}'] = row['ap_3d']
                    metrics[f'{cname}_bev/{tag}'] = row['ap_bev']
                    metrics[f'{cname}_recall_3d/{rtag}'] = row['recall_3d']
                    metrics[f'{cname}_recall_bev/{rtag}'] = row['recall_bev']
                    metrics[f'{cname}_num_gt/{cfg.difficulty}_{key}_{label}'] = nvalid
            tables.append({'kind': key, 'title': title, 'class': cname, 'difficulty': cfg.difficulty,
                           'iou_set': cfg.iou_set,
                           'iou_3d': float(MIN_OVERLAPS[s, 2, ci]), 'iou_bev': float(MIN_OVERLAPS[s, 1, ci]),
                           'rows': rows, 'metrics': metrics})
    return tables


def _cell(v, width, prec):
    return f'{"-":>{width}}' if v != v else f'{v:>{width}.{prec}f}'


def format_breakdown(tables):
    """Text tables appended after the official blocks."""
    out = []
    for t in tables:
        out.append(f"{t['class']} breakdown by {t['title']}, {t['difficulty']} GT, AP_R40, "
                   f"IoU 3d {t['iou_3d']:.2f} / bev {t['iou_bev']:.2f} ({t['iou_set']}):\n")
        out.append(f"{'bin':>9} {'GT':>6} {'TP':>6} {'FN':>6} {'FP':>7} {'rec3d':>6} "
                   f"{'recBEV':>6} {'3d AP':>8} {'bev AP':>8}\n")
        for r in t['rows']:
            fp = f"{r['fp_3d']}{'*' if r['fp_in_every_bin'] else ''}"
            v = [_cell(r[k], w, p) for k, w, p in (('recall_3d', 6, 3), ('recall_bev', 6, 3),
                                                   ('ap_3d', 8, 4), ('ap_bev', 8, 4))]
            out.append(f"{r['bin']:>9} {r['num_gt']:>6d} {r['tp_3d']:>6d} {r['fn_3d']:>6d} {fp:>7} "
                       f"{' '.join(v)}\n")
        if any(r['fp_in_every_bin'] for r in t['rows']):
            out.append('  * no num_points_in_det in the predictions: an unmatched detection is a FP in every bin\n')
    return ''.join(out)
