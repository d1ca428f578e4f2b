"""Whole-scene augmentations: ``random_world_flip``, ``random_world_rotation``, ``random_world_scaling``,
``random_world_translation``.

Each augmentor is called as ``aug(data_dict, rng)`` with ``rng`` a ``np.random.Generator`` (never the
global RNG) and transforms ``points`` (N, 3+C) and ``gt_boxes`` (M, 7[+2 velocity]) in place of the
dict entries. Heading wrapping to [-pi, pi) happens once after all augmentors (DataAugmentor).
"""
import numpy as np

from pdmssd.config import Key
from pdmssd.registry import AUGMENTORS

__all__ = ['RandomWorldFlip', 'RandomWorldRotation', 'RandomWorldScaling', 'RandomWorldTranslation',
           'flip_along_x', 'flip_along_y', 'rotate_scene', 'scale_scene', 'translate_scene']


def flip_along_x(points, boxes):
    """Mirror across the x axis: y -> -y, heading -> -heading (vy -> -vy). Returns new arrays."""
    points, boxes = points.copy(), boxes.copy()
    points[:, 1] = -points[:, 1]
    boxes[:, 1] = -boxes[:, 1]
    boxes[:, 6] = -boxes[:, 6]
    if boxes.shape[1] > 8:
        boxes[:, 8] = -boxes[:, 8]
    return points, boxes


def flip_along_y(points, boxes):
    """Mirror across the y axis: x -> -x, heading -> -(heading + pi) (vx -> -vx). Returns new arrays."""
    points, boxes = points.copy(), boxes.copy()
    points[:, 0] = -points[:, 0]
    boxes[:, 0] = -boxes[:, 0]
    boxes[:, 6] = -(boxes[:, 6] + np.pi)
    if boxes.shape[1] > 7:
        boxes[:, 7] = -boxes[:, 7]
    return points, boxes


def _rot(xy, angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([xy[:, 0] * c - xy[:, 1] * s, xy[:, 0] * s + xy[:, 1] * c], axis=1)


def rotate_scene(points, boxes, angle):
    """Rotate points and box centres counter-clockwise about the LiDAR z axis; heading += angle."""
    points, boxes = points.copy(), boxes.copy()
    points[:, :2] = _rot(points[:, :2].astype(np.float64), angle)
    boxes[:, :2] = _rot(boxes[:, :2].astype(np.float64), angle)
    boxes[:, 6] += angle
    if boxes.shape[1] > 8:
        boxes[:, 7:9] = _rot(boxes[:, 7:9].astype(np.float64), angle)
    return points, boxes


def scale_scene(points, boxes, scale):
    """Scale point xyz and box centre/size (and velocity) by ``scale``; heading and features unchanged."""
    points, boxes = points.copy(), boxes.copy()
    points[:, :3] *= scale
    boxes[:, :6] *= scale
    if boxes.shape[1] > 7:
        boxes[:, 7:] *= scale
    return points, boxes


def translate_scene(points, boxes, offset):
    """Shift point xyz and box centres by ``offset`` (3,); sizes, headings and features unchanged."""
    points, boxes = points.copy(), boxes.copy()
    points[:, :3] += np.asarray(offset, points.dtype)
    boxes[:, :3] += np.asarray(offset, boxes.dtype)
    return points, boxes


def _apply(data_dict, fn, *args):
    """``points, boxes = fn(points, gt_boxes, *args)`` on the dict (an empty (0, 7) box set when it has none)."""
    boxes = data_dict.get('gt_boxes')
    data_dict['points'], boxes = fn(data_dict['points'], np.zeros((0, 7), np.float32) if boxes is None else boxes,
                                    *args)
    if 'gt_boxes' in data_dict:
        data_dict['gt_boxes'] = boxes
    return data_dict


@AUGMENTORS.register('random_world_flip')
class RandomWorldFlip:
    """Flip the scene with probability ``PROBABILITY`` per axis in ``ALONG_AXIS_LIST``."""
    CONFIG_KEYS = {
        'ALONG_AXIS_LIST': Key(['x'], "axes to flip along: 'x' mirrors y, 'y' mirrors x"),
        'PROBABILITY': Key(0.5, 'probability of flipping along each listed axis', bounds='[0, 1]'),
    }

    def __init__(self, cfg, **kwargs):
        self.axes = list(cfg['ALONG_AXIS_LIST'])
        bad = [a for a in self.axes if a not in ('x', 'y')]
        if bad:
            raise ValueError(f"random_world_flip.ALONG_AXIS_LIST: {bad} not in ['x', 'y']")
        self.prob = float(cfg['PROBABILITY'])

    def __call__(self, data_dict, rng):
        for axis in self.axes:
            if rng.random() < self.prob:
                _apply(data_dict, flip_along_x if axis == 'x' else flip_along_y)
        return data_dict


@AUGMENTORS.register('random_world_rotation')
class RandomWorldRotation:
    """Rotate the scene about z by one angle ~ U(WORLD_ROT_ANGLE) (a scalar a means [-a, a])."""
    CONFIG_KEYS = {
        'WORLD_ROT_ANGLE': Key([-0.78539816, 0.78539816], 'rotation angle range in rad', types=(list, tuple, int, float)),
    }

    def __init__(self, cfg, **kwargs):
        r = cfg['WORLD_ROT_ANGLE']
        self.range = [-abs(float(r)), abs(float(r))] if isinstance(r, (int, float)) else [float(v) for v in r]

    def __call__(self, data_dict, rng):
        angle = rng.uniform(self.range[0], self.range[1])
        return _apply(data_dict, rotate_scene, angle)


@AUGMENTORS.register('random_world_scaling')
class RandomWorldScaling:
    """Scale the scene by s ~ U(WORLD_SCALE_RANGE); skipped when the range is narrower than 1e-3."""
    CONFIG_KEYS = {
        'WORLD_SCALE_RANGE': Key([0.95, 1.05], 'scale factor range'),
    }

    def __init__(self, cfg, **kwargs):
        self.range = [float(v) for v in cfg['WORLD_SCALE_RANGE']]

    def __call__(self, data_dict, rng):
        if self.range[1] - self.range[0] < 1e-3:
            return data_dict
        scale = rng.uniform(self.range[0], self.range[1])
        return _apply(data_dict, scale_scene, scale)


@AUGMENTORS.register('random_world_translation')
class RandomWorldTranslation:
    """Shift the whole scene by one offset per frame, each axis ~ N(0, NOISE_TRANSLATE_STD[axis]). With noise in z
    only, the detector sees the road at other heights below the sensor (another mounting, a loaded car, a road
    that bends up or down) and cannot tie a box's height to one absolute z."""
    CONFIG_KEYS = {
        'NOISE_TRANSLATE_STD': Key([0.0, 0.0, 0.05], 'standard deviation (m) of the x, y, z shift; a number: '
                                                     'the same for the three axes', types=(list, tuple, int, float),
                                   bounds='[0, inf)'),
    }

    def __init__(self, cfg, **kwargs):
        std = cfg['NOISE_TRANSLATE_STD']
        std = [std] * 3 if isinstance(std, (int, float)) else list(std)
        if len(std) != 3 or not all(isinstance(v, (int, float)) and v >= 0 for v in std):
            raise ValueError(f'random_world_translation.NOISE_TRANSLATE_STD: expected three numbers >= 0 (or one), '
                             f'got {cfg["NOISE_TRANSLATE_STD"]!r}')
        self.std = np.asarray(std, np.float64)

    def __call__(self, data_dict, rng):
        if not self.std.any():
            return data_dict
        return _apply(data_dict, translate_scene, rng.normal(0.0, 1.0, 3) * self.std)
