"""Point sampling: distance furthest point sampling (D-FPS) and score top-k.

Both return int64 indices and share one padding rule for "more samples than points":
the first N entries are the regular result, entry j >= N repeats entry j % N.
"""
import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import FLOATS, check_finite, check_int, check_tensor

FPS_INIT = 1e10  # initial running min squared distance (as IA-SSD's CUDA kernel)


def _pad_cyclic(idx, total):
    """(B, n) -> (B, total) with entry j = idx[:, j % n]; n >= 1."""
    n = idx.shape[1]
    if total <= n:
        return idx[:, :total]
    reps = torch.arange(total, device=idx.device) % n
    return idx[:, reps]


def _fps_torch(xyz, npoint):
    """Reference loop, vectorised over the batch. Same arithmetic as the C++ kernel:
    d = (dx*dx + dy*dy) + dz*dz in the input dtype (separate torch ops, so no FMA contraction);
    torch.argmax returns the first (lowest) index of the maximum, which is the tie rule.
    The loop is bound by per-op overhead: every op writes into a preallocated buffer, and works on
    (B, N) rows, which for B <= 2 and N <= 16384 stay under torch's parallel grain (a parallel region
    per op costs far more than it saves on a busy 2-core machine)."""
    B, N, _ = xyz.shape
    x, y, z = (xyz[..., a].contiguous() for a in range(3))  # structure of arrays
    xt = torch.stack([x, y, z], 1)                           # (B, 3, N) to fetch the new sample at once
    mind = torch.full((B, N), FPS_INIT, dtype=xyz.dtype, device=xyz.device)
    out = torch.zeros((npoint, B), dtype=torch.long, device=xyz.device)
    cur = torch.zeros((B, 1), dtype=torch.long, device=xyz.device)
    gidx = cur[:, None, :].expand(B, 3, 1)                   # a view: follows every write into cur
    p = torch.empty((B, 3, 1), dtype=xyz.dtype, device=xyz.device)
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    d = torch.empty_like(mind)
    t = torch.empty_like(mind)
    for j in range(1, npoint):
        torch.gather(xt, 2, gidx, out=p)
        torch.sub(x, px, out=t)
        torch.mul(t, t, out=d)
        torch.sub(y, py, out=t)
        t.mul_(t)
        d.add_(t)
        torch.sub(z, pz, out=t)
        t.mul_(t)
        d.add_(t)
        torch.minimum(mind, d, out=mind)
        torch.argmax(mind, dim=1, keepdim=True, out=cur)
        out[j].copy_(cur[:, 0])
    return out.t().contiguous()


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
    if npoint == 0 or B == 0:
        return torch.zeros((B, npoint), dtype=torch.long, device=xyz.device)
    if N == 0:
        raise ValueError(f'{op}: cannot sample {npoint} points from an empty cloud (xyz has N = 0 points); '
                         'filter empty frames before the backbone')
    steps = min(N, npoint)
    ext = _backend.use_ext(op, xyz)
    if not (ext and xyz.device.type == 'cpu'):  # the CPU kernel checks for NaN/Inf itself
        check_finite(op, 'xyz', xyz)
    if ext:
        idx = _backend.state.ext.furthest_point_sample(xyz.contiguous(), steps)
    else:
        idx = _fps_torch(xyz, steps)
    return _pad_cyclic(idx, npoint)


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
    if k == 0 or B == 0:
        return torch.zeros((B, k), dtype=torch.long, device=scores.device)
    if N == 0:
        raise ValueError(f'{op}: cannot take the top {k} of 0 scores (scores has N = 0 columns)')
    if bool(torch.isnan(scores).any()):
        raise ValueError(f'{op}: argument \'scores\' contains NaN')
    kk = min(k, N)
    if _backend.use_ext(op, scores):
        idx = _backend.state.ext.topk_indices(scores.contiguous(), kk)
    else:
        # A stable descending sort keeps equal scores in index order: the tie rule in one call.
        idx = torch.sort(scores, dim=1, descending=True, stable=True)[1][:, :kk]
    return _pad_cyclic(idx, k)
