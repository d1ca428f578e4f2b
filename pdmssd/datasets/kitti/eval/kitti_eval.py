"""Official KITTI object metric (2D bbox, BEV, 3D, AOS; AP at 11 and 40 recall positions).

Entry points:

* :func:`get_official_eval_result` ``(gt_annos, dt_annos, current_classes) -> (result_str, ret_dict)``,
  the OpenPCDet signature (``KittiDataset.evaluation`` calls it).
* :func:`evaluate` -> :class:`KittiEvalResult` with the text, the flat metric dict, the full
  per-class/difficulty/IoU-set table, optional breakdown tables, and :meth:`KittiEvalResult.to_json`.

See docs/evaluation.md for the metric keys and the breakdown semantics.
"""
import json
import os
import warnings
from collections import Counter

import numpy as np

from ..kitti_label import KITTI_TYPES, check_annos
from .breakdown import BreakdownConfig, compute_breakdown, format_breakdown
from .matching import CLASS_NAMES, DIFFICULTIES, IOU_SETS, METRICS, MIN_OVERLAPS, EvalData, ap_r11, ap_r40

# every class name of the KITTI object labels; the metric matches names case-insensitively, DontCare exactly
LABEL_CLASS_NAMES = KITTI_TYPES
KEY_METRIC = {'bbox': 'image', 'bev': 'bev', '3d': '3d', 'aos': 'aos'}
HEADLINE_KEY = 'Car_3d/moderate_R40'


class KittiEvalWarning(UserWarning):
    """Suspicious evaluation input (a class without ground truth, missing prediction files, unknown class names)."""


def resolve_classes(classes):
    """Class names (case-insensitive) or indices into CLASS_NAMES -> list of indices."""
    if isinstance(classes, (str, int, np.integer)):
        classes = [classes]
    lower = [c.lower() for c in CLASS_NAMES]
    out = []
    for c in classes:
        if isinstance(c, (int, np.integer)):
            if not 0 <= int(c) < len(CLASS_NAMES):
                raise ValueError(f'class index {c} out of range; the evaluator knows {list(CLASS_NAMES)}')
            out.append(int(c))
        elif str(c).lower() in lower:
            out.append(lower.index(str(c).lower()))
        else:
            raise ValueError(f'unknown class {c!r}; the KITTI evaluator knows {list(CLASS_NAMES)} '
                             f'(thresholds exist only for these)')
    if not out:
        raise ValueError('no class to evaluate')
    return out


def _frame_id(anno):
    fid = anno.get('frame_id') if isinstance(anno, dict) else None
    if fid is None:
        return None
    arr = np.asarray(fid).reshape(-1)
    return str(arr[0]) if arr.size else None


def align_frames(gt_annos, dt_annos, frame_ids=None):
    """Check both lists describe the same frames; reorder predictions to the GT order if needed.

    Frame ids come from ``frame_ids`` (for the GT list) or each dict's ``frame_id`` key. Raises
    ValueError naming missing / extra / duplicated frame ids, or the two lengths when no ids exist.
    """
    gt_annos, dt_annos = list(gt_annos), list(dt_annos)
    if not gt_annos and not dt_annos:
        raise ValueError('nothing to evaluate: both frame lists are empty')
    gt_ids = [str(f) for f in frame_ids] if frame_ids is not None else [_frame_id(a) for a in gt_annos]
    if frame_ids is not None and len(gt_ids) != len(gt_annos):
        raise ValueError(f'{len(frame_ids)} frame ids given for {len(gt_annos)} ground-truth frames')
    dt_ids = [_frame_id(a) for a in dt_annos]
    if all(i is not None for i in gt_ids) and all(i is not None for i in dt_ids) and gt_annos:
        for side, ids in (('ground truth', gt_ids), ('predictions', dt_ids)):
            dup = sorted(i for i, n in Counter(ids).items() if n > 1)
            if dup:
                raise ValueError(f'duplicate frame ids in the {side}: {dup[:10]}')
        if gt_ids != dt_ids:
            missing = sorted(set(gt_ids) - set(dt_ids))
            extra = sorted(set(dt_ids) - set(gt_ids))
            if missing or extra:
                raise ValueError(f'frame lists differ: {len(missing)} GT frame(s) without predictions '
                                 f'{missing[:10]}, {len(extra)} prediction frame(s) without GT {extra[:10]} '
                                 '(pass an empty annos dict for a frame with no detections)')
            pos = {f: k for k, f in enumerate(dt_ids)}
            dt_annos = [dt_annos[pos[f]] for f in gt_ids]
    elif len(gt_annos) != len(dt_annos):
        raise ValueError(f'{len(gt_annos)} ground-truth frames but {len(dt_annos)} prediction frames; '
                         'give one (possibly empty) annos dict per frame, in the same order')
    names = [g if g is not None else f'#{k}' for k, g in enumerate(gt_ids)]
    for k, (g, d) in enumerate(zip(gt_annos, dt_annos)):
        for side, a in (('ground truth', g), ('predictions', d)):
            where = f'{side} of frame {names[k]}'
            check_annos(a, where=where, require_score=side == 'predictions')
            # NaN boxes or scores (e.g. from a diverged model) would silently never match
            for key in ('truncated', 'occluded', 'alpha', 'bbox', 'dimensions', 'location', 'rotation_y') + \
                    (('score',) if side == 'predictions' else ()):
                if not np.all(np.isfinite(np.asarray(a[key], np.float64))):
                    raise ValueError(f'{where}: {key!r} contains NaN/inf')
            # a negative size makes every BEV / 3D overlap 0 (label files are checked line by line on reading)
            dims = np.asarray(a['dimensions'], np.float64).reshape(-1, 3)
            bad = np.flatnonzero((dims < 0).any(axis=1) & (np.asarray(a['name']).reshape(-1) != 'DontCare'))
            if len(bad):
                raise ValueError(f'{where}: box {int(bad[0])} has a negative size (l h w = {dims[bad[0]].tolist()}); '
                                 f'{len(bad)} such box(es)')
    return gt_annos, dt_annos, names


def unknown_class_counts(annos_list):
    """{name: count} of the boxes whose class the KITTI metric does not know (see LABEL_CLASS_NAMES): they match
    no evaluated class and no DontCare region, so they are ignored (a ``Cars`` GT is missed, an ``Automobile``
    prediction never counts)."""
    known = {c.lower() for c in LABEL_CLASS_NAMES if c != 'DontCare'}
    names = [str(n) for a in annos_list for n in np.asarray(a['name']).reshape(-1)]
    return dict(sorted(Counter(n for n in names if n != 'DontCare' and n.lower() not in known).items()))


def _eval_table(data, class_idx, metrics=METRICS):
    """table[cls][set][metric][diff] -> curve dict; also 'aos' under metric 'bbox' when computed."""
    table = {}
    for ci in class_idx:
        cls = CLASS_NAMES[ci].lower()
        table[ci] = {s: {m: {} for m in metrics} for s in range(MIN_OVERLAPS.shape[0])}
        for di in range(3):
            ign_gt, ign_dt, nvalid = data.ignore_flags(cls, di)
            for s in range(MIN_OVERLAPS.shape[0]):
                for mi, m in enumerate(METRICS):
                    if m in metrics:
                        table[ci][s][m][di] = data.curve(ign_gt, ign_dt, nvalid, mi,
                                                         MIN_OVERLAPS[s, mi, ci], aos=(mi == 0))
    return table


def _fmt_block(name, s, ci, vals, aos, r40):
    th = MIN_OVERLAPS[s, :, ci]
    head = f'{name} {"AP_R40" if r40 else "AP"}@{th[0]:.2f}, {th[1]:.2f}, {th[2]:.2f}:\n'
    lines = [head]
    for m, label in (('bbox', 'bbox'), ('bev', 'bev '), ('3d', '3d  ')):
        v = vals[m]
        lines.append(f'{label} AP:{v[0]:.4f}, {v[1]:.4f}, {v[2]:.4f}\n')
    if aos:
        v = vals['aos']
        lines.append(f'aos  AP:{v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}\n')
    return ''.join(lines)


def _json_safe(x):
    """Strict JSON: NaN -> null, +-inf -> "inf"/"-inf" strings, numpy scalars -> Python."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (float, np.floating)):
        x = float(x)
        if x != x:
            return None
        if x in (float('inf'), float('-inf')):
            return 'inf' if x > 0 else '-inf'
        return x
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    return x


class KittiEvalResult:
    """Evaluation output.

    Attributes:
        text: the customary result string (official blocks, then warnings and breakdown tables).
        metrics: flat dict, OpenPCDet keys first (see docs/evaluation.md).
        entries: list of dicts with explicit class / metric / difficulty / iou_set / iou_threshold /
            recall_points / value fields (the machine-readable form).
        num_gt: {class: {difficulty: number of positive GT}}.
        breakdown: list of breakdown tables (see breakdown.py) or [].
        warnings: list of warning strings.
    """

    def __init__(self, text, metrics, entries, num_gt, breakdown, warnings_, compute_aos, num_frames):
        self.text = text
        self.metrics = metrics
        self.entries = entries
        self.num_gt = num_gt
        self.breakdown = breakdown
        self.warnings = warnings_
        self.compute_aos = compute_aos
        self.num_frames = num_frames
        self.extra = {}  # free-form additions written by to_json (e.g. the CLI's missing files)

    @property
    def headline(self):
        """Car 3D AP_R40 moderate (strict IoU 0.7), or None when Car was not evaluated."""
        return self.metrics.get(HEADLINE_KEY)

    def to_dict(self):
        return {'headline': {'key': HEADLINE_KEY, 'value': self.headline},
                'num_frames': self.num_frames, 'aos_computed': self.compute_aos,
                'num_gt': self.num_gt, 'metrics': self.metrics, 'entries': self.entries,
                'breakdown': self.breakdown, 'warnings': self.warnings, **self.extra}

    def to_json(self, path):
        """Write :meth:`to_dict` as JSON (parent folders created)."""
        path = os.fspath(path)
        if os.path.dirname(path):
            os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, 'w') as f:
            json.dump(_json_safe(self.to_dict()), f, indent=1, allow_nan=False)
        return path


def evaluate(gt_annos, dt_annos, classes=('Car', 'Pedestrian', 'Cyclist'), frame_ids=None,
             breakdown=None):
    """Evaluate predictions against ground truth with the official KITTI rules.

    Args:
        gt_annos: list (one per frame) of annos dicts, DontCare rows kept.
        dt_annos: list of prediction annos dicts (with ``score``), same frames; empty dicts
            (see kitti_label.empty_annos) for frames without detections.
        classes: names or indices of CLASS_NAMES.
        frame_ids: optional GT frame ids; with ``frame_id`` keys in dt_annos the lists are checked
            and predictions reordered to the GT order.
        breakdown: None (no breakdown), True (default bins) or a breakdown.BreakdownConfig.
    Returns:
        KittiEvalResult.
    """
    gt_annos, dt_annos, names = align_frames(gt_annos, dt_annos, frame_ids)
    class_idx = resolve_classes(classes)
    data = EvalData(gt_annos, dt_annos)
    table = _eval_table(data, class_idx)
    text, metrics, entries, num_gt, warns = [], {}, [], {}, []
    for side, annos in (('ground truth', gt_annos), ('predictions', dt_annos)):
        unknown = unknown_class_counts(annos)
        if unknown:
            msg = (f'{side}: {sum(unknown.values())} boxes have a class name the KITTI metric does not know, and are '
                   f'ignored: {unknown} (known: {", ".join(LABEL_CLASS_NAMES)})')
            warnings.warn(msg, KittiEvalWarning, stacklevel=2)
            warns.append(msg)
    for ci in class_idx:
        name = CLASS_NAMES[ci]
        num_gt[name] = {DIFFICULTIES[d]: table[ci][0]['bbox'][d]['num_gt'] for d in range(3)}
        zero = [d for d, n in num_gt[name].items() if n == 0]
        if zero:
            msg = (f'{name}: 0 ground-truth boxes count as positives at {", ".join(zero)} '
                   f'(over {data.num_frames} frames); its AP there is reported as 0 but is undefined')
            warnings.warn(msg, KittiEvalWarning, stacklevel=2)
            warns.append(msg)
    for ci in class_idx:
        name = CLASS_NAMES[ci]
        for s in range(MIN_OVERLAPS.shape[0]):
            for r40 in (False, True):
                apf = ap_r40 if r40 else ap_r11
                vals = {m: [apf(table[ci][s][m][d]['precision']) for d in range(3)] for m in METRICS}
                vals['aos'] = [apf(table[ci][s]['bbox'][d]['aos']) for d in range(3)]
                text.append(_fmt_block(name, s, ci, vals, data.compute_aos, r40))
                for m in METRICS + ('aos',):
                    if m == 'aos' and not data.compute_aos:
                        continue
                    for d in range(3):
                        mi = METRICS.index(m) if m != 'aos' else 0
                        entries.append({'class': name, 'metric': KEY_METRIC[m],
                                        'difficulty': DIFFICULTIES[d], 'iou_set': IOU_SETS[s],
                                        'iou_threshold': float(MIN_OVERLAPS[s, mi, ci]),
                                        'recall_points': 40 if r40 else 11, 'value': vals[m][d],
                                        'num_gt': num_gt[name][DIFFICULTIES[d]]})
    # flat dict: OpenPCDet's keys (strict set, R40) first and in its order, then the extras
    value = {(e['class'], e['metric'], e['difficulty'], e['iou_set'], e['recall_points']): e['value']
             for e in entries}
    for ci in class_idx:
        for m in (['aos'] if data.compute_aos else []) + ['3d', 'bev', 'image']:
            for d in DIFFICULTIES:
                metrics[f'{CLASS_NAMES[ci]}_{m}/{d}_R40'] = value[(CLASS_NAMES[ci], m, d, 'strict', 40)]
    for e in entries:
        suffix = ('_R40' if e['recall_points'] == 40 else '_R11') + ('_loose' if e['iou_set'] == 'loose' else '')
        key = f"{e['class']}_{e['metric']}/{e['difficulty']}{suffix}"
        metrics.setdefault(key, e['value'])
    for name, per in num_gt.items():
        for d, n in per.items():
            metrics[f'{name}_num_gt/{d}'] = n
    tables = []
    if breakdown:
        cfg = breakdown if isinstance(breakdown, BreakdownConfig) else BreakdownConfig()
        tables = compute_breakdown(data, gt_annos, dt_annos, class_idx, cfg, names)
        for t in tables:
            metrics.update(t['metrics'])
    out = ''.join(text)
    if warns:
        out += ''.join(f'WARNING: {w}\n' for w in warns)
    if tables:
        out += format_breakdown(tables)
    return KittiEvalResult(out, metrics, entries, num_gt, tables, warns, data.compute_aos, data.num_frames)


def get_official_eval_result(gt_annos, dt_annos, current_classes, breakdown=None):
    """OpenPCDet-compatible wrapper: returns ``(result_str, ret_dict)``.

    ret_dict starts with OpenPCDet's keys (``<C>_aos|3d|bev|image/<diff>_R40``, strict IoU set,
    in its order) followed by the extras listed in docs/evaluation.md.
    """
    res = evaluate(gt_annos, dt_annos, current_classes, breakdown=breakdown)
    return res.text, res.metrics
