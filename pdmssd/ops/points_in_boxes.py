"""Point-in-box assignment with the IA-SSD rule (``points_in_boxes_gpu``)."""
import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import FLOATS, check_batch, check_finite, check_same, check_tensor

MARGIN = 1e-5  # added to the half sizes in x and y (not z), as in IA-SSD


def box_params(boxes):
    """(B, M, 7) -> (B, M, 8) [cx, cy, cz, dz/2, dx/2 + 1e-5, dy/2 + 1e-5, cos h, sin h].

    Computed once in torch for both backends, so trig and margins are bitwise the same in each."""
    h = boxes[..., 6]
    return torch.stack([boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 5] * 0.5,
                        boxes[..., 3] * 0.5 + MARGIN, boxes[..., 4] * 0.5 + MARGIN,
                        torch.cos(h), torch.sin(h)], dim=-1).contiguous()


def _points_in_boxes_torch(points, prm):
    B, N, _ = points.shape
    M = prm.shape[1]
    out = torch.full((B, N), -1, dtype=torch.long, device=points.device)
    step = max(1, (4 << 20) // max(1, B * N * 8))
    px, py, pz = (points[..., i, None] for i in range(3))   # (B, N, 1)
    for s in range(0, M, step):
        p = prm[:, None, s:s + step]                         # (B, 1, Mc, 8)
        sx = px - p[..., 0]
        sy = py - p[..., 1]
        c, sn = p[..., 6], p[..., 7]
        lx = sx * c + sy * sn       # rotate by -heading
        ly = sy * c - sx * sn
        inside = ((pz - p[..., 2]).abs() <= p[..., 3]) & (lx.abs() < p[..., 4]) & (ly.abs() < p[..., 5])
        hit = inside.any(dim=2)
        first = inside.to(torch.uint8).argmax(dim=2) + s     # argmax gives the first (lowest) box
        out = torch.where((out < 0) & hit, first, out)
    return out


@torch.library.custom_op('pdmssd::points_in_boxes', mutates_args=())
def _points_in_boxes_op(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """The op behind :func:`points_in_boxes` (arguments checked there): NaN/Inf check, backend, kernel."""
    B, N, _ = points.shape
    if B == 0 or N == 0 or boxes.shape[1] == 0:
        return torch.full((B, N), -1, dtype=torch.long, device=points.device)
    check_finite('points_in_boxes', 'boxes', boxes)
    prm = box_params(boxes)
    if _backend.use_ext('points_in_boxes', points):
        return _backend.state.ext.points_in_boxes(points.contiguous(), prm)
    return _points_in_boxes_torch(points, prm)


@_points_in_boxes_op.register_fake
def _(points, boxes):
    return points.new_empty(points.shape[:2], dtype=torch.long)


def points_in_boxes(points, boxes):
    """Index of the box containing each point (IA-SSD rule), -1 outside all boxes.

    Inside means |z - cz| <= dz/2 and, after rotating (x - cx, y - cy) by -heading,
    |local x| < dx/2 + 1e-5 and |local y| < dy/2 + 1e-5. With overlapping boxes the lowest index wins.

    Args:
        points: (B, N, 3) float32/float64 (extra columns are not accepted: slice ``[..., :3]``).
        boxes: (B, M, 7) LiDAR boxes (x, y, z, dx, dy, dz, heading), z = geometric centre, same dtype.
    Returns:
        (B, N) int64 box indices or -1.
    """
    op = 'points_in_boxes'
    check_tensor(op, 'points', points, ndim=3, last=3, dtypes=FLOATS)
    check_tensor(op, 'boxes', boxes, ndim=3, last=7, dtypes=FLOATS)
    check_same(op, ('points', 'boxes'), (points, boxes))
    check_batch(op, ('points', 'boxes'), (points, boxes))
    return _points_in_boxes_op(points, boxes)
