"""The CUDA kernels of csrc/cuda executed on the CPU (docs/ops.md, "CUDA code on a machine without a GPU").

tests/cuda_emu.py compiles the very .cu files as host C++ against the emulation of csrc/cuda/emu (blocks in turn,
the threads of a block as fibers meeting at __syncthreads()). Every kernel runs here through the public ops (the
Python wrappers prepare its inputs as for a GPU) at launch shapes that stress the indexing: fewer points than a
block, sizes that are not a multiple of the block, several frames, ties, empty balls. The reference is the C++ CPU
kernels (or, without the compiled extension, the torch ops, which give the same answers): integer outputs and
gathered values must be bitwise equal. The backward scatter-add is bitwise equal when the emulated threads run in
index order (the CPU kernel's order); with shuffled threads (a GPU's atomics have no fixed order) it may differ by
float rounding only: per element at most n * eps * sum(|terms|) for n added terms (eps the dtype's machine
epsilon), the bound of two summation orders.

Every test runs twice: threads and blocks in index order (schedule 0) and in a seeded shuffle (schedule 7), so that
a result depending on the order of threads between barriers (a race) shows up.
"""
import contextlib
import math
import re

import numpy as np
import pytest
import torch

import cuda_emu
import pdmssd.ops as ops
from pdmssd.ops import _backend

KERNELS = ('furthest_point_sample', 'ball_query', 'gather_forward', 'gather_backward', 'points_in_boxes')
REFERENCE = 'ext' if _backend.state.ext is not None else 'torch'


@pytest.fixture(scope='module')
def emu():
    return cuda_emu.emu_ext()


class EmulatedExt:
    """pdmssd.ops._ext with its CUDA entry points run by the emulation on host tensors (the ops pass CPU tensors to
    ``_ext`` with the arguments a GPU's kernels get)."""

    def __init__(self, emu, real):
        self.emu, self.real = emu, real

    def __getattr__(self, name):
        return getattr(self.emu if name in KERNELS else self.real, name)


@pytest.fixture(params=[0, 7], ids=['in_order', 'shuffled'])
def schedule(request, emu):
    emu.set_schedule(request.param)
    yield request.param
    emu.set_schedule(0)


@contextlib.contextmanager
def emulated(emu):
    """Inside: the public ops run the emulated CUDA kernels."""
    st = _backend.state
    saved = st.ext, st.backend
    st.ext, st.backend = EmulatedExt(emu, saved[0]), 'ext'
    try:
        yield
    finally:
        st.ext, st.backend = saved


def on_both(emu, fn):
    """(reference result, emulated-CUDA result) of ``fn()``."""
    with ops.use_backend(REFERENCE):
        ref = fn()
    with emulated(emu):
        got = fn()
    return ref, got


def launches(emu):
    return emu.launch_record()[0]


# ------------------------------------------------------------------------------------------------ inputs
def cloud(B, N, seed=0, kind='uniform', dtype=torch.float32):
    """(B, N, 3): 'uniform' in a 40 x 40 x 3 m box; 'lattice' on a 0.5 m grid (many equal distances: ties);
    'duplicates' every point three times; 'same' one point repeated (every distance 0)."""
    g = torch.Generator().manual_seed(seed)
    if kind == 'uniform':
        x = torch.rand(B, N, 3, generator=g, dtype=torch.float64) * torch.tensor([40.0, 40.0, 3.0], dtype=torch.float64)
    elif kind == 'lattice':
        x = torch.randint(0, 12, (B, N, 3), generator=g).double() * 0.5
    elif kind == 'duplicates':
        x = (torch.rand(B, -(-N // 3), 3, generator=g, dtype=torch.float64) * 10).repeat_interleave(3, dim=1)[:, :N]
    else:
        x = torch.full((B, N, 3), 1.25, dtype=torch.float64)
    return x.to(dtype).contiguous()


# ------------------------------------------------------------------------------------------------ FPS
# fps_kernel: one block of 512 threads per frame, a strided loop over the points, a shared-memory tree reduction
# (every point sampled, N = 530: the result must be a permutation, so a point the loops skip always shows)
FPS_SHAPES = [(1, 1, 1, 'uniform'), (1, 5, 9, 'uniform'), (2, 300, 40, 'uniform'), (3, 513, 48, 'uniform'),
              (1, 530, 530, 'uniform'), (1, 1200, 64, 'lattice'), (2, 700, 50, 'duplicates'), (1, 64, 20, 'same')]


@pytest.mark.parametrize('B,N,npoint,kind', FPS_SHAPES)
def test_fps(emu, schedule, B, N, npoint, kind):
    xyz = cloud(B, N, seed=N, kind=kind)
    before = launches(emu)
    ref, got = on_both(emu, lambda: ops.furthest_point_sample(xyz, npoint))
    assert launches(emu) == before + 1, 'the emulated kernel did not run'
    assert torch.equal(got, ref)


def test_fps_float64_and_a_frame_per_block(emu, schedule):
    xyz = cloud(4, 777, seed=3, dtype=torch.float64)
    ref, got = on_both(emu, lambda: ops.furthest_point_sample(xyz, 33))
    assert torch.equal(got, ref)
    assert emu.launch_record()[1:] == (4, 512)   # grid = frames, block = 512 threads


# ------------------------------------------------------------------------------------------------ ball query
# ball_query_kernel: one thread per centre, blocks of 256 over B*M centres
BQ_SHAPES = [(1, 10, 3, 1.5, 4), (2, 400, 100, 2.0, 16), (3, 257, 300, 3.0, 32), (1, 1000, 257, 0.7, 8)]


@pytest.mark.parametrize('B,N,M,radius,nsample', BQ_SHAPES)
def test_ball_query(emu, schedule, B, N, M, radius, nsample):
    xyz = cloud(B, N, seed=M)
    centres = torch.cat([xyz[:, :M // 2], cloud(B, M - M // 2, seed=M + 1) + 200.0], 1)  # the far half: empty
    ref, got = on_both(emu, lambda: ops.ball_query(radius, nsample, xyz, centres.contiguous(), return_count=True))
    assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])
    assert (ref[1][:, M // 2:] == 0).all() and (ref[1][:, :M // 2] > 0).all()   # empty and non-empty balls


def test_ball_query_ties_on_the_radius_and_padding(emu, schedule):
    """Lattice points exactly at the radius (d^2 == r^2: not inside), duplicates, balls with fewer hits than
    nsample (padded with the first hit), radius 0 (all empty), float64."""
    xyz = cloud(2, 600, kind='lattice', dtype=torch.float64)
    centres = xyz[:, ::7].contiguous()
    for radius, nsample in ((0.5, 8), (1.0, 64), (0.0, 4)):
        ref, got = on_both(emu, lambda: ops.ball_query(radius, nsample, xyz, centres, return_count=True))
        assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1]), radius


# ------------------------------------------------------------------------------------------------ gathers
# gather_fwd_kernel / gather_bwd_kernel: one thread per output element over B*C*L, blocks of 256; the backward
# adds with atomics, and repeated indices make many threads add into one element
GATHER_SHAPES = [(1, 1, 7, 3), (2, 5, 300, 129), (3, 16, 1000, 257)]
DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16]


def _forward_backward(op, feats, idx, up):
    """(output, gradient of the features) of ``op(feats, idx)`` with upstream gradient ``up``."""
    f = feats.clone().requires_grad_(True)
    y = op(f, idx)
    y.backward(up)
    return y.detach(), f.grad


def assert_equal_up_to_summation_order(got, ref, op, idx, up):
    """Each gradient element sums n terms; two orders of its n roundings differ by at most n * eps * sum(|terms|)
    (eps: the dtype's machine epsilon). n and sum(|terms|) come from the same backward in float64."""
    zeros = torch.zeros(ref.shape, dtype=torch.float64)
    with ops.use_backend(REFERENCE):
        n = _forward_backward(op, zeros, idx, torch.ones_like(up, dtype=torch.float64))[1]
        mag = _forward_backward(op, zeros, idx, up.double().abs())[1]
    bound = n * torch.finfo(ref.dtype).eps * mag
    diff = (got.double() - ref.double()).abs()
    assert (diff <= bound).all(), f'{int((diff > bound).sum())} of {diff.numel()} beyond the rounding bound'


@pytest.mark.parametrize('dtype', DTYPES, ids=lambda d: str(d).split('.')[-1])
@pytest.mark.parametrize('B,C,N,M', GATHER_SHAPES)
@pytest.mark.parametrize('op', ['gather_operation', 'grouping_operation'])
def test_gather_and_grouping_forward_backward(emu, schedule, op, B, C, N, M, dtype):
    g = torch.Generator().manual_seed(N)
    feats = torch.randn(B, C, N, generator=g).to(dtype)
    shape = (B, M) if op == 'gather_operation' else (B, M, 5)
    idx = torch.randint(0, max(1, N // 4), shape, generator=g)   # a quarter of the points: many repeats
    up = torch.randn(B, C, *shape[1:], generator=g).to(dtype)
    fn = getattr(ops, op)
    ref, got = on_both(emu, lambda: _forward_backward(fn, feats, idx, up))
    assert torch.equal(got[0], ref[0])
    if schedule == 0:   # threads in index order add in the CPU kernel's order
        assert torch.equal(got[1], ref[1])
    else:
        assert_equal_up_to_summation_order(got[1], ref[1], fn, idx, up)


def test_gather_backward_is_exact_for_exactly_representable_sums(emu, schedule):
    """Small multiples of 1/8 add exactly in any order: the shuffled atomics must then match bitwise too."""
    g = torch.Generator().manual_seed(5)
    idx = torch.randint(0, 3, (2, 700), generator=g)
    grad = torch.randint(-8, 9, (2, 4, 700), generator=g).float() / 8

    with ops.use_backend(REFERENCE):
        f = torch.zeros(2, 4, 3, requires_grad=True)
        ops.gather_operation(f, idx).backward(grad)
        ref = f.grad
    with emulated(emu):
        f = torch.zeros(2, 4, 3, requires_grad=True)
        ops.gather_operation(f, idx).backward(grad)
    assert torch.equal(f.grad, ref)


# ------------------------------------------------------------------------------------------------ points in boxes
# points_in_boxes_kernel: one thread per point over B*N, blocks of 256, boxes in ascending order
@pytest.mark.parametrize('B,N,M', [(1, 3, 1), (2, 255, 4), (3, 700, 9)])
@pytest.mark.parametrize('dtype', [torch.float32, torch.float64], ids=['float32', 'float64'])
def test_points_in_boxes(emu, schedule, B, N, M, dtype):
    """Overlapping boxes (the lowest index wins), points on the faces (z inclusive, x / y with the 1e-5 margin),
    zero-size padding boxes far away."""
    g = torch.Generator().manual_seed(N)
    centres = torch.rand(B, M, 3, generator=g, dtype=torch.float64) * torch.tensor([6.0, 6.0, 1.0], dtype=torch.float64)
    sizes = 0.5 + torch.rand(B, M, 3, generator=g, dtype=torch.float64) * 3
    heading = (torch.rand(B, M, 1, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    boxes = torch.cat([centres, sizes, heading], -1)
    boxes[:, -1] = torch.tensor([1e5, 1e5, 1e5, 0, 0, 0, 0], dtype=torch.float64)
    pts = torch.rand(B, N, 3, generator=g, dtype=torch.float64) * torch.tensor([8.0, 8.0, 2.0], dtype=torch.float64)
    # every fifth point on the top face of box 0
    pts[:, ::5, :3] = boxes[:, :1, :3] + boxes[:, :1, 3:6] * torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    pts, boxes = pts.to(dtype).contiguous(), boxes.to(dtype).contiguous()
    ref, got = on_both(emu, lambda: ops.points_in_boxes(pts, boxes))
    assert torch.equal(got, ref)
    assert (ref >= 0).any() and (ref < 0).any()


# ------------------------------------------------------------------------------------------------ launch shapes
def test_the_shapes_above_cover_partial_and_single_blocks(emu):
    """The launch configurations the tests produce: fewer elements than a block, a partial last block, several
    blocks (as recorded by the emulation)."""
    seen = []
    for n in (3, 300, 513):
        xyz = cloud(1, n)
        with emulated(emu):
            ops.points_in_boxes(xyz, torch.tensor([[[1.0, 1, 1, 2, 2, 2, 0]]]))
        seen.append(emu.launch_record()[1:])
    assert seen == [(1, 256), (2, 256), (3, 256)]


def test_empty_inputs_launch_nothing(emu):
    """CUDA refuses an empty grid; the ops return empty results without a launch (the emulation would raise)."""
    before = launches(emu)
    with emulated(emu):
        assert ops.furthest_point_sample(torch.zeros(0, 5, 3), 4).shape == (0, 4)
        assert ops.ball_query(1.0, 4, torch.zeros(2, 0, 3), torch.zeros(2, 3, 3)).shape == (2, 3, 4)
        assert ops.gather_operation(torch.zeros(2, 0, 5), torch.zeros(2, 4, dtype=torch.long)).shape == (2, 0, 4)
        assert ops.points_in_boxes(torch.zeros(1, 4, 3), torch.zeros(1, 0, 7)).tolist() == [[-1] * 4]
    assert launches(emu) == before
    with pytest.raises(RuntimeError, match='invalid configuration argument: an empty grid'):
        emu.gather_forward(torch.zeros(0, 3, 5), torch.zeros(0, 2, dtype=torch.long))


# ------------------------------------------------------------------------------------------------ the emulation
def test_emulated_barrier_reduction_matches_numpy(emu, schedule):
    """FPS's block reduction needs every barrier: many frames with N >> 512 (every thread owns several points)."""
    xyz = cloud(5, 2100, seed=11)
    ref, got = on_both(emu, lambda: ops.furthest_point_sample(xyz, 12))
    assert torch.equal(got, ref)
    # an independent check of the first pick: the point furthest from point 0 (lowest index on ties)
    d = ((xyz.double() - xyz[:, :1].double()) ** 2).sum(-1).numpy()
    assert got[:, 1].tolist() == [int(np.argmax(r)) for r in d]


def test_every_kernel_of_csrc_cuda_was_launched_here(emu):
    """Every __global__ kernel of the .cu files ran in this module (runs last: pytest keeps the file's order)."""
    kernels = set()
    for path in cuda_emu.KERNEL_SOURCES:
        kernels |= set(re.findall(r'__global__\s+void\s+(\w+)', open(path).read()))
    launched = {name.split('<')[0] for name, n in emu.launches_by_kernel().items() if n}
    assert kernels and kernels <= launched, f'kernels without an emulated run: {sorted(kernels - launched)}'
