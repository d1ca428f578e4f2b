"""pdmssd.ops as torch.library custom ops: ``torch.library.opcheck`` on every op and backend (schema, fake kernel,
autograd registration, AOT dispatch with dynamic shapes), no graph break at the public functions under
``torch.compile(fullgraph=True)``, the value checks still raising inside compiled code, ``torch.export``, and no
graph break at our ops in the CPU-sized models' forward (``torch._dynamo.explain``, slow)."""
import copy
import os
import sys
from collections import Counter

import numpy as np
import pytest
import torch

import pdmssd.ops as ops
from conftest import REPO_ROOT

BACKENDS = ops.available_backends()
P = torch.ops.pdmssd
OPS_DIR = os.path.join('pdmssd', 'ops') + os.sep


@pytest.fixture(params=BACKENDS)
def backend(request):
    with ops.use_backend(request.param):
        yield request.param


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def cloud(batch, n, seed, dtype=torch.float32):
    """(batch, n, 3) KITTI-like frame: a ground plane plus clustered objects (dense balls, duplicate distances)."""
    rng = np.random.default_rng(seed)
    ground = rng.uniform([0, -40, -1.75], [70.4, 40, -1.6], (batch, n - n // 2, 3))
    centres = rng.uniform([3, -30, -1.0], [65, 30, -0.6], (batch, 8, 1, 3))
    objs = (centres + rng.normal(scale=0.6, size=(batch, 8, n // 2 // 8 + 1, 3))).reshape(batch, -1, 3)
    return torch.from_numpy(np.concatenate([ground, objs[:, :n // 2]], 1)).to(dtype)


def boxes(n, seed, spread=8.0, dtype=torch.float32):
    """(n, 7) LiDAR boxes, close enough to overlap: rotated IoU and NMS have real work to do."""
    rng = np.random.default_rng(seed)
    b = np.concatenate([rng.uniform([0, -spread, -1.5], [spread, spread, -0.5], (n, 3)),
                        rng.uniform([0.6, 0.5, 1.4], [4.5, 1.9, 1.8], (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    return torch.from_numpy(b).to(dtype)


def cases():
    """(id, op, args) with a couple of realistic inputs per op and the empty / edge inputs each op allows."""
    xyz, xyz64 = cloud(2, 600, 0), cloud(1, 400, 1, torch.float64)
    centres = xyz[:, :128].contiguous()
    idx = ops.ball_query(1.6, 16, xyz, centres)
    fps_idx = ops.furthest_point_sample(xyz, 128)
    feats = torch.rand(2, 8, 600, generator=torch.Generator().manual_seed(2), requires_grad=True)
    feats64 = torch.rand(1, 5, 400, generator=torch.Generator().manual_seed(3), dtype=torch.float64,
                         requires_grad=True)
    scores = torch.sigmoid(torch.randn(2, 600, generator=torch.Generator().manual_seed(4)) * 20)  # ties at 1.0
    b, b64 = boxes(40, 5), boxes(12, 6, dtype=torch.float64)
    gt = torch.stack([boxes(6, 7, spread=30), boxes(6, 8, spread=30)])
    gt[..., :3] += xyz[:, :6]                                  # boxes around real points
    s = torch.rand(40, generator=torch.Generator().manual_seed(9)).round(decimals=1)  # score ties
    empty_idx = torch.zeros(2, 0, dtype=torch.long)
    pp = torch.randn(600, 12, generator=torch.Generator().manual_seed(10))       # group_first_layer: frame 0
    w_xyz = torch.randn(12, 3, generator=torch.Generator().manual_seed(11))
    flat = idx[0].reshape(-1)
    _, count = ops.ball_query(1.6, 16, xyz, centres, return_count=True)
    layers = [torch.randn(20, 12, generator=torch.Generator().manual_seed(12)),
              torch.randn(24, 20, generator=torch.Generator().manual_seed(13))]
    biases = [torch.randn(20, generator=torch.Generator().manual_seed(14)), torch.zeros(24)]
    mlp_args = (pp, xyz[0], centres[0], idx[0], count[0], w_xyz, torch.rand(12), layers, biases)
    return [
        ('fps', P.furthest_point_sample, (xyz, 128)),
        ('fps_float64_more_than_n', P.furthest_point_sample, (xyz64[:, :30], 50)),
        ('fps_empty_batch', P.furthest_point_sample, (torch.zeros(0, 10, 3), 5)),
        ('fps_zero', P.furthest_point_sample, (xyz, 0)),
        ('topk', P.topk_indices, (scores, 100)),
        ('topk_more_than_n', P.topk_indices, (scores[:, :7].double(), 9)),
        ('topk_zero', P.topk_indices, (scores, 0)),
        ('ball_query', P.ball_query, (1.6, 16, xyz, centres)),
        ('ball_query_float64', P.ball_query, (0.8, 8, xyz64, xyz64[:, ::7])),
        ('ball_query_no_points', P.ball_query, (0.5, 4, torch.zeros(2, 0, 3), centres)),
        ('ball_query_no_centres', P.ball_query, (0.5, 4, xyz, torch.zeros(2, 0, 3))),
        ('grouping', P.grouping_operation, (feats, idx)),
        ('grouping_float64', P.grouping_operation, (feats64, ops.ball_query(0.8, 8, xyz64, xyz64[:, ::7]))),
        ('grouping_empty', P.grouping_operation, (feats, torch.zeros(2, 0, 16, dtype=torch.long))),
        ('gather', P.gather_operation, (feats, fps_idx)),
        ('gather_float64', P.gather_operation, (feats64, ops.furthest_point_sample(xyz64, 64))),
        ('gather_empty', P.gather_operation, (feats, empty_idx)),
        ('gather_backward', P.gather_backward, (torch.rand(2, 8, 128), fps_idx, 600)),
        ('gather_backward_empty', P.gather_backward, (torch.rand(2, 8, 0), empty_idx, 600)),
        ('group_first_layer', P.group_first_layer, (pp, xyz[0], centres[0], flat, torch.zeros(0, dtype=torch.long),
                                                    16, w_xyz, True)),
        ('group_first_layer_compact', P.group_first_layer, (pp.double(), xyz[0].double(), centres[0].double(),
                                                            flat[::3], torch.arange(len(flat))[::3] // 16, 0,
                                                            w_xyz.double(), False)),
        ('group_first_layer_empty', P.group_first_layer, (pp, xyz[0], centres[0], flat[:0],
                                                          torch.zeros(0, dtype=torch.long), 0, w_xyz, True)),
        ('group_mlp_max', P.group_mlp_max, mlp_args),
        ('group_mlp_max_float64', P.group_mlp_max, tuple(t.double() if isinstance(t, torch.Tensor) and
                                                         t.is_floating_point() else t for t in mlp_args[:7]) +
         ([t.double() for t in layers], [t.double() for t in biases])),
        ('group_mlp_max_no_centres', P.group_mlp_max, (pp, xyz[0], centres[0, :0], idx[0, :0], count[0, :0],
                                                       *mlp_args[5:])),
        ('points_in_boxes', P.points_in_boxes, (xyz, gt)),
        ('points_in_boxes_float64', P.points_in_boxes, (xyz64, gt[:1].double())),
        ('points_in_boxes_no_boxes', P.points_in_boxes, (xyz, torch.zeros(2, 0, 7))),
        ('iou_bev', P.boxes_iou_bev, (b, b[:7])),
        ('iou_bev_empty', P.boxes_iou_bev, (torch.zeros(0, 7), b)),
        ('iou3d', P.boxes_iou3d, (b64, b64)),
        ('iou3d_empty', P.boxes_iou3d, (b, torch.zeros(0, 7))),
        ('nms', P.nms_bev, (b, s, 0.1)),
        ('nms_float64', P.nms_bev, (b64, b64[:, 0].sin(), 0.01)),
        ('nms_one', P.nms_bev, (b[:1], s[:1], 0.1)),
        ('nms_empty', P.nms_bev, (torch.zeros(0, 7), torch.zeros(0), 0.1)),
    ]


CASE_IDS = [c[0] for c in cases()]


def test_every_public_op_is_registered():
    """Each public function of pdmssd.ops runs through an op of the pdmssd namespace (grouping/gather share the
    backward op pdmssd::gather_backward)."""
    names = {'furthest_point_sample', 'topk_indices', 'ball_query', 'grouping_operation', 'gather_operation',
             'gather_backward', 'group_first_layer', 'group_mlp_max', 'points_in_boxes', 'boxes_iou_bev', 'boxes_iou3d',
             'nms_bev'}
    for name in names:
        assert isinstance(getattr(P, name).default, torch._ops.OpOverload), name
    assert {str(c[1]).split('.')[1] for c in cases()} == names
    for public in ops.__all__:
        if public not in ('BACKEND', 'available_backends', 'set_backend', 'use_backend', 'group_mlp_max_fast'):
            assert public in names, public


@pytest.mark.parametrize('case', CASE_IDS)
def test_opcheck(backend, case):
    """Schema, fake kernel (shapes, dtypes, strides; NMS through a dynamic size), autograd registration and AOT
    dispatch with dynamic shapes, each against the real kernel of the backend."""
    _, op, args = next(c for c in cases() if c[0] == case)
    torch.library.opcheck(op, args)


def test_custom_ops_give_the_public_answers(backend):
    """The ops as the public functions call them: same tensors as the functions (the wrappers only check)."""
    xyz = cloud(2, 600, 0)
    centres = xyz[:, :128].contiguous()
    idx, cnt = ops.ball_query(1.6, 16, xyz, centres, return_count=True)
    for got, want in zip(P.ball_query(1.6, 16, xyz, centres), (idx, cnt)):
        assert torch.equal(got, want)
    assert torch.equal(P.furthest_point_sample(xyz, 128), ops.furthest_point_sample(xyz, 128))
    b = boxes(40, 5)
    s = torch.rand(40, generator=torch.Generator().manual_seed(9))
    assert torch.equal(P.nms_bev(b, s, 0.1), ops.nms_bev(b, s, 0.1))


# ------------------------------------------------------------------------------------------------ torch.compile
def _one_scale(xyz, centres, feats):
    """Frame 0's ball query and one grouped scale of 8 -> 6 channels on it, as an SA layer runs it."""
    idx, count = ops.ball_query(1.6, 16, xyz[:1], centres[:1], return_count=True)
    f = feats[0]
    return ops.group_mlp_max(f.t().contiguous(), xyz[0], centres[0], idx[0], count[0], f[:, :3].contiguous(),
                             f[:, 0], [f[:6, :8].contiguous()], [f[:6, 9]])


def compiled_calls():
    """(id, function of the public API, args): every public op, as the models call it."""
    xyz = cloud(2, 600, 0)
    centres = xyz[:, :128].contiguous()
    feats = torch.rand(2, 8, 600, generator=torch.Generator().manual_seed(2))
    gt = torch.stack([boxes(6, 7, spread=30), boxes(6, 8, spread=30)])
    gt[..., :3] += xyz[:, :6]
    b = boxes(40, 5)
    s = torch.rand(40, generator=torch.Generator().manual_seed(9))
    return [
        ('fps', lambda x: ops.furthest_point_sample(x, 128), (xyz,)),
        ('topk', lambda x: ops.topk_indices(x[..., 0], 64), (xyz,)),
        ('ball_query', lambda x, c: ops.ball_query(1.6, 16, x, c, return_count=True), (xyz, centres)),
        ('grouping', lambda f, x, c: ops.grouping_operation(f, ops.ball_query(1.6, 16, x, c)), (feats, xyz, centres)),
        ('gather', lambda f, x: ops.gather_operation(f, ops.furthest_point_sample(x, 128)), (feats, xyz)),
        ('points_in_boxes', ops.points_in_boxes, (xyz, gt)),
        ('iou_bev', ops.boxes_iou_bev, (b, b[:7])),
        ('iou3d', ops.boxes_iou3d, (b, b[:7])),
        ('nms', lambda bb, ss: ops.nms_bev(bb, ss, 0.1), (b, s)),
        ('group_mlp_max', _one_scale, (xyz, centres, feats)),
    ]


@pytest.mark.parametrize('case', [c[0] for c in compiled_calls()])
def test_compiled_without_graph_break(backend, case):
    """fullgraph=True fails on any graph break: the public functions, checks included, trace into one graph
    (NMS, whose output size depends on the data, needs capture_dynamic_output_shape_ops)."""
    _, fn, args = next(c for c in compiled_calls() if c[0] == case)
    with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True):
        got = torch.compile(fn, fullgraph=True, backend='eager')(*args)
    want = fn(*args)
    for g, w in zip(*[(x,) if isinstance(x, torch.Tensor) else x for x in (got, want)]):
        assert torch.equal(g, w)


def test_compiled_gradient_is_the_eager_one(backend):
    """The registered autograd formula traced by AOTAutograd (pdmssd::gather_backward in the backward graph)."""
    xyz = cloud(2, 600, 0)
    nb = ops.ball_query(1.6, 16, xyz, xyz[:, :128].contiguous())
    w = torch.rand(2, 8, 128, 16, generator=torch.Generator().manual_seed(1))

    def loss(f):
        return (ops.grouping_operation(f, nb) * w).sum() + ops.gather_operation(f, nb[..., 0]).sum()

    grads = []
    for fn in (loss, torch.compile(loss, fullgraph=True, backend='aot_eager')):
        f = torch.rand(2, 8, 600, generator=torch.Generator().manual_seed(2), requires_grad=True)
        fn(f).backward()
        grads.append(f.grad)
    assert torch.equal(grads[0], grads[1])
    assert grads[0].abs().sum() > 0


def test_value_checks_raise_in_compiled_code(backend):
    """NaN coordinates, NaN scores and out-of-range indices are checked inside the ops, on the real data, so
    they raise the same ValueError when the op runs in a compiled graph."""
    bad = cloud(1, 100, 0)
    bad[0, 7, 2] = float('nan')
    fps = torch.compile(lambda x: ops.furthest_point_sample(x, 16), fullgraph=True, backend='eager')
    with pytest.raises(ValueError, match="furthest_point_sample: argument 'xyz' contains NaN"):
        fps(bad)
    gather = torch.compile(ops.gather_operation, fullgraph=True, backend='eager')
    with pytest.raises(ValueError, match=r"gather_operation: argument 'idx' holds indices in \[0, 100\]"):
        gather(torch.rand(1, 4, 100), torch.tensor([[0, 100]]))
    topk = torch.compile(lambda s: ops.topk_indices(s, 2), fullgraph=True, backend='eager')
    with pytest.raises(ValueError, match="topk_indices: argument 'scores' contains NaN"):
        topk(torch.tensor([[0.5, float('nan'), 0.1]]))


class _Pipeline(torch.nn.Module):
    """A point-based detector's op sequence: sample, gather, group, assign, suppress."""

    def forward(self, xyz, feats, gt, b, s):
        idx = ops.furthest_point_sample(xyz, 64)
        centres = ops.gather_operation(xyz.transpose(1, 2).contiguous(), idx).transpose(1, 2).contiguous()
        nb = ops.ball_query(2.0, 8, xyz, centres)
        grouped = ops.grouping_operation(feats, nb)
        inside = ops.points_in_boxes(centres, gt)
        top = ops.topk_indices(grouped.amax(dim=(1, 3)), 16)
        keep = ops.nms_bev(b, s, 0.1)
        return grouped, inside, top, keep, ops.boxes_iou3d(b[keep], b)


def test_export_keeps_the_ops_with_a_dynamic_number_of_points():
    xyz, feats = cloud(1, 300, 0), torch.rand(1, 4, 300, generator=torch.Generator().manual_seed(1))
    gt = boxes(5, 7, spread=30)[None]
    gt[..., :3] += xyz[:, :5]
    b, s = boxes(30, 5), torch.rand(30, generator=torch.Generator().manual_seed(9))
    n = torch.export.Dim('n', min=65, max=100000)
    ep = torch.export.export(_Pipeline(), (xyz, feats, gt, b, s),
                             dynamic_shapes=({1: n}, {2: n}, None, None, None))
    targets = Counter(str(node.target) for node in ep.graph.nodes if node.op == 'call_function')
    for name in ('furthest_point_sample', 'gather_operation', 'ball_query', 'grouping_operation',
                 'points_in_boxes', 'topk_indices', 'nms_bev', 'boxes_iou3d'):
        assert targets[f'pdmssd.{name}.default'] == 1, (name, targets)
    for n_pts, seed in ((300, 0), (517, 3)):  # the exported program runs at another size too
        xyz, feats = cloud(1, n_pts, seed), torch.rand(1, 4, n_pts, generator=torch.Generator().manual_seed(seed))
        for got, want in zip(ep.module()(xyz, feats, gt, b, s), _Pipeline()(xyz, feats, gt, b, s)):
            assert torch.equal(got, want)


# ------------------------------------------------------------------------------------------------ models
def ops_breaks(explained):
    """Graph breaks caused by pdmssd.ops: a frame in pdmssd/ops on the break's stack, or an op of ours named in
    its reason (e.g. a dynamic-shape op)."""
    out = []
    for br in explained.break_reasons:
        stack = [f'{fr.filename}:{fr.lineno}' for fr in br.user_stack]
        if any(OPS_DIR in s for s in stack) or 'pdmssd.' in br.reason.split('\n')[0]:
            out.append((br.reason.split('\n')[0], stack[-3:]))
    return out


# train: the default rows layout gathers neighbours with index_select; channels first groups with our op
EXPECTED = {'train': {'furthest_point_sample', 'topk_indices', 'ball_query', 'gather_operation', 'points_in_boxes'},
            'train_channels_first': {'furthest_point_sample', 'topk_indices', 'ball_query', 'grouping_operation',
                                     'gather_operation', 'points_in_boxes'},
            'eval': {'furthest_point_sample', 'topk_indices', 'ball_query', 'gather_operation', 'nms_bev',
                     'boxes_iou3d'}}


@pytest.mark.slow
# PDM-SSD(J) runs every op of IA-SSD's backbone and head and the neck's besides; the channels-first layout is IA-SSD's
@pytest.mark.parametrize('name, mode', [('ia_ssd_cpu', 'train_channels_first'), ('pdm_ssd_cpu', 'train'),
                                        ('pdm_ssd_cpu', 'eval')])
def test_model_forward_has_no_graph_break_at_our_ops(name, mode):
    """The whole forward of the CPU-sized configs (train: with targets and losses, on the default rows layout and
    on channels first; eval: with NMS and the recall record) traced by dynamo: breaks remain in model code
    (``.item()``, boolean masks), none at our ops."""
    sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
    import model_bench as mb
    from pdmssd.models.model_utils import pointwise
    model, _, n_feat = mb.build(name)
    model.train(mode != 'eval')
    batch = mb.make_batch(1024, 2, n_feat, with_boxes=True)
    # eval: NMS has a data-dependent output size, traced only with this flag (train: the flag would make dynamo
    # trace model code that guards on data, e.g. box_coder's class check, which raises instead of breaking)
    with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=mode == 'eval'), \
            pointwise.use_layout('channels_first' if mode == 'train_channels_first' else 'auto'):
        explained = torch._dynamo.explain(model)(copy.copy(batch))
    assert ops_breaks(explained) == []
    seen = {str(node.target).split('.')[1] for gm in explained.graphs for node in gm.graph.nodes
            if node.op == 'call_function' and str(node.target).startswith('pdmssd.')}
    assert EXPECTED[mode] <= seen, EXPECTED[mode] - seen
