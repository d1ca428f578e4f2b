"""Ball query: the first ``nsample`` source points (in index order) within a radius of each centre."""
import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import FLOATS, check_batch, check_finite, check_int, check_same, check_tensor

_CHUNK_BYTES = 8 << 20  # torch temporaries stay well below the 32 MiB where these VMs page-fault afresh


def _sqdist(xyz, centres):
    """(B, N, 3), (B, Mc, 3) -> (B, Mc, N) squared distances, (dx*dx + dy*dy) + dz*dz as in the kernels."""
    d = None
    for a in range(3):
        t = xyz[:, None, :, a] - centres[:, :, None, a]
        t = t * t
        d = t if d is None else d + t
    return d


def _first_k(mask, nsample):
    """mask (B, Mc, N) bool -> idx (B, Mc, nsample), count (B, Mc): first hits in index order."""
    B, Mc, N = mask.shape
    rank = mask.cumsum(dim=2)                       # 1-based rank of each hit among its row's hits
    take = mask & (rank <= nsample)
    b, m, n = take.nonzero(as_tuple=True)           # row-major order: ascending n within each row
    idx = torch.zeros((B, Mc, nsample), dtype=torch.long, device=mask.device)
    idx[b, m, rank[b, m, n] - 1] = n
    count = rank[:, :, -1].clamp(max=nsample) if N else torch.zeros((B, Mc), dtype=torch.long,
                                                                    device=mask.device)
    slot = torch.arange(nsample, device=mask.device)
    idx = torch.where(slot < count[..., None], idx, idx[..., :1])  # empty slots repeat the first hit (or 0)
    return idx, count


def _ball_query_torch(r2, nsample, xyz, new_xyz):
    B, N, _ = xyz.shape
    M = new_xyz.shape[1]
    per_row = max(1, N) * (xyz.element_size() + 8 + 2)
    step = max(1, _CHUNK_BYTES // (per_row * max(1, B)))
    idx_parts, cnt_parts = [], []
    for s in range(0, M, step):
        c = new_xyz[:, s:s + step]
        mask = _sqdist(xyz, c) < r2
        i, n = _first_k(mask, nsample)
        idx_parts.append(i)
        cnt_parts.append(n)
    return torch.cat(idx_parts, 1), torch.cat(cnt_parts, 1)


def ball_query(radius, nsample, xyz, new_xyz, return_count=False):
    """Ball query with IA-SSD (pointnet2 CUDA) semantics.

    Args:
        radius: float >= 0; a point is a neighbour if its squared distance is < radius**2 (strict), the
            square taken in the input dtype.
        nsample: int >= 1, neighbours per centre.
        xyz: (B, N, 3) float32/float64 source points.
        new_xyz: (B, M, 3) centres, same dtype and device.
        return_count: also return the number of hits.
    Returns:
        idx (B, M, nsample) int64: the first ``nsample`` neighbours in ascending index order; if a ball
        holds fewer, the empty slots repeat the first neighbour; an empty ball is all 0 (so gathering is
        always in range: check ``count == 0`` to detect empty balls).
        count (B, M) int64, only with return_count: hits, capped at nsample.
    """
    op = 'ball_query'
    check_tensor(op, 'xyz', xyz, ndim=3, last=3, dtypes=FLOATS)
    check_tensor(op, 'new_xyz', new_xyz, ndim=3, last=3, dtypes=FLOATS)
    check_same(op, ('xyz', 'new_xyz'), (xyz, new_xyz))
    check_batch(op, ('xyz', 'new_xyz'), (xyz, new_xyz))
    nsample = check_int(op, 'nsample', nsample, minimum=1)
    try:
        radius = float(radius)
    except (TypeError, ValueError):
        raise ValueError(f'{op}: argument \'radius\' must be a float, got {type(radius).__name__}') from None
    if not radius >= 0 or radius == float('inf'):
        raise ValueError(f'{op}: argument \'radius\' must be finite and >= 0, got {radius}')
    B, N, _ = xyz.shape
    M = new_xyz.shape[1]
    if B == 0 or M == 0 or N == 0:  # no kernel launch: every ball is empty
        idx = torch.zeros((B, M, nsample), dtype=torch.long, device=xyz.device)
        count = torch.zeros((B, M), dtype=torch.long, device=xyz.device)
        return (idx, count) if return_count else idx
    check_finite(op, 'xyz', xyz)
    check_finite(op, 'new_xyz', new_xyz)
    r = torch.tensor(radius, dtype=xyz.dtype)
    r2 = r * r  # squared in the input dtype, exactly as the kernels do
    if _backend.use_ext(op, xyz):
        idx, count = _backend.state.ext.ball_query(float(r2), nsample, xyz.contiguous(), new_xyz.contiguous())
    else:
        idx, count = _ball_query_torch(r2.to(xyz.device), nsample, xyz, new_xyz)
    return (idx, count) if return_count else idx
