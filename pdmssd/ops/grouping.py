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


def _mlp_max_torch(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases):
    """:func:`group_mlp_max` with torch ops (differentiable): the first layer over every slot, where each ball's
    slots beyond its count take its first slot's row (an empty ball: ``fill``), the layers, a max over K."""
    M, K = idx.shape
    live = torch.arange(K, device=idx.device) < count.clamp(max=K)[:, None]          # (M, K)
    first = torch.where(live[:, :1], idx[:, :1], 0)
    safe = torch.where(live, idx, first)                                             # gathers stay in range
    if point_part.shape[0]:
        rows = _first_layer_torch(point_part, xyz, ctr, safe.reshape(-1), None, K, w_xyz, True)
        rows = rows.view(M, K, point_part.shape[1])
        rows = torch.where(live[:, :, None], rows, rows[:, :1])
        rows = torch.where(live[:, :1, None], rows, fill.to(rows.dtype))
    else:
        rows = fill.to(point_part.dtype).expand(M, K, fill.shape[0])
    h = rows.reshape(M * K, fill.shape[0])
    for w, b in zip(weights, biases):
        h = torch.relu(torch.addmm(b, h, w.t()))
    return h.view(M, K, weights[-1].shape[0]).amax(1)


def _check_count(op, count):
    if count.numel() and int(count.min()) < 0:
        raise ValueError(f'{op}: argument \'count\' has negative entries')


def _check_slots(op, idx, count, n):
    """count >= 0, and the first min(count, K) indices of each ball in [0, n) (the kernel reads only those)."""
    _check_count(op, count)
    live = torch.arange(idx.shape[1], device=idx.device) < count[:, None]
    used = idx[live]
    if used.numel() and (int(used.min()) < 0 or int(used.max()) >= n):
        raise IndexError(f'{op}: an index in \'idx\' (among a ball\'s first \'count\' slots) is outside [0, {n})')


def _mlp_max_values(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases):
    """:func:`group_mlp_max` on real tensors without autograd: the extension's kernel where it applies (it checks
    the indices itself), else the torch ops."""
    if _mlp_kernel_applies(point_part, (point_part, xyz, ctr, w_xyz, fill, *weights, *biases)):
        _check_count('group_mlp_max', count)
        return _backend.state.ext.group_mlp_max(
            point_part.contiguous(), xyz.contiguous(), ctr.contiguous(), idx.contiguous(), count.contiguous(),
            w_xyz.contiguous(), fill.contiguous(), [w.contiguous() for w in weights], [b.contiguous() for b in biases],
            True)
    _check_slots('group_mlp_max', idx, count, point_part.shape[0])
    return _mlp_max_torch(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases)


def _mlp_kernel_applies(point_part, tensors):
    """Whether the extension's kernel computes :func:`group_mlp_max` here: CPU, float32 throughout, a build that
    has the kernel."""
    return (point_part.device.type == 'cpu' and all(t.dtype == torch.float32 for t in tensors)
            and _backend.use_ext('group_mlp_max', point_part))


@torch.library.custom_op('pdmssd::group_mlp_max', mutates_args=())
def _group_mlp_max_op(point_part: torch.Tensor, xyz: torch.Tensor, ctr: torch.Tensor, idx: torch.Tensor,
                      count: torch.Tensor, w_xyz: torch.Tensor, fill: torch.Tensor, weights: list[torch.Tensor],
                      biases: list[torch.Tensor]) -> torch.Tensor:
    """The op behind :func:`group_mlp_max` without autograd (arguments checked there)."""
    return _mlp_max_values(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases)


@_group_mlp_max_op.register_fake
def _(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases):
    return point_part.new_empty((ctr.shape[0], weights[-1].shape[0]))


def group_mlp_max_fast():
    """Whether :func:`group_mlp_max` runs its vectorised CPU kernel (AVX2 + FMA) in this process. Where it does
    not, a float32 CPU call runs the kernel's portable loops (4-float vectors, about 4x slower on an AVX2 CPU),
    and the SA layers keep the BLAS matmuls, one layer at a time."""
    ext = _backend.state.ext
    return _backend.state.backend == 'ext' and ext is not None and ext.group_mlp_max_simd()


def group_mlp_max(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases):
    """One grouped scale of a set-abstraction layer, from its first layer to the max-pool (inference):

        h_1(m, j) = ReLU(point_part[idx[m, j]] + w_xyz @ (xyz[idx[m, j]] - ctr[m])),
        h_l(m, j) = ReLU(weights[l] @ h_{l-1}(m, j) + biases[l]),      out[m] = max_j h_L(m, j),

    over a ball's first min(count[m], K) slots (the ball query repeats the first neighbour in the others, which
    cannot change the maximum); an empty ball (count 0) has the one row h_1 = ``fill``. ``point_part`` is the
    first layer's feature part W_f f_j + b for every source point (see :func:`group_first_layer`).

    Args:
        point_part: (N, C1) float; xyz: (N, 3); ctr: (M, 3); idx: (M, K) int64 rows into the N points (the
            first min(count, K) of each row must be in range); count: (M,) int64 >= 0, neighbours found;
            w_xyz: (C1, 3); fill: (C1,), the first layer's output at zero input (ReLU of its bias);
            weights: non-empty list of (C_l, C_{l-1}) with C_0 = C1; biases: list of (C_l,).
    Returns:
        (M, C_L). On CPU float32 one kernel of the compiled extension (the op ``pdmssd::group_mlp_max``: no
        activation of a layer leaves the cache); with autograd, on other devices, in other dtypes and on the
        torch backend, torch ops (which carry the gradients). The two agree to float rounding.
    """
    op = 'group_mlp_max'
    check_tensor(op, 'point_part', point_part, ndim=2, dtypes=_DTYPES)
    check_tensor(op, 'xyz', xyz, ndim=2, last=3)
    check_tensor(op, 'ctr', ctr, ndim=2, last=3)
    check_tensor(op, 'idx', idx, ndim=2, dtypes=(torch.int64,))
    check_tensor(op, 'count', count, ndim=1, dtypes=(torch.int64,))
    check_tensor(op, 'w_xyz', w_xyz, ndim=2, last=3)
    check_tensor(op, 'fill', fill, ndim=1)
    weights, biases = list(weights), list(biases)
    if not weights or len(weights) != len(biases):
        raise ValueError(f'{op}: need one bias per weight and at least one layer, got {len(weights)} weights and '
                         f'{len(biases)} biases')
    for i, (w, b) in enumerate(zip(weights, biases)):
        check_tensor(op, f'weights[{i}]', w, ndim=2)
        check_tensor(op, f'biases[{i}]', b, ndim=1)
    tensors = (point_part, xyz, ctr, idx, count, w_xyz, fill, *weights, *biases)
    check_same(op, ('point_part', 'xyz', 'ctr', 'idx', 'count', 'w_xyz', 'fill') + tuple(
        f'{n}[{i}]' for n in ('weights', 'biases') for i in range(len(weights))), tensors, what=('device',))
    N, C = point_part.shape
    M, K = idx.shape
    if xyz.shape[0] != N or w_xyz.shape[0] != C or fill.shape[0] != C:
        raise ValueError(f'{op}: point_part {tuple(point_part.shape)}, xyz {tuple(xyz.shape)}, w_xyz '
                         f'{tuple(w_xyz.shape)} and fill {tuple(fill.shape)} disagree '
                         '(need (N, C), (N, 3), (C, 3), (C,))')
    if ctr.shape[0] != M or count.shape[0] != M or K < 1:
        raise ValueError(f'{op}: ctr {tuple(ctr.shape)}, idx {tuple(idx.shape)} and count {tuple(count.shape)} '
                         'disagree (need (M, 3), (M, K >= 1), (M,))')
    width = C
    for i, (w, b) in enumerate(zip(weights, biases)):
        if w.shape[1] != width or b.shape[0] != w.shape[0]:
            raise ValueError(f'{op}: layer {i} has weight {tuple(w.shape)} and bias {tuple(b.shape)} after width '
                             f'{width} (need (C_l, {width}) and (C_l,))')
        width = w.shape[0]
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors if t.is_floating_point()):
        _check_slots(op, idx, count, N)
        return _mlp_max_torch(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases)
    if torch.compiler.is_compiling() or point_part.device.type != 'cpu' or torch.autograd._profiler_enabled():
        return _group_mlp_max_op(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases)
    # eager on the CPU: without the custom op's dispatch (as group_first_layer); a profiler sees the op
    return _mlp_max_values(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases)
