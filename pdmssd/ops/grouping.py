"""Feature gathering by index: grouping_operation (B,C,N)x(B,M,K) and gather_operation (B,C,N)x(B,M).

Both are differentiable in ``features``; the backward is a scatter-add of the output gradient."""
import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import check_batch, check_index, check_same, check_tensor

_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


class _GatherExt(torch.autograd.Function):
    """Gather along dim 2 with flat indices idx (B, L) in the extension; backward scatter-adds."""

    @staticmethod
    def forward(ctx, features, idx):
        ctx.save_for_backward(idx)
        ctx.n = features.shape[2]
        return _backend.state.ext.gather_forward(features.contiguous(), idx)

    @staticmethod
    def backward(ctx, grad_out):
        (idx,) = ctx.saved_tensors
        grad = None
        if ctx.needs_input_grad[0]:
            grad = _backend.state.ext.gather_backward(grad_out.contiguous(), idx, ctx.n)
        return grad, None


def _gather_flat(op, features, flat):
    """features (B, C, N), flat (B, L) int64 -> (B, C, L)."""
    B, C, N = features.shape
    L = flat.shape[1]
    if B and C and L and _backend.use_ext(op, features):  # empty: torch.gather, no kernel launch
        return _GatherExt.apply(features, flat.contiguous())
    return torch.gather(features, 2, flat[:, None, :].expand(B, C, L))


def _check(op, features, idx, idx_ndim):
    check_tensor(op, 'features', features, ndim=3, dtypes=_DTYPES)
    check_tensor(op, 'idx', idx, ndim=idx_ndim, dtypes=(torch.int64, torch.int32))
    check_same(op, ('features', 'idx'), (features, idx), what=('device',))
    check_batch(op, ('features', 'idx'), (features, idx))
    check_index(op, 'idx', idx, features.shape[2])


def grouping_operation(features, idx):
    """Group features of neighbours: out[b, c, m, k] = features[b, c, idx[b, m, k]].

    Args:
        features: (B, C, N) float tensor.
        idx: (B, M, K) int64/int32 indices in [0, N) (e.g. from ball_query).
    Returns:
        (B, C, M, K), same dtype as ``features``; gradient flows to ``features``.
    """
    op = 'grouping_operation'
    _check(op, features, idx, 3)
    B, M, K = idx.shape
    out = _gather_flat(op, features, idx.reshape(B, M * K).long())
    return out.view(B, features.shape[1], M, K)


def gather_operation(features, idx):
    """Gather features of sampled points: out[b, c, m] = features[b, c, idx[b, m]].

    Args:
        features: (B, C, N) float tensor.
        idx: (B, M) int64/int32 indices in [0, N) (e.g. from furthest_point_sample).
    Returns:
        (B, C, M), same dtype as ``features``; gradient flows to ``features``.
    """
    op = 'gather_operation'
    _check(op, features, idx, 2)
    return _gather_flat(op, features, idx.long())
