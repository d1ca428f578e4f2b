"""Loss terms shared by the IA-SSD head and heads derived from it (IA-SSD, Zhang et al., CVPR 2022).

Every function returns a finite value when it gets no positives (an empty selection gives 0 with a gradient path, so
a step with no positive point is still a valid step).
"""
import torch
import torch.nn.functional as F

from pdmssd.models.model_utils.host import values_known
from pdmssd.utils.box_utils import boxes3d_to_corners3d


def zero_with_graph(t):
    """A scalar 0 connected to ``t``'s graph (a loss term with nothing to sum; +0.0 avoids printing -0.0)."""
    return t.sum() * 0.0 + 0.0


def smooth_l1(diff, beta):
    """Elementwise smooth-L1 (Huber / beta) of ``diff``: 0.5 d^2 / beta if |d| < beta else |d| - 0.5 beta."""
    ad = diff.abs()
    if beta < 1e-5:
        return ad
    return torch.where(ad < beta, 0.5 * ad ** 2 / beta, ad - 0.5 * beta)


def sigmoid_bce(logits, targets):
    """Elementwise sigmoid binary cross-entropy on logits (numerically stable form)."""
    return torch.clamp(logits, min=0) - logits * targets + torch.log1p(torch.exp(-logits.abs()))


def weighted_sigmoid_bce(logits, targets, weights):
    """IA-SSD's 'WeightedCrossEntropy': per-class sigmoid BCE, mean over classes, weighted sum over points.

    Args:
        logits, targets: (N, C); weights: (N,).
    Returns:
        scalar ``sum_n weights[n] * mean_c BCE(logits[n, c], targets[n, c])``.
    """
    return (sigmoid_bce(logits, targets).mean(dim=-1) * weights).sum()


def soft_class_targets(labels, num_class, soft=None):
    """(N,) labels (-1/0/1..C) -> (N, C) one-hot of the foreground classes (background/ignored rows are 0),
    optionally multiplied by per-point soft weights (centerness)."""
    one_hot = F.one_hot(torch.clamp(labels, min=0), num_class + 1)[:, 1:].to(torch.float32)
    if soft is not None:
        one_hot = one_hot * soft[:, None]
    return one_hot


def vote_loss(seeds, offsets, targets, labels, num_class=None):
    """Contextual vote loss: per class, mean smooth-L1 (beta = 1) of ``seeds + offsets - targets`` over that class's
    positive seeds and the 3 coordinates; then the mean over the classes present.

    Args:
        seeds, offsets (raw, unclamped), targets: (K, 3); labels: (K,) long, > 0 = positive.
        num_class: the classes 1..num_class that may be present; only used for tensors without values (fake
            tensors), whose classes cannot be read: the same ops then run for every class.
    Returns:
        scalar; 0 (connected to ``offsets``) when no seed is positive.
    """
    pos = labels > 0
    known = values_known(labels)
    if known and not bool(pos.any()):
        return zero_with_graph(offsets)
    err = smooth_l1(seeds + offsets - targets, beta=1.0).mean(dim=1)
    classes = torch.unique(labels[pos]).tolist() if known else range(1, (num_class or 1) + 1)
    per_class = [err[labels == c].mean() for c in classes]
    return torch.stack(per_class).mean()


def corner_loss(pred_boxes, gt_boxes):
    """Per-box corner loss: mean over the 8 corners of smooth-L1 (beta = 1) of the corner distance, taking the smaller
    of the distances to the GT corners and to the GT corners with heading + pi.

    Args:
        pred_boxes, gt_boxes: (N, 7).
    Returns:
        (N,) losses.
    """
    pc = boxes3d_to_corners3d(pred_boxes)  # differentiable torch path
    gc = boxes3d_to_corners3d(gt_boxes)
    flipped = gt_boxes.clone()
    flipped[:, 6] = flipped[:, 6] + torch.pi
    gcf = boxes3d_to_corners3d(flipped)
    d = torch.minimum(torch.linalg.norm(pc - gc, dim=2), torch.linalg.norm(pc - gcf, dim=2))
    return smooth_l1(d, beta=1.0).mean(dim=1)
