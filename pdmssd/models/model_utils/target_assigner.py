"""Point-to-GT-box target assignment for IA-SSD-style heads (IA-SSD, Zhang et al., CVPR 2022).

All functions work on batched, detached coordinates ``points (B, N, 3)`` and ``gt_boxes (B, M, 8)`` (box + 1-based
class id; rows with class id <= 0 are padding and never match anything). The point-in-box test is
``pdmssd.ops.points_in_boxes`` (x/y margin 1e-5, z inclusive, lowest box index wins).

Assignment rule of :func:`assign_points_to_boxes`:

* a point inside an original box is positive with that box (the lowest index wins);
* else, with ``extend_width``, a point inside an enlarged box (total size + width) is positive with the lowest-index
  enlarged box containing it (the "extend_gt" shell);
* else, with ``ignore_width``, a point inside an enlarged box is ignored (label -1);
* else background (label 0). Points of frames marked invalid (no input points) are ignored (-1).
"""
import torch

from pdmssd import ops
from pdmssd.models.model_utils.host import may_be_true

_FAR = 1.0e5  # padded GT rows are moved here (zero size) so that no point can fall inside them


def enlarge_box3d(boxes, extra_width):
    """(..., 7+) boxes -> copy with (dx, dy, dz) increased by ``extra_width`` (total size, i.e. w/2 per side)."""
    out = boxes.clone()
    w = torch.as_tensor(extra_width, dtype=boxes.dtype, device=boxes.device)
    out[..., 3:6] = out[..., 3:6] + w
    return out


def valid_box_mask(gt_boxes):
    """(B, M, 8) -> (B, M) bool: rows with a class id > 0 (zero-padded rows are False)."""
    return gt_boxes[..., 7] > 0


def _clean_boxes(gt_boxes):
    """Padded rows become zero-size boxes far away, so the point-in-box op never matches them."""
    boxes = gt_boxes[..., :7].clone()
    pad = ~valid_box_mask(gt_boxes)
    if may_be_true(pad):
        far = boxes.new_tensor([_FAR, _FAR, _FAR, 0.0, 0.0, 0.0, 0.0])
        boxes[pad] = far
    return boxes


def points_in_boxes(points, boxes7):
    """(B, N, 3), (B, M, 7) -> (B, N) long box index or -1 (handles M = 0 and N = 0 without calling the op)."""
    B, N = points.shape[:2]
    if boxes7.shape[1] == 0 or N == 0:
        return torch.full((B, N), -1, dtype=torch.long, device=points.device)
    return ops.points_in_boxes(points.contiguous(), boxes7.contiguous())


def centerness(points, boxes):
    """Centerness of points w.r.t. their boxes (the soft mask of IA-SSD's centroid-aware sampling).

    Args:
        points: (K, 3); boxes: (K, 7) the box assigned to each point.
    Returns:
        (K,) ``(max(prod_a min(f_a, b_a) / max(f_a, b_a), 1e-6)) ** (1/3)`` with f/b the distances to the front/back
        faces along each box axis (negative outside the box, hence the clamp).
    """
    d = points - boxes[:, :3]
    c, s = torch.cos(-boxes[:, 6]), torch.sin(-boxes[:, 6])
    local = torch.stack([d[:, 0] * c - d[:, 1] * s, d[:, 0] * s + d[:, 1] * c, d[:, 2]], dim=1)
    half = boxes[:, 3:6] / 2
    front, back = half - local, half + local
    # max(f, b) > 0 always (their sum is the box size), so the ratio is finite for non-degenerate boxes.
    ratio = torch.minimum(front, back) / torch.clamp(torch.maximum(front, back), min=1e-6)
    return torch.clamp(ratio.prod(dim=1), min=1e-6) ** (1.0 / 3.0)


def assign_points_to_boxes(points, gt_boxes, extend_width=None, ignore_width=None, frame_valid=None,
                           box_coder=None, with_centerness=False):
    """Label points with GT boxes.

    Args:
        points: (B, N, 3) detached coordinates.
        gt_boxes: (B, M, 8) zero-padded GT boxes with 1-based class ids.
        extend_width: 3 floats or None: enlarged boxes also make a point positive (original box has priority).
        ignore_width: 3 floats or None: points only in the enlarged box get label -1.
        frame_valid: (B,) bool or None: points of invalid frames get label -1.
        box_coder: optional coder; positives get ``box_coder.encode_torch`` labels.
        with_centerness: also return centerness w.r.t. the assigned original box (0 for non-positives).
    Returns:
        dict with ``point_cls_labels`` (B, N) long (-1 ignore, 0 background, else class id), ``fg_mask`` (B, N) bool,
        ``gt_of_points`` (B, N, 8) assigned box (zeros for non-positives), optionally ``point_box_labels``
        (B, N, 8) and ``centerness`` (B, N).
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f'assign_points_to_boxes: points must be (B, N, 3), got {tuple(points.shape)}')
    if gt_boxes.dim() != 3 or gt_boxes.shape[-1] < 8 or gt_boxes.shape[0] != points.shape[0]:
        raise ValueError(f'assign_points_to_boxes: gt_boxes must be (B={points.shape[0]}, M, 8), '
                         f'got {tuple(gt_boxes.shape)}')
    points = points.detach()
    gt_boxes = gt_boxes.detach()
    B, N = points.shape[:2]
    boxes = _clean_boxes(gt_boxes)
    idx = points_in_boxes(points, boxes)
    fg = idx >= 0
    if extend_width is not None:
        idx_ext = points_in_boxes(points, enlarge_box3d(boxes, extend_width))
        idx = torch.where(fg, idx, idx_ext)
        fg = idx >= 0
    safe = torch.clamp(idx, min=0)
    assigned = torch.gather(gt_boxes[..., :8], 1, safe[..., None].expand(B, N, 8)) if gt_boxes.shape[1] else \
        gt_boxes.new_zeros((B, N, 8))
    fg = fg & (assigned[..., 7] > 0)  # defensive: never assign a padded row
    labels = torch.where(fg, assigned[..., 7].long(), torch.zeros_like(idx))
    if ignore_width is not None:
        idx_ign = points_in_boxes(points, enlarge_box3d(boxes, ignore_width))
        labels[(~fg) & (idx_ign >= 0)] = -1
    if frame_valid is not None:
        labels[~frame_valid.to(points.device)] = -1
        fg = labels > 0
    gt_of_points = torch.where(fg[..., None], assigned, torch.zeros_like(assigned))
    out = {'point_cls_labels': labels, 'fg_mask': fg, 'gt_of_points': gt_of_points}
    if box_coder is not None:
        box_labels = points.new_zeros((B, N, 8))
        if may_be_true(fg):   # (the masked writes below write nothing for an empty mask)
            box_labels[fg] = box_coder.encode_torch(gt_of_points[fg][:, :7], points[fg], gt_of_points[fg][:, 7].long())
        out['point_box_labels'] = box_labels
    if with_centerness:
        ctr = points.new_zeros((B, N))
        if may_be_true(fg):
            ctr[fg] = centerness(points[fg], gt_of_points[fg][:, :7])
        out['centerness'] = ctr
    return out
