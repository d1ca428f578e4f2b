"""Infos and GT database of the custom dataset.

``custom_infos_<split>.pkl``: list of per-frame dicts::

    point_cloud: {lidar_idx: '<id>', num_features: C, path: 'points/<id>.npy'}
    annos:       {name (M,), gt_boxes_lidar (M,7) float32, num_points_in_gt (M,) int32}   (labelled splits)

``num_points_in_gt`` uses the ``points_in_boxes_cpu`` rule on all points. The train GT database goes to
``gt_database/<id>_<name>_<i>.bin`` (float32 (n, C), xyz relative to the box centre) and
``custom_dbinfos_train.pkl`` (same entry keys as KITTI's, ``difficulty`` 0, ``bbox`` zeros).
"""
import logging
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from pdmssd.utils import box_utils
from ..kitti.gt_database import write_object_points
from ..kitti.kitti_readers import read_split, save_pickle
from .custom_io import find_point_file, read_custom_label, read_custom_points

__all__ = ['get_custom_frame_info', 'create_custom_infos', 'create_custom_gt_database']

logger = logging.getLogger('pdmssd.datasets')


def get_custom_frame_info(root, frame_id, num_features, has_label=True):
    """Info dict of one frame (see module docstring)."""
    path = find_point_file(root, frame_id)
    info = {'point_cloud': {'lidar_idx': frame_id, 'num_features': num_features,
                            'path': os.path.relpath(path, root)}}
    if has_label:
        boxes, names = read_custom_label(os.path.join(root, 'labels', f'{frame_id}.txt'))
        pts = read_custom_points(path, num_features)
        counts = box_utils.points_in_boxes_mask(pts, boxes).sum(axis=1).astype(np.int32)
        info['annos'] = {'name': names, 'gt_boxes_lidar': boxes, 'num_points_in_gt': counts}
    return info


def create_custom_gt_database(root, infos, split='train', save_path=None):
    """GT database of a labelled split; returns the dbinfos path."""
    from tqdm import tqdm
    save_path = save_path or root
    db_name = 'gt_database' if split == 'train' else f'gt_database_{split}'
    os.makedirs(os.path.join(save_path, db_name), exist_ok=True)
    db = {}
    for info in tqdm(infos, desc=f'custom gt database {split}'):
        fid = info['point_cloud']['lidar_idx']
        pts = read_custom_points(os.path.join(root, info['point_cloud']['path']), info['point_cloud']['num_features'])
        boxes, names = info['annos']['gt_boxes_lidar'], info['annos']['name']
        masks = box_utils.points_in_boxes_mask(pts, boxes)
        for i in range(len(boxes)):
            rel = os.path.join(db_name, f'{fid}_{names[i]}_{i}.bin')
            n = write_object_points(pts, boxes[i], os.path.join(save_path, rel), mask=masks[i])
            db.setdefault(str(names[i]), []).append({
                'name': str(names[i]), 'path': rel, 'image_idx': fid, 'gt_idx': i, 'box3d_lidar': boxes[i].copy(),
                'num_points_in_gt': n, 'difficulty': 0, 'bbox': np.zeros(4, np.float32), 'score': -1.0})
    path = os.path.join(save_path, f'custom_dbinfos_{split}.pkl')
    save_pickle(db, path)
    return path


def create_custom_infos(data_path, num_features=4, save_path=None, workers=4, splits=('train', 'val', 'test'),
                        with_gt_database=True):
    """Write ``custom_infos_<split>.pkl`` for every split with an ImageSets file (test: no labels read)
    and the train GT database. Returns ``{name: path}``."""
    from tqdm import tqdm
    save_path = save_path or data_path
    written, infos = {}, {}
    for split in splits:
        split_file = os.path.join(data_path, 'ImageSets', f'{split}.txt')
        if not os.path.isfile(split_file):
            logger.warning('skipping split %s: %s not found', split, split_file)
            continue
        ids = read_split(split_file)
        has_label = split != 'test'

        def one(fid):
            return get_custom_frame_info(data_path, fid, num_features, has_label)
        with ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
            infos[split] = list(tqdm(ex.map(one, ids), total=len(ids), desc=f'custom infos {split}'))
        path = os.path.join(save_path, f'custom_infos_{split}.pkl')
        save_pickle(infos[split], path)
        written[split] = path
    if with_gt_database and 'train' in infos:
        written['dbinfos_train'] = create_custom_gt_database(data_path, infos['train'], 'train', save_path)
    return written
