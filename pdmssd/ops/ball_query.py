"""Ball query: the first ``nsample`` source points (in index order) within a radius of each centre."""
import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import FLOATS, check_batch, check_finite, check_int, check_same, check_tensor

_CHUNK_BYTES = 8 << 20  # torch temporaries stay well below the 32 MiB where these VMs page-fault afresh
_BRUTE_MAX_PAIRS = 1 << 18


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
    """Brute force in chunks of centres: the plainest form of the rule, used for small inputs."""
    B, N, _ = xyz.shape
    M = new_xyz.shape[1]
    per_row = max(1, N) * (xyz.element_size() + 8 + 2)
    step = max(1, _CHUNK_BYTES // (per_row * max(1, B)))
    idx_parts, cnt_parts = [], []
    for s in range(0, M, step):
        mask = _sqdist(xyz, new_xyz[:, s:s + step]) < r2
        i, n = _first_k(mask, nsample)
        idx_parts.append(i)
        cnt_parts.append(n)
    return torch.cat(idx_parts, 1), torch.cat(cnt_parts, 1)


_OFFSETS_YZ = torch.stack(torch.meshgrid(*[torch.arange(-1, 2)] * 2, indexing='ij'), -1).reshape(9, 2)
_NRUN = 9
_CAND_BUDGET = 1 << 20  # candidate (centre, point) pairs per chunk


def _ball_query_grid_torch(r2, radius, nsample, xyz, new_xyz):
    """Exact ball query on a uniform grid in pure torch (same answer as the brute force).

    Cells are >= radius * (1 + 1e-4) wide, so all neighbours lie in the 27 cells around a centre. Points
    are sorted by (frame, cell, index) and counted per cell; each centre's candidates are gathered from
    9 contiguous ranges (3 x-adjacent cells each), tested with the same arithmetic as the kernels, and
    the hits sorted by (centre, index) give the first nsample per centre."""
    B, N, _ = xyz.shape
    M = new_xyz.shape[1]
    dev = xyz.device
    lo = xyz.amin(1).double()                                          # (B, 3)
    ext = xyz.amax(1).double() - lo
    cell = max(radius * (1.0 + 1e-4), 1e-12)
    max_cells = 2.0 * N + 4096.0
    while True:
        total = float((torch.floor(ext / cell) + 1).prod(1).max())
        if total <= max_cells:
            break
        cell *= max(1.05, (total / max_cells) ** (1.0 / 3.0))
    dims = (torch.floor(ext / cell) + 1).long()                       # (B, 3)
    pc = torch.minimum(((xyz.double() - lo[:, None]) / cell).floor().long().clamp(min=0), dims[:, None] - 1)
    ncell = dims.prod(1)
    off = torch.cumsum(ncell, 0) - ncell                               # first key of each frame
    key = ((pc[..., 2] * dims[:, None, 1] + pc[..., 1]) * dims[:, None, 0] + pc[..., 0] + off[:, None])
    skey, order = torch.sort(key.reshape(-1), stable=True)             # by (frame, cell, index)
    spts = xyz.reshape(-1, 3)[order]
    sidx = order % N
    qf = ((new_xyz.double() - lo[:, None]) / cell).floor()
    qc = torch.maximum(torch.minimum(qf, dims[:, None].double()), torch.full_like(qf, -1.0)).long()
    # The 3 x-adjacent cells of a (y, z) row are contiguous in key order: 9 ranges per centre, not 27.
    nb = qc[:, :, None, 1:] + _OFFSETS_YZ.to(dev)                      # (B, M, 9, 2) (y, z)
    dd = dims[:, None, None, :]
    valid = ((nb >= 0) & (nb < dd[..., 1:])).all(-1)
    x0 = torch.minimum((qc[..., 0] - 1).clamp(min=0), dims[:, None, 0] - 1)[..., None]
    x1 = torch.minimum((qc[..., 0] + 1).clamp(min=0), dims[:, None, 0] - 1)[..., None]
    row = (nb[..., 1] * dd[..., 1] + nb[..., 0]) * dd[..., 0] + off[:, None, None]
    k0 = torch.where(valid, row + x0, torch.zeros_like(row)).reshape(-1)
    k1 = torch.where(valid, row + x1, torch.zeros_like(row)).reshape(-1)
    per_cell = torch.bincount(skey, minlength=int(ncell.sum()))       # dense cell table: O(1) lookups
    first_of_cell = torch.cumsum(per_cell, 0) - per_cell
    start = first_of_cell[k0]
    cnt = torch.where(valid.reshape(-1), first_of_cell[k1] + per_cell[k1] - start,
                      torch.zeros_like(start)).reshape(B * M, _NRUN)
    centres = new_xyz.reshape(-1, 3)
    per_q = cnt.sum(1)
    idx = torch.zeros((B * M, nsample), dtype=torch.long, device=dev)
    count = torch.zeros(B * M, dtype=torch.long, device=dev)
    q0 = 0
    csum = torch.cumsum(per_q, 0).tolist()
    while q0 < B * M:
        base = csum[q0 - 1] if q0 else 0
        q1 = q0 + 1
        # grow the chunk while it stays within the candidate budget
        lo_i, hi_i = q0 + 1, B * M
        while lo_i < hi_i:
            mid = (lo_i + hi_i + 1) // 2
            if csum[mid - 1] - base <= _CAND_BUDGET:
                lo_i = mid
            else:
                hi_i = mid - 1
        q1 = max(q1, lo_i)
        c = cnt[q0:q1].reshape(-1)
        seg = torch.repeat_interleave(torch.arange(c.numel(), device=dev), c)
        first = torch.cumsum(c, 0) - c
        pos = (start.reshape(B * M, _NRUN)[q0:q1].reshape(-1)[seg] +
               (torch.arange(seg.numel(), device=dev) - first[seg]))
        qid = seg // _NRUN                                                # local centre id in the chunk
        d = None
        for a in range(3):
            t = spts[pos, a] - centres[q0 + qid, a]
            t = t * t
            d = t if d is None else d + t
        hit = d < r2
        hq, hp = qid[hit], sidx[pos[hit]]
        hk, _ = torch.sort(hq * N + hp)                               # by (centre, index)
        hq, hp = hk // N, hk % N
        nq = q1 - q0
        n_hits = torch.bincount(hq, minlength=nq)
        rank = torch.arange(hk.numel(), device=dev) - (torch.cumsum(n_hits, 0) - n_hits)[hq]
        take = rank < nsample
        block = torch.zeros((nq, nsample), dtype=torch.long, device=dev)
        block[hq[take], rank[take]] = hp[take]
        kept = n_hits.clamp(max=nsample)
        slot = torch.arange(nsample, device=dev)
        idx[q0:q1] = torch.where(slot < kept[:, None], block, block[:, :1])
        count[q0:q1] = kept
        q0 = q1
    return idx.view(B, M, nsample), count.view(B, M)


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
    r = torch.tensor(radius, dtype=xyz.dtype)
    r2 = r * r  # squared in the input dtype, exactly as the kernels do
    ext = _backend.use_ext(op, xyz)
    if not (ext and xyz.device.type == 'cpu'):  # the CPU kernel checks for NaN/Inf itself
        check_finite(op, 'xyz', xyz)
        check_finite(op, 'new_xyz', new_xyz)
    if ext:
        idx, count = _backend.state.ext.ball_query(float(r2), nsample, xyz.contiguous(), new_xyz.contiguous())
    else:
        r2 = r2.to(xyz.device)
        if B * N * M <= _BRUTE_MAX_PAIRS:  # tiny inputs: the grid's setup costs more than it saves
            idx, count = _ball_query_torch(r2, nsample, xyz, new_xyz)
        else:
            idx, count = _ball_query_grid_torch(r2, radius, nsample, xyz, new_xyz)
    return (idx, count) if return_count else idx
