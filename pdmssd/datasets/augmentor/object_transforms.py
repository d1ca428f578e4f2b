"""Per-object augmentations for domain robustness: ``random_object_scaling`` (ST3D's random object scaling,
Yang et al., CVPR 2021) and ``object_size_normalization`` (statistical normalisation, Wang et al., "Train in
Germany, Test in the USA", CVPR 2020).

Both resize labelled objects together with the points inside them, in each box's own frame and about the centre
of its bottom face: the object keeps standing where it stood (scaling about the box centre would sink a grown car
into the road and lift a shrunk one off it). Points that a grown box now covers but that belonged to no object
(ground, clutter) are removed, as the object would hide them. An object whose resized footprint would overlap
another box in bird's-eye view keeps its size.
"""
import numpy as np

from pdmssd.config import Key
from pdmssd.registry import AUGMENTORS
from pdmssd.utils.box_utils import boxes_bev_overlap, points_in_boxes_owner

__all__ = ['RandomObjectScaling', 'ObjectSizeNormalization', 'resize_objects']


def resize_objects(points, boxes, factors):
    """Resize each box k by ``factors[k]`` = (fl, fw, fh) about its bottom centre, with its points.

    Args: points (N, 3+C), boxes (M, 7+) LiDAR boxes, factors (M, 3). A point inside several boxes moves with
    the first. Returns (points (N', 3+C), boxes (M, 7+)), new arrays; boxes whose resized footprint would
    overlap another box keep their size (and their points stay)."""
    points = np.array(points, copy=True)
    boxes = np.array(boxes, dtype=np.float64, copy=True)
    factors = np.array(factors, np.float64).reshape(len(boxes), 3)
    if len(boxes) == 0 or len(points) == 0:
        return points, boxes.astype(np.float32)
    owner = points_in_boxes_owner(points[:, :3], boxes)
    new = boxes.copy()
    new[:, 3:6] *= factors
    new[:, 2] = boxes[:, 2] - boxes[:, 5] / 2 + new[:, 5] / 2
    # Only a box whose circumscribed circle (at the larger of its two sizes) reaches another's can collide: the
    # exact test below runs for those alone (the same answer; boxes_bev_overlap skips such pairs itself).
    reach = np.maximum(np.hypot(new[:, 3], new[:, 4]), np.hypot(boxes[:, 3], boxes[:, 4])) / 2
    dist = np.hypot(boxes[:, None, 0] - boxes[None, :, 0], boxes[:, None, 1] - boxes[None, :, 1])
    near = ~(dist > reach[:, None] + reach[None, :] + 1e-5)
    np.fill_diagonal(near, False)
    for k in np.flatnonzero(near.any(axis=1)):   # in order: the boxes before k as decided, those after as they were
        if boxes_bev_overlap(new[k:k + 1], np.r_[new[:k], boxes[k + 1:]]).any():
            new[k] = boxes[k]
            factors[k] = 1.0
    scaled = (factors != 1.0).any(axis=1)
    moved = np.flatnonzero(owner >= 0)
    moved = moved[scaled[owner[moved]]]                  # the points of the objects that change size
    k = owner[moved]
    b, f = boxes[k], factors[k]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    p = points[moved, :3]
    dx, dy = p[:, 0] - b[:, 0], p[:, 1] - b[:, 1]
    lx, ly = (dx * c + dy * s) * f[:, 0], (-dx * s + dy * c) * f[:, 1]
    bottom = b[:, 2] - b[:, 5] / 2
    points[moved, 0] = b[:, 0] + lx * c - ly * s
    points[moved, 1] = b[:, 1] + lx * s + ly * c
    points[moved, 2] = bottom + (p[:, 2] - bottom) * f[:, 2]
    grown = np.flatnonzero((factors > 1.0).any(axis=1))
    if len(grown):
        hidden = (points_in_boxes_owner(points[:, :3], new[grown]) >= 0) & (owner < 0)
        points = points[~hidden]
    return points, new.astype(np.float32)


def _apply(data_dict, factors):
    if 'gt_boxes' not in data_dict or len(data_dict['gt_boxes']) == 0:
        return data_dict
    data_dict['points'], data_dict['gt_boxes'] = resize_objects(data_dict['points'], data_dict['gt_boxes'],
                                                                factors)
    return data_dict


@AUGMENTORS.register('random_object_scaling')
class RandomObjectScaling:
    """ST3D's random object scaling: every labelled object is scaled by its own factor ~ U(SCALE_UNIFORM_NOISE),
    the same along its length, width and height, so the detector cannot rely on the source domain's exact sizes."""
    CONFIG_KEYS = {
        'SCALE_UNIFORM_NOISE': Key([0.9, 1.1], 'range of the per-object scale factor (lo <= hi)', bounds='(0, inf)',
                                   length=2),
    }

    def __init__(self, cfg, **kwargs):
        lo, hi = (float(v) for v in cfg['SCALE_UNIFORM_NOISE'])
        if not (0.0 < lo <= hi):
            raise ValueError(f'random_object_scaling.SCALE_UNIFORM_NOISE: need 0 < lo <= hi, got {[lo, hi]}')
        self.range = (lo, hi)

    def __call__(self, data_dict, rng):
        m = len(data_dict.get('gt_boxes', ()))
        if m == 0 or self.range[1] - self.range[0] < 1e-6 and self.range[0] == 1.0:
            return data_dict
        return _apply(data_dict, np.repeat(rng.uniform(*self.range, size=(m, 1)), 3, axis=1))


@AUGMENTORS.register('object_size_normalization')
class ObjectSizeNormalization:
    """Statistical normalisation: every object of a listed class gets its size changed by that class's
    ``SIZE_DELTA`` (dl, dw, dh) in metres, the target domain's mean size minus the source domain's, so a detector
    trained on the source learns the target's sizes. Deterministic (``rng`` unused)."""
    CONFIG_KEYS = {
        'SIZE_DELTA': Key({}, "{class name: [dl, dw, dh]} metres added to each object's (length, width, height)"),
    }

    def __init__(self, cfg, class_names=None, **kwargs):
        self.delta = {}
        for name, d in dict(cfg['SIZE_DELTA']).items():
            if not isinstance(d, (list, tuple)) or len(d) != 3 or not all(isinstance(v, (int, float)) for v in d):
                raise ValueError(f'object_size_normalization.SIZE_DELTA[{name!r}]: expected [dl, dw, dh] in '
                                 f'metres, got {d!r}')
            self.delta[str(name)] = np.asarray(d, np.float64)

    def __call__(self, data_dict, rng):
        boxes = data_dict.get('gt_boxes')
        if boxes is None or len(boxes) == 0 or not self.delta:
            return data_dict
        names = np.asarray(data_dict['gt_names'])
        delta = np.array([self.delta.get(str(n), np.zeros(3)) for n in names])
        size = np.asarray(boxes, np.float64)[:, 3:6]
        if (size + delta <= 0.05).any():
            k = int(np.argwhere(size + delta <= 0.05)[0, 0])
            raise ValueError(f'object_size_normalization: SIZE_DELTA {self.delta[str(names[k])].tolist()} leaves '
                             f'a {names[k]} of size {size[k].round(2).tolist()} at or below 5 cm')
        return _apply(data_dict, (size + delta) / size)
