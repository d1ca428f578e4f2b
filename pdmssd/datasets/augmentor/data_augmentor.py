"""The training augmentation pipeline: ``DATA_AUGMENTOR.AUG_CONFIG_LIST`` applied in order.

Every augmentor gets the dataset's ``np.random.Generator``; after the list, headings are wrapped to
[-pi, pi) and boxes of non-target classes (``gt_boxes_mask`` False) are dropped (their points stay).
"""
import numpy as np

from pdmssd.config import Key
from pdmssd.registry import AUGMENTORS
from pdmssd.utils.box_utils import limit_period

__all__ = ['DATA_AUGMENTOR_KEYS', 'DataAugmentor']

DATA_AUGMENTOR_KEYS = {
    'DISABLE_AUG_LIST': Key(['placeholder'], 'augmentor NAMEs in AUG_CONFIG_LIST to skip (e.g. for the last epochs)'),
    'AUG_CONFIG_LIST': Key([], 'augmentors applied in training, in order', each_module='AUGMENTORS'),
}


class DataAugmentor:
    """Builds the augmentors of a resolved ``DATA_AUGMENTOR`` config.

    Args:
        cfg: resolved DATA_AUGMENTOR mapping.
        root_path: data root handed to augmentors that read files (gt_sampling).
        class_names: detected classes.
    """

    def __init__(self, cfg, root_path, class_names, logger=None):
        self.cfg = cfg
        disabled = set(cfg['DISABLE_AUG_LIST'] or [])
        self.names, self.augmentors = [], []
        for aug_cfg in cfg['AUG_CONFIG_LIST']:
            if aug_cfg['NAME'] in disabled:
                continue
            self.names.append(aug_cfg['NAME'])
            self.augmentors.append(AUGMENTORS.build(aug_cfg, root_path=root_path, class_names=class_names,
                                                    logger=logger))

    @property
    def needs_road_plane(self):
        return any(getattr(a, 'use_road_plane', False) for a in self.augmentors)

    def set_stateless(self, flag=True):
        """Make augmentors with cross-frame state (gt_sampling) draw per frame only (see set_sample_seed)."""
        for aug in self.augmentors:
            if hasattr(aug, 'stateless'):
                aug.stateless = bool(flag)

    def __call__(self, data_dict, rng):
        """data_dict with ``points`` (N,C), ``gt_boxes`` (M,7), ``gt_names`` (M,), ``gt_boxes_mask`` (M,)."""
        for aug in self.augmentors:
            data_dict = aug(data_dict, rng)
        if 'gt_boxes' in data_dict and len(data_dict['gt_boxes']):
            boxes = np.array(data_dict['gt_boxes'], copy=True)
            boxes[:, 6] = limit_period(boxes[:, 6], offset=0.5, period=2 * np.pi)
            data_dict['gt_boxes'] = boxes
        mask = data_dict.pop('gt_boxes_mask', None)
        if mask is not None and 'gt_boxes' in data_dict:
            data_dict['gt_boxes'] = data_dict['gt_boxes'][mask]
            data_dict['gt_names'] = np.asarray(data_dict['gt_names'])[mask]
        return data_dict
