"""Point sampling: distance furthest point sampling (D-FPS) and score top-k.

Both return int64 indices and share one padding rule for "more samples than points":
the first N entries are the regular result, entry j >= N repeats entry j % N.
"""
import math

import torch
# a plain bool in eager; False (skip the host-side check, the kernel sees real sizes) for a traced unknown size
from torch.fx.experimental.symbolic_shapes import guard_or_false

from pdmssd.ops import _backend
from pdmssd.ops._validate import FLOATS, check_finite, check_int, check_tensor

FPS_INIT = 1e10  # initial running min squared distance (as IA-SSD's CUDA kernel)
_FPS_BLOCKED_MIN = 8192  # points from which the torch loop's two-level argmax pays off (measured)


def _square_diff_ops(a, b, out):
    torch.sub(a, b, out=out)
    out.mul_(out)


def _pick_square_diff():
    """out = (a - b) * (a - b) elementwise. torch's unreduced MSE kernel computes exactly that
    (``diff = a - b; diff * diff``) in one pass, ~10 % of a 16384-point FPS step; it is a private
    binding, so it is used only if present and bitwise equal to sub + mul here, else the two ops."""
    fn = getattr(getattr(torch._C, '_nn', None), 'mse_loss', None)
    if fn is None:
        return _square_diff_ops
    try:
        g = torch.Generator().manual_seed(0)
        for dt in (torch.float32, torch.float64):
            a = torch.randn(2, 3, 37, generator=g, dtype=dt) * 100
            b = torch.randn(2, 3, 1, generator=g, dtype=dt).expand(2, 3, 37)
            got, ref = torch.empty_like(a), torch.empty_like(a)
            fn(a, b, 0, out=got)  # reduction 0 = 'none'
            _square_diff_ops(a, b, ref)
            if not torch.equal(got, ref):
                return _square_diff_ops
    except Exception:  # noqa: BLE001 - any change in the private binding: use the public ops
        return _square_diff_ops
    return lambda a, b, out: fn(a, b, 0, out=out)


_square_diff = _pick_square_diff()


def _pad_cyclic(idx, total):
    """(B, n) -> (B, total) with entry j = idx[:, j % n]; n >= 1."""
    n = idx.shape[1]
    if total <= n:
        return idx[:, :total]
    reps = torch.arange(total, device=idx.device) % n
    return idx[:, reps]


def _fps_torch(xyz, npoint):
    """Reference loop, vectorised over the batch. Same arithmetic as the C++ kernel:
    d = (dx*dx + dy*dy) + dz*dz in the input dtype (separate torch ops, so no FMA contraction).
    The loop is bound by per-op cost, so every op writes into a preallocated buffer, the squared
    differences of the 3 coordinates take one op (:func:`_square_diff`), and the argmax
    (a scalar loop in torch, half the step time at N = 16384) is done in two levels: the vectorised
    max of each block of ``blk`` consecutive points, the first block holding the overall max, then
    the first max inside that block. Blocks are index ranges and both argmaxes return the first
    (lowest) index of their maximum, so this is the lowest index of the global maximum: the tie rule.
    Rows are padded to whole blocks with copies of point 0 whose running min starts at -1, below any
    squared distance, so they are never chosen. For B <= 2 and N <= 16384 the rows stay under torch's
    parallel grain (a parallel region per op costs far more than it saves on a busy 2-core machine)."""
    xyz = xyz.detach()  # indices only: the out= ops below refuse tensors that track gradients
    B, N, _ = xyz.shape
    dev, dt = xyz.device, xyz.dtype
    # ~sqrt(N) points per block; below _FPS_BLOCKED_MIN points a single block (plain argmax) is faster
    blk = 1 << max(4, round(math.log2(max(N, 1)) / 2)) if N >= _FPS_BLOCKED_MIN else N
    nb = -(-N // blk)
    npad = nb * blk
    # (3, B, Npad) coordinates: each coordinate's (B, Npad) plane is contiguous, so the elementwise ops
    # below run on flat 1-D views (markedly cheaper per call in torch than the same op on 2-D views)
    xt = torch.empty((3, B, npad), dtype=dt, device=dev)
    xt[:, :, :N] = xyz.permute(2, 0, 1)
    xt[:, :, N:] = xyz[:, :1].permute(2, 0, 1)
    mind = torch.full((B, npad), FPS_INIT, dtype=dt, device=dev)
    mind[:, N:] = -1.0
    mind_flat, mind_b = mind.view(-1), mind.view(B, nb, blk)
    out = torch.zeros((npoint, B), dtype=torch.long, device=dev)
    p = torch.empty((3, B, 1), dtype=dt, device=dev)
    pe = p.expand(3, B, npad)                                          # a view: follows every write into p
    diff = torch.empty_like(xt)
    dx2, dy2, dz2 = (diff[a].view(-1) for a in range(3))
    d = torch.empty(B * npad, dtype=dt, device=dev)
    bmax = torch.empty((B, nb), dtype=dt, device=dev)
    bi = torch.empty((B, 1), dtype=torch.long, device=dev)
    bi_rows = bi.view(B, 1, 1).expand(B, 1, blk)                      # a view: follows every write into bi
    row = torch.empty((B, 1, blk), dtype=dt, device=dev)
    li = torch.empty((B, 1), dtype=torch.long, device=dev)
    # views made once (a view per step costs as much as a small op): output rows and their gather indices
    outs = list(out.unbind(0))
    picks = [o.view(1, B, 1).expand(3, B, 1) for o in outs]
    li0, bi0 = li[:, 0], bi[:, 0]
    for j in range(1, npoint):
        torch.gather(xt, 2, picks[j - 1], out=p)
        _square_diff(xt, pe, diff)
        torch.add(dx2, dy2, out=d)
        d.add_(dz2)
        torch.minimum(mind_flat, d, out=mind_flat)
        if nb == 1:  # small clouds: one argmax beats the four ops of the two-level one
            torch.argmax(mind, dim=1, out=outs[j])
            continue
        torch.amax(mind_b, dim=2, out=bmax)
        torch.argmax(bmax, dim=1, keepdim=True, out=bi)
        torch.gather(mind_b, 1, bi_rows, out=row)
        torch.argmax(row, dim=2, out=li)
        torch.add(li0, bi0, alpha=blk, out=outs[j])             # global index = block * blk + offset
    return out.t().contiguous()


@torch.library.custom_op('pdmssd::furthest_point_sample', mutates_args=())
def _fps_op(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """The op behind :func:`furthest_point_sample` (arguments checked there): NaN/Inf check, backend, kernel."""
    B, N, _ = xyz.shape
    if npoint == 0 or B == 0:
        return torch.zeros((B, npoint), dtype=torch.long, device=xyz.device)
    steps = min(N, npoint)
    ext = _backend.use_ext('furthest_point_sample', xyz)
    if not (ext and xyz.device.type == 'cpu'):  # the CPU kernel checks for NaN/Inf itself
        check_finite('furthest_point_sample', 'xyz', xyz)
    if ext:
        idx = _backend.state.ext.furthest_point_sample(xyz.contiguous(), steps)
    else:
        idx = _fps_torch(xyz, steps)
    return _pad_cyclic(idx, npoint)


@_fps_op.register_fake
def _(xyz, npoint):
    return xyz.new_empty((xyz.shape[0], npoint), dtype=torch.long)


def furthest_point_sample(xyz, npoint):
    """Distance furthest point sampling (D-FPS) with IA-SSD semantics.

    Args:
        xyz: (B, N, 3) float32/float64 point coordinates (any strides).
        npoint: number of samples per frame (int >= 0).
    Returns:
        (B, npoint) int64 indices in selection order. Entry 0 is index 0; each next entry is the point
        with the largest running min squared distance to the points chosen so far (running minimum
        initialised to 1e10; exact ties go to the lowest index).
        If N < npoint, the first N entries are FPS over all N points and entry j >= N repeats entry
        j % N (a permutation of 0..N-1 followed by cyclic repeats when the points are distinct).
    Raises:
        ValueError: wrong shape/dtype, NaN/Inf coordinates, or N == 0 with npoint > 0.
    """
    op = 'furthest_point_sample'
    check_tensor(op, 'xyz', xyz, ndim=3, last=3, dtypes=FLOATS)
    npoint = check_int(op, 'npoint', npoint)
    B, N, _ = xyz.shape
    if guard_or_false(N == 0) and npoint > 0 and B > 0:
        raise ValueError(f'{op}: cannot sample {npoint} points from an empty cloud (xyz has N = 0 points); '
                         'filter empty frames before the backbone')
    return _fps_op(xyz, npoint)


@torch.library.custom_op('pdmssd::topk_indices', mutates_args=())
def _topk_op(scores: torch.Tensor, k: int) -> torch.Tensor:
    """The op behind :func:`topk_indices` (arguments checked there): NaN check, backend, kernel."""
    B, N = scores.shape
    if k == 0 or B == 0:
        return torch.zeros((B, k), dtype=torch.long, device=scores.device)
    if bool(torch.isnan(scores).any()):
        raise ValueError('topk_indices: argument \'scores\' contains NaN')
    kk = min(k, N)
    if _backend.use_ext('topk_indices', scores):
        idx = _backend.state.ext.topk_indices(scores.contiguous(), kk)
    else:
        # A stable descending sort keeps equal scores in index order: the tie rule in one call.
        # contiguous: the fake kernel promises a dense (B, k) result
        idx = torch.sort(scores, dim=1, descending=True, stable=True)[1][:, :kk].contiguous()
    return _pad_cyclic(idx, k)


@_topk_op.register_fake
def _(scores, k):
    return scores.new_empty((scores.shape[0], k), dtype=torch.long)


def topk_indices(scores, k):
    """Indices of the k highest scores per frame.

    Args:
        scores: (B, N) float32/float64 (any strides); NaN is rejected.
        k: int >= 0.
    Returns:
        (B, k) int64, sorted by descending score; equal scores keep ascending index order (lowest
        index first), so the result is deterministic on every backend. If k > N, the first N entries
        are all points in that order and entry j >= N repeats entry j % N.
    Raises:
        ValueError: wrong shape/dtype, NaN scores, or N == 0 with k > 0.
    """
    op = 'topk_indices'
    check_tensor(op, 'scores', scores, ndim=2, dtypes=FLOATS)
    k = check_int(op, 'k', k)
    B, N = scores.shape
    if guard_or_false(N == 0) and k > 0 and B > 0:
        raise ValueError(f'{op}: cannot take the top {k} of 0 scores (scores has N = 0 columns)')
    return _topk_op(scores, k)
