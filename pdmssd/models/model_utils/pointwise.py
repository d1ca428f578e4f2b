"""Shared MLPs on a rows layout: activations as (L, C) matrices, one row per point (or per grouped neighbour).

A 1x1 convolution over (B, C, M, K) is a matrix product over the B*M*K positions. On the NCHW layout torch runs
it at about half the machine's matmul rate (at 1 thread and batch < 16 through its unblocked slow path); on rows
it is one ``addmm`` per layer, BatchNorm sees channels-last data, ReLU runs in place (or inside the matmul: oneDNN's
fused linear + bias + ReLU, for the BatchNorm-folded model) and the neighbour max-pool reduces contiguous blocks of
K rows. The maths is the same; only the summation order inside the products differs.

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

_LINEAR = (nn.Conv1d, nn.Conv2d, nn.Linear)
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


def batchnorm_rows(bn, x):
    """BatchNorm1d/2d on rows x (L, C), statistics over all L rows (as over B*M*K positions channels first).

    The 2-D (L, C) input takes torch's vectorised channels-last kernels, forward and backward. The running-statistics
    bookkeeping is the one of ``nn.BatchNorm*.forward`` (``num_batches_tracked``, momentum None = cumulative
    average), so a state dict trained here equals one trained channels first up to float rounding."""
    factor = 0.0 if bn.momentum is None else bn.momentum
    if bn.training and bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        factor = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
    use_batch_stats = bn.training or (bn.running_mean is None and bn.running_var is None)
    keep_stats = not bn.training or bn.track_running_stats
    return F.batch_norm(x, bn.running_mean if keep_stats else None, bn.running_var if keep_stats else None,
                        bn.weight, bn.bias, use_batch_stats, factor, bn.eps)


_onednn_enabled = [True]
_fused_linear_relu = [None]   # None: not probed yet; then whether this torch build has the kernel
_fused_conv_relu = [None]


@contextlib.contextmanager
def onednn_fusion(enabled):
    """Allow (default) or forbid the oneDNN fused linear/conv + ReLU kernels inside the block (the unfused ops
    give the same result; e.g. FLOP counters only see aten matmuls)."""
    old = _onednn_enabled[0]
    _onednn_enabled[0] = bool(enabled)
    try:
        yield
    finally:
        _onednn_enabled[0] = old


def _onednn_linear_relu_ok(x):
    """Whether oneDNN's fused linear + bias + ReLU kernel may run on ``x``: CPU float32, no autograd (the
    kernel has no backward), and the op exists in this torch build (checked once; any failure falls back)."""
    if not _onednn_enabled[0] or x.device.type != 'cpu' or x.dtype != torch.float32 \
            or (torch.is_grad_enabled() and x.requires_grad):
        return False
    if _fused_linear_relu[0] is None:
        try:
            a, w = torch.randn(4, 3), torch.randn(2, 3)
            out = torch.ops.mkldnn._linear_pointwise(a, w, None, 'relu', [], '')
            _fused_linear_relu[0] = bool(torch.allclose(out, torch.relu(a @ w.t()), atol=1e-5))
        except (AttributeError, RuntimeError, NotImplementedError):
            _fused_linear_relu[0] = False
    return _fused_linear_relu[0]



def linear_relu_rows(layer, x):
    """ReLU(linear_rows(layer, x)) in one pass when oneDNN's fused kernel can run, else addmm + in-place ReLU."""
    if _onednn_linear_relu_ok(x) and not layer.weight.requires_grad:
        w = layer.weight.reshape(layer.weight.shape[0], -1)
        return torch.ops.mkldnn._linear_pointwise(x.contiguous(), w, layer.bias, 'relu', [], '')
    return torch.relu_(linear_rows(layer, x))


def mlp_rows(seq, x, start=0):
    """Run the children ``seq[start:]`` of a shared MLP on rows x (L, C) -> (L, C_out).

    Children: pointwise Conv1d/Conv2d/Linear, BatchNorm1d/2d, ReLU, Identity (a BatchNorm folded away by
    ``fuse_for_inference``). ReLU is applied in place: no input of a later backward is overwritten (addmm and
    BatchNorm do not keep their outputs). A linear layer directly followed by ReLU (the fused model) runs as one
    kernel without autograd.
    """
    if start == 0 and all(isinstance(m, _ROWS_NATIVE) for m in seq) and not _onednn_linear_relu_ok(x):
        return seq(x)   # Linear / BatchNorm1d take rows as they are: the module call (and its hooks) as before
    layers = [m for m in list(seq)[start:] if not isinstance(m, nn.Identity)]
    i = 0
    while i < len(layers):
        m = layers[i]
        if isinstance(m, _LINEAR) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU):
            x = linear_relu_rows(m, x)
            i += 2
            continue
        if isinstance(m, _LINEAR):
            x = linear_rows(m, x)
        elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            x = batchnorm_rows(m, x)
        elif isinstance(m, nn.ReLU):
            x = torch.relu_(x)
        else:
            raise TypeError(f'mlp_rows: unsupported layer {type(m).__name__}')
        i += 1
    return x


def _onednn_conv_relu_ok(x, conv):
    """Like :func:`_onednn_linear_relu_ok` for oneDNN's fused conv2d + bias + ReLU."""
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
