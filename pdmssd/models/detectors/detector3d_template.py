"""Small detector base: builds the configured modules in ``MODULE_TOPOLOGY`` order, runs them on the batch_dict,
and shares post-processing. Subclasses register themselves in ``DETECTORS`` and declare ``CONFIG_KEYS``.

``model(batch_dict)``: training -> ``(ret_dict {'loss'}, tb_dict, disp_dict)``; eval -> ``(pred_dicts, recall_dict)``.
"""
import torch
import torch.nn as nn

from pdmssd.config import resolve_keys
from pdmssd.models.model_utils.post_processing import post_process
from pdmssd.registry import BACKBONES, HEADS, NECKS


class Detector3DTemplate(nn.Module):
    """Base of point-based detectors.

    Args:
        model_cfg: the MODEL section (checked against ``self.CONFIG_KEYS``).
        num_class: number of foreground classes.
        dataset: optional dataset (gives ``class_names``, ``num_point_features``, ``point_cloud_range``).
        **info: used when no dataset is given: ``num_point_features`` (incl. xyz, default 4), ``point_cloud_range``,
            ``class_names``.
    """
    MODULE_TOPOLOGY = ['backbone_3d', 'neck', 'point_head']
    CONFIG_KEYS = {}

    def __init__(self, model_cfg, num_class, dataset=None, **info):
        super().__init__()
        self.model_cfg = resolve_keys(model_cfg, self.CONFIG_KEYS, where='MODEL')
        self.num_class = num_class
        # The dataset is only read here (not stored), so deep-copying or pickling the model never copies it.
        if dataset is not None:
            self.class_names = list(dataset.class_names)
            n_feat = int(dataset.num_point_features)
            pc_range = dataset.point_cloud_range
        else:
            self.class_names = list(info.get('class_names', [f'class{i + 1}' for i in range(num_class)]))
            n_feat = int(info.get('num_point_features', 4))
            pc_range = info.get('point_cloud_range', None)
        if len(self.class_names) != num_class:
            raise ValueError(f'build_detector: num_class={num_class} but class_names has {len(self.class_names)} '
                             f'entries {self.class_names}')
        self.register_buffer('global_step', torch.LongTensor(1).zero_())
        self.model_info = {'num_point_features': n_feat, 'num_class': num_class,
                           'point_cloud_range': pc_range, 'class_names': self.class_names}
        self.module_list = []
        for name in self.MODULE_TOPOLOGY:
            module = getattr(self, f'build_{name}')()
            if module is not None:
                self.add_module(name, module)
                self.module_list.append(module)

    @property
    def mode(self):
        return 'TRAIN' if self.training else 'TEST'

    def update_global_step(self):
        self.global_step += 1

    def build_backbone_3d(self):
        cfg = self.model_cfg.get('BACKBONE_3D', None)
        if cfg is None:
            return None
        m = BACKBONES.build(cfg, input_channels=self.model_info['num_point_features'], num_class=self.num_class,
                            point_cloud_range=self.model_info['point_cloud_range'])
        self.model_info['num_point_features'] = m.num_point_features
        # F4 = the vote layer's input (what PDM-SSD's neck dilates).
        self.model_info['vote_input_channels'] = getattr(m, 'vote_input_channels', m.num_point_features)
        return m

    def build_neck(self):
        cfg = self.model_cfg.get('NECK', None)
        if cfg is None:
            return None
        return NECKS.build(cfg, input_channels=self.model_info['vote_input_channels'], num_class=self.num_class,
                           point_cloud_range=self.model_info['point_cloud_range'], model_info=self.model_info)

    def build_point_head(self):
        cfg = self.model_cfg.get('POINT_HEAD', None)
        if cfg is None:
            return None
        return HEADS.build(cfg, input_channels=self.model_info['num_point_features'], num_class=self.num_class,
                           predict_boxes_when_training=False, model_info=self.model_info)

    def post_processing(self, batch_dict):
        """pred_dicts (list of B dicts) and recall_dict from ``batch_cls_preds``/``batch_box_preds``."""
        B = int(batch_dict['batch_size'])
        boxes = batch_dict['batch_box_preds'].reshape(B, -1, 7)
        cls = batch_dict['batch_cls_preds'].reshape(B, boxes.shape[1], -1)
        return post_process(boxes, cls, self.model_cfg.POST_PROCESSING, frame_valid=batch_dict.get('frame_valid'),
                            gt_boxes=batch_dict.get('gt_boxes'),
                            cls_normalized=batch_dict.get('cls_preds_normalized', False))
