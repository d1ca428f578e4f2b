"""Point/box processors: ``mask_points_and_boxes_outside_range``, ``sample_points``, ``shuffle_points``.

Called as ``proc(data_dict, rng)`` with the dataset's ``np.random.Generator``. Context passed at
construction: ``point_cloud_range`` (6,), ``training`` (bool), ``empty_frame_policy``.

Empty frames (no point left): policy ``'dummy_point'`` (default) inserts one point at the range's
minimum corner with zero features and logs a warning naming the frame, so that the model sees a
valid (if meaningless) input; ``'error'`` raises ValueError naming the frame.
"""
import logging

import numpy as np

from pdmssd.config import ConfigError, Key
from pdmssd.registry import PROCESSORS
from pdmssd.utils import box_utils

__all__ = ['EMPTY_FRAME_POLICIES', 'handle_empty_points', 'MaskPointsAndBoxesOutsideRange', 'SamplePoints',
           'ShufflePoints', 'sample_point_indices']

logger = logging.getLogger('pdmssd.datasets')
EMPTY_FRAME_POLICIES = ('dummy_point', 'error')


def handle_empty_points(data_dict, policy, point_cloud_range, stage):
    """Apply the empty-frame policy when ``points`` has 0 rows (see module docstring)."""
    pts = data_dict['points']
    if len(pts):
        return data_dict
    frame = data_dict.get('frame_id')
    if policy == 'error':
        raise ValueError(f'frame {frame}: no point left after {stage} (point cloud range {list(point_cloud_range)}); '
                         f'check the point file / POINT_CLOUD_RANGE, or set EMPTY_FRAME_POLICY: dummy_point')
    logger.warning('frame %s: no point left after %s; inserting one dummy point at %s (EMPTY_FRAME_POLICY=dummy_point)',
                   frame, stage, list(point_cloud_range[:3]))
    dummy = np.zeros((1, pts.shape[1]), dtype=np.float32)
    dummy[0, :3] = np.asarray(point_cloud_range[:3], dtype=np.float32)
    data_dict['points'] = dummy
    return data_dict


def _mode_value(value, training, where):
    """``{'train': a, 'test': b}`` -> a or b; a plain value is used for both."""
    if isinstance(value, dict):
        key = 'train' if training else 'test'
        if key not in value:
            raise ValueError(f'{where}: missing {key!r} entry in {dict(value)}')
        return value[key]
    return value


@PROCESSORS.register('mask_points_and_boxes_outside_range')
class MaskPointsAndBoxesOutsideRange:
    """Keep points with x, y inside the range (inclusive; z is not filtered, as OpenPCDet/IA-SSD);
    in training also drop GT boxes outside it (rule chosen by the keys)."""
    CONFIG_KEYS = {
        'REMOVE_OUTSIDE_BOXES': Key(True, 'drop GT boxes outside the range (training only)'),
        'USE_CENTER_TO_FILTER': Key(True, 'box kept iff its centre is inside the 3-D range (OpenPCDet >= 2022-08); '
                                          'False: corner rule'),
        'MIN_NUM_CORNERS': Key(1, 'corner rule: box kept iff at least this many corners are inside the range'),
        'CORNERS_USE_Z': Key(False, 'corner rule also checks z (IA-SSD / OpenPCDet 2020-06..2022-08) '
                                    'instead of BEV only'),
        'FILTER_Z': Key(False, 'also drop points outside the z range (OpenPCDet/IA-SSD do not)'),
    }

    def __init__(self, cfg, point_cloud_range, training, empty_frame_policy='dummy_point', **kwargs):
        self.cfg = cfg
        self.pc_range = np.asarray(point_cloud_range, dtype=np.float32)
        self.training = training
        self.empty_frame_policy = empty_frame_policy

    def __call__(self, data_dict, rng=None):
        pts = data_dict['points']
        r = self.pc_range
        data_dict['points'] = pts[box_utils.mask_points_in_range(pts, r, use_z=self.cfg['FILTER_Z'])]
        data_dict = handle_empty_points(data_dict, self.empty_frame_policy, r, 'mask_points_and_boxes_outside_range')
        if self.training and self.cfg['REMOVE_OUTSIDE_BOXES'] and data_dict.get('gt_boxes') is not None:
            boxes = data_dict['gt_boxes']
            m = box_utils.mask_boxes_outside_range(boxes, r, min_num_corners=self.cfg['MIN_NUM_CORNERS'],
                                                   use_center_to_filter=self.cfg['USE_CENTER_TO_FILTER'],
                                                   use_z=self.cfg['CORNERS_USE_Z'])
            data_dict['gt_boxes'] = boxes[m]
            if 'gt_names' in data_dict:
                data_dict['gt_names'] = np.asarray(data_dict['gt_names'])[m]
        return data_dict


def sample_point_indices(points, num_points, rng, far_distance=40.0):
    """IA-SSD ``sample_points`` rule: indices (num_points,) into ``points`` (N,3+), N > 0.

    N > n: if #far (||xyz|| >= far_distance) < n keep all far points plus n - #far near points drawn
    without replacement, else n of all points without replacement. N <= n: every index, plus n - N drawn
    *with* replacement (duplicates). The result is shuffled.
    """
    n_all = len(points)
    if n_all == 0:
        raise ValueError('sample_point_indices: no points to sample from')
    if num_points < n_all:
        dist = np.linalg.norm(points[:, :3], axis=1)
        far = np.flatnonzero(dist >= far_distance)
        near = np.flatnonzero(dist < far_distance)
        if num_points > len(far):
            choice = np.concatenate([far, rng.choice(near, num_points - len(far), replace=False)])
        else:
            choice = rng.choice(n_all, num_points, replace=False)
    else:
        choice = np.arange(n_all)
        if num_points > n_all:
            choice = np.concatenate([choice, rng.choice(n_all, num_points - n_all, replace=True)])
    rng.shuffle(choice)
    return choice


@PROCESSORS.register('sample_points')
class SamplePoints:
    """Sample a fixed number of points per frame (IA-SSD rule, see :func:`sample_point_indices`)."""
    CONFIG_KEYS = {
        'NUM_POINTS': Key({'train': 16384, 'test': 16384}, 'points per frame, per mode; -1 disables',
                          types=(dict, int)),
        'FAR_DISTANCE': Key(40.0, 'points at least this far (3-D norm, m) are always kept when possible'),
    }

    def __init__(self, cfg, point_cloud_range, training, empty_frame_policy='dummy_point', **kwargs):
        value = cfg['NUM_POINTS']
        # both modes are checked, so that a bad test value already stops the training
        for n in (value.values() if isinstance(value, dict) else [value]):
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not (n == -1 or n > 0):
                raise ConfigError(f'DATA_PROCESSOR sample_points.NUM_POINTS {value!r}: {n!r} is not valid; the '
                                  f'points per frame are -1 (no sampling) or a positive integer')
        self.num_points = int(_mode_value(cfg['NUM_POINTS'], training, 'sample_points.NUM_POINTS'))
        self.far = float(cfg['FAR_DISTANCE'])
        self.pc_range = np.asarray(point_cloud_range, dtype=np.float32)
        self.empty_frame_policy = empty_frame_policy

    def __call__(self, data_dict, rng):
        if self.num_points < 0:
            return data_dict
        data_dict = handle_empty_points(data_dict, self.empty_frame_policy, self.pc_range, 'sample_points')
        idx = sample_point_indices(data_dict['points'], self.num_points, rng, self.far)
        data_dict['points'] = data_dict['points'][idx]
        return data_dict


@PROCESSORS.register('shuffle_points')
class ShufflePoints:
    """Random permutation of the points (per mode; OpenPCDet: train only)."""
    CONFIG_KEYS = {
        'SHUFFLE_ENABLED': Key({'train': True, 'test': False}, 'shuffle per mode', types=(dict, bool)),
    }

    def __init__(self, cfg, point_cloud_range=None, training=True, **kwargs):
        self.enabled = bool(_mode_value(cfg['SHUFFLE_ENABLED'], training, 'shuffle_points.SHUFFLE_ENABLED'))

    def __call__(self, data_dict, rng):
        if self.enabled:
            data_dict['points'] = data_dict['points'][rng.permutation(len(data_dict['points']))]
        return data_dict
