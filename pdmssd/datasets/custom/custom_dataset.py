"""``CustomDataset``: LiDAR-only frames (no calibration, no image), format in :mod:`.custom_io`.

Same augmentation (GT sampling from ``custom_dbinfos_train.pkl`` optional), processing and batch
format as KITTI; ``calib``/``image_shape`` are absent from the batch. Point features are set by
``POINT_FEATURE_ENCODING`` (``src_feature_list`` = columns on disk; xyz-only works).
Evaluation: the KITTI 3D/BEV metric on LiDAR boxes mapped to a virtual camera (``MAP_CLASS_TO_KITTI``
names the KITTI class each custom class is scored as; 2D-box AP and difficulties are meaningless
there, as every box gets the same 50-px 2D box, so only the 3D and BEV numbers matter).
"""
import os

import numpy as np

from pdmssd.config import ConfigError, Key
from pdmssd.registry import DATASETS
from ..dataset_template import TEMPLATE_KEYS, DatasetTemplate
from ..kitti.kitti_infos import load_infos
from .custom_io import read_custom_points

__all__ = ['CustomDataset', 'lidar_boxes_to_eval_annos']

_KEYS = dict(TEMPLATE_KEYS)
_KEYS['DATA_PATH'] = Key('data/custom', 'data root; a relative path is relative to the working directory')
_KEYS['INFO_PATH'] = Key(schema={'train': Key(['custom_infos_train.pkl'], 'infos pkls (relative to the data root)'),
                                 'test': Key(['custom_infos_val.pkl'], 'infos pkls (relative to the data root)')},
                         doc='infos files per mode')


def _virtual_calib():
    """LiDAR -> 'camera' axes (x_cam = -y, y_cam = -z, z_cam = x), identity rectification."""
    from ..kitti.calibration import Calibration
    v2c = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], dtype=np.float64)
    p2 = np.array([[700, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]], dtype=np.float64)
    return Calibration(p2, np.eye(3), v2c, source='<virtual custom calib>')


def lidar_boxes_to_eval_annos(boxes, names, scores=None, name_map=None):
    """KITTI-evaluator annos of LiDAR boxes (M,7): camera boxes via a virtual calibration, bbox
    [0, 0, 50, 50], truncated/occluded 0 (so every box counts at every difficulty)."""
    from pdmssd.datasets.kitti.eval.submission import lidar_boxes_to_kitti_annos
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    names = np.asarray([name_map.get(n, n) if name_map else n for n in names]).astype(str)
    m = len(boxes)
    scores = np.asarray(scores, np.float64).reshape(m) if scores is not None else -np.ones(m)
    return lidar_boxes_to_kitti_annos(boxes, names.reshape(m), scores, _virtual_calib(), lidar_only=True)


@DATASETS.register('CustomDataset')
class CustomDataset(DatasetTemplate):
    """LiDAR-only dataset (see module docstring and docs/custom_dataset.md)."""
    CONFIG_KEYS = {
        **_KEYS,
        'MAP_CLASS_TO_KITTI': Key({}, 'evaluation: custom class -> KITTI class (Car/Pedestrian/Cyclist/...) it is '
                                      'scored as; unmapped names must already be KITTI names'),
    }

    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None, seed=None, rank=None):
        super().__init__(dataset_cfg, class_names, training=training, root_path=root_path, logger=logger,
                         seed=seed, rank=rank)
        if self.data_augmentor is not None and self.data_augmentor.needs_road_plane:
            raise ConfigError('CustomDataset has no road planes / calibration: set gt_sampling.USE_ROAD_PLANE: False')
        self.split = self.dataset_cfg.DATA_SPLIT[self.mode]
        self.infos = []
        for rel in self.dataset_cfg.INFO_PATH[self.mode]:
            self.infos.extend(load_infos(os.path.join(self.root_path, rel)))
        src = self.point_feature_encoder.src_num_features
        for info in self.infos[:1]:
            stored = info['point_cloud'].get('num_features', src)
            if stored != src:
                raise ConfigError(f'DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list has {src} names but the infos '
                                  f'were created with {stored} point features (tools/create_custom_infos.py '
                                  f'--num-features)')
        self.logger.info('CustomDataset: %d frames of split %s (%s mode) from %s', len(self.infos), self.split,
                         self.mode, self.root_path)

    def get_input_dict(self, index):
        info = self.infos[index]
        fid = str(info['point_cloud']['lidar_idx'])
        path = os.path.join(self.root_path, info['point_cloud']['path'])
        points = read_custom_points(path, self.point_feature_encoder.src_num_features,
                                    nonfinite=self.dataset_cfg.NONFINITE_POINTS)
        input_dict = {'frame_id': fid, 'points': points}
        if 'annos' in info:
            input_dict['gt_boxes'] = np.array(info['annos']['gt_boxes_lidar'], np.float32).reshape(-1, 7)  # a copy: infos stay intact
            input_dict['gt_names'] = np.asarray(info['annos']['name']).astype(str)
        return input_dict

    def evaluation(self, det_annos, class_names, eval_metric='kitti', output_path=None, breakdown=None):
        """KITTI 3D/BEV AP on the virtual camera (see module docstring). Returns (result_str, result_dict).

        Arguments as :meth:`KittiDataset.evaluation`."""
        if eval_metric != 'kitti':
            raise ValueError(f"evaluation: only eval_metric='kitti' is implemented, got {eval_metric!r}")
        if not self.infos or 'annos' not in self.infos[0]:
            raise ValueError(f'split {self.split!r} has no labels; cannot evaluate')
        from ..kitti.eval import get_official_eval_result
        name_map = dict(self.dataset_cfg.MAP_CLASS_TO_KITTI or {})
        gt, dt = [], []
        by_id = {str(a.get('frame_id')): a for a in det_annos}
        for k, info in enumerate(self.infos):
            fid = str(info['point_cloud']['lidar_idx'])
            g = lidar_boxes_to_eval_annos(info['annos']['gt_boxes_lidar'], info['annos']['name'], name_map=name_map)
            g['frame_id'] = fid
            gt.append(g)
            d = by_id.get(fid, det_annos[k] if len(det_annos) == len(self.infos) else None)
            if d is None or len(d.get('boxes_lidar', [])) == 0:
                d = lidar_boxes_to_eval_annos(np.zeros((0, 7)), [], scores=np.zeros(0))
            else:
                d = lidar_boxes_to_eval_annos(d['boxes_lidar'], d['name'], scores=d['score'], name_map=name_map)
            d['frame_id'] = fid
            dt.append(d)
        kitti_classes = [name_map.get(c, c) for c in class_names]
        return get_official_eval_result(gt, dt, kitti_classes, breakdown=breakdown)
