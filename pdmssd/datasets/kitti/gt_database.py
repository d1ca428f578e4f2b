"""GT database for copy-paste augmentation (``gt_database/*.bin`` + ``kitti_dbinfos_<split>.pkl``).

For every non-DontCare object i of every frame of the split, the points of the **full** cloud (no FOV
filter) inside the box by the ``points_in_boxes_cpu`` rule (1 cm BEV margin, as OpenPCDet) are
written to ``gt_database/<frame>_<name>_<i>.bin`` as float32 (n, 4) with xyz relative to the box
centre. The dbinfos pkl maps class name -> list of
``{name, path, image_idx, gt_idx, box3d_lidar (7,), num_points_in_gt, difficulty, bbox (4,), score}``
with ``path`` relative to the data root.
"""
import logging
import os

import numpy as np

from pdmssd.utils import box_utils
from .kitti_readers import read_points_bin, save_pickle

__all__ = ['create_groundtruth_database', 'write_object_points']

logger = logging.getLogger('pdmssd.datasets')


def write_object_points(points, box_lidar, path, mask):
    """Write the points ``points[mask]`` (``mask``: (N,) bool, the points of (N,C) inside ``box_lidar`` (7,)),
    centred on the box, to ``path``. Returns the number of points written."""
    obj = points[mask].astype(np.float32, copy=True)
    obj[:, :3] -= np.asarray(box_lidar, dtype=np.float32)[None, :3]
    obj.tofile(path)
    return len(obj)


def create_groundtruth_database(data_path, infos, split='train', save_path=None, num_features=4):
    """Build the GT database of ``infos`` (the frames of ``split``, all under ``training/``).

    Returns the path of the dbinfos pkl. Database folder: ``gt_database`` for train,
    ``gt_database_<split>`` otherwise (OpenPCDet naming).
    """
    from tqdm import tqdm
    save_path = save_path or data_path
    db_name = 'gt_database' if split == 'train' else f'gt_database_{split}'
    db_dir = os.path.join(save_path, db_name)
    os.makedirs(db_dir, exist_ok=True)
    all_db = {}
    for info in tqdm(infos, desc=f'gt database {split}'):
        idx = info['point_cloud']['lidar_idx']
        annos = info.get('annos')
        if annos is None:
            raise ValueError(f'frame {idx}: infos of split {split!r} have no annos; the GT database needs labels')
        points = read_points_bin(os.path.join(data_path, 'training', 'velodyne', f'{idx}.bin'), num_features)
        names = np.asarray(annos['name'])
        boxes = np.asarray(annos['gt_boxes_lidar'], dtype=np.float32).reshape(-1, 7)
        num_obj = len(boxes)
        masks = box_utils.points_in_boxes_mask(points, boxes)
        for i in range(num_obj):
            rel = os.path.join(db_name, f'{idx}_{names[i]}_{i}.bin')
            n = write_object_points(points, boxes[i], os.path.join(save_path, rel), mask=masks[i])
            entry = {'name': str(names[i]), 'path': rel, 'image_idx': idx, 'gt_idx': i,
                     'box3d_lidar': boxes[i].copy(), 'num_points_in_gt': n,
                     'difficulty': int(annos['difficulty'][i]),
                     'bbox': np.asarray(annos['bbox'][i], dtype=np.float32),
                     'score': float(annos['score'][i]) if 'score' in annos else -1.0}
            all_db.setdefault(str(names[i]), []).append(entry)
    for name, entries in all_db.items():
        logger.info('gt database %s: %d %s objects', split, len(entries), name)
    path = os.path.join(save_path, f'kitti_dbinfos_{split}.pkl')
    save_pickle(all_db, path)
    return path
