"""Post-processing of per-point box predictions: sigmoid scores, score threshold, rotated BEV NMS, recall records
(as IA-SSD's OpenPCDet config). The config schema ``POST_PROCESSING_KEYS`` is shared by every detector of the package.
"""
import torch
from torch.fx.experimental.symbolic_shapes import guard_or_false

from pdmssd import ops
from pdmssd.config import Key
from pdmssd.models.model_utils.host import values_known

NMS_CONFIG_KEYS = {
    'MULTI_CLASSES_NMS': Key(False, 'run NMS per predicted class (True) or once over all classes (False, IA-SSD)'),
    'NMS_TYPE': Key('nms_gpu', 'greedy NMS on rotated BEV IoU (pdmssd.ops.nms_bev; name kept from OpenPCDet, runs on '
                    'CPU and GPU)', choices=['nms_gpu']),
    'NMS_THRESH': Key(0.01, 'a box is suppressed if its BEV IoU with a kept higher-scored box is > this',
                      bounds='[0, 1]'),
    'NMS_PRE_MAXSIZE': Key(4096, 'keep at most this many highest-scored boxes before NMS', bounds='[1, inf)'),
    'NMS_POST_MAXSIZE': Key(500, 'keep at most this many boxes after NMS', bounds='[1, inf)'),
}

POST_PROCESSING_KEYS = {
    'RECALL_MODE': Key('normal', 'recall bookkeeping of the eval loop', choices=['normal']),
    'RECALL_THRESH_LIST': Key([0.3, 0.5, 0.7], '3-D IoU thresholds at which GT recall is counted (logging only)',
                              bounds='[0, 1]'),
    'SCORE_THRESH': Key(0.1, 'drop boxes whose max sigmoid class score is below this', bounds='[0, 1]'),
    'OUTPUT_RAW_SCORE': Key(False, 'output the raw max logit instead of the sigmoid score'),
    'EVAL_METRIC': Key('kitti', 'metric used by the dataset evaluation', choices=['kitti']),
    'NMS_CONFIG': Key(schema=NMS_CONFIG_KEYS, doc='non-maximum suppression'),
}


def class_agnostic_nms(box_scores, box_preds, nms_config, score_thresh=None):
    """Score threshold, top-NMS_PRE_MAXSIZE, greedy rotated-BEV NMS, top-NMS_POST_MAXSIZE.

    Args:
        box_scores: (N,); box_preds: (N, 7).
    Returns:
        (K,) long indices into the inputs, by descending score; (K,) their scores.
    """
    idx = torch.arange(box_scores.shape[0], device=box_scores.device)
    if score_thresh is not None:
        keep = box_scores >= score_thresh
        idx, box_scores, box_preds = idx[keep], box_scores[keep], box_preds[keep]
    # guard_or_false / sym_min: plain bool / min in eager; in an exported graph the size after the score threshold
    # is data-dependent, and the general path below handles 0 boxes too.
    if guard_or_false(box_scores.numel() == 0):
        return idx, box_scores
    k = torch.sym_min(nms_config.NMS_PRE_MAXSIZE, box_scores.shape[0])
    order = ops.topk_indices(box_scores[None], k)[0]  # descending, ties -> lowest index (deterministic)
    keep = ops.nms_bev(box_preds[order].contiguous(), box_scores[order].contiguous(), nms_config.NMS_THRESH)
    sel = order[keep[:nms_config.NMS_POST_MAXSIZE]]
    return idx[sel], box_scores[sel]


def multi_class_nms(cls_scores, box_preds, nms_config, score_thresh=None):
    """Per-class NMS. cls_scores (N, C). Returns indices, scores and 1-based labels, sorted by descending score."""
    idx_all, score_all, label_all = [], [], []
    for c in range(cls_scores.shape[1]):
        sel, sc = class_agnostic_nms(cls_scores[:, c], box_preds, nms_config, score_thresh)
        idx_all.append(sel)
        score_all.append(sc)
        label_all.append(torch.full_like(sel, c + 1))
    idx, scores, labels = torch.cat(idx_all), torch.cat(score_all), torch.cat(label_all)
    order = torch.sort(scores, descending=True, stable=True)[1][:nms_config.NMS_POST_MAXSIZE]
    return idx[order], scores[order], labels[order]


def generate_recall_record(box_preds, gt_boxes, recall_dict, thresh_list):
    """Accumulate, per threshold, the number of GT boxes whose best 3-D IoU with the predictions is > thresh.

    Args:
        box_preds: (K, 7); gt_boxes: (M, 8) with zero-padded rows (class id 0) dropped here.
    """
    if 'gt' not in recall_dict:
        recall_dict['gt'] = 0
        for t in thresh_list:
            recall_dict[f'rcnn_{t}'] = 0
    gt = gt_boxes[gt_boxes[:, 7] > 0] if gt_boxes is not None and gt_boxes.numel() else None
    if gt is None or gt.shape[0] == 0:
        return recall_dict
    recall_dict['gt'] += int(gt.shape[0])
    if box_preds.shape[0] > 0:
        iou = ops.boxes_iou3d(box_preds[:, :7].contiguous(), gt[:, :7].contiguous())
        best = iou.max(dim=0)[0]
        for t in thresh_list:
            recall_dict[f'rcnn_{t}'] += int((best > t).sum())
    return recall_dict


def post_process(batch_box_preds, batch_cls_preds, post_cfg, frame_valid=None, gt_boxes=None, cls_normalized=False):
    """Per-frame predictions.

    Args:
        batch_box_preds: (B, N, 7) decoded boxes; batch_cls_preds: (B, N, C) logits (or probabilities if
            ``cls_normalized``); post_cfg: resolved POST_PROCESSING config; frame_valid: (B,) bool, invalid frames
            (no input points) get no predictions; gt_boxes: (B, M, 8) for recall records, optional.
    Returns:
        pred_dicts: list of B dicts ``pred_boxes (K, 7)``, ``pred_scores (K,)``, ``pred_labels (K,)`` long 1-based;
        recall_dict.
    """
    nms_cfg = post_cfg.NMS_CONFIG
    pred_dicts, recall_dict = [], {}
    for b in range(batch_box_preds.shape[0]):
        boxes, logits = batch_box_preds[b], batch_cls_preds[b]
        # (an exported frame is valid: tools/export.py requires >= 1 point; without values to read (export, fake
        # tensors) the frame takes the general path, which handles any validity)
        if frame_valid is not None and values_known(frame_valid) and not bool(frame_valid[b]):
            boxes, logits = boxes[:0], logits[:0]
        probs = logits if cls_normalized else torch.sigmoid(logits)
        if nms_cfg.MULTI_CLASSES_NMS:
            sel, scores, labels = multi_class_nms(probs, boxes, nms_cfg, post_cfg.SCORE_THRESH)
            raw = logits[sel, labels - 1]
        else:
            max_prob, label = probs.max(dim=-1) if probs.shape[0] else (probs.new_zeros(0), probs.new_zeros(0).long())
            sel, scores = class_agnostic_nms(max_prob, boxes, nms_cfg, post_cfg.SCORE_THRESH)
            labels = label[sel] + 1
            raw = logits.max(dim=-1)[0][sel] if logits.shape[0] else scores
        if post_cfg.OUTPUT_RAW_SCORE:
            scores = raw
        final_boxes = boxes[sel]
        if gt_boxes is not None:
            generate_recall_record(final_boxes, gt_boxes[b], recall_dict, post_cfg.RECALL_THRESH_LIST)
        pred_dicts.append({'pred_boxes': final_boxes, 'pred_scores': scores, 'pred_labels': labels.long()})
    return pred_dicts, recall_dict
