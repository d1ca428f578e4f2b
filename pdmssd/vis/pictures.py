"""All the pictures of one frame in one call (used by ``tools/demo.py`` and ``tools/quickstart.py``).

Writes, under ``out_dir``:

* ``<frame>_bev.png``     points, GT (green) and predicted boxes with headings and scores (always),
* ``<frame>_image.png``   camera image with projected boxes (when an image and a calibration are given),
* ``<frame>_pdm.png``     the PDM-SSD four-panel figure (when the model produced PDM neck maps).
"""
import os

from pdmssd.vis.bev import save_bev_png
from pdmssd.vis.image import read_image, save_image_png
from pdmssd.vis.pdm_figure import save_pdm_figure


def save_frame_pictures(out_dir, frame_id, points, pred, class_names, pc_range, gt_boxes=None, image=None,
                        calib=None, pdm_maps=None, title=None, score_thresh=0.0):
    """Write the frame's pictures. Returns ``{'bev': path, 'image': path?, 'pdm': path?}``.

    Args:
        points: (N, 3+C) the input cloud (before sampling; drawn thinned).
        pred: prediction dict of :meth:`pdmssd.api.Detector.predict` (``boxes``, ``scores``, ``labels``).
        gt_boxes: optional (M, 7+) LiDAR GT boxes.
        image: optional (H, W, 3) array or image path; ``calib``: its ``Calibration``.
        pdm_maps: optional dict of :func:`pdmssd.vis.pdm_figure.pdm_maps_from_batch`.
        score_thresh: predictions below it are not drawn (the title says how many are).
    """
    os.makedirs(out_dir, exist_ok=True)
    shown = int((pred['scores'] >= score_thresh).sum())
    title = title or (f'frame {frame_id}: {len(pred["boxes"])} detections'
                      + (f', {shown} with score >= {score_thresh:g} drawn' if score_thresh > 0 else ''))
    common = dict(pred_boxes=pred['boxes'], pred_scores=pred['scores'], pred_labels=pred['labels'],
                  class_names=class_names, score_thresh=score_thresh)
    paths = {'bev': save_bev_png(os.path.join(out_dir, f'{frame_id}_bev.png'), points, gt_boxes,
                                 pc_range=pc_range, title=title, **common)}
    if image is not None and calib is not None:
        img = read_image(image) if isinstance(image, (str, os.PathLike)) else image
        paths['image'] = save_image_png(os.path.join(out_dir, f'{frame_id}_image.png'), img, calib, gt_boxes,
                                        title=title, **common)
    else:
        img = None
    if pdm_maps is not None:
        paths['pdm'] = save_pdm_figure(os.path.join(out_dir, f'{frame_id}_pdm.png'), pdm_maps, points, gt_boxes,
                                       pc_range=pc_range, image=img, calib=calib if img is not None else None,
                                       title=f'PDM-SSD, {title}', **common)
    return paths
