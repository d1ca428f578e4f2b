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


def _first_layer_torch(point_part, xyz, ctr, idx, centre, k, w_xyz, relu):
    """:func:`group_first_layer` with torch ops (differentiable): two gathers, a subtraction, addmm, ReLU."""
    if k > 0:
        L = ctr.shape[0]
        rel = (xyz.index_select(0, idx).view(L, k, 3) - ctr.view(L, 1, 3)).view(-1, 3)
    else:
        rel = xyz.index_select(0, idx) - ctr.index_select(0, centre)
    pre = torch.addmm(point_part.index_select(0, idx), rel, w_xyz.t())
    return torch.relu_(pre) if relu else pre


def _kernel_applies(point_part, xyz, ctr, idx, w_xyz):
    """Whether the extension's kernel computes :func:`group_first_layer` here: CPU, one float32 / float64 dtype
    for all, rows to compute."""
    return (idx.numel() > 0 and point_part.dtype in (torch.float32, torch.float64)
            and xyz.dtype == ctr.dtype == w_xyz.dtype == point_part.dtype
            and point_part.device.type == 'cpu' and _backend.use_ext('group_first_layer', point_part))


def _first_layer_kernel(point_part, xyz, ctr, idx, centre, k, w_xyz, relu):
    return _backend.state.ext.group_first_layer(point_part.contiguous(), xyz.contiguous(), ctr.contiguous(),
                                                idx.contiguous(), centre.contiguous(), k, w_xyz.contiguous(), relu)


@torch.library.custom_op('pdmssd::group_first_layer', mutates_args=())
def _group_first_layer_op(point_part: torch.Tensor, xyz: torch.Tensor, ctr: torch.Tensor, idx: torch.Tensor,
                          centre: torch.Tensor, k: int, w_xyz: torch.Tensor, relu: bool) -> torch.Tensor:
    """The op behind :func:`group_first_layer` without autograd (arguments checked there): the extension's kernel
    where it applies, else the torch ops."""
    if _kernel_applies(point_part, xyz, ctr, idx, w_xyz):
        return _first_layer_kernel(point_part, xyz, ctr, idx, centre, k, w_xyz, relu)
    return _first_layer_torch(point_part, xyz, ctr, idx, centre, k, w_xyz, relu)


@_group_first_layer_op.register_fake
def _(point_part, xyz, ctr, idx, centre, k, w_xyz, relu):
    return point_part.new_empty((idx.shape[0], point_part.shape[1]))


def group_first_layer(point_part, xyz, ctr, idx, w_xyz, k=0, centre=None, relu=False):
    """First shared-MLP layer of one grouped scale on the rows layout (one row per grouped neighbour):

        out[r] = point_part[idx[r]] + w_xyz @ (xyz[idx[r]] - ctr[c(r)]),   ReLU'd when ``relu``,

    with c(r) = r // k when ``k`` > 0 (k consecutive rows per centre) or ``centre[r]``. ``point_part`` is the
    feature part W_f f_j + b of the layer for every source point, so the relative xyz enter only through the 3
    xyz columns of the weight and stay relative to the centre (no large coordinates cancel).

    Args:
        point_part: (N, C) float; xyz: (N, 3); ctr: (M, 3); idx: (R,) int64 rows into the N points;
        w_xyz: (C, 3); k: int >= 0; centre: (R,) int64 rows into the M centres, when ``k`` is 0.
    Returns:
        (R, C). Without autograd, on CPU float32 / float64, one kernel of the compiled extension (one pass over
        the rows; the op ``pdmssd::group_first_layer``); with autograd or autocast, on other devices and on the
        torch backend, torch ops (two gathers, a subtraction, addmm, ReLU), which carry the gradients. The two
        agree to float rounding.
    """
    op = 'group_first_layer'
    check_tensor(op, 'point_part', point_part, ndim=2, dtypes=_DTYPES)
    check_tensor(op, 'xyz', xyz, ndim=2, last=3)
    check_tensor(op, 'ctr', ctr, ndim=2, last=3)
    check_tensor(op, 'idx', idx, ndim=1, dtypes=(torch.int64,))
    check_tensor(op, 'w_xyz', w_xyz, ndim=2, last=3)
    check_same(op, ('point_part', 'xyz', 'ctr', 'w_xyz', 'idx'), (point_part, xyz, ctr, w_xyz, idx), what=('device',))
    if xyz.shape[0] != point_part.shape[0] or w_xyz.shape[0] != point_part.shape[1]:
        raise ValueError(f'{op}: point_part {tuple(point_part.shape)}, xyz {tuple(xyz.shape)} and w_xyz '
                         f'{tuple(w_xyz.shape)} disagree (need (N, C), (N, 3), (C, 3))')
    if k > 0:
        if idx.shape[0] != k * ctr.shape[0]:
            raise ValueError(f'{op}: {idx.shape[0]} rows for {ctr.shape[0]} centres of k = {k}')
        centre = idx.new_empty(0)
    else:
        check_tensor(op, 'centre', centre, ndim=1, dtypes=(torch.int64,))
        if centre.shape[0] != idx.shape[0]:
            raise ValueError(f'{op}: centre has {centre.shape[0]} rows, idx {idx.shape[0]}')
    k, relu = int(k), bool(relu)
    # autograd, and autocast (whose casts of the addmm's mixed-precision inputs the torch ops take): the torch ops
    if (torch.is_grad_enabled() and any(t.requires_grad for t in (point_part, xyz, ctr, w_xyz))) \
            or torch.is_autocast_enabled(point_part.device.type):
        return _first_layer_torch(point_part, xyz, ctr, idx, centre, k, w_xyz, relu)
    if not torch.compiler.is_compiling() and _kernel_applies(point_part, xyz, ctr, idx, w_xyz):
        # eager on the CPU: the kernel without the custom op's dispatch (~30 us a call; the SA layers call it once
        # per block of centres). Traced code and other devices go through the registered op.
        return _first_layer_kernel(point_part, xyz, ctr, idx, centre, k, w_xyz, relu)
    return _group_first_layer_op(point_part, xyz, ctr, idx, centre, k, w_xyz, relu)
