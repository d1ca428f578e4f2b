"""Overlaps used by the KITTI evaluator, on the CPU (numpy + numba ``@njit``; never numba.cuda).

* :func:`image_box_iou`: axis-aligned 2D IoU of image boxes, no +1 px (official ``image_box_overlap``).
* :func:`bev_box_iou`: rotated-rectangle IoU in the camera ground plane (x, z).
* :func:`box3d_iou`: camera-frame 3D IoU (BEV intersection times vertical overlap in camera y).

The rotated intersection clips one rectangle against the other (Sutherland-Hodgman, float64).
Points on an edge count as inside, so touching and collinear edges give a degenerate polygon
of area 0 instead of a failure, and two exactly identical boxes are detected up front so that
their IoU is exactly 1.0 (the official float32 CUDA kernel can return ~0 there).
"""
import math

import numpy as np
from numba import njit

__all__ = ['image_box_iou', 'bev_box_iou', 'box3d_iou', 'rotated_intersection',
           'camera_boxes_bev', 'camera_boxes_3d']


@njit(cache=True)
def _rect_corners(cx, cz, l, w, ry, out):
    """Corners (4,2) of a camera BEV rectangle, counter-clockwise in (x, z).

    Local (a, b) = (+-l/2, +-w/2) maps to x = a cos ry + b sin ry, z = -a sin ry + b cos ry,
    a proper rotation, so the local CCW order stays CCW.
    """
    c = math.cos(ry)
    s = math.sin(ry)
    la = (0.5 * l, -0.5 * l, -0.5 * l, 0.5 * l)
    lb = (0.5 * w, 0.5 * w, -0.5 * w, -0.5 * w)
    for k in range(4):
        out[k, 0] = la[k] * c + lb[k] * s + cx
        out[k, 1] = -la[k] * s + lb[k] * c + cz


@njit(cache=True)
def _clip_area(subj, clip, buf_a, buf_b):
    """Area of convex polygon ``subj`` (4,2) clipped by convex CCW polygon ``clip`` (4,2)."""
    n = 4
    for k in range(4):
        buf_a[k, 0] = subj[k, 0]
        buf_a[k, 1] = subj[k, 1]
    src = buf_a
    dst = buf_b
    for e in range(4):
        if n == 0:
            return 0.0
        x0 = clip[e, 0]
        z0 = clip[e, 1]
        ex = clip[(e + 1) % 4, 0] - x0
        ez = clip[(e + 1) % 4, 1] - z0
        m = 0
        for k in range(n):
            if m > dst.shape[0] - 2:
                break  # cannot happen for convex input; guards the buffer against rounding noise
            px = src[k, 0]
            pz = src[k, 1]
            qx = src[(k + 1) % n, 0]
            qz = src[(k + 1) % n, 1]
            dp = ex * (pz - z0) - ez * (px - x0)  # >= 0: left of (on) the edge = inside
            dq = ex * (qz - z0) - ez * (qx - x0)
            if dp >= 0.0:
                dst[m, 0] = px
                dst[m, 1] = pz
                m += 1
                if dq < 0.0:
                    t = dp / (dp - dq)
                    dst[m, 0] = px + t * (qx - px)
                    dst[m, 1] = pz + t * (qz - pz)
                    m += 1
            elif dq >= 0.0:
                t = dp / (dp - dq)
                dst[m, 0] = px + t * (qx - px)
                dst[m, 1] = pz + t * (qz - pz)
                m += 1
        n = m
        tmp = src
        src = dst
        dst = tmp
    if n < 3:
        return 0.0
    area = 0.0
    for k in range(n):
        area += src[k, 0] * src[(k + 1) % n, 1] - src[(k + 1) % n, 0] * src[k, 1]
    return max(0.5 * area, 0.0)


@njit(cache=True)
def _rot_inter(a, b, ca, cb, buf_a, buf_b):
    """Intersection area of rotated rectangles a, b = (x, z, l, w, ry)."""
    if a[2] <= 0.0 or a[3] <= 0.0 or b[2] <= 0.0 or b[3] <= 0.0:
        return 0.0  # DontCare rows carry dims -1: no area, no overlap
    if a[0] == b[0] and a[1] == b[1] and a[2] == b[2] and a[3] == b[3] and a[4] == b[4]:
        return a[2] * a[3]  # identical: exact, so IoU is exactly 1
    # cheap reject: centres farther apart than the sum of half diagonals
    dx = a[0] - b[0]
    dz = a[1] - b[1]
    ra = 0.5 * math.sqrt(a[2] * a[2] + a[3] * a[3])
    rb = 0.5 * math.sqrt(b[2] * b[2] + b[3] * b[3])
    if dx * dx + dz * dz > (ra + rb) * (ra + rb):
        return 0.0
    _rect_corners(a[0], a[1], a[2], a[3], a[4], ca)
    _rect_corners(b[0], b[1], b[2], b[3], b[4], cb)
    inter = _clip_area(ca, cb, buf_a, buf_b)
    return min(inter, a[2] * a[3], b[2] * b[3])


@njit(cache=True)
def _work_buffers():
    """Corner arrays of the two rectangles and the two clipping buffers of :func:`_rot_inter`.

    Clipping adds at most one vertex per edge (4 -> 8); 32 leaves room for rounding noise.
    """
    return np.empty((4, 2)), np.empty((4, 2)), np.empty((32, 2)), np.empty((32, 2))


@njit(cache=True)
def _rot_inter_matrix(boxes, qboxes):
    n = boxes.shape[0]
    k = qboxes.shape[0]
    out = np.zeros((n, k), dtype=np.float64)
    ca, cb, buf_a, buf_b = _work_buffers()
    for i in range(n):
        for j in range(k):
            out[i, j] = _rot_inter(boxes[i], qboxes[j], ca, cb, buf_a, buf_b)
    return out


@njit(cache=True)
def _bev_iou_matrix(boxes, qboxes):
    inter = _rot_inter_matrix(boxes, qboxes)
    for i in range(boxes.shape[0]):
        for j in range(qboxes.shape[0]):
            if inter[i, j] > 0.0:
                union = boxes[i, 2] * boxes[i, 3] + qboxes[j, 2] * qboxes[j, 3] - inter[i, j]
                inter[i, j] = min(inter[i, j] / union, 1.0)
    return inter


@njit(cache=True)
def _iou3d_matrix(boxes, qboxes):
    """boxes (N,7) camera: x, y(bottom), z, l, h, w, ry."""
    n = boxes.shape[0]
    k = qboxes.shape[0]
    out = np.zeros((n, k), dtype=np.float64)
    ca, cb, buf_a, buf_b = _work_buffers()
    a = np.empty(5)
    b = np.empty(5)
    for i in range(n):
        a[0] = boxes[i, 0]; a[1] = boxes[i, 2]; a[2] = boxes[i, 3]; a[3] = boxes[i, 5]; a[4] = boxes[i, 6]
        for j in range(k):
            same = True
            for c in range(7):
                if boxes[i, c] != qboxes[j, c]:
                    same = False
                    break
            if same and boxes[i, 3] > 0.0 and boxes[i, 4] > 0.0 and boxes[i, 5] > 0.0:
                out[i, j] = 1.0
                continue
            # +y points down and y is the bottom face, so the box spans [y - h, y]
            iw = min(boxes[i, 1], qboxes[j, 1]) - max(boxes[i, 1] - boxes[i, 4], qboxes[j, 1] - qboxes[j, 4])
            if iw <= 0.0:
                continue
            b[0] = qboxes[j, 0]; b[1] = qboxes[j, 2]; b[2] = qboxes[j, 3]; b[3] = qboxes[j, 5]; b[4] = qboxes[j, 6]
            inter = _rot_inter(a, b, ca, cb, buf_a, buf_b)
            if inter <= 0.0:
                continue
            inc = iw * inter
            vol1 = boxes[i, 3] * boxes[i, 4] * boxes[i, 5]
            vol2 = qboxes[j, 3] * qboxes[j, 4] * qboxes[j, 5]
            out[i, j] = min(inc / (vol1 + vol2 - inc), 1.0)
    return out


@njit(cache=True)
def _image_iou_matrix(boxes, qboxes, criterion):
    n = boxes.shape[0]
    k = qboxes.shape[0]
    out = np.zeros((n, k), dtype=np.float64)
    for j in range(k):
        qarea = (qboxes[j, 2] - qboxes[j, 0]) * (qboxes[j, 3] - qboxes[j, 1])
        for i in range(n):
            iw = min(boxes[i, 2], qboxes[j, 2]) - max(boxes[i, 0], qboxes[j, 0])
            if iw <= 0.0:
                continue
            ih = min(boxes[i, 3], qboxes[j, 3]) - max(boxes[i, 1], qboxes[j, 1])
            if ih <= 0.0:
                continue
            area = (boxes[i, 2] - boxes[i, 0]) * (boxes[i, 3] - boxes[i, 1])
            if criterion == -1:
                ua = area + qarea - iw * ih
            elif criterion == 0:
                ua = area
            else:
                ua = qarea
            if ua > 0.0:
                out[i, j] = iw * ih / ua
    return out


def _as2d(x, width, what):
    arr = np.ascontiguousarray(np.asarray(x, dtype=np.float64))
    if arr.size == 0:
        return arr.reshape(0, width)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f'{what}: expected shape (N, {width}), got {arr.shape}')
    return arr


def image_box_iou(boxes, qboxes, criterion=-1):
    """2D IoU of image boxes x1, y1, x2, y2: (N,4), (K,4) -> (N,K) float64.

    criterion -1: IoU; 0: intersection / area of ``boxes``; 1: intersection / area of ``qboxes``.
    Zero unless the intersection has width > 0 and height > 0.
    """
    return _image_iou_matrix(_as2d(boxes, 4, 'image_box_iou'), _as2d(qboxes, 4, 'image_box_iou'),
                             int(criterion))


def rotated_intersection(boxes, qboxes):
    """Intersection areas of BEV rectangles (x, z, l, w, ry): (N,5), (K,5) -> (N,K)."""
    return _rot_inter_matrix(_as2d(boxes, 5, 'rotated_intersection'), _as2d(qboxes, 5, 'rotated_intersection'))


def bev_box_iou(boxes, qboxes):
    """Rotated BEV IoU of (x, z, l, w, ry) rectangles: (N,5), (K,5) -> (N,K) float64."""
    return _bev_iou_matrix(_as2d(boxes, 5, 'bev_box_iou'), _as2d(qboxes, 5, 'bev_box_iou'))


def box3d_iou(boxes, qboxes):
    """3D IoU of camera boxes (x, y_bottom, z, l, h, w, ry): (N,7), (K,7) -> (N,K) float64."""
    return _iou3d_matrix(_as2d(boxes, 7, 'box3d_iou'), _as2d(qboxes, 7, 'box3d_iou'))


def camera_boxes_bev(annos):
    """annos -> (K,5) x, z, l, w, ry (dimensions are stored l, h, w)."""
    loc = np.asarray(annos['location'], np.float64).reshape(-1, 3)
    dims = np.asarray(annos['dimensions'], np.float64).reshape(-1, 3)
    ry = np.asarray(annos['rotation_y'], np.float64).reshape(-1, 1)
    return np.concatenate([loc[:, [0, 2]], dims[:, [0, 2]], ry], axis=1)


def camera_boxes_3d(annos):
    """annos -> (K,7) x, y, z, l, h, w, ry."""
    loc = np.asarray(annos['location'], np.float64).reshape(-1, 3)
    dims = np.asarray(annos['dimensions'], np.float64).reshape(-1, 3)
    ry = np.asarray(annos['rotation_y'], np.float64).reshape(-1, 1)
    return np.concatenate([loc, dims, ry], axis=1)
