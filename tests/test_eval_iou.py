"""Rotated / 3D / image IoU of the KITTI evaluator against independent references and hand cases."""
import math

import numpy as np
from scipy.spatial import ConvexHull

from pdmssd.datasets.kitti.eval import bev_box_iou, box3d_iou, image_box_iou, rotated_intersection


def _corners(b):
    x, z, l, w, r = b
    a = np.array([l, -l, -l, l]) / 2
    c = np.array([w, w, -w, -w]) / 2
    return np.stack([a * math.cos(r) + c * math.sin(r) + x, -a * math.sin(r) + c * math.cos(r) + z], 1)


def _inside(p, poly, eps=1e-9):
    """p inside convex CCW polygon (edges included)."""
    for k in range(4):
        e = poly[(k + 1) % 4] - poly[k]
        q = p - poly[k]
        if e[0] * q[1] - e[1] * q[0] < -eps:
            return False
    return True


def _seg_cross(p1, p2, q1, q2):
    d1, d2 = p2 - p1, q2 - q1
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-12:
        return None
    t = ((q1 - p1)[0] * d2[1] - (q1 - p1)[1] * d2[0]) / den
    u = ((q1 - p1)[0] * d1[1] - (q1 - p1)[1] * d1[0]) / den
    if -1e-12 <= t <= 1 + 1e-12 and -1e-12 <= u <= 1 + 1e-12:
        return p1 + t * d1
    return None


def _reference_inter(a, b):
    """Brute-force polygon intersection: vertices inside the other box + all edge crossings, hull area."""
    ca, cb = _corners(a), _corners(b)
    pts = [p for p in ca if _inside(p, cb)] + [p for p in cb if _inside(p, ca)]
    for i in range(4):
        for j in range(4):
            x = _seg_cross(ca[i], ca[(i + 1) % 4], cb[j], cb[(j + 1) % 4])
            if x is not None:
                pts.append(x)
    if len(pts) < 3:
        return 0.0
    try:
        return ConvexHull(np.array(pts)).volume
    except Exception:  # collinear points: zero area
        return 0.0


def test_random_rotated_boxes_match_brute_force():
    rng = np.random.default_rng(1)
    n = 300
    a = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 5, n),
                  rng.uniform(0.5, 3, n), rng.uniform(-np.pi, np.pi, n)], 1)
    b = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 5, n),
                  rng.uniform(0.5, 3, n), rng.uniform(-np.pi, np.pi, n)], 1)
    inter = np.array([rotated_intersection(a[i:i + 1], b[i:i + 1])[0, 0] for i in range(n)])
    ref = np.array([_reference_inter(a[i], b[i]) for i in range(n)])
    assert np.sum(ref > 0) > 150  # the test really exercises overlaps
    np.testing.assert_allclose(inter, ref, atol=1e-9, rtol=1e-9)
    iou = bev_box_iou(a, b)
    diag = np.diag(iou)
    np.testing.assert_allclose(diag, ref / (a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - ref), atol=1e-9)
    np.testing.assert_allclose(iou, bev_box_iou(b, a).T, atol=1e-12)  # symmetric


def test_identical_boxes_are_exactly_one():
    rng = np.random.default_rng(2)
    n = 200
    b = np.stack([rng.uniform(-50, 50, n), rng.uniform(0, 70, n), rng.uniform(0.3, 12, n),
                  rng.uniform(0.3, 3, n), rng.uniform(-np.pi, np.pi, n)], 1)
    b[:10, 4] = [0, np.pi / 2, -np.pi / 2, np.pi, -np.pi, np.pi / 4, 1e-12, 3 * np.pi / 4, 2.0, -3.0]
    assert np.all(np.diag(bev_box_iou(b, b)) == 1.0)
    b3 = np.concatenate([b[:, :1], rng.uniform(1, 2, (n, 1)), b[:, 1:2], b[:, 2:3],
                         rng.uniform(0.5, 4, (n, 1)), b[:, 3:4], b[:, 4:5]], 1)
    assert np.all(np.diag(box3d_iou(b3, b3)) == 1.0)
    img = np.array([[10.3, 20.7, 110.1, 87.9], [0, 0, 1241, 374]])
    assert np.all(np.diag(image_box_iou(img, img)) == 1.0)


def test_touching_and_collinear_edges():
    a = np.array([[0.0, 0.0, 4.0, 2.0, 0.0]])
    touching = np.array([[4.0, 0.0, 4.0, 2.0, 0.0], [0.0, 2.0, 4.0, 2.0, 0.0], [4.0, 2.0, 4.0, 2.0, 0.0]])
    assert np.all(bev_box_iou(a, touching) == 0.0)
    # shares the whole top/bottom edges (collinear), half overlapping along x: IoU = 4 / (8+8-4)
    half = np.array([[2.0, 0.0, 4.0, 2.0, 0.0]])
    assert abs(bev_box_iou(a, half)[0, 0] - 4 / 12) < 1e-12
    # same rectangle rotated by pi: the same set of points
    assert abs(bev_box_iou(a, np.array([[0.0, 0.0, 4.0, 2.0, np.pi]]))[0, 0] - 1.0) < 1e-12
    # contained with a shared edge
    inner = np.array([[-1.0, 0.0, 2.0, 2.0, 0.0]])
    assert abs(bev_box_iou(a, inner)[0, 0] - 4 / 8) < 1e-12
    # a square rotated 45 degrees inside a big square: area 2 of its own
    big = np.array([[0.0, 0.0, 10.0, 10.0, 0.3]])
    diamond = np.array([[0.0, 0.0, math.sqrt(2), math.sqrt(2), math.pi / 4]])
    assert abs(rotated_intersection(big, diamond)[0, 0] - 2.0) < 1e-12
    # touching images boxes give 0 (no +1 px)
    assert image_box_iou([[0, 0, 10, 10]], [[10, 0, 20, 10]])[0, 0] == 0.0


def test_hand_computed_3d_and_image_iou():
    a = np.array([[0.0, 2.0, 10.0, 4.0, 1.5, 2.0, 0.3]])   # x, y(bottom), z, l, h, w, ry
    up = a.copy()
    up[0, 1] -= 0.75                                        # lifted by h/2: overlap h/2
    assert abs(box3d_iou(a, up)[0, 0] - (0.75 / (3.0 - 0.75))) < 1e-12
    far = a.copy()
    far[0, 1] -= 1.5                                        # lifted by h: touching faces
    assert box3d_iou(a, far)[0, 0] == 0.0
    shifted = a.copy()
    shifted[0, 0] += 2.0 * math.cos(0.3)                    # half the length along the box axis
    shifted[0, 2] -= 2.0 * math.sin(0.3)
    assert abs(box3d_iou(a, shifted)[0, 0] - 1 / 3) < 1e-9
    assert abs(image_box_iou([[0, 0, 10, 10]], [[5, 0, 15, 10]])[0, 0] - 50 / 150) < 1e-12
    # criterion 0 = intersection over the first box's area (DontCare rule)
    assert abs(image_box_iou([[0, 0, 10, 10]], [[5, 0, 100, 100]], 0)[0, 0] - 0.5) < 1e-12
    # DontCare-like boxes (dims -1) never overlap anything
    dc = np.array([[-1000.0, -1000.0, -1000.0, -1.0, -1.0, -1.0, -10.0]])
    assert box3d_iou(dc, dc)[0, 0] == 0.0 and box3d_iou(a, dc)[0, 0] == 0.0


def test_empty_inputs_have_right_shapes():
    assert bev_box_iou(np.zeros((0, 5)), np.zeros((3, 5))).shape == (0, 3)
    assert box3d_iou(np.zeros((2, 7)), np.zeros((0, 7))).shape == (2, 0)
    assert image_box_iou([], np.zeros((1, 4))).shape == (0, 1)
