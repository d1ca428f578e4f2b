"""The PDM-SSD detection-results figure (paper, "detection results on KITTI val"): four panels.

1. camera image with the predicted boxes projected (BEV points + boxes when there is no image),
2. space covered by BEV grid cells after point dilation (dilated occupancy; the dilation centres,
   i.e. cells holding an F4 point, darker),
3. ground-truth heatmap (sparse: only covered cells carry targets),
4. predicted heatmap (sigmoid, max over classes), with the votes (white) and, in joint mode, the pseudo
   centres taken from the heatmap's top-K cells (cyan): the two centre sets of the hybrid head.

Grids are (H, W) = (ny, nx) arrays over the x-y extent of the point-cloud range, row j = y cell,
column i = x cell (the PDM neck's layout, docs/batch_dict.md); they are drawn in the BEV convention
of :mod:`pdmssd.vis.common` (forward up, left left) with the GT boxes outlined.
"""
import numpy as np

from pdmssd.vis.bev import DEFAULT_RANGE, draw_bev, draw_boxes_bev, draw_points_bev
from pdmssd.vis.common import GT_COLOR, as_numpy, clean_boxes, new_figure, save_png, setup_bev_axes
from pdmssd.vis.image import draw_image_boxes, read_image


def draw_grid_map(ax, grid, pc_range, title, cmap='magma', vmin=0.0, vmax=1.0, gt_boxes=None, points=None):
    """Draw an (H, W) BEV grid (row = y cell, column = x cell) over ``pc_range`` on ``ax``."""
    grid = np.asarray(grid, dtype=np.float32)
    x0, y0, _, x1, y1, _ = [float(v) for v in pc_range]
    setup_bev_axes(ax, pc_range, title)
    # Plot coordinates are u = -y (horizontal), v = x (vertical): transpose to rows = x, then flip the
    # columns so that the largest y (leftmost) comes first.
    img = grid.T[:, ::-1]
    im = ax.imshow(img, origin='lower', extent=(-y1, -y0, x0, x1), cmap=cmap, vmin=vmin, vmax=vmax,
                   interpolation='nearest', aspect='equal')
    if points is not None:
        draw_points_bev(ax, points, pc_range, max_points=20000)
    if gt_boxes is not None:
        draw_boxes_bev(ax, clean_boxes(gt_boxes), GT_COLOR, text=False, linewidth=0.9)
    return im


def coverage_image(coverage, centres=None):
    """Coverage panel values: 0 empty, 0.55 covered by dilation, 1 dilation centre (occupied cell)."""
    out = (np.asarray(coverage) > 0).astype(np.float32) * 0.55
    if centres is not None:
        out[np.asarray(centres) > 0] = 1.0
    return out


def save_pdm_figure(path, maps, points=None, gt_boxes=None, pred_boxes=None, pred_scores=None,
                    pred_labels=None, class_names=None, pc_range=DEFAULT_RANGE, image=None, calib=None,
                    title=None, score_thresh=0.0, width_px=1600):
    """Write the four-panel PDM-SSD figure. Returns ``path``.

    Args:
        maps: dict with ``coverage`` (H, W) dilated occupancy, optional ``centres`` (H, W) occupancy of
            the dilation centres, ``pred_heatmap`` (H, W) and optional ``gt_heatmap`` (H, W), all in [0, 1]
            (see :func:`pdm_maps_from_batch`).
        image, calib: optional camera image (array or path) and ``Calibration`` for panel 1.
    """
    panel_w = width_px // 3
    bev_h = int(panel_w * (pc_range[3] - pc_range[0]) / (pc_range[4] - pc_range[1]) * 1.08) + 60
    if image is not None and calib is not None:
        image = read_image(image) if not isinstance(image, np.ndarray) else image
        top_h = int(width_px * image.shape[0] / image.shape[1]) + 26
    else:
        image, top_h = None, bev_h
    height_px = top_h + bev_h + (30 if title else 0)
    fig = new_figure(width_px, height_px)
    if title:
        fig.suptitle(title, fontsize=11, y=1 - 8 / height_px, va='top')
    t = (30 if title else 0) / height_px
    top_frac, bot_frac = top_h / height_px, bev_h / height_px
    if image is not None:
        ax = fig.add_axes([0.0, 1 - t - top_frac, 1.0, top_frac - 24 / height_px])
        draw_image_boxes(ax, image, calib, None, pred_boxes, pred_scores, pred_labels, class_names,
                         '(1) image with predicted boxes', score_thresh)
    else:
        ax = fig.add_axes([0.35, 1 - t - top_frac + 50 / height_px, 0.3, top_frac - 80 / height_px])
        draw_bev(ax, points, gt_boxes, pred_boxes, pred_scores, pred_labels, class_names, pc_range,
                 '(1) points with predicted (and GT) boxes', score_thresh)
    panels = [
        ('(2) covered by dilated grid', coverage_image(maps['coverage'], maps.get('centres')), 'Blues', 1.0),
        ('(3) ground-truth heatmap', maps.get('gt_heatmap'), 'magma', 1.0),
        ('(4) predicted heatmap', maps['pred_heatmap'], 'magma', 1.0),
    ]
    for k, (name, grid, cmap, vmax) in enumerate(panels):
        ax = fig.add_axes([k / 3 + 0.045, 50 / height_px, 1 / 3 - 0.06, bot_frac - 80 / height_px])
        if grid is None:
            setup_bev_axes(ax, pc_range, name + ': not available')
            continue
        im = draw_grid_map(ax, grid, pc_range, name, cmap=cmap, vmax=vmax, gt_boxes=gt_boxes)
        if k == 2:
            _draw_centres(ax, maps.get('votes'), maps.get('pseudo_centers'))
        if k > 0:       # heatmaps: a colour bar, so that a weak (untrained) prediction reads as weak
            cax = ax.inset_axes([0.86, 0.55, 0.025, 0.4])
            fig.colorbar(im, cax=cax)
            cax.tick_params(labelsize=6, colors='white')
    return save_png(fig, path)


def _draw_centres(ax, votes, pseudo):
    from pdmssd.vis.common import to_uv
    handles = []
    for pts, color, label in ((votes, 'white', 'votes'), (pseudo, '#00e5ff', 'pseudo centres')):
        if pts is None or len(pts) == 0:
            continue
        uv = to_uv(np.asarray(pts)[:, :2])
        handles.append(ax.scatter(uv[:, 0], uv[:, 1], s=4, c=color, marker='o', linewidths=0,
                                  label=f'{label} ({len(uv)})'))
    if handles:
        ax.legend(handles=handles, loc='lower left', fontsize=6, framealpha=0.6)


# ----------------------------------------------------------------------------------------- batch_dict
def pdm_maps_from_batch(batch_dict, index=0, keys=None):
    """Pull the figure's grids for frame ``index`` out of a PDM-SSD ``batch_dict`` (after a forward pass).

    Args:
        keys: override of the key names ``{'coverage', 'centres', 'pred_heatmap', 'gt_heatmap'}``.
    Returns:
        dict of (H, W) float32 numpy arrays (``gt_heatmap``/``centres`` absent when the batch has none),
        plus ``votes`` (Nv, 3) and ``pseudo_centers`` (K, 3) when present,
        or None when the batch holds no PDM neck output (e.g. IA-SSD, or PDM-SSD in auxiliary mode at
        inference, whose neck does not run).
    """
    names = dict(PDM_BATCH_KEYS)
    names.update(keys or {})
    if names['pred_heatmap'] not in batch_dict or names['coverage'] not in batch_dict:
        return None
    out = {}
    pred = as_numpy(batch_dict[names['pred_heatmap']])[index]              # (C, H, W) logits
    out['pred_heatmap'] = (1.0 / (1.0 + np.exp(-pred.astype(np.float64)))).max(axis=0).astype(np.float32)
    out['coverage'] = as_numpy(batch_dict[names['coverage']])[index].astype(np.float32)
    if names['centres'] in batch_dict:
        out['centres'] = as_numpy(batch_dict[names['centres']])[index].astype(np.float32)
    if names['gt_heatmap'] in batch_dict and batch_dict[names['gt_heatmap']] is not None:
        out['gt_heatmap'] = as_numpy(batch_dict[names['gt_heatmap']])[index].max(axis=0).astype(np.float32)
    if names['votes'] in batch_dict:
        out['votes'] = as_numpy(batch_dict[names['votes']])[index].astype(np.float32)
    if names['pseudo_centers'] in batch_dict:
        out['pseudo_centers'] = as_numpy(batch_dict[names['pseudo_centers']])[index].astype(np.float32)
    return out


# Key names written by the PDM neck (docs/batch_dict.md, "PDM neck keys").
PDM_BATCH_KEYS = {
    'coverage': 'pdm_bev_mask',            # (B, H, W) bool, dilated occupancy
    'centres': 'pdm_occupancy',            # (B, H, W) bool, cells holding an F4 point
    'pred_heatmap': 'pdm_heatmap',         # (B, num_class, H, W) logits
    'gt_heatmap': 'pdm_heatmap_target',    # (B, num_class, H, W) in [0, 1]; written by pdmssd.api, not the neck
    'votes': 'vote_xyz',                   # (B, Nv, 3) votes of the IA-SSD vote layer
    'pseudo_centers': 'pdm_pseudo_centers',  # (B, K, 3) joint mode: top-K heatmap cells
}
