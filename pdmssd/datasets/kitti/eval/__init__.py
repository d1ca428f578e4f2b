"""KITTI object evaluation on the CPU (official metric, breakdowns, submission files)."""
from .kitti_eval import (CLASS_NAMES, HEADLINE_KEY, MIN_OVERLAPS, KittiEvalResult, KittiEvalWarning,
                         align_frames, evaluate, get_official_eval_result, resolve_classes)
from .rotate_iou import bev_box_iou, box3d_iou, image_box_iou, rotated_intersection

__all__ = ['CLASS_NAMES', 'HEADLINE_KEY', 'MIN_OVERLAPS', 'KittiEvalResult', 'KittiEvalWarning',
           'align_frames', 'evaluate', 'get_official_eval_result', 'resolve_classes',
           'bev_box_iou', 'box3d_iou', 'image_box_iou', 'rotated_intersection']
