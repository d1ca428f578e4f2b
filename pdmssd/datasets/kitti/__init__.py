"""KITTI: calibration, readers, infos, GT database, dataset (label IO: kitti_label, evaluation: eval/)."""
from . import kitti_label  # noqa: F401
from .calibration import Calibration, get_fov_flag
from .kitti_dataset import KittiDataset
from .kitti_infos import create_kitti_infos, get_kitti_obj_level, load_infos
from .gt_database import create_groundtruth_database
from .kitti_readers import read_image_shape, read_points_bin, read_road_plane, read_split

__all__ = ['Calibration', 'get_fov_flag', 'KittiDataset', 'create_kitti_infos', 'get_kitti_obj_level',
           'load_infos', 'create_groundtruth_database', 'read_image_shape', 'read_points_bin',
           'read_road_plane', 'read_split']
