"""CUDA kernels vs the CPU kernels of the same build, at the benchmark's sizes (16384-point frames, IA-SSD's
sampling / grouping shapes). Skipped without a GPU or without CUDA kernels in ``pdmssd.ops._ext``
(``tools/gpu_check.sh`` builds them and runs this file).

Integer outputs (FPS / ball-query / points-in-boxes indices) must be identical; float outputs of the gathers are
copies and must be identical too; their backward (scatter-add) may differ only by float summation order.
"""
import numpy as np
import pytest
import torch

import pdmssd.ops as ops


def _cuda_reason():
    if not torch.cuda.is_available():
        return f'no CUDA device (torch {torch.__version__}, CUDA build {torch.version.cuda})'
    from pdmssd.ops import _backend
    ext = _backend.state.ext
    if ext is None or not ext.has_cuda():
        return 'pdmssd.ops._ext has no CUDA kernels (build with FORCE_CUDA=1, see tools/gpu_check.sh)'
    return None


REASON = _cuda_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or '')


def frame(n=16384, batch=2, seed=0):
    """(B, n, 3) KITTI-like cloud: ground plane plus clustered objects (ties and dense balls both occur)."""
    rng = np.random.default_rng(seed)
    ground = rng.uniform([0, -40, -1.75], [70.4, 40, -1.6], (batch, n // 2, 3))
    centres = rng.uniform([3, -30, -1.0], [65, 30, -0.6], (batch, 32, 1, 3))
    objs = (centres + rng.normal(scale=0.6, size=(batch, 32, n // 2 // 32, 3))).reshape(batch, -1, 3)
    return torch.from_numpy(np.concatenate([ground, objs], 1)).float()


@pytest.fixture(autouse=True)
def _ext_backend():
    with ops.use_backend('ext'):
        yield


@pytest.mark.parametrize('n,npoint', [(16384, 4096), (4096, 1024), (65536, 4096)])
def test_fps_matches_cpu(n, npoint):
    xyz = frame(n)
    assert torch.equal(ops.furthest_point_sample(xyz.cuda(), npoint).cpu(), ops.furthest_point_sample(xyz, npoint))


@pytest.mark.parametrize('n,m,radius,k', [(16384, 4096, 0.2, 16), (16384, 4096, 0.8, 32), (4096, 1024, 1.6, 32),
                                          (512, 256, 4.8, 16), (256, 256, 6.4, 32)])
def test_ball_query_matches_cpu(n, m, radius, k):
    xyz = frame(n)
    centres = xyz[:, :m].contiguous()
    idx_c, cnt_c = ops.ball_query(radius, k, xyz.cuda(), centres.cuda(), return_count=True)
    idx, cnt = ops.ball_query(radius, k, xyz, centres, return_count=True)
    assert torch.equal(idx_c.cpu(), idx) and torch.equal(cnt_c.cpu(), cnt)


def _forward_backward_on_both(op, feats, idx, grad):
    """(output, feature gradient) of ``op(feats, idx)`` on CPU and on CUDA, both as CPU tensors."""
    out = {}
    for dev in ('cpu', 'cuda'):
        f = feats.to(dev).requires_grad_(True)
        y = op(f, idx.to(dev))
        y.backward(grad.to(dev))
        out[dev] = (y.detach().cpu(), f.grad.cpu())
    assert torch.equal(out['cuda'][0], out['cpu'][0])
    torch.testing.assert_close(out['cuda'][1], out['cpu'][1], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize('c,n,m,k', [(4, 16384, 4096, 32), (64, 4096, 1024, 32), (256, 256, 256, 32)])
def test_grouping_forward_backward_matches_cpu(c, n, m, k):
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(2, c, n, generator=g)
    idx = torch.randint(0, n, (2, m, k), generator=g, dtype=torch.int32)
    grad = torch.randn(2, c, m, k, generator=g)
    _forward_backward_on_both(ops.grouping_operation, feats, idx, grad)


@pytest.mark.parametrize('c,n,m', [(64, 16384, 4096), (256, 512, 256)])
def test_gather_forward_backward_matches_cpu(c, n, m):
    g = torch.Generator().manual_seed(2)
    feats = torch.randn(2, c, n, generator=g)
    idx = torch.randint(0, n, (2, m), generator=g, dtype=torch.int32)
    grad = torch.randn(2, c, m, generator=g)
    _forward_backward_on_both(ops.gather_operation, feats, idx, grad)


def test_points_in_boxes_matches_cpu():
    xyz = frame(16384)
    g = torch.Generator().manual_seed(3)
    centres = torch.rand(2, 40, 3, generator=g) * torch.tensor([70.0, 80.0, 2.0]) - torch.tensor([0, 40.0, 2.0])
    sizes = torch.rand(2, 40, 3, generator=g) * 4 + 0.5
    boxes = torch.cat([centres, sizes, torch.rand(2, 40, 1, generator=g) * 6.3], -1)
    assert torch.equal(ops.points_in_boxes(xyz.cuda(), boxes.cuda()).cpu(), ops.points_in_boxes(xyz, boxes))


def test_topk_matches_cpu():
    g = torch.Generator().manual_seed(4)
    scores = torch.rand(2, 1024, generator=g).round(decimals=2)   # many exact ties
    assert torch.equal(ops.topk_indices(scores.cuda(), 512).cpu(), ops.topk_indices(scores, 512))


def _cases_on_cuda():
    from test_ops_library import cases   # the opcheck inputs of the CPU suite, moved to the GPU
    return [(name, op, tuple(a.detach().cuda().requires_grad_(a.requires_grad) if isinstance(a, torch.Tensor) else a
                             for a in args)) for name, op, args in cases()]


@pytest.mark.parametrize('case', ['fps', 'ball_query', 'grouping', 'gather', 'gather_backward', 'points_in_boxes',
                                  'topk', 'iou3d', 'nms', 'grouping_empty'])
def test_opcheck_on_cuda(case):
    """The custom ops' kernels on CUDA tensors (CUDA kernels, or torch ops on the GPU) against their fake kernels."""
    _, op, args = next(c for c in _cases_on_cuda() if c[0] == case)
    torch.library.opcheck(op, args)
