"""Rotated box IoU (BEV and 3-D) by exact convex polygon clipping, and greedy rotated-BEV NMS.

Both backends do the same arithmetic in the same order: the box corners are computed once in torch,
then clipped with Sutherland-Hodgman (A clipped by the 4 edges of B), and the area is a triangle fan
from the first vertex. Identical boxes therefore give inter == union bitwise, i.e. IoU exactly 1.0.
A pair whose axis-aligned bounding boxes are strictly disjoint has IoU 0 without clipping.
"""
import numpy as np
import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import FLOATS, check_finite, check_same, check_tensor

_PAIR_CHUNK = 1 << 16


def box_corners_bev(boxes):
    """(N, 7) -> (N, 4, 2) BEV corners, counter-clockwise for dx, dy > 0."""
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    hx, hy = boxes[:, 3] * 0.5, boxes[:, 4] * 0.5
    lx = torch.stack([-hx, hx, hx, -hx], dim=1)
    ly = torch.stack([-hy, -hy, hy, hy], dim=1)
    x = boxes[:, 0:1] + (lx * c[:, None] - ly * s[:, None])
    y = boxes[:, 1:2] + (lx * s[:, None] + ly * c[:, None])
    return torch.stack([x, y], dim=2).contiguous()


def _z_range(boxes):
    """(N, 7) -> (N, 2) [bottom, top]."""
    h = boxes[:, 5] * 0.5
    return torch.stack([boxes[:, 2] - h, boxes[:, 2] + h], dim=1).contiguous()


def _fan_area(px, py, n):
    """Area of convex polygons (P, S) given vertex counts n (P,), summed in vertex order."""
    acc = torch.zeros_like(px[:, 0])
    x0, y0 = px[:, 0], py[:, 0]
    for i in range(1, px.shape[1] - 1):
        term = (px[:, i] - x0) * (py[:, i + 1] - y0) - (px[:, i + 1] - x0) * (py[:, i] - y0)
        acc = acc + torch.where(i + 1 < n, term, torch.zeros_like(term))
    return torch.clamp(acc, min=0) * 0.5


def _clip_area(ca, cb):
    """Area of (polygon A clipped by the 4 half-planes of B): (P, 4, 2), (P, 4, 2) -> (P,)."""
    P = ca.shape[0]
    S = 8
    px = torch.cat([ca[:, :, 0], ca.new_zeros((P, S - 4))], 1)
    py = torch.cat([ca[:, :, 1], ca.new_zeros((P, S - 4))], 1)
    n = torch.full((P,), 4, dtype=torch.long, device=ca.device)
    slot = torch.arange(S, device=ca.device)
    for e in range(4):
        bx0, by0 = cb[:, e, 0:1], cb[:, e, 1:2]
        ex, ey = cb[:, (e + 1) % 4, 0:1] - bx0, cb[:, (e + 1) % 4, 1:2] - by0
        s = ex * (py - by0) - ey * (px - bx0)       # >= 0: on or left of the edge (inside)
        valid = slot < n[:, None]
        nxt = torch.where(slot + 1 < n[:, None], slot + 1, torch.zeros_like(slot))
        pxn, pyn, sn = px.gather(1, nxt), py.gather(1, nxt), s.gather(1, nxt)
        ins, insn = s >= 0, sn >= 0
        keep = valid & ins
        cut = valid & (ins != insn)
        t = s / torch.where(cut, s - sn, torch.ones_like(s))
        ix = px + t * (pxn - px)
        iy = py + t * (pyn - py)
        cx = torch.stack([px, ix], 2).reshape(P, 2 * S)
        cy = torch.stack([py, iy], 2).reshape(P, 2 * S)
        cv = torch.stack([keep, cut], 2).reshape(P, 2 * S)
        order = torch.argsort((~cv).to(torch.int8), dim=1, stable=True)[:, :S]
        px, py, n = cx.gather(1, order), cy.gather(1, order), cv.sum(1)
    return _fan_area(px, py, n)


def _inter_bev_torch(ca, cb):
    """(N, 4, 2), (M, 4, 2) -> (N, M) intersection areas."""
    N, M = ca.shape[0], cb.shape[0]
    amin, amax = ca.amin(1), ca.amax(1)
    bmin, bmax = cb.amin(1), cb.amax(1)
    near = ((amax[:, None, 0] >= bmin[None, :, 0]) & (bmax[None, :, 0] >= amin[:, None, 0]) &
            (amax[:, None, 1] >= bmin[None, :, 1]) & (bmax[None, :, 1] >= amin[:, None, 1]))
    inter = ca.new_zeros((N, M))
    ia, ib = near.nonzero(as_tuple=True)
    for s in range(0, ia.numel(), _PAIR_CHUNK):
        a, b = ia[s:s + _PAIR_CHUNK], ib[s:s + _PAIR_CHUNK]
        inter[a, b] = _clip_area(ca[a], cb[b])
    return inter


def _rect_area(c):
    return _fan_area(c[:, :, 0], c[:, :, 1], torch.full((c.shape[0],), 4, dtype=torch.long, device=c.device))


def _iou_torch(ca, cb, za=None, zb=None):
    inter = _inter_bev_torch(ca, cb)
    area_a, area_b = _rect_area(ca), _rect_area(cb)
    if za is None:
        union = (area_a[:, None] + area_b[None, :]) - inter
    else:
        h = (torch.minimum(za[:, None, 1], zb[None, :, 1]) - torch.maximum(za[:, None, 0], zb[None, :, 0]))
        inter = inter * torch.clamp(h, min=0)
        va, vb = area_a * (za[:, 1] - za[:, 0]), area_b * (zb[:, 1] - zb[:, 0])
        union = (va[:, None] + vb[None, :]) - inter
    iou = inter / torch.where(union > 0, union, torch.ones_like(union))
    return torch.where(union > 0, iou, torch.zeros_like(iou)).clamp(max=1)


def _check_boxes(op, name, boxes):
    """Shape and dtype: checked in the public functions, before the op."""
    check_tensor(op, name, boxes, ndim=2, last=7, dtypes=FLOATS)


def _check_box_values(op, name, boxes):
    """Values: checked inside the ops, where the data is at hand also when the op runs in a compiled graph."""
    check_finite(op, name, boxes)
    if boxes.numel() and bool((boxes[:, 3:6] < 0).any()):
        raise ValueError(f'{op}: argument {name!r} has negative box sizes (columns dx, dy, dz)')


def _iou(op, boxes_a, boxes_b, three_d):
    """The body of the IoU ops (arguments checked by :func:`_check_iou_args`)."""
    _check_box_values(op, 'boxes_a', boxes_a)
    _check_box_values(op, 'boxes_b', boxes_b)
    N, M = boxes_a.shape[0], boxes_b.shape[0]
    if N == 0 or M == 0:
        return boxes_a.new_zeros((N, M))
    ca, cb = box_corners_bev(boxes_a), box_corners_bev(boxes_b)
    za, zb = (_z_range(boxes_a), _z_range(boxes_b)) if three_d else (None, None)
    if _backend.use_ext(op, boxes_a):
        e = za if three_d else ca.new_zeros(0)
        return _backend.state.ext.boxes_iou(ca, cb, e, zb if three_d else e, three_d)
    return _iou_torch(ca, cb, za, zb)


@torch.library.custom_op('pdmssd::boxes_iou_bev', mutates_args=())
def _iou_bev_op(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    return _iou('boxes_iou_bev', boxes_a, boxes_b, False)


@torch.library.custom_op('pdmssd::boxes_iou3d', mutates_args=())
def _iou3d_op(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    return _iou('boxes_iou3d', boxes_a, boxes_b, True)


for _op in (_iou_bev_op, _iou3d_op):
    _op.register_fake(lambda boxes_a, boxes_b: boxes_a.new_empty((boxes_a.shape[0], boxes_b.shape[0])))


def _check_iou_args(op, boxes_a, boxes_b):
    _check_boxes(op, 'boxes_a', boxes_a)
    _check_boxes(op, 'boxes_b', boxes_b)
    check_same(op, ('boxes_a', 'boxes_b'), (boxes_a, boxes_b))


def boxes_iou_bev(boxes_a, boxes_b):
    """Rotated bird's-eye-view IoU.

    Args:
        boxes_a: (N, 7) float32/float64 LiDAR boxes (x, y, z, dx, dy, dz, heading); z, dz ignored.
        boxes_b: (M, 7), same dtype and device.
    Returns:
        (N, M) IoU in [0, 1], same dtype; zero-area pairs give 0. Not differentiable.
    """
    _check_iou_args('boxes_iou_bev', boxes_a, boxes_b)
    return _iou_bev_op(boxes_a, boxes_b)


def boxes_iou3d(boxes_a, boxes_b):
    """Rotated 3-D IoU: BEV intersection area times z overlap, over the union of volumes.

    Args / Returns: as :func:`boxes_iou_bev`, z = geometric centre.
    """
    _check_iou_args('boxes_iou3d', boxes_a, boxes_b)
    return _iou3d_op(boxes_a, boxes_b)


def _nms_torch(corners, thresh):
    """Greedy NMS on boxes already sorted by descending score; returns positions into that order."""
    iou = _iou_torch(corners, corners)
    over = (iou > thresh).cpu().numpy()
    removed = np.zeros(corners.shape[0], dtype=bool)
    keep = []
    for i in range(corners.shape[0]):
        if removed[i]:
            continue
        keep.append(i)
        removed |= over[i]   # row i: IoU(kept box i, box j), the same orientation as the C++ kernel
    return torch.as_tensor(keep, dtype=torch.long, device=corners.device)


@torch.library.custom_op('pdmssd::nms_bev', mutates_args=())
def _nms_op(boxes: torch.Tensor, scores: torch.Tensor, thresh: float) -> torch.Tensor:
    """The op behind :func:`nms_bev` (arguments checked there): value checks, backend, kernel."""
    op = 'nms_bev'
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    _check_box_values(op, 'boxes', boxes)
    if bool(torch.isnan(scores).any()):
        raise ValueError(f"{op}: argument 'scores' contains NaN")
    order = torch.sort(scores, descending=True, stable=True)[1]
    corners = box_corners_bev(boxes[order])
    if _backend.use_ext(op, boxes):
        pos = _backend.state.ext.nms_bev(corners, thresh)
    else:
        pos = _nms_torch(corners, thresh)
    return order[pos]


@_nms_op.register_fake
def _(boxes, scores, thresh):
    # K, the number of kept boxes, depends on the data: a dynamic size in [0, N] (N when it is static)
    n = boxes.shape[0]
    k = torch.library.get_ctx().new_dynamic_size(max=n if isinstance(n, int) else None)
    return boxes.new_empty((k,), dtype=torch.long)


def nms_bev(boxes, scores, thresh):
    """Greedy non-maximum suppression on rotated BEV IoU.

    Boxes are visited by descending score (equal scores: lower index first); a box is dropped if its
    IoU with an already kept box is > ``thresh``.

    Args:
        boxes: (N, 7) float32/float64 LiDAR boxes.
        scores: (N,) same dtype and device; NaN is rejected.
        thresh: IoU threshold (float).
    Returns:
        keep (K,) int64 indices into ``boxes``, by descending score.
    """
    op = 'nms_bev'
    _check_boxes(op, 'boxes', boxes)
    check_tensor(op, 'scores', scores, ndim=1, dtypes=FLOATS)
    check_same(op, ('boxes', 'scores'), (boxes, scores))
    if scores.shape[0] != boxes.shape[0]:
        raise ValueError(f'{op}: scores has {scores.shape[0]} entries but boxes has {boxes.shape[0]} rows')
    return _nms_op(boxes, scores, float(thresh))
