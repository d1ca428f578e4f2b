"""3D box conversions and geometric tests (numpy; ``limit_period`` and ``boxes3d_to_corners3d`` also take torch).

Conventions (OpenPCDet):
* LiDAR box (N,7): ``x, y, z, dx, dy, dz, heading``; (x,y,z) is the geometric centre, heading is the
  angle from +x to the box length axis, counter-clockwise about +z.
* KITTI camera box (N,7): ``x, y, z, l, h, w, ry``; (x,y,z) is the bottom-face centre in rect
  camera coordinates, ry the yaw about camera +y (down).
"""
import math

import numpy as np
from numba import njit

try:
    import torch
except ImportError:  # pragma: no cover - torch is a hard dependency of the package, numpy paths work without
    torch = None

__all__ = ['limit_period', 'boxes3d_kitti_camera_to_lidar', 'boxes3d_lidar_to_kitti_camera',
           'boxes3d_to_corners3d', 'boxes3d_to_corners3d_kitti_camera', 'boxes3d_kitti_camera_to_imageboxes',
           'points_in_boxes_mask', 'points_in_boxes_owner', 'points_in_boxes_hull_count',
           'mask_boxes_outside_range', 'enlarge_box3d', 'boxes_bev_overlap', 'rotate_points_along_z', 'check_boxes']


def _is_torch(x):
    return torch is not None and isinstance(x, torch.Tensor)


def limit_period(val, offset=0.5, period=2 * math.pi):
    """Wrap angles: ``val - floor(val / period + offset) * period``; offset 0.5 -> [-period/2, period/2)."""
    if _is_torch(val):
        return val - torch.floor(val / period + offset) * period
    val = np.asarray(val)
    return val - np.floor(val / period + offset) * period


def check_boxes(boxes, where='boxes', width=7):
    """Return ``boxes`` as a (N, >=width) float array; ValueError naming ``where`` otherwise."""
    b = np.asarray(boxes)
    if b.size == 0:
        return b.reshape(0, max(width, b.shape[-1] if b.ndim == 2 else width)).astype(np.float32)
    if b.ndim != 2 or b.shape[1] < width:
        raise ValueError(f'{where}: expected boxes of shape (N, {width}), got {b.shape}')
    return b


def boxes3d_kitti_camera_to_lidar(boxes3d_camera, calib):
    """KITTI camera boxes (N,7) ``x y z l h w ry`` (bottom centre, rect) -> LiDAR boxes (N,7).

    centre = rect_to_lidar(x, y, z) + (0, 0, h/2); (dx, dy, dz) = (l, w, h); heading = -(ry + pi/2)
    (not wrapped, as OpenPCDet).
    """
    b = check_boxes(boxes3d_camera, 'boxes3d_kitti_camera_to_lidar')
    dtype = b.dtype if b.dtype in (np.float32, np.float64) else np.float64
    xyz_lidar = calib.rect_to_lidar(b[:, 0:3].astype(np.float64))
    l, h, w, r = b[:, 3:4], b[:, 4:5], b[:, 5:6], b[:, 6:7]
    xyz_lidar[:, 2] += h[:, 0] / 2
    return np.concatenate([xyz_lidar, l, w, h, -(r + np.pi / 2)], axis=1).astype(dtype)


def boxes3d_lidar_to_kitti_camera(boxes3d_lidar, calib):
    """LiDAR boxes (N,7) -> KITTI camera boxes (N,7) ``x y z l h w ry`` (bottom centre, rect), ry = -heading - pi/2."""
    b = check_boxes(boxes3d_lidar, 'boxes3d_lidar_to_kitti_camera')
    dtype = b.dtype if b.dtype in (np.float32, np.float64) else np.float64
    xyz = b[:, 0:3].astype(np.float64).copy()
    dx, dy, dz, r = b[:, 3:4], b[:, 4:5], b[:, 5:6], b[:, 6:7]
    xyz[:, 2] -= dz[:, 0] / 2
    xyz_cam = calib.lidar_to_rect(xyz)
    return np.concatenate([xyz_cam, dx, dz, dy, -r - np.pi / 2], axis=1).astype(dtype)


def rotate_points_along_z(points, angle):
    """Rotate (B,N,3+) points by (B,) angles about +z (counter-clockwise). numpy or torch."""
    if _is_torch(points):
        c, s = torch.cos(angle), torch.sin(angle)
        x, y = points[..., 0], points[..., 1]
        xr = x * c[:, None] - y * s[:, None]
        yr = x * s[:, None] + y * c[:, None]
        return torch.cat([xr[..., None], yr[..., None], points[..., 2:]], dim=-1)
    points = np.asarray(points)
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x, y = points[..., 0], points[..., 1]
    out = points.copy()
    out[..., 0] = x * c - y * s
    out[..., 1] = x * s + y * c
    return out


_CORNER_SIGNS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                          [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=np.float64) / 2


def boxes3d_to_corners3d(boxes3d):
    """LiDAR boxes (N,7+) -> corners (N,8,3), OpenPCDet order: (+,+,-), (+,-,-), (-,-,-), (-,+,-), then +dz.

    numpy or torch (same type out)."""
    if _is_torch(boxes3d):
        signs = torch.as_tensor(_CORNER_SIGNS, dtype=boxes3d.dtype, device=boxes3d.device)
        local = boxes3d[:, None, 3:6] * signs[None]
        corners = rotate_points_along_z(local, boxes3d[:, 6])
        return corners + boxes3d[:, None, 0:3]
    b = check_boxes(boxes3d, 'boxes3d_to_corners3d')
    local = b[:, None, 3:6].astype(np.float64) * _CORNER_SIGNS[None]
    corners = rotate_points_along_z(local, b[:, 6]) + b[:, None, 0:3]
    return corners.astype(b.dtype if b.dtype in (np.float32, np.float64) else np.float64)


def boxes3d_to_corners3d_kitti_camera(boxes3d, bottom_center=True):
    """KITTI camera boxes (N,7) ``x y z l h w ry`` -> corners (N,8,3) in rect coordinates.

    Local x in +-l/2, y in {0, -h} (bottom_center) or +-h/2, z in +-w/2; rotated about camera y by ry.
    """
    b = np.asarray(check_boxes(boxes3d, 'boxes3d_to_corners3d_kitti_camera'), dtype=np.float64)
    l, h, w, ry = b[:, 3:4], b[:, 4:5], b[:, 5:6], b[:, 6]
    xs = l / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    zs = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    if bottom_center:
        ys = -h * np.array([0, 0, 0, 0, 1, 1, 1, 1])
    else:
        ys = h / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    x = xs * c + zs * s
    z = -xs * s + zs * c
    return np.stack([x, ys, z], axis=2) + b[:, None, 0:3]


def boxes3d_kitti_camera_to_imageboxes(boxes3d, calib, image_shape=None):
    """KITTI camera boxes (N,7) -> image_2 boxes (N,4) ``x1 y1 x2 y2``: projected corners' min/max
    (divided by w), clipped to [0, W-1] x [0, H-1] when ``image_shape`` = (H, W) is given."""
    corners = boxes3d_to_corners3d_kitti_camera(boxes3d)
    boxes, _ = calib.corners3d_to_img_boxes(corners)
    if image_shape is not None and len(boxes):
        h, w = int(image_shape[0]), int(image_shape[1])
        boxes[:, 0] = np.clip(boxes[:, 0], 0, w - 1)
        boxes[:, 1] = np.clip(boxes[:, 1], 0, h - 1)
        boxes[:, 2] = np.clip(boxes[:, 2], 0, w - 1)
        boxes[:, 3] = np.clip(boxes[:, 3], 0, h - 1)
    return boxes


def points_in_boxes_mask(points, boxes, margin=0.01):
    """OpenPCDet ``points_in_boxes_cpu`` rule (GT database, removal under sampled boxes).

    A point is in a box iff ``|z - cz| <= dz/2`` and ``|local x| < dx/2 + margin`` and
    ``|local y| < dy/2 + margin`` (1 cm BEV margin by default).
    Args: points (N,3+), boxes (M,7+). Returns bool (M,N).
    """
    return _points_in_boxes(points, boxes, margin, 'points_in_boxes_mask', every=True)[0]


def points_in_boxes_owner(points, boxes, margin=0.01):
    """(N,) int64: the first box of (M,7+) ``boxes`` that holds each of the (N,3+) ``points`` under the
    :func:`points_in_boxes_mask` rule, -1 for a point in none; ``where(mask.any(0), mask.argmax(0), -1)`` without
    the (M, N) mask."""
    return _points_in_boxes(points, boxes, margin, 'points_in_boxes_owner', every=False)[1]


def _points_in_boxes(points, boxes, margin, where, every):
    p = np.asarray(points)
    b = check_boxes(boxes, where)
    mask = np.zeros((len(b), len(p)) if every else (0, 0), dtype=bool)
    owner = np.full(len(p), -1, dtype=np.int64)
    if len(b) == 0 or len(p) == 0:
        return mask, owner
    bb = np.asarray(b[:, :7], dtype=np.float64)
    # per box: centre, half sizes (x, y with the margin), heading's cos / sin, and the half diagonal of an
    # axis-aligned pre-filter that only skips points the exact test would refuse
    prm = np.stack([bb[:, 0], bb[:, 1], bb[:, 2], bb[:, 5] / 2, bb[:, 3] / 2 + margin, bb[:, 4] / 2 + margin,
                    np.cos(bb[:, 6]), np.sin(bb[:, 6]),
                    np.hypot(bb[:, 3] / 2 + margin, bb[:, 4] / 2 + margin) + 1e-6], axis=1)
    _points_in_boxes_kernel(np.ascontiguousarray(p[:, :3], dtype=np.float64), prm, every, mask, owner)
    return mask, owner


@njit(cache=True)
def _points_in_boxes_kernel(xyz, prm, every, mask, owner):
    """For point j (float64 xyz (N, 3)) inside box i (``prm`` rows of _points_in_boxes): owner[j] = the first
    such i and, when ``every``, mask[i, j] = True."""
    for j in range(xyz.shape[0]):
        x, y, z = xyz[j, 0], xyz[j, 1], xyz[j, 2]
        for i in range(prm.shape[0]):
            dx, dy = x - prm[i, 0], y - prm[i, 1]
            if abs(dx) > prm[i, 8] or abs(dy) > prm[i, 8] or abs(z - prm[i, 2]) > prm[i, 3]:
                continue
            lx = dx * prm[i, 6] + dy * prm[i, 7]
            ly = -dx * prm[i, 7] + dy * prm[i, 6]
            if abs(lx) < prm[i, 4] and abs(ly) < prm[i, 5]:
                if owner[j] < 0:
                    owner[j] = i
                if not every:
                    break
                mask[i, j] = True


def points_in_boxes_hull_count(points, boxes):
    """Per-box count of points inside the closed convex hull of the box's 8 corners (OpenPCDet infos
    ``num_points_in_gt``: scipy Delaunay ``find_simplex >= 0``). points (N,3+), boxes (M,7). Returns int32 (M,)."""
    from scipy.spatial import Delaunay
    p = np.asarray(points, dtype=np.float64)[:, :3]
    b = check_boxes(boxes, 'points_in_boxes_hull_count')
    counts = np.zeros(len(b), dtype=np.int32)
    if len(p) == 0:
        return counts
    corners = boxes3d_to_corners3d(np.asarray(b[:, :7], dtype=np.float64))
    for i in range(len(b)):
        # Cheap pre-filter by the corners' axis-aligned bounds; Delaunay only on the survivors.
        lo, hi = corners[i].min(0) - 1e-6, corners[i].max(0) + 1e-6
        cand = p[np.all((p >= lo) & (p <= hi), axis=1)]
        if len(cand) == 0:
            continue
        try:
            hull = Delaunay(corners[i])
        except Exception:   # degenerate (zero-size) box: no volume, no points
            continue
        counts[i] = int((hull.find_simplex(cand) >= 0).sum())
    return counts


def mask_boxes_outside_range(boxes, limit_range, min_num_corners=1, use_center_to_filter=False,
                             use_z=True):
    """Bool (N,) mask of boxes kept by the range filter.

    ``use_center_to_filter``: centre inside the 3-D range (inclusive). Otherwise at least
    ``min_num_corners`` of the 8 corners inside the range (inclusive), in 3-D (``use_z``, IA-SSD /
    OpenPCDet 2020-06..2022-08) or in BEV only.
    """
    b = check_boxes(boxes, 'mask_boxes_outside_range')
    r = np.asarray(limit_range, dtype=np.float64)
    if len(b) == 0:
        return np.zeros(0, dtype=bool)
    if use_center_to_filter:
        c = b[:, 0:3]
        return np.all((c >= r[0:3]) & (c <= r[3:6]), axis=1)
    corners = boxes3d_to_corners3d(np.asarray(b[:, :7], dtype=np.float64))
    dims = 3 if use_z else 2
    inside = np.all((corners[..., :dims] >= r[0:dims]) & (corners[..., :dims] <= r[3:3 + dims]), axis=2)
    return inside.sum(axis=1) >= min_num_corners


def mask_points_in_range(points, point_cloud_range, use_z=False):
    """Bool (N,) mask of the points (N, 3+) inside ``point_cloud_range`` (x_min, y_min, z_min, x_max, y_max, z_max),
    bounds inclusive: x and y, and z too with ``use_z``. numpy arrays or torch tensors (the same comparisons, also
    when traced by ``torch.export``); the range is compared in its own dtype."""
    r = point_cloud_range
    keep = (points[:, 0] >= r[0]) & (points[:, 0] <= r[3]) & (points[:, 1] >= r[1]) & (points[:, 1] <= r[4])
    if use_z:
        keep = keep & (points[:, 2] >= r[2]) & (points[:, 2] <= r[5])
    return keep


def enlarge_box3d(boxes3d, extra_width=(0, 0, 0)):
    """Add ``extra_width`` (3,) to dx, dy, dz (centre kept). (N,7+) -> copy."""
    b = np.array(check_boxes(boxes3d, 'enlarge_box3d'), copy=True)
    b[:, 3:6] += np.asarray(extra_width, dtype=b.dtype)[None, :]
    return b


def boxes_bev_overlap(boxes_a, boxes_b, eps=1e-9):
    """Bool (N,M): the rotated BEV rectangles of two LiDAR box sets overlap with positive area.

    Exact separating-axis test on the 4 edge normals of both rectangles; rectangles that only touch
    (shared edge/corner, overlap area 0) do not overlap. Equivalent to ``rotated BEV IoU > 0``, the
    collision rule of OpenPCDet's GT sampler, without computing the IoU.
    """
    a = check_boxes(boxes_a, 'boxes_bev_overlap(a)')
    b = check_boxes(boxes_b, 'boxes_bev_overlap(b)')
    overlap = np.zeros((len(a), len(b)), dtype=bool)
    if len(a) == 0 or len(b) == 0:
        return overlap
    a64, b64 = np.asarray(a[:, :7], np.float64), np.asarray(b[:, :7], np.float64)
    # the headings' cos / sin from numpy, as boxes3d_to_corners3d takes them, so the corners are the same
    _bev_overlap_kernel(a64, b64, np.cos(a64[:, 6]), np.sin(a64[:, 6]), np.cos(b64[:, 6]), np.sin(b64[:, 6]),
                        eps, overlap)
    return overlap


@njit(cache=True)
def _bev_corners(box, c, s):
    """(4, 2) bottom-face BEV corners of a LiDAR box, computed as :func:`boxes3d_to_corners3d` computes them."""
    out = np.empty((4, 2))
    for k, (sx, sy) in enumerate(((0.5, 0.5), (0.5, -0.5), (-0.5, -0.5), (-0.5, 0.5))):
        lx, ly = box[3] * sx, box[4] * sy
        out[k, 0] = (lx * c - ly * s) + box[0]
        out[k, 1] = (lx * s + ly * c) + box[1]
    return out


@njit(cache=True)
def _bev_overlap_kernel(a, b, ca, sa, cb, sb, eps, overlap):
    """Sets overlap[i, j] where rectangles a[i] and b[j] overlap (separating-axis test on the 4 edge normals)."""
    ra = np.hypot(a[:, 3], a[:, 4]) / 2
    rb = np.hypot(b[:, 3], b[:, 4]) / 2
    corners_b = [_bev_corners(b[j], cb[j], sb[j]) for j in range(len(b))]
    for i in range(len(a)):
        pa_c = _bev_corners(a[i], ca[i], sa[i])
        for j in range(len(b)):
            # rectangles whose circumscribed circles are apart cannot overlap (NaN stays a candidate)
            if np.hypot(a[i, 0] - b[j, 0], a[i, 1] - b[j, 1]) > ra[i] + rb[j] + 1e-6:
                continue
            pb_c = corners_b[j]
            separated = False
            for ax0, ax1 in ((ca[i], sa[i]), (-sa[i], ca[i]), (cb[j], sb[j]), (-sb[j], cb[j])):
                amin, amax, bmin, bmax, nan = np.inf, -np.inf, np.inf, -np.inf, False
                for k in range(4):
                    pa = pa_c[k, 0] * ax0 + pa_c[k, 1] * ax1
                    pb = pb_c[k, 0] * ax0 + pb_c[k, 1] * ax1
                    nan = nan or np.isnan(pa) or np.isnan(pb)
                    amin, amax = min(amin, pa), max(amax, pa)
                    bmin, bmax = min(bmin, pb), max(bmax, pb)
                # an axis with a NaN projection separates nothing: a NaN box overlaps every box near it
                if not nan and (amax <= bmin + eps or bmax <= amin + eps):
                    separated = True
                    break
            overlap[i, j] = not separated
