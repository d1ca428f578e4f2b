"""LiDAR-only custom dataset (format: docs/custom_dataset.md)."""
from .custom_dataset import CustomDataset, lidar_boxes_to_eval_annos
from .custom_infos import create_custom_gt_database, create_custom_infos, get_custom_frame_info
from .custom_io import find_point_file, read_custom_label, read_custom_points, write_custom_label

__all__ = ['CustomDataset', 'lidar_boxes_to_eval_annos', 'create_custom_gt_database', 'create_custom_infos',
           'get_custom_frame_info', 'find_point_file', 'read_custom_label', 'read_custom_points',
           'write_custom_label']
