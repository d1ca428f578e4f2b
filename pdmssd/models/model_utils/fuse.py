"""Inference-time fusion: every BatchNorm folded into the convolution / linear layer in front of it.

In eval mode BatchNorm is a fixed per-channel affine map y = g (x - mean) / sqrt(var + eps) + beta, so a layer
``x -> W x (+ b)`` followed by it equals one layer with W' = s W (s = g / sqrt(var + eps) per output channel) and
b' = s (b - mean) + beta. Folding removes one full pass over every activation tensor (BatchNorm) and lets the
shared MLPs run as plain ``addmm`` calls.

``fuse_for_inference(model)`` returns a folded copy (the original stays trainable and untouched); the copy is in
eval mode and refuses to run in training mode, because its BatchNorm statistics are gone.
"""
import copy

import torch
import torch.nn as nn

_FOLDABLE = (nn.Conv1d, nn.Conv2d, nn.Linear)
_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d)


@torch.no_grad()
def fold_batchnorm(layer, bn):
    """Fold an eval-mode ``bn`` into ``layer`` (Conv1d/Conv2d/Linear) in place; the folded layer gets a bias.

    The arithmetic is done in float64 so that folding adds no error beyond the final float32 rounding.
    """
    if not isinstance(layer, _FOLDABLE) or not isinstance(bn, _NORMS):
        raise TypeError(f'fold_batchnorm: cannot fold {type(bn).__name__} into {type(layer).__name__}')
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError('fold_batchnorm: BatchNorm without running statistics (track_running_stats=False) '
                         'normalises with batch statistics and cannot be folded')
    w = layer.weight.double()
    scale = bn.running_var.double().add(bn.eps).rsqrt()
    if bn.weight is not None:
        scale = scale * bn.weight.double()
    bias = layer.bias.double() if layer.bias is not None else torch.zeros_like(scale)
    bias = (bias - bn.running_mean.double()) * scale
    if bn.bias is not None:
        bias = bias + bn.bias.double()
    shape = (-1,) + (1,) * (w.dim() - 1)
    layer.weight.copy_((w * scale.view(shape)).to(layer.weight.dtype))
    if layer.bias is None:
        layer.bias = nn.Parameter(bias.to(layer.weight.dtype), requires_grad=False)
    else:
        layer.bias.copy_(bias.to(layer.bias.dtype))
    return layer


def fold_sequential(seq):
    """In place: every (Conv/Linear, BatchNorm) pair of consecutive children of ``seq`` is folded and the
    BatchNorm replaced by ``nn.Identity``. Returns the number of folded pairs."""
    names = list(seq._modules)
    n = 0
    for a, b in zip(names[:-1], names[1:]):
        layer, bn = seq._modules[a], seq._modules[b]
        if isinstance(layer, _FOLDABLE) and isinstance(bn, _NORMS) and bn.num_features == layer.weight.shape[0]:
            fold_batchnorm(layer, bn)
            seq._modules[b] = nn.Identity()
            n += 1
    return n


def _refuse_training(module, _inputs):
    if module.training:
        raise RuntimeError('this model was fused for inference (BatchNorm folded into the weights); train the '
                           'original model, not the copy returned by fuse_for_inference')


def fuse_for_inference(model, inplace=False):
    """Eval-mode model with every BatchNorm folded into the layer before it (see the module docstring).

    Args:
        model: any nn.Module; BatchNorms are folded where they directly follow a Conv1d/Conv2d/Linear inside an
            nn.Sequential (every shared MLP, FC branch and the heatmap convolutions of this package).
        inplace: fold ``model`` itself instead of a deep copy (saves memory; the model can then no longer train).
    Returns:
        the fused model, in eval mode, with ``fused_for_inference = True`` and ``num_folded`` (pairs folded).
        Its forward raises if it is put back into training mode.
    """
    fused = model if inplace else copy.deepcopy(model)
    fused.eval()
    n = 0
    for m in list(fused.modules()):
        if isinstance(m, nn.Sequential):
            n += fold_sequential(m)
    for p in fused.parameters():
        p.requires_grad_(False)
    fused.fused_for_inference = True
    fused.num_folded = n
    fused.register_forward_pre_hook(_refuse_training)
    return fused


def is_fused(model):
    """Whether ``model`` came out of :func:`fuse_for_inference`."""
    return bool(getattr(model, 'fused_for_inference', False))
