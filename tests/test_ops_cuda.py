"""How the ops dispatch CUDA tensors, and the CUDA kernels against the CPU kernels of the same build.

Dispatch (runs everywhere; a CPU-only build checks the routing with a stand-in extension and fake CUDA tensors):
with CUDA kernels every op that has one (``_backend.CUDA_KERNELS``) hands CUDA tensors to it, never silently to the
torch fallback; without them a CUDA tensor gets the documented fallback with a warning, and the CPU-only extension
refuses one with a clear error; fake CUDA tensors reach the ops' fake kernels.

GPU (skipped without a GPU or without CUDA kernels in ``pdmssd.ops._ext``; ``tools/gpu_check.sh`` builds them and
runs this file): the kernels at the benchmark's sizes (16384-point frames, IA-SSD's sampling / grouping shapes).
Integer outputs (FPS / ball-query / points-in-boxes indices) must be identical; float outputs of the gathers are
copies and must be identical too; their backward (scatter-add) may differ only by float summation order.
"""
import importlib
import logging
import os
import re
import warnings

import numpy as np
import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode

import pdmssd.ops as ops
from pdmssd.ops import _backend, grouping, sampling
from conftest import REPO_ROOT

# (pdmssd.ops.ball_query / points_in_boxes name the public functions; these are their modules)
bq_mod, pib_mod = (importlib.import_module(f'pdmssd.ops.{m}') for m in ('ball_query', 'points_in_boxes'))

CUDA = torch.device('cuda', 0)


def _cuda_reason():
    if not torch.cuda.is_available():
        return f'no CUDA device (torch {torch.__version__}, CUDA build {torch.version.cuda})'
    ext = _backend.state.ext
    if ext is None or not ext.has_cuda():
        return 'pdmssd.ops._ext has no CUDA kernels (build with FORCE_CUDA=1, see tools/gpu_check.sh)'
    return None


REASON = _cuda_reason()
needs_gpu = pytest.mark.skipif(REASON is not None, reason=REASON or '')


def on_gpu(test):
    return needs_gpu(pytest.mark.usefixtures('_ext_backend')(test))


# ------------------------------------------------------------------------------------------------ dispatch
class StandInExt:
    """What the dispatch sees of an extension with CUDA kernels: ``has_cuda``, ``cuda_ops``, ``cuda_arch_list``,
    and kernels that record their calls and return (fake) outputs of the right shape."""

    def __init__(self, cuda_ops=_backend.CUDA_KERNELS, has_cuda=True, archs=''):
        self._ops, self._has_cuda, self._archs, self.calls = list(cuda_ops), has_cuda, archs, []

    def has_cuda(self):
        return self._has_cuda

    def cuda_ops(self):
        return list(self._ops) if self._has_cuda else []

    def cuda_arch_list(self):
        return self._archs

    def _called(self, name, *tensors):
        self.calls.append((name, {str(t.device) for t in tensors}))

    def furthest_point_sample(self, xyz, npoint):
        self._called('furthest_point_sample', xyz)
        return xyz.new_zeros((xyz.shape[0], npoint), dtype=torch.long)

    def ball_query(self, r2, nsample, xyz, centres):
        self._called('ball_query', xyz, centres)
        B, M = centres.shape[:2]
        return xyz.new_zeros((B, M, nsample), dtype=torch.long), xyz.new_zeros((B, M), dtype=torch.long)

    def gather_forward(self, features, idx):
        self._called('gather_forward', features, idx)
        return features.new_zeros(features.shape[:2] + idx.shape[1:])

    def gather_backward(self, grad, idx, n):
        self._called('gather_backward', grad, idx)
        return grad.new_zeros((grad.shape[0], grad.shape[1], n))

    def points_in_boxes(self, points, params):
        self._called('points_in_boxes', points, params)
        return points.new_zeros(points.shape[:2], dtype=torch.long)


def use_stand_in(setattr_, ext):
    """The ops see ``ext`` as the extension (backend 'ext'), with fresh one-time messages and a compute capability
    8.0 (no GPU to ask). The value checks the CUDA path does with torch ops (NaN/Inf, index range) are switched off:
    fake tensors have no values. ``setattr_``: monkeypatch.setattr, or setattr in a throwaway process."""
    for name, value in (('ext', ext), ('backend', 'ext'), ('warned', set()), ('arch_ok', {})):
        setattr_(_backend.state, name, value)
    setattr_(torch.cuda, 'get_device_capability', lambda device=None: (8, 0))
    for mod in (sampling, bq_mod, pib_mod):
        setattr_(mod, 'check_finite', lambda *a: None)
    setattr_(grouping, 'check_index', lambda *a: None)
    return ext


@pytest.fixture
def stand_in(monkeypatch):
    return use_stand_in(monkeypatch.setattr, StandInExt())


def fake_cuda(mode, *shape, dtype=torch.float32):
    with mode:
        return torch.zeros(shape, dtype=dtype, device=CUDA)


def routing_main():
    """In a process with the fake CUDA runtime (indexing a fake CUDA tensor needs a CUDA device guard): the real
    implementation of every op with a CUDA kernel (not its fake kernel) on fake CUDA inputs; prints the kernels
    the stand-in extension saw, as JSON."""
    import json
    ext = use_stand_in(setattr, StandInExt())
    mode = FakeTensorMode()
    xyz, feats = fake_cuda(mode, 2, 64, 3), fake_cuda(mode, 2, 4, 64)
    with warnings.catch_warnings(), mode:
        warnings.simplefilter('error')   # no fallback warning either
        sampling._fps_op._init_fn(xyz, 8)
        bq_mod._ball_query_op._init_fn(0.5, 4, xyz, xyz[:, :8].contiguous())
        grouping._grouping_op._init_fn(feats, torch.zeros(2, 8, 4, dtype=torch.long, device=CUDA))
        grouping._gather_op._init_fn(feats, torch.zeros(2, 8, dtype=torch.long, device=CUDA))
        grouping._gather_backward_op._init_fn(torch.zeros(2, 4, 8, device=CUDA),
                                              torch.zeros(2, 8, dtype=torch.long, device=CUDA), 64)
        pib_mod._points_in_boxes_op._init_fn(xyz, torch.zeros(2, 3, 7, device=CUDA))
    print(json.dumps([[name, sorted(devs)] for name, devs in ext.calls]))


def test_cuda_kernel_list_matches_the_cuda_sources():
    """CUDA_KERNELS is what a CUDA build's cuda_ops() returns (csrc/bindings.cpp), and each has its entry point in
    csrc/cuda (declared in ops.h, defined in a .cu file)."""
    bindings = open(os.path.join(REPO_ROOT, 'csrc', 'bindings.cpp')).read()
    listed = re.search(r'std::vector<std::string> cuda_ops\(\) \{\n#ifdef PDMSSD_WITH_CUDA\n\s*return \{([^}]*)\}',
                       bindings)
    assert listed and sorted(re.findall(r'"(\w+)"', listed.group(1))) == sorted(_backend.CUDA_KERNELS)
    declared = set(re.findall(r'(\w+)_cuda\(', open(os.path.join(REPO_ROOT, 'csrc', 'ops.h')).read()))
    sources = ''.join(open(os.path.join(REPO_ROOT, 'csrc', 'cuda', f)).read()
                      for f in os.listdir(os.path.join(REPO_ROOT, 'csrc', 'cuda')) if f.endswith('.cu'))
    defined = set(re.findall(r'^\S.*?(\w+)_cuda\(', sources, re.M))
    assert declared == defined == {'fps', 'ball_query', 'gather_forward', 'gather_backward', 'points_in_boxes'}


@pytest.mark.subprocess
def test_with_cuda_kernels_each_op_hands_cuda_tensors_to_its_kernel():
    import json
    import subprocess
    import sys
    import cuda_emu
    r = subprocess.run([sys.executable, '-c', 'import test_ops_cuda; test_ops_cuda.routing_main()'],
                       env=cuda_emu.fake_cuda_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1]) == [
        ['furthest_point_sample', ['cuda:0']], ['ball_query', ['cuda:0']], ['gather_forward', ['cuda:0']],
        ['gather_forward', ['cuda:0']], ['gather_backward', ['cuda:0']], ['points_in_boxes', ['cuda:0']]]


def test_ops_without_a_cuda_kernel_use_torch_on_the_gpu_by_design(stand_in, caplog):
    t = fake_cuda(FakeTensorMode(), 4, 7)
    with caplog.at_level(logging.INFO, logger='pdmssd'):
        for op in ('topk_indices', 'boxes_iou_bev', 'boxes_iou3d', 'nms_bev'):
            assert _backend.use_ext(op, t) is False
            assert _backend.use_ext(op, t) is False   # the line is logged once
    assert sorted(r.getMessage() for r in caplog.records) == sorted(
        f'pdmssd.ops.{op}: no CUDA kernel by design, using the torch op on the GPU'
        for op in ('topk_indices', 'boxes_iou_bev', 'boxes_iou3d', 'nms_bev'))


def test_a_cuda_build_without_one_of_the_kernels_is_never_a_silent_fallback(stand_in, caplog):
    stand_in._ops.remove('ball_query')
    with caplog.at_level(logging.WARNING, logger='pdmssd'):
        assert _backend.check_cuda_kernels(stand_in) == ['ball_query']
    assert 'has no kernel for ball_query' in caplog.text
    with pytest.warns(RuntimeWarning, match=r'pdmssd.ops.ball_query: the extension was built without its CUDA '
                                            r'kernel; CUDA tensors use the pure-torch op'):
        assert _backend.use_ext('ball_query', fake_cuda(FakeTensorMode(), 2, 5, 3)) is False
    assert _backend.use_ext('furthest_point_sample', fake_cuda(FakeTensorMode(), 2, 5, 3)) is True


@pytest.mark.parametrize('has_ext', [True, False], ids=['cpu_only_ext', 'no_ext'])
def test_without_cuda_kernels_cuda_tensors_take_the_documented_fallback(stand_in, monkeypatch, has_ext):
    """An extension built without CUDA (or none at all): a warning once, then the torch ops, which run on CUDA."""
    monkeypatch.setattr(_backend.state, 'ext', StandInExt(has_cuda=False) if has_ext else None)
    monkeypatch.setattr(_backend.state, 'ext_error', None if has_ext else 'ImportError: no _ext')
    message = ('the extension was built without CUDA kernels; CUDA tensors use the pure-torch ops on the GPU'
               if has_ext else r'compiled extension not available \(ImportError: no _ext\); CUDA tensors use the '
               'pure-torch ops on the GPU')
    if not has_ext:
        monkeypatch.setattr(_backend.state, 'backend', 'torch')
    mode = FakeTensorMode()
    xyz = fake_cuda(mode, 2, 64, 3)
    with pytest.warns(RuntimeWarning, match=message):
        assert _backend.use_ext('furthest_point_sample', xyz) is False
    with warnings.catch_warnings():
        warnings.simplefilter('error')    # once only
        assert _backend.use_ext('ball_query', xyz) is False
        with mode:
            idx = sampling._fps_torch(xyz, 8)   # the fallback the op then runs: torch ops, on the (fake) GPU
    assert idx.device == CUDA and idx.shape == (2, 8)


@pytest.mark.parametrize('archs,cap,ok', [('sm_80;sm_90', (8, 6), True), ('sm_80', (7, 5), False),
                                          ('sm_80;compute_80', (12, 0), True), ('sm_90', (8, 0), False)])
def test_a_gpu_the_kernels_were_not_built_for_falls_back_with_the_rebuild_command(stand_in, monkeypatch, archs,
                                                                                   cap, ok):
    stand_in._archs = archs
    monkeypatch.setattr(torch.cuda, 'get_device_capability', lambda device=None: cap)
    t = fake_cuda(FakeTensorMode(), 2, 5, 3)
    if ok:
        assert _backend.use_ext('ball_query', t) is True
    else:
        with pytest.warns(RuntimeWarning, match=rf'TORCH_CUDA_ARCH_LIST="{cap[0]}.{cap[1]}" pip install -e .'):
            assert _backend.use_ext('ball_query', t) is False


@pytest.mark.skipif(_backend.state.ext is None or _backend.state.ext.has_cuda(),
                    reason='needs the CPU-only build of the extension')
def test_the_cpu_only_extension_refuses_a_cuda_tensor_with_a_clear_error():
    xyz = fake_cuda(FakeTensorMode(), 1, 16, 3)
    for call in (lambda e: e.furthest_point_sample(xyz, 4), lambda e: e.ball_query(1.0, 4, xyz, xyz),
                 lambda e: e.points_in_boxes(xyz, xyz)):
        with pytest.raises(RuntimeError, match='pdmssd.ops._ext was built without CUDA kernels'):
            call(_backend.state.ext)


def test_fake_cuda_tensors_reach_the_fake_kernels(stand_in):
    """Under FakeTensorMode the public ops never run an implementation (nor the extension): their fake kernels
    give the outputs (shapes, dtype, device)."""
    mode = FakeTensorMode()
    xyz, feats = fake_cuda(mode, 2, 64, 3), fake_cuda(mode, 2, 4, 64)
    with mode:
        idx = ops.furthest_point_sample(xyz, 8)
        nb = ops.ball_query(0.5, 4, xyz, xyz.narrow(1, 0, 8).contiguous())
        out = [idx, nb, ops.grouping_operation(feats, nb), ops.gather_operation(feats, idx),
               ops.points_in_boxes(xyz, torch.zeros(2, 3, 7, device=CUDA)),
               ops.topk_indices(torch.zeros(2, 64, device=CUDA), 8)]
    assert stand_in.calls == []
    assert [tuple(t.shape) for t in out] == [(2, 8), (2, 8, 4), (2, 4, 8, 4), (2, 4, 8), (2, 64), (2, 8)]
    assert all(t.device == CUDA for t in out)


@on_gpu
def test_on_a_gpu_each_op_calls_its_cuda_kernel(monkeypatch):
    """The real extension, spied on: every op with a CUDA kernel hands it the CUDA tensors."""
    real, calls = _backend.state.ext, []

    class Spy:
        def __getattr__(self, name):
            fn = getattr(real, name)
            if name not in ('furthest_point_sample', 'ball_query', 'gather_forward', 'gather_backward',
                            'points_in_boxes'):
                return fn
            return lambda *a: calls.append((name, {str(t.device) for t in a if isinstance(t, torch.Tensor)}))\
                or fn(*a)
    monkeypatch.setattr(_backend.state, 'ext', Spy())
    xyz = frame(2048).cuda()
    feats = torch.randn(2, 8, 2048, device='cuda', requires_grad=True)
    idx = ops.furthest_point_sample(xyz, 64)
    nb = ops.ball_query(1.0, 8, xyz, xyz[:, :64].contiguous())
    (ops.grouping_operation(feats, nb).sum() + ops.gather_operation(feats, idx).sum()).backward()
    ops.points_in_boxes(xyz, torch.tensor([[[10.0, 0, 0, 4, 2, 2, 0]]], device='cuda').expand(2, 1, 7).contiguous())
    assert {n for n, _ in calls} == {'furthest_point_sample', 'ball_query', 'gather_forward', 'gather_backward',
                                      'points_in_boxes'}
    assert all(devs == {'cuda:0'} for _, devs in calls)


# ------------------------------------------------------------------------------------------------ GPU
def frame(n=16384, batch=2, seed=0):
    """(B, n, 3) KITTI-like cloud: ground plane plus clustered objects (ties and dense balls both occur)."""
    rng = np.random.default_rng(seed)
    ground = rng.uniform([0, -40, -1.75], [70.4, 40, -1.6], (batch, n // 2, 3))
    centres = rng.uniform([3, -30, -1.0], [65, 30, -0.6], (batch, 32, 1, 3))
    objs = (centres + rng.normal(scale=0.6, size=(batch, 32, n // 2 // 32, 3))).reshape(batch, -1, 3)
    return torch.from_numpy(np.concatenate([ground, objs], 1)).float()


@pytest.fixture
def _ext_backend():
    with ops.use_backend('ext'):
        yield


@on_gpu
@pytest.mark.parametrize('n,npoint', [(16384, 4096), (4096, 1024), (65536, 4096)])
def test_fps_matches_cpu(n, npoint):
    xyz = frame(n)
    assert torch.equal(ops.furthest_point_sample(xyz.cuda(), npoint).cpu(), ops.furthest_point_sample(xyz, npoint))


@on_gpu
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


@on_gpu
@pytest.mark.parametrize('c,n,m,k', [(4, 16384, 4096, 32), (64, 4096, 1024, 32), (256, 256, 256, 32)])
def test_grouping_forward_backward_matches_cpu(c, n, m, k):
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(2, c, n, generator=g)
    idx = torch.randint(0, n, (2, m, k), generator=g, dtype=torch.int32)
    grad = torch.randn(2, c, m, k, generator=g)
    _forward_backward_on_both(ops.grouping_operation, feats, idx, grad)


@on_gpu
@pytest.mark.parametrize('c,n,m', [(64, 16384, 4096), (256, 512, 256)])
def test_gather_forward_backward_matches_cpu(c, n, m):
    g = torch.Generator().manual_seed(2)
    feats = torch.randn(2, c, n, generator=g)
    idx = torch.randint(0, n, (2, m), generator=g, dtype=torch.int32)
    grad = torch.randn(2, c, m, generator=g)
    _forward_backward_on_both(ops.gather_operation, feats, idx, grad)


@on_gpu
def test_points_in_boxes_matches_cpu():
    xyz = frame(16384)
    g = torch.Generator().manual_seed(3)
    centres = torch.rand(2, 40, 3, generator=g) * torch.tensor([70.0, 80.0, 2.0]) - torch.tensor([0, 40.0, 2.0])
    sizes = torch.rand(2, 40, 3, generator=g) * 4 + 0.5
    boxes = torch.cat([centres, sizes, torch.rand(2, 40, 1, generator=g) * 6.3], -1)
    assert torch.equal(ops.points_in_boxes(xyz.cuda(), boxes.cuda()).cpu(), ops.points_in_boxes(xyz, boxes))


@on_gpu
def test_topk_matches_cpu():
    g = torch.Generator().manual_seed(4)
    scores = torch.rand(2, 1024, generator=g).round(decimals=2)   # many exact ties
    assert torch.equal(ops.topk_indices(scores.cuda(), 512).cpu(), ops.topk_indices(scores, 512))


def _cases_on_cuda():
    from test_ops_library import cases   # the opcheck inputs of the CPU suite, moved to the GPU
    return [(name, op, tuple(a.detach().cuda().requires_grad_(a.requires_grad) if isinstance(a, torch.Tensor) else a
                             for a in args)) for name, op, args in cases()]


@on_gpu
@pytest.mark.parametrize('case', ['fps', 'ball_query', 'grouping', 'gather', 'gather_backward', 'points_in_boxes',
                                  'topk', 'iou3d', 'nms', 'grouping_empty'])
def test_opcheck_on_cuda(case):
    """The custom ops' kernels on CUDA tensors (CUDA kernels, or torch ops on the GPU) against their fake kernels."""
    _, op, args = next(c for c in _cases_on_cuda() if c[0] == case)
    torch.library.opcheck(op, args)
