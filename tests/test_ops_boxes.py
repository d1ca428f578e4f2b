"""points_in_boxes, boxes_iou_bev / boxes_iou3d and nms_bev: every backend vs independent numpy references."""
import math

import numpy as np
import pytest
import torch

import pdmssd.ops as ops

BACKENDS = ops.available_backends()


@pytest.fixture(params=BACKENDS)
def backend(request):
    with ops.use_backend(request.param):
        yield request.param


# ---------------------------------------------------------------- numpy references (float64)
def corners_np(box):
    x, y, _, dx, dy, _, h = box
    c, s = math.cos(h), math.sin(h)
    loc = np.array([[-dx, -dy], [dx, -dy], [dx, dy], [-dx, dy]]) / 2
    return np.stack([x + loc[:, 0] * c - loc[:, 1] * s, y + loc[:, 0] * s + loc[:, 1] * c], 1)


def clip_np(subject, clip):
    """Sutherland-Hodgman: convex polygon `subject` clipped by the CCW convex polygon `clip`."""
    out = list(subject)
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]
        side = lambda p: (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])  # noqa: E731
        inp, out = out, []
        for j in range(len(inp)):
            p, q = inp[j - 1], inp[j]
            sp, sq = side(p), side(q)
            if sq >= 0:
                if sp < 0:
                    out.append(p + (q - p) * (sp / (sp - sq)))
                out.append(q)
            elif sp >= 0:
                out.append(p + (q - p) * (sp / (sp - sq)))
        if not out:
            return np.zeros((0, 2))
    return np.array(out)


def area_np(poly):
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def iou_np(a, b, three_d):
    inter = area_np(clip_np(corners_np(a), corners_np(b)))
    if three_d:
        h = min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2)
        inter *= max(h, 0.0)
        union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    else:
        union = a[3] * a[4] + b[3] * b[4] - inter
    return inter / union if union > 0 else 0.0


def nms_np(boxes, scores, thresh):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        if all(iou_np(boxes[k], boxes[i], False) <= thresh for k in keep):
            keep.append(i)
    return keep


def random_boxes(n, seed, spread=8.0):
    rng = np.random.default_rng(seed)
    b = np.concatenate([rng.uniform(-spread, spread, (n, 2)), rng.uniform(-1, 1, (n, 1)),
                        rng.uniform(0.5, 4.5, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    b[n // 2:n // 2 + 3] = b[:3]                    # exact duplicates
    b[n // 2 + 3, :6] = b[3, :6]
    b[n // 2 + 3, 6] = b[3, 6] + np.pi / 2           # same square-ish box rotated
    return b


# ---------------------------------------------------------------- points_in_boxes
def pib_np(points, boxes):
    out = np.full(len(points), -1)
    for i, p in enumerate(points):
        for m, (x, y, z, dx, dy, dz, h) in enumerate(boxes):
            sx, sy = p[0] - x, p[1] - y
            lx, ly = sx * math.cos(h) + sy * math.sin(h), -sx * math.sin(h) + sy * math.cos(h)
            if abs(p[2] - z) <= dz / 2 and abs(lx) < dx / 2 + 1e-5 and abs(ly) < dy / 2 + 1e-5:
                out[i] = m
                break
    return out


def test_points_in_boxes_random(backend):
    rng = np.random.default_rng(7)
    boxes = torch.as_tensor(np.stack([random_boxes(12, 8, 5), random_boxes(12, 9, 5)]))
    pts = torch.as_tensor(rng.uniform([-8, -8, -3], [8, 8, 3], size=(2, 1500, 3)))
    got = ops.points_in_boxes(pts, boxes)
    assert got.dtype == torch.long and got.shape == (2, 1500)
    for b in range(2):
        assert np.array_equal(got[b].numpy(), pib_np(pts[b].numpy(), boxes[b].numpy()))
    assert (got >= 0).sum() > 100 and (got == -1).sum() > 1000
    f32 = ops.points_in_boxes(pts.float(), boxes.float())
    assert (f32 != got).float().mean() < 1e-3  # float32 differs only at rounding-close boundaries


def test_points_in_boxes_boundaries(backend):
    box = torch.tensor([[[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, 0.0], [1.0, 2.0, 0.5, 8.0, 8.0, 8.0, 0.0]]],
                       dtype=torch.float64)
    pts = torch.tensor([[[1.0, 2.0, 1.0],            # z on the top face: inside (inclusive), box 0
                         [1.0, 2.0, 1.0 + 1e-9],     # just above: only the big box 1
                         [3.0, 2.0, 0.5],            # local x == dx/2: inside (margin 1e-5)
                         [3.0 + 0.9e-5, 2.0, 0.5],   # within the margin
                         [3.0 + 1.1e-5, 2.0, 0.5],   # beyond the margin: box 1
                         [1.0, 3.0 + 1.1e-5, 0.5],   # y beyond margin: box 1
                         [50.0, 50.0, 0.0]]],        # outside both
                       dtype=torch.float64)
    assert ops.points_in_boxes(pts, box).tolist() == [[0, 1, 0, 0, 1, 1, -1]]
    rot = torch.tensor([[[0.0, 0.0, 0.0, 4.0, 1.0, 2.0, math.pi / 2]]], dtype=torch.float64)
    p2 = torch.tensor([[[0.0, 1.9, 0.0], [1.9, 0.0, 0.0]]], dtype=torch.float64)
    assert ops.points_in_boxes(p2, rot).tolist() == [[0, -1]]  # heading turns the long side onto y


def test_points_in_boxes_edge_cases(backend):
    assert ops.points_in_boxes(torch.rand(2, 5, 3), torch.zeros(2, 0, 7)).tolist() == [[-1] * 5] * 2
    assert ops.points_in_boxes(torch.rand(2, 0, 3), torch.rand(2, 3, 7)).shape == (2, 0)
    with pytest.raises(ValueError, match="'boxes'.*last dim 7"):
        ops.points_in_boxes(torch.rand(1, 5, 3), torch.rand(1, 2, 8))
    with pytest.raises(ValueError, match="'points'.*last dim 3"):
        ops.points_in_boxes(torch.rand(1, 5, 4), torch.rand(1, 2, 7))
    with pytest.raises(ValueError, match="batch size of 'boxes'"):
        ops.points_in_boxes(torch.rand(2, 5, 3), torch.rand(1, 2, 7))
    pts = torch.rand(1, 3, 20).transpose(1, 2) * 4  # non-contiguous
    boxes = torch.tensor([[[2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 0.3]]])
    assert np.array_equal(ops.points_in_boxes(pts, boxes)[0].numpy(), pib_np(pts[0].double().numpy(),
                                                                            boxes[0].double().numpy()))


# ---------------------------------------------------------------- IoU
@pytest.mark.parametrize('three_d', [False, True])
def test_iou_random_vs_polygon_clipping(backend, three_d):
    a, b = random_boxes(30, 10), random_boxes(25, 11)
    fn = ops.boxes_iou3d if three_d else ops.boxes_iou_bev
    got = fn(torch.as_tensor(a), torch.as_tensor(b)).numpy()
    ref = np.array([[iou_np(x, y, three_d) for y in b] for x in a])
    assert got.shape == (30, 25)
    assert np.abs(got - ref).max() < 1e-9
    assert (ref > 0.01).sum() > 20  # the scene really has overlaps
    g32 = fn(torch.as_tensor(a, dtype=torch.float32), torch.as_tensor(b, dtype=torch.float32))
    assert g32.dtype == torch.float32 and np.abs(g32.numpy() - ref).max() < 1e-4


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_iou_known_cases(backend, dtype):
    t = lambda rows: torch.tensor(rows, dtype=dtype)  # noqa: E731
    ref = t([[0.3, -1.7, 0.2, 3.9, 1.6, 1.5, 0.61]])
    same = ops.boxes_iou_bev(ref, ref.clone())
    assert same.item() == 1.0 and ops.boxes_iou3d(ref, ref.clone()).item() == 1.0  # exactly
    sq = t([[0, 0, 0, 2, 2, 2, 0.3]])
    rot = t([[0, 0, 0, 2, 2, 2, 0.3 + math.pi / 2]])
    assert abs(ops.boxes_iou_bev(sq, rot).item() - 1.0) < 1e-6
    far = t([[10, 0, 0, 2, 2, 2, 0.0]])
    assert ops.boxes_iou_bev(sq, far).item() == 0.0
    a = t([[0, 0, 0, 2, 2, 2, 0.0]])
    touch = t([[2, 0, 0, 2, 2, 2, 0.0]])         # shares the edge x = 1
    corner = t([[2, 2, 0, 2, 2, 2, 0.0]])        # shares one corner
    assert ops.boxes_iou_bev(a, touch).item() == 0.0 and ops.boxes_iou_bev(a, corner).item() == 0.0
    rt = t([[0, 0, 0, 2, 2, 2, 0.7], [0, 0, 0, 2, 2, 2, 0.7]])
    rt[1, 0], rt[1, 1] = 2 * math.cos(0.7), 2 * math.sin(0.7)  # rotated, touching along an edge
    assert abs(ops.boxes_iou_bev(rt[:1], rt[1:]).item()) < 1e-6
    half = t([[1, 0, 0, 2, 2, 2, 0.0]])          # half overlap: inter 2, union 6
    assert abs(ops.boxes_iou_bev(a, half).item() - 1 / 3) < 1e-6
    up = t([[1, 0, 1, 2, 2, 2, 0.0]])            # and half in z: inter 2, union 16 - 2
    assert abs(ops.boxes_iou3d(a, up).item() - 2 / 14) < 1e-6
    inside = t([[0, 0, 0, 1, 1, 2, 0.4]])        # contained: area ratio
    assert abs(ops.boxes_iou_bev(a, inside).item() - 0.25) < 1e-6
    flat = t([[0, 0, 0, 0, 2, 2, 0.0]])          # zero area
    assert ops.boxes_iou_bev(a, flat).item() == 0.0 and ops.boxes_iou3d(flat, flat).item() == 0.0


def test_iou_backends_identical():
    if 'ext' not in BACKENDS:
        pytest.skip('compiled extension not built')
    for dtype in (torch.float32, torch.float64):
        a = torch.as_tensor(random_boxes(60, 12), dtype=dtype)
        b = torch.as_tensor(random_boxes(50, 13), dtype=dtype)
        for fn in (ops.boxes_iou_bev, ops.boxes_iou3d):
            res = {}
            for be in BACKENDS:
                with ops.use_backend(be):
                    res[be] = fn(a, b)
            assert torch.equal(res['ext'], res['torch']), (fn.__name__, dtype)


def test_iou_edge_cases(backend):
    assert ops.boxes_iou_bev(torch.zeros(0, 7), torch.rand(3, 7)).shape == (0, 3)
    assert ops.boxes_iou3d(torch.rand(3, 7), torch.zeros(0, 7)).shape == (3, 0)
    with pytest.raises(ValueError, match="'boxes_b'.*dtype"):
        ops.boxes_iou_bev(torch.rand(2, 7), torch.rand(2, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match="'boxes_a'.*negative box sizes"):
        ops.boxes_iou_bev(torch.tensor([[0, 0, 0, -1.0, 1, 1, 0]]), torch.rand(2, 7))
    with pytest.raises(ValueError, match="'boxes_a'.*last dim 7"):
        ops.boxes_iou3d(torch.rand(2, 6), torch.rand(2, 7))
    a = torch.as_tensor(random_boxes(8, 14)).t().contiguous().t()  # non-contiguous
    ref = np.array([[iou_np(x, y, False) for y in a.numpy()] for x in a.numpy()])
    assert np.abs(ops.boxes_iou_bev(a, a).numpy() - ref).max() < 1e-9


# ---------------------------------------------------------------- NMS
@pytest.mark.parametrize('thresh', [0.01, 0.1, 0.5, 0.8])
def test_nms_matches_reference(backend, thresh):
    boxes = random_boxes(80, 15, spread=6)
    rng = np.random.default_rng(16)
    scores = np.round(rng.uniform(size=80), 1)  # many exact score ties
    got = ops.nms_bev(torch.as_tensor(boxes), torch.as_tensor(scores), thresh)
    assert got.dtype == torch.long
    assert got.tolist() == nms_np(boxes, scores, thresh)
    g32 = ops.nms_bev(torch.as_tensor(boxes, dtype=torch.float32), torch.as_tensor(scores, dtype=torch.float32),
                      thresh)
    assert g32.tolist() == got.tolist()


def test_nms_known_and_edge_cases(backend):
    boxes = torch.tensor([[0, 0, 0, 2, 2, 2, 0.0], [0.1, 0, 0, 2, 2, 2, 0.0], [5, 5, 0, 1, 1, 1, 0.0],
                          [0, 0, 0, 2, 2, 2, 0.0]])
    scores = torch.tensor([0.5, 0.9, 0.3, 0.9])
    assert ops.nms_bev(boxes, scores, 0.5).tolist() == [1, 2]  # tie 0.9: index 1 before 3; 3 and 0 dropped
    assert ops.nms_bev(boxes, scores, 1.0).tolist() == [1, 3, 0, 2]  # IoU 1.0 is not > 1.0
    assert ops.nms_bev(torch.zeros(0, 7), torch.zeros(0), 0.1).shape == (0,)
    with pytest.raises(ValueError, match='scores has 3 entries'):
        ops.nms_bev(boxes, scores[:3], 0.1)
    with pytest.raises(ValueError, match='NaN'):
        ops.nms_bev(boxes, torch.tensor([0.5, float('nan'), 0.1, 0.2]), 0.1)


def test_nms_backends_identical():
    if 'ext' not in BACKENDS:
        pytest.skip('compiled extension not built')
    boxes = torch.as_tensor(random_boxes(300, 17, spread=15), dtype=torch.float32)
    scores = torch.rand(300, generator=torch.Generator().manual_seed(0))
    res = {}
    for be in BACKENDS:
        with ops.use_backend(be):
            res[be] = ops.nms_bev(boxes, scores, 0.01)
    assert torch.equal(res['ext'], res['torch'])
