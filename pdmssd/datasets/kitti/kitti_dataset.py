"""``KittiDataset``: KITTI 3D object detection frames from OpenPCDet-style infos pkls.

Per frame (``get_input_dict``): velodyne points (optionally only those in the image_2 field of view),
the calibration (re-read from ``calib/<id>.txt``, as OpenPCDet does), image shape from the infos,
and for labelled splits the LiDAR GT boxes of every non-DontCare row (rebuilt from location /
dimensions / rotation_y) with their names. The rest is DatasetTemplate.
"""
import copy
import os

import numpy as np

from pdmssd.config import ConfigError, Key
from pdmssd.registry import DATASETS
from ..dataset_template import TEMPLATE_KEYS, DatasetTemplate
from .calibration import Calibration
from .kitti_infos import annos_to_lidar_boxes, load_infos
from .kitti_label import KITTI_TYPES
from .kitti_readers import read_points_bin, read_road_plane

__all__ = ['KittiDataset']


@DATASETS.register('KittiDataset')
class KittiDataset(DatasetTemplate):
    """KITTI dataset (see module docstring and docs/data.md).

    Infos are read from ``INFO_PATH[mode]`` (relative to the data root); frames are under
    ``training/`` except for a split literally named ``test`` (``testing/``).
    """
    INTENSITY_RANGE = (0.0, 1.0)          # KITTI stores the reflectance in [0, 1]
    LABEL_TYPES = KITTI_TYPES
    CONFIG_KEYS = {
        **TEMPLATE_KEYS,
        'FOV_POINTS_ONLY': Key(True, 'keep only points that project into image_2 with rect depth >= 0'),
        'NUM_SRC_FEATURES': Key(4, 'float32 columns per point in velodyne/*.bin'),
    }

    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None, seed=None, rank=None):
        super().__init__(dataset_cfg, class_names, training=training, root_path=root_path, logger=logger,
                         seed=seed, rank=rank)
        cfg = self.dataset_cfg
        self.split = cfg.DATA_SPLIT[self.mode]
        self.root_split_path = os.path.join(self.root_path, 'testing' if self.split == 'test' else 'training')
        if self.point_feature_encoder.src_num_features != cfg.NUM_SRC_FEATURES:
            raise ConfigError(f'DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list has '
                              f'{self.point_feature_encoder.src_num_features} names but NUM_SRC_FEATURES is '
                              f'{cfg.NUM_SRC_FEATURES}')
        self.use_road_plane = bool(self.data_augmentor is not None and self.data_augmentor.needs_road_plane)
        if self.use_road_plane and not os.path.isdir(os.path.join(self.root_split_path, 'planes')):
            raise ConfigError(f"gt_sampling.USE_ROAD_PLANE is True but {os.path.join(self.root_split_path, 'planes')} "
                              f'does not exist; download the road planes or set USE_ROAD_PLANE: False')
        self.infos = []
        for rel in cfg.INFO_PATH[self.mode]:
            self.infos.extend(load_infos(os.path.join(self.root_path, rel)))
        self.logger.info('KittiDataset: %d frames of split %s (%s mode) from %s', len(self.infos), self.split,
                         self.mode, self.root_path)

    # ------------------------------------------------------------------ files
    def get_lidar(self, idx):
        """float32 (N, NUM_SRC_FEATURES) of velodyne/<idx>.bin (non-finite rows per NONFINITE_POINTS)."""
        return read_points_bin(os.path.join(self.root_split_path, 'velodyne', f'{idx}.bin'),
                               self.dataset_cfg.NUM_SRC_FEATURES, nonfinite=self.dataset_cfg.NONFINITE_POINTS)

    def label_file(self, frame_id):
        return os.path.join(self.root_split_path, 'label_2', f'{frame_id}.txt')

    def get_calib(self, idx):
        return Calibration.from_file(os.path.join(self.root_split_path, 'calib', f'{idx}.txt'))

    def get_road_plane(self, idx):
        path = os.path.join(self.root_split_path, 'planes', f'{idx}.txt')
        plane = read_road_plane(path)
        if plane is None:
            raise FileNotFoundError(f'road plane {path} not found (gt_sampling.USE_ROAD_PLANE is True)')
        return plane

    # ------------------------------------------------------------------ items
    def get_input_dict(self, index):
        info = self.infos[index]
        idx = str(info['point_cloud']['lidar_idx'])
        calib = self.get_calib(idx)
        img_shape = np.asarray(info['image']['image_shape'], dtype=np.int32)
        points = self.get_lidar(idx)
        if self.dataset_cfg.FOV_POINTS_ONLY:
            points = points[calib.fov_flag(points, img_shape)]
        input_dict = {'frame_id': idx, 'calib': calib, 'image_shape': img_shape, 'points': points}
        if 'annos' in info:
            annos = info['annos']
            names = np.asarray(annos['name']).astype(str)
            keep = names != 'DontCare'
            input_dict['gt_names'] = names[keep]
            input_dict['gt_boxes'] = annos_to_lidar_boxes(annos, calib)
            if self.use_road_plane:
                input_dict['road_plane'] = self.get_road_plane(idx)
        return input_dict

    # ------------------------------------------------------------------ predictions / evaluation
    def generate_prediction_dicts(self, batch_dict, pred_dicts, class_names, output_path=None):
        """KITTI annos per frame (camera boxes, 2D boxes clipped to the image, alpha; plus ``boxes_lidar``,
        ``frame_id``). With ``output_path``, writes 16-column ``<frame_id>.txt`` result files."""
        from .eval.submission import lidar_predictions_to_annos, write_predictions
        annos = []
        for i, pd in enumerate(pred_dicts):
            annos.append(lidar_predictions_to_annos(
                pd['pred_boxes'], pd['pred_scores'], pd['pred_labels'], class_names, batch_dict['calib'][i],
                batch_dict['image_shape'][i], frame_id=str(batch_dict['frame_id'][i])))
        if output_path is not None:
            write_predictions(os.fspath(output_path), annos)
        return annos

    def evaluation(self, det_annos, class_names, eval_metric='kitti', output_path=None, breakdown=None):
        """Official KITTI metric (EVAL's evaluator) against this dataset's infos annos.

        Returns ``(result_str, result_dict)``. ``det_annos`` must follow the infos order (with
        ``frame_id`` keys they are reordered/checked by the evaluator). ``eval_metric`` must be 'kitti';
        ``output_path`` is accepted for OpenPCDet call compatibility (result files are written by
        ``generate_prediction_dicts``); ``breakdown`` is passed to the evaluator.
        """
        if eval_metric != 'kitti':
            raise ValueError(f"evaluation: only eval_metric='kitti' is implemented, got {eval_metric!r}")
        if not self.infos or 'annos' not in self.infos[0]:
            raise ValueError(f'split {self.split!r} has no labels; cannot evaluate (write result files instead)')
        from .eval import get_official_eval_result
        gt_annos = []
        for info in self.infos:
            a = copy.deepcopy(info['annos'])
            a['frame_id'] = str(info['point_cloud']['lidar_idx'])
            gt_annos.append(a)
        dt_annos = [copy.deepcopy(a) for a in det_annos]
        return get_official_eval_result(gt_annos, dt_annos, class_names, breakdown=breakdown)
