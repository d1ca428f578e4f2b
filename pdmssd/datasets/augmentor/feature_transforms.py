"""Point-feature augmentations: ``random_intensity_drop``.

KITTI's HDL-64E reports reflectance 0 for many returns (about 16-18 % of the camera-view points of the real
frames, against about 5 % in our synthetic scans, docs/synthetic.md): dark, glossy and far surfaces, and lasers of
low gain. Zeroing a random share of the points' reflectance in training keeps a detector from trusting a value
that another sensor, or the real one, does not deliver. To drop the feature altogether, leave it out of
``POINT_FEATURE_ENCODING.used_feature_list`` instead.
"""
import numpy as np

from pdmssd.config import Key
from pdmssd.registry import AUGMENTORS

__all__ = ['RandomIntensityDrop']


@AUGMENTORS.register('random_intensity_drop')
class RandomIntensityDrop:
    """Set the reflectance (column ``FEATURE_INDEX`` of ``points``) of a share ~ U(DROP_SHARE) of the frame's
    points, chosen at random, to 0."""
    CONFIG_KEYS = {
        'DROP_SHARE': Key([0.0, 0.2], 'range (lo <= hi) of the per-frame share of points whose reflectance is set '
                                      'to 0', bounds='[0, 1]', length=2),
        'FEATURE_INDEX': Key(3, 'column of the reflectance in the point array (x, y, z are 0-2)', bounds='[3, inf)'),
    }

    def __init__(self, cfg, **kwargs):
        lo, hi = (float(v) for v in cfg['DROP_SHARE'])
        if not (0.0 <= lo <= hi <= 1.0):
            raise ValueError(f'random_intensity_drop.DROP_SHARE: need 0 <= lo <= hi <= 1, got {[lo, hi]}')
        self.range = (lo, hi)
        self.index = int(cfg['FEATURE_INDEX'])
        if self.index < 3:
            raise ValueError(f'random_intensity_drop.FEATURE_INDEX: {self.index} is a coordinate column (0-2)')

    def __call__(self, data_dict, rng):
        points = data_dict['points']
        if points.shape[1] <= self.index:
            raise ValueError(f'random_intensity_drop: points have {points.shape[1]} columns, no column '
                             f'FEATURE_INDEX = {self.index}')
        share = rng.uniform(*self.range)
        drop = rng.random(len(points)) < share
        if drop.any():
            points = points.copy()
            points[drop, self.index] = 0.0
            data_dict['points'] = points
        return data_dict
