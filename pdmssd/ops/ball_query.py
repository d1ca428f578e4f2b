"""Ball query: the first ``nsample`` source points (in index order) within a radius of each centre."""
import bisect

import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import FLOATS, check_batch, check_finite, check_int, check_same, check_tensor

_CHUNK_BYTES = 8 << 20  # torch temporaries stay well below the 32 MiB where these VMs page-fault afresh
_BRUTE_MAX_PAIRS = 1 << 16  # below this the brute force beats the grid's fixed op count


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


_ROW_OFFSETS = torch.stack(torch.meshgrid(*[torch.arange(3)] * 2, indexing='ij'), -1).reshape(9, 2)
_NRUN = 9
_CAND_BUDGET = 1 << 19  # candidate (centre, point) pairs per chunk: ~30 bytes each, ~16 MB of temporaries
_CELLS_PER_POINT = 8.0  # dense cell table size per frame: cells are coarsened beyond this


def _ball_query_grid_torch(r2, radius, nsample, xyz, new_xyz):
    """Exact ball query on a uniform grid in pure torch (same answer as the brute force).

    r' = radius * (1 + 1e-4) plus 1e-12 of the coordinates' magnitude bounds |dx|, |dy|, |dz| of every
    hit despite the rounding of the distance (input dtype) and of the cell coordinates (float64). Cells
    are >= r' wide, so [q - r', q + r'] overlaps at most 3 cells per axis. Points are sorted by (frame,
    cell, index) and counted per cell (a dense table of <= _CELLS_PER_POINT cells per point: cells are
    coarsened for sparse clouds). Each centre's candidates are the <= 9 contiguous key ranges of its
    (y, z) rows, each spanning exactly the x cells that overlap [q - r', q + r']. The candidates are
    tested with the kernels' arithmetic, and the hits, sorted by (centre, index), give the first
    nsample per centre."""
    B, N, _ = xyz.shape
    M = new_xyz.shape[1]
    dev = xyz.device
    lo = xyz.amin(1).double()                                          # (B, 3)
    ext = xyz.amax(1).double() - lo
    qd = new_xyz.double() - lo[:, None]                               # centres relative to the grid origin
    scale = float(torch.maximum(qd.abs().amax(), ext.amax()) + lo.abs().amax())
    reach = radius * (1.0 + 1e-4) + 1e-12 * scale
    cell = max(reach, 1e-12)
    max_cells = _CELLS_PER_POINT * N + 4096.0  # per frame: a dense cell table, O(1) range lookups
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
    flat = xyz.reshape(-1, 3)
    sx, sy, sz = (flat[:, a].index_select(0, order) for a in range(3))  # sorted points, one column each
    sidx = order % N
    # cells overlapped by [q - r', q + r'] per axis, clamped to [-1, dim] before the cast (far centres)
    dmax = dims[:, None].double()
    c_lo = torch.minimum(((qd - reach) / cell).floor().clamp(min=-1.0), dmax).long()  # (B, M, 3)
    c_hi = torch.minimum(((qd + reach) / cell).floor().clamp(min=-1.0), dmax).long()
    dd = dims[:, None]
    x0 = torch.minimum(c_lo[..., 0].clamp(min=0), dd[..., 0] - 1)
    x1 = torch.minimum(c_hi[..., 0].clamp(min=0), dd[..., 0] - 1)
    x_ok = (c_hi[..., 0] >= 0) & (c_lo[..., 0] < dd[..., 0])
    yz = c_lo[..., None, 1:] + _ROW_OFFSETS.to(dev)                   # (B, M, 9, 2) (y, z) rows
    valid = ((yz >= 0) & (yz <= c_hi[..., None, 1:]) & (yz < dd[..., None, 1:])).all(-1) & x_ok[..., None]
    row = (yz[..., 1] * dd[..., None, 1] + yz[..., 0]) * dd[..., None, 0] + off[:, None, None]
    per_cell = torch.bincount(skey, minlength=int(ncell.sum()))
    cell_end = torch.cumsum(per_cell, 0)
    k0 = torch.where(valid, row + x0[..., None], 0).reshape(-1)
    k1 = torch.where(valid, row + x1[..., None], 0).reshape(-1)
    start = cell_end[k0] - per_cell[k0]
    cnt = torch.where(valid.reshape(-1), cell_end[k1] - start, 0)
    Q = B * M
    per_q = cnt.view(Q, _NRUN).sum(1)
    csum = torch.cumsum(per_q, 0).tolist()                            # one sync: chunk bounds on the host
    cx, cy, cz = (new_xyz[..., a].reshape(-1) for a in range(3))
    idx = torch.zeros((Q, nsample), dtype=torch.long, device=dev)
    count = torch.zeros(Q, dtype=torch.long, device=dev)
    slot = torch.arange(nsample, device=dev)
    q0 = 0
    while q0 < Q:
        base = csum[q0 - 1] if q0 else 0
        q1 = max(q0 + 1, bisect.bisect_right(csum, base + _CAND_BUDGET, lo=q0))  # grow within the budget
        tot = csum[q1 - 1] - base
        if tot == 0:
            q0 = q1
            continue
        nq = q1 - q0
        c = cnt[q0 * _NRUN:q1 * _NRUN]
        # candidate j of run i sits at start[i] + (j - first candidate of run i)
        pos = torch.arange(tot, device=dev) + torch.repeat_interleave(
            start[q0 * _NRUN:q1 * _NRUN] - (torch.cumsum(c, 0) - c), c, output_size=tot)
        qid = torch.repeat_interleave(torch.arange(q0, q1, device=dev), per_q[q0:q1], output_size=tot)
        t = sx.index_select(0, pos) - cx.index_select(0, qid)
        d = t * t
        t = sy.index_select(0, pos) - cy.index_select(0, qid)
        d = d + t * t                                                  # (dx*dx + dy*dy) + dz*dz, no FMA
        t = sz.index_select(0, pos) - cz.index_select(0, qid)
        d = d + t * t
        hit = d < r2
        hq = qid[hit] - q0
        n_hits = torch.bincount(hq, minlength=nq)
        hk, _ = torch.sort(hq * N + sidx[pos[hit]])                   # by (centre, index)
        kept = n_hits.clamp(max=nsample)
        first = torch.cumsum(n_hits, 0) - n_hits
        # slot s holds hit s; empty slots repeat the first hit; an empty ball reads a dummy and becomes 0
        g = first[:, None] + torch.where(slot < kept[:, None], slot, 0)
        vals = hk.index_select(0, g.clamp(max=max(hk.numel() - 1, 0)).reshape(-1)).view(nq, nsample) \
            if hk.numel() else torch.zeros((nq, nsample), dtype=torch.long, device=dev)
        vals = vals - (torch.arange(nq, device=dev) * N)[:, None]
        idx[q0:q1] = torch.where(kept[:, None] > 0, vals, 0)
        count[q0:q1] = kept
        q0 = q1
    return idx.view(B, M, nsample), count.view(B, M)


@torch.library.custom_op('pdmssd::ball_query', mutates_args=())
def _ball_query_op(radius: float, nsample: int, xyz: torch.Tensor,
                   new_xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The op behind :func:`ball_query` (arguments checked there): NaN/Inf check, backend, kernel -> (idx, count)."""
    op = 'ball_query'
    B, N, _ = xyz.shape
    M = new_xyz.shape[1]
    if B == 0 or M == 0 or N == 0:  # no kernel launch: every ball is empty
        return (torch.zeros((B, M, nsample), dtype=torch.long, device=xyz.device),
                torch.zeros((B, M), dtype=torch.long, device=xyz.device))
    r = torch.tensor(radius, dtype=xyz.dtype)
    r2 = r * r  # squared in the input dtype, exactly as the kernels do
    ext = _backend.use_ext(op, xyz)
    if not (ext and xyz.device.type == 'cpu'):  # the CPU kernel checks for NaN/Inf itself
        check_finite(op, 'xyz', xyz)
        check_finite(op, 'new_xyz', new_xyz)
    if ext:
        return _backend.state.ext.ball_query(float(r2), nsample, xyz.contiguous(), new_xyz.contiguous())
    r2 = r2.to(xyz.device)
    if B * N * M <= _BRUTE_MAX_PAIRS:  # tiny inputs: the grid's setup costs more than it saves
        return _ball_query_torch(r2, nsample, xyz, new_xyz)
    return _ball_query_grid_torch(r2, radius, nsample, xyz, new_xyz)


@_ball_query_op.register_fake
def _(radius, nsample, xyz, new_xyz):
    B, M = new_xyz.shape[:2]
    return xyz.new_empty((B, M, nsample), dtype=torch.long), xyz.new_empty((B, M), dtype=torch.long)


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
    idx, count = _ball_query_op(radius, nsample, xyz, new_xyz)
    return (idx, count) if return_count else idx
