"""Shared MLPs on a rows layout: activations as (L, C) matrices, one row per point (or per grouped neighbour).

A 1x1 convolution over (B, C, M, K) is a matrix product over the B*M*K positions. On the NCHW layout torch runs
it at about half the machine's matmul rate (at 1 thread and batch < 16 through its unblocked slow path); on rows
it is one ``addmm`` per layer, BatchNorm sees channels-last data (or is folded away, for inference), ReLU runs in
place and the neighbour max-pool reduces contiguous blocks of K rows. The maths is the same; only the summation
order inside the products differs.

The modules are the usual ``nn.Sequential`` of Conv1d/Conv2d (1x1) / Linear, BatchNorm1d/2d and ReLU, so
parameters, state-dict names and BatchNorm running statistics stay exactly those of the channels-first code.
Which layout the point backbone uses is a policy (:func:`current_layout`): rows, for training and inference, unless
``PDMSSD_MLP_LAYOUT=channels_first`` (or ``tools/train.py --mlp_layout channels_first``).
"""
import contextlib
import os

import torch
import torch.nn as nn
import torch.nn.functional as F

LINEAR_LAYERS = (nn.Conv1d, nn.Conv2d, nn.Linear)
_ROWS_NATIVE = (nn.Linear, nn.BatchNorm1d, nn.ReLU, nn.Identity)
LAYOUTS = ('auto', 'rows', 'channels_first')
_layout = [os.environ.get('PDMSSD_MLP_LAYOUT', 'auto').strip().lower() or 'auto']
if _layout[0] not in LAYOUTS:
    raise ValueError(f'PDMSSD_MLP_LAYOUT={_layout[0]!r} is not one of {LAYOUTS}')


def current_layout(training=False):
    """Layout the point backbone's shared MLPs run on: 'rows' or 'channels_first' (the original NCHW code).

    The policy (``set_layout`` / ``use_layout`` / env ``PDMSSD_MLP_LAYOUT``) is 'auto' by default, which is rows for
    inference and training: the same maths as channels first and 1.2-1.3x faster training steps on CPU
    (docs/performance.md), with other float rounding; docs/memorisation.md and docs/training.md show that it learns
    the same. 'channels_first' reproduces, bit for bit, training runs made before rows became the default.
    ``training`` is kept for callers that ask per mode; both modes follow the same policy.
    """
    del training
    return 'rows' if _layout[0] == 'auto' else _layout[0]


def set_layout(name):
    """'auto', 'rows' or 'channels_first' (see :func:`current_layout`)."""
    if name not in LAYOUTS:
        raise ValueError(f'set_layout: {name!r} is not one of {LAYOUTS}')
    _layout[0] = name


@contextlib.contextmanager
def use_layout(name):
    """Run the point backbone's shared MLPs on ``name`` inside the block (see :func:`current_layout`)."""
    old = _layout[0]
    set_layout(name)
    try:
        yield
    finally:
        _layout[0] = old


def linear_rows(layer, x):
    """1x1 Conv1d/Conv2d or Linear applied to rows x (L, C_in) -> (L, C_out), bias fused into the product."""
    w = layer.weight
    if w.dim() > 2:
        if any(k != 1 for k in w.shape[2:]):
            raise ValueError(f'linear_rows: {type(layer).__name__} with kernel {tuple(w.shape[2:])} is not pointwise')
        w = w.reshape(w.shape[0], w.shape[1])
    return F.linear(x, w, layer.bias)


def batchnorm_rows(bn, x, row_weight=None):
    """BatchNorm1d/2d on rows x (L, C), statistics over all L rows (as over B*M*K positions channels first).

    The 2-D (L, C) input takes torch's vectorised channels-last kernels, forward and backward. The running-statistics
    bookkeeping is the one of ``nn.BatchNorm*.forward`` (``num_batches_tracked``, momentum None = cumulative
    average), so a state dict trained here equals one trained channels first up to float rounding.

    ``row_weight`` (L,) float: row l stands for ``row_weight[l]`` identical rows (the compact rows of the SA layers,
    which leave out a ball's repeated slots); batch statistics are then those of the expanded rows
    (:class:`_WeightedBatchNorm`). Without batch statistics (eval mode) the weights change nothing."""
    factor = 0.0 if bn.momentum is None else bn.momentum
    if bn.training and bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        factor = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
    use_batch_stats = bn.training or (bn.running_mean is None and bn.running_var is None)
    keep_stats = not bn.training or bn.track_running_stats
    if row_weight is not None and use_batch_stats:
        y, mean, var = _WeightedBatchNorm.apply(x, row_weight, bn.weight, bn.bias, bn.eps)
        if keep_stats and bn.running_mean is not None:
            with torch.no_grad():
                n = float(row_weight.sum())
                bn.running_mean.lerp_(mean.to(bn.running_mean.dtype), factor)
                bn.running_var.lerp_((var * (n / max(n - 1.0, 1.0))).to(bn.running_var.dtype), factor)
        return y
    return F.batch_norm(x, bn.running_mean if keep_stats else None, bn.running_var if keep_stats else None,
                        bn.weight, bn.bias, use_batch_stats, factor, bn.eps)


def _at_least_fp32(t):
    return t if t.dtype in (torch.float32, torch.float64) else t.float()


class _WeightedBatchNorm(torch.autograd.Function):
    """Training-mode BatchNorm of rows x (R, C) where row r stands for ``weight[r]`` identical rows: the output,
    mean and biased variance of BatchNorm over the W = sum(weight) expanded rows, and its backward, where the
    gradient of row r is the sum of its copies' gradients:

        dx_r = gamma * rstd * (g_r - weight_r / W * (sum_s g_s + xhat_r * sum_s g_s xhat_s)).

    Computed in float32 or wider (as BatchNorm under autocast). Returns (y (R, C), mean (C,), var (C,))."""

    @staticmethod
    def forward(ctx, x, weight, gamma, beta, eps):
        with torch.autocast(x.device.type, enabled=False):
            return _WeightedBatchNorm._forward(ctx, _at_least_fp32(x), weight, gamma, beta, eps)

    @staticmethod
    def _forward(ctx, x, weight, gamma, beta, eps):
        w = (weight / weight.sum()).to(x.dtype)
        mean = w @ x
        xhat = x - mean
        var = w @ (xhat * xhat)
        rstd = torch.rsqrt(var + eps)
        xhat.mul_(rstd)
        y = xhat * gamma if gamma is not None else xhat.clone()
        if beta is not None:
            y.add_(beta)
        ctx.save_for_backward(xhat, w, rstd, gamma)
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    def backward(ctx, gy, _gmean, _gvar):
        with torch.autocast(gy.device.type, enabled=False):
            return _WeightedBatchNorm._backward(ctx, _at_least_fp32(gy))

    @staticmethod
    def _backward(ctx, gy):
        xhat, w, rstd, gamma = ctx.saved_tensors
        gbeta = gy.sum(0)
        ggamma = (gy * xhat).sum(0)
        scale = rstd * gamma if gamma is not None else rstd
        gx = torch.addcmul(gbeta, xhat, ggamma)       # sum g + xhat * sum g xhat
        gx = torch.addcmul(gy, w[:, None], gx, value=-1.0).mul_(scale)
        return (gx, None, ggamma if gamma is not None and ctx.needs_input_grad[2] else None,
                gbeta if ctx.needs_input_grad[3] else None, None)


_onednn_enabled = [True]
_fused_conv_relu = [None]   # None: not probed yet; then whether this torch build has the kernel


@contextlib.contextmanager
def onednn_fusion(enabled):
    """Allow (default) or forbid the oneDNN fused conv + ReLU kernel inside the block (the unfused ops give the
    same result; e.g. FLOP counters only see aten convolutions)."""
    old = _onednn_enabled[0]
    _onednn_enabled[0] = bool(enabled)
    try:
        yield
    finally:
        _onednn_enabled[0] = old


def linear_relu_rows(layer, x):
    """ReLU(linear_rows(layer, x)): one addmm (bias in the product) and an in-place ReLU.

    Not oneDNN's fused linear + bias + ReLU kernel: on the 2-core AMD EPYC of docs/performance.md the
    addmm (MKL) runs the model's shapes 5-10 % faster than it although the ReLU costs one more pass over the
    output (the 2048^2 product: 158 against 132 GFLOP/s), and the whole inference path ran 4-9 % faster."""
    return torch.relu_(linear_rows(layer, x))


def mlp_rows(seq, x, start=0, row_weight=None):
    """Run the children ``seq[start:]`` of a shared MLP on rows x (L, C) -> (L, C_out).

    Children: pointwise Conv1d/Conv2d/Linear, BatchNorm1d/2d, ReLU, Identity (a BatchNorm folded away by
    ``fuse_for_inference``). ReLU is applied in place: no input of a later backward is overwritten (addmm and
    BatchNorm do not keep their outputs). ``row_weight``: see :func:`batchnorm_rows`.
    """
    if start == 0 and all(isinstance(m, _ROWS_NATIVE) for m in seq):
        return seq(x)   # Linear / BatchNorm1d take rows as they are: the module call (and its hooks) as before
    return _run_layers([m for m in list(seq)[start:] if not isinstance(m, nn.Identity)], x, row_weight)


def mlp_max_rows(seq, x, pool, start=0, row_weight=None):
    """``pool(mlp_rows(seq, x, start, row_weight))`` for a max-pool ``pool`` over groups of rows, (L, C) -> (G, C).

    Without autograd a last Linear + ReLU pools before its bias and ReLU: x -> x + b and ReLU are non-decreasing
    (IEEE rounding is monotonic), so max_k ReLU(y_k + b) = ReLU(max_k y_k + b), and the product runs without the
    bias (no broadcast copy of it into the L rows, no read of it in the GEMM, no ReLU pass over the L rows). The
    values are those of the unpooled order up to where the GEMM rounds its bias addition (a few ulp)."""
    layers = [m for m in list(seq)[start:] if not isinstance(m, nn.Identity)]
    if torch.is_grad_enabled() or len(layers) < 2 or not isinstance(layers[-2], LINEAR_LAYERS) \
            or not isinstance(layers[-1], nn.ReLU) or layers[-2].bias is None:
        return pool(mlp_rows(seq, x, start, row_weight))
    last = layers[-2]
    x = _run_layers(layers[:-2], x, row_weight)
    w = last.weight.reshape(last.weight.shape[0], -1)
    return torch.relu_(pool(torch.mm(x, w.t())).add_(last.bias))


def _run_layers(layers, x, row_weight):
    """Apply ``layers`` (Linear-like / BatchNorm / ReLU, no Identity) to rows x; Linear + ReLU as one step."""
    i = 0
    while i < len(layers):
        m = layers[i]
        if isinstance(m, LINEAR_LAYERS) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU):
            x = linear_relu_rows(m, x)
            i += 2
            continue
        if isinstance(m, LINEAR_LAYERS):
            x = linear_rows(m, x)
        elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            x = batchnorm_rows(m, x, row_weight)
        elif isinstance(m, nn.ReLU):
            x = torch.relu_(x)
        else:
            raise TypeError(f'mlp_rows: unsupported layer {type(m).__name__}')
        i += 1
    return x


def _onednn_conv_relu_ok(x, conv):
    """Whether oneDNN's fused conv2d + bias + ReLU kernel may run on ``x``: CPU float32, no autograd (the kernel
    has no backward), and the op exists in this torch build (checked once; any failure falls back)."""
    if not _onednn_enabled[0] or x.device.type != 'cpu' or x.dtype != torch.float32 or torch.is_grad_enabled() \
            or conv.groups != 1 or not isinstance(conv.padding, tuple):
        return False
    if _fused_conv_relu[0] is None:
        try:
            a, w = torch.randn(1, 3, 5, 5), torch.randn(2, 3, 3, 3)
            out = torch.ops.mkldnn._convolution_pointwise(a, w, None, [1, 1], [1, 1], [1, 1], 1, 'relu', [], '')
            _fused_conv_relu[0] = bool(torch.allclose(out, torch.relu(F.conv2d(a, w, padding=1)), atol=1e-5))
        except (AttributeError, RuntimeError, NotImplementedError):
            _fused_conv_relu[0] = False
    return _fused_conv_relu[0]



def conv2d_stack(seq, x):
    """Run an nn.Sequential of Conv2d / BatchNorm2d / ReLU / Identity on x (B, C, H, W). Without autograd a
    Conv2d directly followed by ReLU (the fused model) runs as one oneDNN kernel; otherwise module by module."""
    if not any(isinstance(m, nn.Conv2d) and _onednn_conv_relu_ok(x, m) for m in seq):
        return seq(x)
    layers = [m for m in seq if not isinstance(m, nn.Identity)]
    i = 0
    while i < len(layers):
        m = layers[i]
        if isinstance(m, nn.Conv2d) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU) \
                and _onednn_conv_relu_ok(x, m):
            x = torch.ops.mkldnn._convolution_pointwise(x, m.weight, m.bias, list(m.padding), list(m.stride),
                                                        list(m.dilation), m.groups, 'relu', [], '')
            i += 2
            continue
        x = m(x)
        i += 1
    return x


def neighbour_max(rows, k):
    """Max-pool over groups of ``k`` consecutive rows: (L*k, C) -> (L, C).

    Without autograd ``amax`` (no indices); with it ``max`` with indices, whose backward is one scatter, where
    ``amax``'s backward compares, counts and divides over all L*k rows (about 1.4x slower forward + backward).
    The gradient goes to one of tied maxima, as in the channels-first ``max(dim=-1)``."""
    grouped = rows.view(-1, k, rows.shape[-1])
    if torch.is_grad_enabled() and rows.requires_grad:
        return grouped.max(dim=1)[0]
    return grouped.amax(dim=1)


def channels_first_to_rows(t):
    """(B, C, N) -> (B*N, C) contiguous."""
    return t.transpose(1, 2).reshape(-1, t.shape[1])


def rows_to_channels_first(rows, batch_size):
    """(B*N, C) -> (B, C, N) contiguous (the layout of the backbone's feature stack)."""
    return rows.view(batch_size, -1, rows.shape[-1]).transpose(1, 2).contiguous()
