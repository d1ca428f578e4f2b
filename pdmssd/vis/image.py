"""Camera picture: the image_2 frame with 3D LiDAR boxes projected through the KITTI calibration.

Boxes are projected corner by corner with ``Calibration.lidar_to_img``; an edge is drawn only when
both its corners are in front of the camera (rect depth > 0.1 m), so boxes behind the camera never
smear across the picture. The front face of each box carries a cross to show its heading.
"""
import os

import numpy as np

from pdmssd.vis.common import (BOX_EDGES, FRONT_EDGES, GT_COLOR, as_numpy, box_corners_3d, class_color,
                               clean_boxes, new_figure, save_png)


def read_image(path):
    """Read a PNG/JPEG as (H, W, 3) float RGB in [0, 1]; clear error naming the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'{path}: image file not found')
    try:
        from PIL import Image
        with Image.open(path) as im:
            img = np.asarray(im.convert('RGB'), dtype=np.float32) / 255.0
    except Exception as err:       # PIL raises several unrelated types for a corrupt file
        raise ValueError(f'{path}: cannot read image ({err})') from None
    return img


def project_boxes(boxes, calib):
    """(M, 7) LiDAR boxes -> ``(uv (M, 8, 2), depth (M, 8))`` in image_2 pixels."""
    corners = box_corners_3d(boxes).reshape(-1, 3)
    if len(corners) == 0:
        return np.zeros((0, 8, 2)), np.zeros((0, 8))
    uv, depth = calib.lidar_to_img(corners)
    return np.asarray(uv, np.float64).reshape(-1, 8, 2), np.asarray(depth, np.float64).reshape(-1, 8)


def draw_image_boxes(ax, image, calib, gt_boxes=None, pred_boxes=None, pred_scores=None, pred_labels=None,
                     class_names=None, title=None, score_thresh=0.0):
    """Show ``image`` (H, W, 3) on ``ax`` with projected GT (green) and predicted (class colours) boxes."""
    h, w = image.shape[:2]
    ax.imshow(image, interpolation='bilinear')
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    gt = clean_boxes(gt_boxes)
    _draw_projected(ax, gt, calib, [GT_COLOR] * len(gt), None, 1.6)
    pb = as_numpy(pred_boxes)
    if pb is None or len(pb) == 0:
        return
    pb = pb.reshape(-1, pb.shape[-1])
    ps = None if pred_scores is None else as_numpy(pred_scores).reshape(-1)
    pl = np.ones(len(pb), np.int64) if pred_labels is None else as_numpy(pred_labels).reshape(-1)
    idx = np.arange(len(pb)) if ps is None else np.flatnonzero(ps >= score_thresh)
    if ps is not None:                                   # highest scores first: they get the text labels
        idx = idx[np.argsort(-ps[idx], kind='stable')]
    tags = []
    for k in idx:
        lab = int(pl[k])
        name = class_names[lab - 1] if class_names and 1 <= lab <= len(class_names) else str(lab)
        tags.append(f'{name} {ps[k]:.2f}' if ps is not None else name)
    _draw_projected(ax, pb[idx], calib, [class_color(pl[k]) for k in idx], tags, 1.2)


def _draw_projected(ax, boxes, calib, colors, tags, lw, max_text=25):
    """Project and draw ``boxes``; ``tags`` (texts, boxes in descending score order) label the first
    ``max_text`` boxes."""
    if len(boxes) == 0:
        return
    from matplotlib.collections import LineCollection
    uv, depth = project_boxes(boxes[:, :7], calib)
    edges = np.array(BOX_EDGES + FRONT_EDGES)                              # (E,2)
    front = depth > 0.1                                                    # (M,8)
    ok = front[:, edges[:, 0]] & front[:, edges[:, 1]]                     # (M,E) both ends in front
    segs = uv[:, edges]                                                    # (M,E,2,2)
    seg_colors = np.repeat(np.array(colors, dtype=object)[:, None], len(edges), axis=1)
    ax.add_collection(LineCollection(segs[ok], colors=seg_colors[ok].tolist(), linewidths=lw))
    if tags:
        for k in range(min(len(boxes), max_text)):
            if not front[k].any():
                continue
            top = uv[k, 4:][front[k, 4:]] if front[k, 4:].any() else uv[k][front[k]]
            ax.text(top[:, 0].mean(), top[:, 1].min() - 4, tags[k], color=colors[k], fontsize=7,
                    ha='center', va='bottom', clip_on=True)


def save_image_png(path, image, calib, gt_boxes=None, pred_boxes=None, pred_scores=None, pred_labels=None,
                   class_names=None, title=None, score_thresh=0.0, width_px=1242):
    """Write the camera picture as a PNG ``width_px`` wide (height from the image's aspect). Returns ``path``."""
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image)
    h, w = image.shape[:2]
    title_px = 22 if title else 0
    height_px = int(round(width_px * h / w)) + title_px
    fig = new_figure(width_px, height_px)
    ax = fig.add_axes([0, 0, 1, 1 - title_px / height_px])
    draw_image_boxes(ax, image, calib, gt_boxes, pred_boxes, pred_scores, pred_labels, class_names, title,
                     score_thresh)
    return save_png(fig, path)
