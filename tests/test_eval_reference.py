"""The packed / numba evaluator against a plain per-frame Python transcription of the spec.

The reference below follows the KITTI devkit's evaluate_object.cpp literally (one frame at a time, Python lists, no
packing, no vectorised flags); it shares only the IoU functions, which test_eval_iou.py checks
against brute force. Any bug in offsets, flag vectorisation or threshold handling shows up here.
"""
import math

import numpy as np

from pdmssd.datasets.kitti.eval import bev_box_iou, box3d_iou, evaluate, image_box_iou
from pdmssd.datasets.kitti.eval.kitti_eval import CLASS_NAMES, MIN_OVERLAPS
from pdmssd.datasets.kitti.eval.synthetic_annos import make_dataset

MIN_H, MAX_OCC, MAX_TR = [40, 25, 25], [0, 1, 2], [0.15, 0.3, 0.5]


def _flags(g, d, cls, diff):
    ig, idt, dc = [], [], []
    for i, name in enumerate(g['name']):
        n = name.lower()
        vc = 1 if n == cls else 0 if (cls, n) in (('car', 'van'), ('pedestrian', 'person_sitting')) else -1
        h = g['bbox'][i, 3] - g['bbox'][i, 1]
        hard = g['occluded'][i] > MAX_OCC[diff] or g['truncated'][i] > MAX_TR[diff] or h <= MIN_H[diff]
        ig.append(0 if vc == 1 and not hard else 1 if vc == 0 or (vc == 1 and hard) else -1)
        if name == 'DontCare':
            dc.append(g['bbox'][i])
    for j, name in enumerate(d['name']):
        h = abs(d['bbox'][j, 3] - d['bbox'][j, 1])
        idt.append(1 if h < MIN_H[diff] else 0 if name.lower() == cls else -1)
    return ig, idt, np.array(dc).reshape(-1, 4)


def _overlap(g, d, metric):
    if metric == 0:
        return image_box_iou(d['bbox'], g['bbox'])
    cam = lambda a: np.concatenate([a['location'], a['dimensions'], a['rotation_y'][:, None]], 1)  # noqa: E731
    if metric == 1:
        return bev_box_iou(cam(d)[:, [0, 2, 3, 5, 6]], cam(g)[:, [0, 2, 3, 5, 6]])
    return box3d_iou(cam(d), cam(g))


def _stats(ov, g, d, ig, idt, dc, metric, thr, t, fp_mode):
    nd = len(idt)
    assigned = [False] * nd
    tp = fp = fn = 0
    sim, scores = 0.0, []
    for i in range(len(ig)):
        if ig[i] == -1:
            continue
        best, val, maxo, took_ign = -1, None, 0.0, False
        for j in range(nd):
            if idt[j] == -1 or assigned[j] or (fp_mode and d['score'][j] < t) or ov[j, i] <= thr:
                continue
            if not fp_mode:
                if val is None or d['score'][j] > val:
                    best, val = j, d['score'][j]
            elif idt[j] == 0 and (ov[j, i] > maxo or took_ign):
                best, val, maxo, took_ign = j, 1, ov[j, i], False
            elif idt[j] == 1 and val is None:
                best, val, took_ign = j, 1, True
        if val is None:
            fn += ig[i] == 0
        elif ig[i] == 1 or idt[best] == 1:
            assigned[best] = True
        else:
            tp += 1
            scores.append(d['score'][best])
            sim += (1 + math.cos(g['alpha'][i] - d['alpha'][best])) / 2
            assigned[best] = True
    if fp_mode:
        free = [j for j in range(nd) if not assigned[j] and idt[j] == 0 and d['score'][j] >= t]
        fp = len(free)
        if metric == 0 and len(dc):
            o = image_box_iou(d['bbox'], dc, 0)
            for c in range(len(dc)):
                for j in free:
                    if not assigned[j] and o[j, c] > thr:
                        assigned[j] = True
                        fp -= 1
    return tp, fp, fn, sim, scores


def _reference_ap(gt, dt, ci, diff, metric, s):
    cls, thr = CLASS_NAMES[ci].lower(), MIN_OVERLAPS[s, metric, ci]
    frames = [(g, d, *_flags(g, d, cls, diff), _overlap(g, d, metric)) for g, d in zip(gt, dt)]
    num_gt = sum(f[2].count(0) for f in frames)
    scores = sorted([x for g, d, ig, idt, dc, ov in frames
                     for x in _stats(ov, g, d, ig, idt, dc, metric, thr, 0.0, False)[4]], reverse=True)
    th, cur = [], 0.0
    for i, sc in enumerate(scores):
        l_r = (i + 1) / num_gt
        r_r = (i + 2) / num_gt if i < len(scores) - 1 else l_r
        if i < len(scores) - 1 and (r_r - cur) < (cur - l_r):
            continue
        th.append(sc)
        cur += 1 / 40
    prec, aos = np.zeros(41), np.zeros(41)
    for k, t in enumerate(th):
        tot = np.sum([_stats(ov, g, d, ig, idt, dc, metric, thr, t, True)[:4]
                      for g, d, ig, idt, dc, ov in frames], axis=0)
        prec[k] = tot[0] / (tot[0] + tot[1])
        aos[k] = tot[3] / (tot[0] + tot[1])
    for k in range(len(th)):
        prec[k], aos[k] = prec[k:].max(), aos[k:].max()
    return prec[1:].sum() / 40 * 100, prec[::4].sum() / 11 * 100, aos[1:].sum() / 40 * 100


def test_matches_per_frame_reference():
    gt, dt = make_dataset(40, seed=21, max_objects=14, num_fp=3)
    res = evaluate(gt, dt, ['Car', 'Pedestrian'])
    compared = 0
    for ci, cname in ((0, 'Car'), (1, 'Pedestrian')):
        for diff, dname in enumerate(('easy', 'moderate', 'hard')):
            for metric, mname in enumerate(('image', 'bev', '3d')):
                for s, suffix in ((0, ''), (1, '_loose')):
                    r40, r11, aos40 = _reference_ap(gt, dt, ci, diff, metric, s)
                    assert abs(res.metrics[f'{cname}_{mname}/{dname}_R40{suffix}'] - r40) < 1e-9
                    assert abs(res.metrics[f'{cname}_{mname}/{dname}_R11{suffix}'] - r11) < 1e-9
                    if metric == 0:
                        assert abs(res.metrics[f'{cname}_aos/{dname}_R40{suffix}'] - aos40) < 1e-9
                    compared += 1
    assert compared == 36
    assert 0 < res.metrics['Car_3d/moderate_R40'] < 100 and 0 < res.metrics['Pedestrian_bev/hard_R40'] < 100
