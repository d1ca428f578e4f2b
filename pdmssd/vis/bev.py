"""Bird's-eye-view picture: points, ground-truth boxes and predicted boxes with headings and scores.

Plot convention (see :mod:`pdmssd.vis.common`): forward (x) up, left (y) left. GT boxes are green,
predictions take their class colour; each box has a line from its centre to the middle of its front
edge (the heading direction), and each prediction is labelled ``name score``.
"""
import numpy as np

from pdmssd.utils.box_utils import mask_points_in_range
from pdmssd.vis.common import (GT_COLOR, as_numpy, box_corners_bev, class_color, clean_boxes, new_figure,
                               save_png, setup_bev_axes, to_uv)

DEFAULT_RANGE = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)


def draw_points_bev(ax, points, pc_range=None, max_points=60000, color_by='height'):
    """Scatter (N, 3+C) points on a BEV axes; colour = height (z) or the 4th column (``'intensity'``)."""
    points = as_numpy(points)
    if points is None or len(points) == 0:
        return
    points = points.reshape(-1, points.shape[-1])
    if pc_range is not None:
        points = points[mask_points_in_range(points, np.asarray(pc_range, dtype=np.float64))]
    if len(points) > max_points:       # thin evenly (not randomly) so the picture is reproducible
        points = points[np.linspace(0, len(points) - 1, max_points).astype(np.int64)]
    if color_by == 'intensity' and points.shape[1] > 3:
        c, vmin, vmax = points[:, 3], 0.0, max(float(points[:, 3].max()), 1e-6)
    else:
        c, vmin, vmax = points[:, 2], -2.5, 1.0
    uv = to_uv(points[:, :2])
    size = 1.0 if len(points) < 30000 else 0.4          # sparse clouds: bigger dots stay visible
    ax.scatter(uv[:, 0], uv[:, 1], s=size, c=c, cmap='Greys', vmin=vmin - (vmax - vmin) * 0.6, vmax=vmax,
               linewidths=0, rasterized=True)


def draw_boxes_bev(ax, boxes, color, labels=None, scores=None, class_names=None, linewidth=1.2, text=True,
                   linestyle='-', max_text=25):
    """Draw (M, 7) LiDAR boxes as rotated rectangles with a heading line; optional ``name score`` text.

    Args:
        color: one colour for all boxes, or None to colour each by its 1-based ``labels``.
        max_text: only the ``max_text`` highest-scoring boxes get a text label (readability).
    """
    boxes = as_numpy(boxes)
    if boxes is None or len(boxes) == 0:
        return
    boxes = boxes.reshape(-1, boxes.shape[-1])
    labels = None if labels is None else as_numpy(labels).reshape(-1)
    scores = None if scores is None else as_numpy(scores).reshape(-1)
    corners = to_uv(box_corners_bev(boxes[:, :7]))                       # (M,4,2)
    centres = to_uv(boxes[:, :2])
    fronts = (corners[:, 0] + corners[:, 3]) / 2
    cols = [color if color is not None else class_color(labels[k] if labels is not None else 1)
            for k in range(len(boxes))]
    # One LineCollection for all edges: per-box ax.plot calls dominate the drawing time for many boxes.
    ring = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)      # (M,4,2,2) the 4 edges
    heading = np.stack([centres, fronts], axis=1)[:, None]                # (M,1,2,2) centre -> front
    segs = np.concatenate([ring, heading], axis=1).reshape(-1, 2, 2)
    from matplotlib.collections import LineCollection
    ax.add_collection(LineCollection(segs, colors=np.repeat(np.array(cols, dtype=object), 5).tolist(),
                                     linewidths=linewidth, linestyles=linestyle))
    if text and (scores is not None or labels is not None):
        order = np.argsort(-scores, kind='stable') if scores is not None else np.arange(len(boxes))
        for k in order[:max_text]:
            name = ''
            if labels is not None and class_names:
                lab = int(labels[k])
                name = class_names[lab - 1] if 1 <= lab <= len(class_names) else str(lab)
            tag = f'{name} {scores[k]:.2f}'.strip() if scores is not None else name
            top = corners[k][np.argmax(corners[k][:, 1])]
            ax.text(top[0], top[1] + 0.6, tag, color=cols[k], fontsize=6, ha='center', va='bottom', clip_on=True)


def draw_bev(ax, points=None, gt_boxes=None, pred_boxes=None, pred_scores=None, pred_labels=None,
             class_names=None, pc_range=DEFAULT_RANGE, title=None, score_thresh=0.0):
    """Compose one BEV panel on ``ax``: points, GT (green) and predictions (class colours)."""
    setup_bev_axes(ax, pc_range, title)
    ax.set_facecolor('white')
    draw_points_bev(ax, points, pc_range)
    gt = clean_boxes(gt_boxes)
    draw_boxes_bev(ax, gt, GT_COLOR, text=False, linewidth=1.6)
    pb = as_numpy(pred_boxes)
    if pb is not None and len(pb):
        ps = None if pred_scores is None else as_numpy(pred_scores).reshape(-1)
        pl = None if pred_labels is None else as_numpy(pred_labels).reshape(-1)
        keep = np.ones(len(pb), bool) if ps is None else ps >= score_thresh
        draw_boxes_bev(ax, pb[keep], None, pl[keep] if pl is not None else None,
                       ps[keep] if ps is not None else None, class_names)
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], color=GT_COLOR, lw=1.6, label=f'ground truth ({len(gt)})')]
    n_pred = 0 if pb is None else int(len(pb) if pred_scores is None else (as_numpy(pred_scores) >= score_thresh).sum())
    handles.append(Line2D([], [], color=class_color(1), lw=1.2, label=f'predictions ({n_pred})'))
    ax.legend(handles=handles, loc='lower left', fontsize=7, framealpha=0.8)


def save_bev_png(path, points=None, gt_boxes=None, pred_boxes=None, pred_scores=None, pred_labels=None,
                 class_names=None, pc_range=DEFAULT_RANGE, title=None, score_thresh=0.0, size_px=(900, 900)):
    """Write a BEV PNG of ``size_px`` (width, height) pixels. Returns ``path``."""
    fig = new_figure(*size_px)
    ax = fig.add_axes([0.09, 0.07, 0.88, 0.87])
    draw_bev(ax, points, gt_boxes, pred_boxes, pred_scores, pred_labels, class_names, pc_range, title,
             score_thresh)
    return save_png(fig, path)
