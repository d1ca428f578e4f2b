"""Core of the KITTI metric: ignore flags, per-frame matching, score thresholds, precision curves.

Behaviour follows the official ``kitti_object_eval_python`` / OpenPCDet evaluator (see
docs/evaluation.md); the implementation is our own: all frames are packed into flat arrays
(``*_off`` are per-frame offsets, length F+1) and the hot loops run in numba ``@njit`` on the CPU.

Conventions: ``ign_gt`` 0 = positive, 1 = neutral (ignored: harder difficulty or neighbour
class), -1 = irrelevant; ``ign_dt`` 0 = counts, 1 = neutral (too small), -1 = other class.
Overlap blocks are indexed [det, gt] and stored row-major per frame.
"""
import math

import numpy as np
from numba import njit

from .rotate_iou import _bev_iou_matrix, _image_iou_matrix, _iou3d_matrix, camera_boxes_3d

NUM_SAMPLE_PTS = 41
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)
DIFFICULTIES = ('easy', 'moderate', 'hard')
METRICS = ('bbox', 'bev', '3d')
CLASS_NAMES = ('Car', 'Pedestrian', 'Cyclist', 'Van', 'Person_sitting', 'Truck')   # the classes with thresholds
# [iou set][metric bbox, bev, 3d][class in CLASS_NAMES order]
MIN_OVERLAPS = np.array([
    [[0.7, 0.5, 0.5, 0.7, 0.5, 0.7],
     [0.7, 0.5, 0.5, 0.7, 0.5, 0.7],
     [0.7, 0.5, 0.5, 0.7, 0.5, 0.7]],
    [[0.7, 0.5, 0.5, 0.7, 0.5, 0.5],
     [0.5, 0.25, 0.25, 0.5, 0.25, 0.5],
     [0.5, 0.25, 0.25, 0.5, 0.25, 0.5]],
])
IOU_SETS = ('strict', 'loose')
# neighbour classes are neutral (not FN, and a detection on them is not a FP)
NEIGHBOURS = {'car': 'van', 'pedestrian': 'person_sitting'}
_NO_DET = -10000000.0


@njit(cache=True)
def _flat_overlaps(metric, dt_boxes, dt_off, gt_boxes, gt_off):
    """Per-frame [det, gt] overlap blocks, concatenated. Returns (values, offsets (F+1,))."""
    nf = gt_off.shape[0] - 1
    ov_off = np.zeros(nf + 1, dtype=np.int64)
    for f in range(nf):
        ov_off[f + 1] = ov_off[f] + (dt_off[f + 1] - dt_off[f]) * (gt_off[f + 1] - gt_off[f])
    out = np.zeros(ov_off[nf], dtype=np.float64)
    for f in range(nf):
        if ov_off[f + 1] == ov_off[f]:
            continue
        d = dt_boxes[dt_off[f]:dt_off[f + 1]]
        g = gt_boxes[gt_off[f]:gt_off[f + 1]]
        if metric == 0:
            m = _image_iou_matrix(d, g, -1)
        elif metric == 1:
            m = _bev_iou_matrix(d, g)
        else:
            m = _iou3d_matrix(d, g)
        out[ov_off[f]:ov_off[f + 1]] = m.ravel()
    return out, ov_off


@njit(cache=True)
def _match_frame(ov, o0, nd, ng, g0, d0, gt_alpha, dt_alpha, dt_score, ign_gt, ign_dt, fp_ok,
                 dcov, c0, nc, metric, min_overlap, thresh, compute_fp, compute_aos, assigned,
                 scores_out, ns):
    """Match one frame. Returns (tp, fp, fn, similarity, ns) and appends TP scores to scores_out."""
    for j in range(nd):
        assigned[j] = False
    tp = 0
    fp = 0
    fn = 0
    sim = 0.0
    for i in range(ng):
        ig = ign_gt[g0 + i]
        if ig == -1:
            continue
        det_idx = -1
        valid = _NO_DET
        max_ov = 0.0
        took_ignored = False
        for j in range(nd):
            idt = ign_dt[d0 + j]
            if idt == -1 or assigned[j]:
                continue
            s = dt_score[d0 + j]
            if compute_fp and s < thresh:
                continue
            o = ov[o0 + j * ng + i]
            if o <= min_overlap:
                continue
            if not compute_fp:
                if s > valid:  # threshold pass: highest-scoring overlapping detection
                    det_idx = j
                    valid = s
            elif (o > max_ov or took_ignored) and idt == 0:  # FP pass: largest overlap wins
                max_ov = o
                det_idx = j
                valid = 1.0
                took_ignored = False
            elif valid == _NO_DET and idt == 1:  # neutral det only while nothing else is chosen
                det_idx = j
                valid = 1.0
                took_ignored = True
        if valid == _NO_DET:
            if ig == 0:
                fn += 1
        elif ig == 1 or ign_dt[d0 + det_idx] == 1:
            assigned[det_idx] = True
        else:
            tp += 1
            if not compute_fp:
                scores_out[ns] = dt_score[d0 + det_idx]
                ns += 1
            if compute_aos:
                sim += (1.0 + math.cos(gt_alpha[g0 + i] - dt_alpha[d0 + det_idx])) / 2.0
            assigned[det_idx] = True
    if compute_fp:
        for j in range(nd):
            if not assigned[j] and ign_dt[d0 + j] == 0 and dt_score[d0 + j] >= thresh and fp_ok[d0 + j]:
                fp += 1
        if metric == 0:
            # DontCare (image metric only): an unassigned detection mostly inside a DontCare
            # region (intersection / detection area > min_overlap) is not a false positive
            for c in range(nc):
                for j in range(nd):
                    if assigned[j] or ign_dt[d0 + j] != 0 or dt_score[d0 + j] < thresh:
                        continue
                    if dcov[c0 + j * nc + c] > min_overlap:
                        assigned[j] = True
                        if fp_ok[d0 + j]:
                            fp -= 1
    return tp, fp, fn, sim, ns


@njit(cache=True)
def _collect_tp_scores(ov, ov_off, gt_off, dt_off, dt_score, ign_gt, ign_dt, min_overlap):
    """Threshold pass over all frames (score threshold 0, no FP counting): TP scores (T,)."""
    nf = gt_off.shape[0] - 1
    scores = np.empty(gt_off[nf] + 1, dtype=np.float64)
    max_nd = 1
    for f in range(nf):
        max_nd = max(max_nd, dt_off[f + 1] - dt_off[f])
    assigned = np.zeros(max_nd, dtype=np.bool_)
    dummy_f = np.zeros(1)
    fp_ok = np.ones(1, dtype=np.bool_)
    ns = 0
    for f in range(nf):
        nd = dt_off[f + 1] - dt_off[f]
        ng = gt_off[f + 1] - gt_off[f]
        res = _match_frame(ov, ov_off[f], nd, ng, gt_off[f], dt_off[f], dummy_f, dummy_f, dt_score,
                           ign_gt, ign_dt, fp_ok, dummy_f, 0, 0, 1, min_overlap, 0.0, False,
                           False, assigned, scores, ns)
        ns = res[4]
    return scores[:ns]


@njit(cache=True)
def _accumulate(thresholds, ov, ov_off, gt_off, dt_off, gt_alpha, dt_alpha, dt_score, ign_gt,
                ign_dt, fp_ok, dcov, dcov_off, dc_off, metric, min_overlap, compute_aos):
    """Sum tp, fp, fn, similarity over frames for each score threshold -> (T, 4)."""
    nf = gt_off.shape[0] - 1
    pr = np.zeros((thresholds.shape[0], 4), dtype=np.float64)
    max_nd = 1
    for f in range(nf):
        max_nd = max(max_nd, dt_off[f + 1] - dt_off[f])
    assigned = np.zeros(max_nd, dtype=np.bool_)
    dummy_s = np.zeros(1)
    for f in range(nf):
        nd = dt_off[f + 1] - dt_off[f]
        ng = gt_off[f + 1] - gt_off[f]
        nc = dc_off[f + 1] - dc_off[f]
        for t in range(thresholds.shape[0]):
            tp, fp, fn, sim, _ = _match_frame(ov, ov_off[f], nd, ng, gt_off[f], dt_off[f], gt_alpha,
                                              dt_alpha, dt_score, ign_gt, ign_dt, fp_ok, dcov,
                                              dcov_off[f], nc, metric, min_overlap, thresholds[t],
                                              True, compute_aos, assigned, dummy_s, 0)
            pr[t, 0] += tp
            pr[t, 1] += fp
            pr[t, 2] += fn
            pr[t, 3] += sim
    return pr


@njit(cache=True)
def get_thresholds(scores, num_gt, num_sample_pts=41):
    """Pick at most ``num_sample_pts`` score thresholds from TP scores (official 41-point rule)."""
    s = np.sort(scores)[::-1]
    out = np.empty(max(s.shape[0], 1), dtype=np.float64)
    n = 0
    if num_gt <= 0:
        return out[:0]
    current = 0.0
    total = s.shape[0]
    for i in range(total):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < total - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < total - 1:
            continue
        out[n] = s[i]
        n += 1
        current += 1.0 / (num_sample_pts - 1.0)
    return out[:n]


def _safe_div(a, b):
    return np.divide(a, b, out=np.zeros_like(a, dtype=np.float64), where=b > 0)


def ap_r11(prec):
    """11-point AP in percent from a monotone 41-entry curve (entries 0, 4, ..., 40)."""
    return float(np.sum(prec[..., 0::4], axis=-1) / 11.0 * 100.0)


def ap_r40(prec):
    """40-point AP in percent (entries 1..40; entry 0 is excluded)."""
    return float(np.sum(prec[..., 1:], axis=-1) / 40.0 * 100.0)


class EvalData:
    """All frames of one evaluation packed into flat arrays, with lazily computed overlaps.

    Args:
        gt_annos, dt_annos: equal-length lists of validated annos dicts (dt with ``score``).
    """

    def __init__(self, gt_annos, dt_annos):
        self.num_frames = len(gt_annos)
        cat = np.concatenate
        self.gt_off = np.zeros(self.num_frames + 1, np.int64)
        self.gt_off[1:] = np.cumsum([len(a['name']) for a in gt_annos])
        self.dt_off = np.zeros(self.num_frames + 1, np.int64)
        self.dt_off[1:] = np.cumsum([len(a['name']) for a in dt_annos])

        def field(annos, key, width=None):
            parts = [np.asarray(a[key], np.float64).reshape(-1, width) if width else
                     np.asarray(a[key], np.float64).reshape(-1) for a in annos]
            if not parts:
                return np.zeros((0, width) if width else 0)
            return np.ascontiguousarray(cat(parts))

        def names(annos):
            parts = [np.asarray(a['name']).reshape(-1).astype(str) for a in annos]
            return cat(parts) if parts else np.zeros(0, dtype=str)

        self.gt_name_raw = names(gt_annos)
        self.gt_name = np.char.lower(self.gt_name_raw)
        self.dt_name = np.char.lower(names(dt_annos))
        self.gt_bbox = field(gt_annos, 'bbox', 4)
        self.dt_bbox = field(dt_annos, 'bbox', 4)
        self.gt_alpha = field(gt_annos, 'alpha')
        self.dt_alpha = field(dt_annos, 'alpha')
        self.gt_occ = field(gt_annos, 'occluded')
        self.gt_trunc = field(gt_annos, 'truncated')
        self.dt_score = field(dt_annos, 'score')
        self.gt_box3d = (np.ascontiguousarray(cat([camera_boxes_3d(a) for a in gt_annos]))
                         if gt_annos else np.zeros((0, 7)))
        self.dt_box3d = (np.ascontiguousarray(cat([camera_boxes_3d(a) for a in dt_annos]))
                         if dt_annos else np.zeros((0, 7)))
        # AOS only when the predictions carry alpha (official rule: look at the first detection
        # of the first frame that has detections)
        self.compute_aos = False
        for a in dt_annos:
            if len(a['alpha']) > 0:
                self.compute_aos = bool(np.asarray(a['alpha']).reshape(-1)[0] != -10)
                break
        self._overlaps = {}
        self._prepare_dontcare()

    def _prepare_dontcare(self):
        is_dc = self.gt_name_raw == 'DontCare'
        frame_of_gt = np.repeat(np.arange(self.num_frames), np.diff(self.gt_off))
        counts = np.bincount(frame_of_gt[is_dc], minlength=self.num_frames)
        self.dc_off = np.zeros(self.num_frames + 1, np.int64)
        self.dc_off[1:] = np.cumsum(counts)
        dc_boxes = np.ascontiguousarray(self.gt_bbox[is_dc]).reshape(-1, 4)
        blocks, off = [], [0]
        for f in range(self.num_frames):
            d = self.dt_bbox[self.dt_off[f]:self.dt_off[f + 1]]
            c = dc_boxes[self.dc_off[f]:self.dc_off[f + 1]]
            if len(d) and len(c):
                blocks.append(_image_iou_matrix(d, c, 0).ravel())  # inter / detection area
                off.append(off[-1] + blocks[-1].size)
            else:
                off.append(off[-1])
        self.dcov = np.concatenate(blocks) if blocks else np.zeros(1)
        self.dcov_off = np.asarray(off, np.int64)

    def overlaps(self, metric):
        """Flat [det, gt] overlaps for metric 0 (bbox), 1 (bev) or 2 (3d)."""
        if metric not in self._overlaps:
            if metric == 0:
                d, g = self.dt_bbox, self.gt_bbox
            elif metric == 1:
                d = np.ascontiguousarray(self.dt_box3d[:, [0, 2, 3, 5, 6]])
                g = np.ascontiguousarray(self.gt_box3d[:, [0, 2, 3, 5, 6]])
            else:
                d, g = self.dt_box3d, self.gt_box3d
            self._overlaps[metric] = _flat_overlaps(metric, d, self.dt_off, g, self.gt_off)
        return self._overlaps[metric]

    def ignore_flags(self, cls, difficulty):
        """(ign_gt (G,) int64, ign_dt (D,) int64, num_valid_gt) for a lower-case class name."""
        d = difficulty
        valid = np.where(self.gt_name == cls, 1, -1)
        if cls in NEIGHBOURS:
            valid[self.gt_name == NEIGHBOURS[cls]] = 0
        height = self.gt_bbox[:, 3] - self.gt_bbox[:, 1]
        hard = ((self.gt_occ > MAX_OCCLUSION[d]) | (self.gt_trunc > MAX_TRUNCATION[d])
                | (height <= MIN_HEIGHT[d]))
        ign_gt = np.full(len(valid), -1, np.int64)
        ign_gt[(valid == 0) | ((valid == 1) & hard)] = 1
        ign_gt[(valid == 1) & ~hard] = 0
        dt_h = np.abs(self.dt_bbox[:, 3] - self.dt_bbox[:, 1])
        ign_dt = np.where(dt_h < MIN_HEIGHT[d], 1, np.where(self.dt_name == cls, 0, -1)).astype(np.int64)
        return ign_gt, ign_dt, int(np.sum(ign_gt == 0))

    def curve(self, ign_gt, ign_dt, num_valid_gt, metric, min_overlap, fp_ok=None, aos=False):
        """Monotone 41-entry precision / recall / aos curves plus counts with all detections.

        Returns dict: precision, recall, aos (41,), thresholds (T,), and tp, fp, fn counted at
        score threshold -inf (every detection), used by the breakdown tables.
        """
        ov, ov_off = self.overlaps(metric)
        if fp_ok is None:
            fp_ok = np.ones(len(ign_dt), dtype=np.bool_)
        scores = _collect_tp_scores(ov, ov_off, self.gt_off, self.dt_off, self.dt_score, ign_gt,
                                    ign_dt, float(min_overlap))
        # at most 41 entries by construction; the cap only guards the fixed-size curves
        thresholds = get_thresholds(scores, num_valid_gt, NUM_SAMPLE_PTS)[:NUM_SAMPLE_PTS]
        aos = bool(aos and metric == 0 and self.compute_aos)
        all_t = np.concatenate([thresholds, [-np.inf]])
        pr = _accumulate(all_t, ov, ov_off, self.gt_off, self.dt_off, self.gt_alpha, self.dt_alpha,
                         self.dt_score, ign_gt, ign_dt, fp_ok, self.dcov, self.dcov_off, self.dc_off,
                         metric, float(min_overlap), aos)
        counts, pr = pr[-1], pr[:-1]
        n = len(thresholds)
        prec = np.zeros(NUM_SAMPLE_PTS)
        rec = np.zeros(NUM_SAMPLE_PTS)
        aos_c = np.zeros(NUM_SAMPLE_PTS)
        rec[:n] = _safe_div(pr[:, 0], pr[:, 0] + pr[:, 2])
        prec[:n] = _safe_div(pr[:, 0], pr[:, 0] + pr[:, 1])
        if aos:
            aos_c[:n] = _safe_div(pr[:, 3], pr[:, 0] + pr[:, 1])
        # monotone envelope: value[k] = max(value[k:]); entries past the list stay 0
        for arr in (prec, rec, aos_c):
            arr[:n] = np.maximum.accumulate(arr[:n][::-1])[::-1]
        return {'precision': prec, 'recall': rec, 'aos': aos_c, 'thresholds': thresholds,
                'tp': int(counts[0]), 'fp': int(counts[1]), 'fn': int(counts[2]),
                'num_gt': num_valid_gt}
