"""Feature gathering by index: grouping_operation (B,C,N)x(B,M,K) and gather_operation (B,C,N)x(B,M).

Both are differentiable in ``features``; the backward is a scatter-add of the output gradient
(the op ``pdmssd::gather_backward``, so that compiled graphs can hold it too)."""
import math

import torch

from pdmssd.ops import _backend
from pdmssd.ops._validate import check_batch, check_index, check_same, check_tensor

_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _gather_flat(op, features, flat):
    """features (B, C, N), flat (B, L) int64 in [0, N) -> (B, C, L)."""
    B, C, N = features.shape
    L = flat.shape[1]
    if B and C and L and _backend.use_ext(op, features):  # empty: torch.gather, no kernel launch
        return _backend.state.ext.gather_forward(features.contiguous(), flat.contiguous())
    return torch.gather(features, 2, flat[:, None, :].expand(B, C, L))


@torch.library.custom_op('pdmssd::gather_backward', mutates_args=())
def _gather_backward_op(grad_out: torch.Tensor, idx: torch.Tensor, n: int) -> torch.Tensor:
    """Gradient of :func:`_gather_flat`: grad_out (B, C, L), idx (B, L) int64 -> (B, C, n), a scatter-add."""
    B, C, L = grad_out.shape
    # the extension's backward kernel exists wherever its forward does (CUDA: 'gather_operation' in cuda_ops)
    if B and C and L and _backend.use_ext('gather_operation', grad_out):
        return _backend.state.ext.gather_backward(grad_out.contiguous(), idx.contiguous(), n)
    # what torch.gather's own backward computes (same op, same order)
    return grad_out.new_zeros((B, C, n)).scatter_add_(2, idx[:, None, :].expand(B, C, L), grad_out)


@_gather_backward_op.register_fake
def _(grad_out, idx, n):
    return grad_out.new_empty((grad_out.shape[0], grad_out.shape[1], n))


def _setup_context(ctx, inputs, output):
    """Autograd of the grouping / gather ops: keep the indices and N."""
    features, idx = inputs
    ctx.save_for_backward(idx)
    ctx.n = features.shape[2]


def _backward(ctx, grad):
    """d features = scatter-add of ``grad`` (B, C, M[, K]) at ``idx`` (B, M[, K]); none for the indices."""
    (idx,) = ctx.saved_tensors
    if not ctx.needs_input_grad[0]:
        return None, None
    B, L = idx.shape[0], math.prod(idx.shape[1:])   # grouping: (B, C, M, K) -> (B, C, M*K)
    return _gather_backward_op(grad.reshape(B, grad.shape[1], L), idx.reshape(B, L), ctx.n), None


@torch.library.custom_op('pdmssd::grouping_operation', mutates_args=())
def _grouping_op(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The op behind :func:`grouping_operation` (arguments checked there; idx int64): range check, kernel."""
    check_index('grouping_operation', 'idx', idx, features.shape[2])
    B, M, K = idx.shape
    return _gather_flat('grouping_operation', features, idx.reshape(B, M * K)).view(B, features.shape[1], M, K)


@torch.library.custom_op('pdmssd::gather_operation', mutates_args=())
def _gather_op(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The op behind :func:`gather_operation` (arguments checked there; idx int64): range check, kernel."""
    check_index('gather_operation', 'idx', idx, features.shape[2])
    return _gather_flat('gather_operation', features, idx)


for _op in (_grouping_op, _gather_op):
    _op.register_autograd(_backward, setup_context=_setup_context)


@_grouping_op.register_fake
def _(features, idx):
    return features.new_empty((features.shape[0], features.shape[1], idx.shape[1], idx.shape[2]))


@_gather_op.register_fake
def _(features, idx):
    return features.new_empty((features.shape[0], features.shape[1], idx.shape[1]))


def _check(op, features, idx, idx_ndim):
    check_tensor(op, 'features', features, ndim=3, dtypes=_DTYPES)
    check_tensor(op, 'idx', idx, ndim=idx_ndim, dtypes=(torch.int64, torch.int32))
    check_same(op, ('features', 'idx'), (features, idx), what=('device',))
    check_batch(op, ('features', 'idx'), (features, idx))


def grouping_operation(features, idx):
    """Group features of neighbours: out[b, c, m, k] = features[b, c, idx[b, m, k]].

    Args:
        features: (B, C, N) float tensor.
        idx: (B, M, K) int64/int32 indices in [0, N) (e.g. from ball_query).
    Returns:
        (B, C, M, K), same dtype as ``features``; gradient flows to ``features``.
    """
    _check('grouping_operation', features, idx, 3)
    return _grouping_op(features, idx.long())


def gather_operation(features, idx):
    """Gather features of sampled points: out[b, c, m] = features[b, c, idx[b, m]].

    Args:
        features: (B, C, N) float tensor.
        idx: (B, M) int64/int32 indices in [0, N) (e.g. from furthest_point_sample).
    Returns:
        (B, C, M), same dtype as ``features``; gradient flows to ``features``.
    """
    _check('gather_operation', features, idx, 2)
    return _gather_op(features, idx.long())
