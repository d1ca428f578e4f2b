"""KITTI infos (``kitti_infos_<split>.pkl``) in OpenPCDet's structure.

Each pkl is a list with one dict per frame::

    point_cloud: {num_features: 4, lidar_idx: '000008'}
    image:       {image_idx: '000008', image_shape: int32 (2,) [H, W]}
    calib:       {P2, R0_rect, Tr_velo_to_cam: (4,4) float}
    annos:       (train/val only) label arrays of kitti_label (N rows incl. DontCare) plus
                 difficulty (N,) int32, index (N,) int32 (0..M-1, -1 for DontCare),
                 gt_boxes_lidar (M,7) float32, num_points_in_gt (N,) int32 (-1 for DontCare)

``num_points_in_gt`` counts FOV-filtered points inside the closed box hull, as OpenPCDet's infos do.
"""
import logging
import os
import pickle
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from pdmssd.utils import box_utils
from .calibration import Calibration
from .kitti_label import read_label
from .gt_database import create_groundtruth_database
from .kitti_readers import read_image_shape, read_points_bin, read_split, save_pickle

__all__ = ['get_kitti_obj_level', 'frame_paths', 'get_frame_info', 'get_infos', 'annos_to_lidar_boxes',
           'create_kitti_infos', 'load_infos']

logger = logging.getLogger('pdmssd.datasets')


def get_kitti_obj_level(bbox, truncated, occluded):
    """OpenPCDet infos difficulty (N,) int32: 0 easy, 1 moderate, 2 hard, -1 none.

    H = y2 - y1 + 1; first match of (H>=40, trunc<=0.15, occ<=0), (25, 0.30, 1), (25, 0.50, 2).
    """
    bbox = np.asarray(bbox, dtype=np.float64).reshape(-1, 4)
    h = bbox[:, 3] - bbox[:, 1] + 1
    tr = np.asarray(truncated, dtype=np.float64).reshape(-1)
    oc = np.asarray(occluded, dtype=np.float64).reshape(-1)
    level = np.full(len(h), -1, dtype=np.int32)
    for lvl, (min_h, max_tr, max_oc) in reversed(list(enumerate([(40, 0.15, 0), (25, 0.30, 1), (25, 0.50, 2)]))):
        ok = (h >= min_h) & (tr <= max_tr) & (oc <= max_oc)
        level[ok] = lvl     # reversed order: the easiest matching level is written last and wins
    return level


def frame_paths(root, split_dir, idx):
    """Dict of the standard file paths of frame ``idx`` under ``root/split_dir`` ('training'/'testing')."""
    base = os.path.join(root, split_dir)
    return {'velodyne': os.path.join(base, 'velodyne', f'{idx}.bin'),
            'label': os.path.join(base, 'label_2', f'{idx}.txt'),
            'calib': os.path.join(base, 'calib', f'{idx}.txt'),
            'image': os.path.join(base, 'image_2', f'{idx}.png'),
            'plane': os.path.join(base, 'planes', f'{idx}.txt')}


def annos_to_lidar_boxes(annos, calib):
    """LiDAR boxes (M,7) float32 of the non-DontCare rows of ``annos`` (label order kept)."""
    keep = np.asarray(annos['name']) != 'DontCare'
    cam = np.concatenate([np.asarray(annos['location'], np.float64).reshape(-1, 3)[keep],
                          np.asarray(annos['dimensions'], np.float64).reshape(-1, 3)[keep],
                          np.asarray(annos['rotation_y'], np.float64).reshape(-1)[keep, None]], axis=1)
    return box_utils.boxes3d_kitti_camera_to_lidar(cam, calib).astype(np.float32)


def _check_dontcare_last(names, source):
    names = list(names)
    if 'DontCare' in names:
        first = names.index('DontCare')
        if any(n != 'DontCare' for n in names[first:]):
            raise ValueError(f'{source}: DontCare rows must come after every object row (KITTI convention; '
                             f'infos `index` and gt_boxes_lidar rely on it)')


def get_frame_info(root, split_dir, idx, has_label=True, count_points=True):
    """Info dict of one frame (see module docstring). Errors name the offending file."""
    paths = frame_paths(root, split_dir, idx)
    calib = Calibration.from_file(paths['calib'])
    info = {'point_cloud': {'num_features': 4, 'lidar_idx': idx},
            'image': {'image_idx': idx, 'image_shape': read_image_shape(paths['image'])},
            'calib': calib.to_info()}
    if not has_label:
        return info
    annos = read_label(paths['label'])
    _check_dontcare_last(annos['name'], paths['label'])
    n = len(annos['name'])
    num_obj = int((annos['name'] != 'DontCare').sum())
    annos['bbox'] = annos['bbox'].astype(np.float32)
    annos['location'] = annos['location'].astype(np.float32)
    annos['difficulty'] = get_kitti_obj_level(annos['bbox'], annos['truncated'], annos['occluded'])
    annos['index'] = np.array(list(range(num_obj)) + [-1] * (n - num_obj), dtype=np.int32)
    annos['gt_boxes_lidar'] = annos_to_lidar_boxes(annos, calib)
    if count_points:
        pts = read_points_bin(paths['velodyne'])
        fov = calib.fov_flag(pts, info['image']['image_shape'])
        counts = -np.ones(n, dtype=np.int32)
        counts[:num_obj] = box_utils.points_in_boxes_hull_count(pts[fov], annos['gt_boxes_lidar'])
        annos['num_points_in_gt'] = counts
    info['annos'] = annos
    return info


class FrameErrors(ValueError):
    """Frames that could not be read; the message lists every one (``<frame id>: <problem>``)."""

    def __init__(self, what, errors, num_frames, max_listed=50):
        self.errors = list(errors)
        listed = '\n  '.join(self.errors[:max_listed])
        more = f'\n  ... and {len(self.errors) - max_listed} more' if len(self.errors) > max_listed else ''
        super().__init__(f'{len(self.errors)} of {num_frames} frames of {what} could not be read:\n  {listed}{more}')


def get_infos(root, split_dir, ids, has_label=True, count_points=True, workers=4, desc='infos'):
    """Infos of the frames ``ids`` (list of str), in order, computed with ``workers`` threads.

    Every frame is tried: bad frames (missing or corrupt files) are collected and raised together as one
    :class:`FrameErrors`, so one run lists everything to fix (as ``tools/validate_dataset.py`` does).
    """
    from tqdm import tqdm

    def one(idx):
        try:
            return get_frame_info(root, split_dir, idx, has_label, count_points), None
        except (OSError, ValueError) as err:
            return None, f'{idx}: {err}'
    if workers <= 1:
        done = [one(i) for i in tqdm(ids, desc=desc)]
    else:
        with ThreadPoolExecutor(max_workers=workers) as ex:
            done = list(tqdm(ex.map(one, ids), total=len(ids), desc=desc))
    errors = [err for _, err in done if err is not None]
    if errors:
        raise FrameErrors(f'{root}/{split_dir} ({desc})', errors, len(ids))
    return [info for info, _ in done]


def load_infos(path):
    """Load an infos pkl (ours or OpenPCDet's): a list of frame dicts. Errors name the file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f'infos file not found: {path} (create it with tools/create_kitti_infos.py)')
    with open(path, 'rb') as f:
        infos = pickle.load(f)
    if isinstance(infos, dict) and 'data_list' in infos:
        raise ValueError(f'{path}: this is an mmdetection3d v2 info file (dict with data_list); '
                         f'pdmssd reads OpenPCDet infos: run tools/create_kitti_infos.py')
    if not isinstance(infos, list):
        raise ValueError(f'{path}: expected a list of frame infos, got {type(infos).__name__}')
    return infos


def create_kitti_infos(data_path, save_path=None, workers=4, splits=('train', 'val', 'test'),
                       with_gt_database=True):
    """Write ``kitti_infos_{train,val,trainval,test}.pkl`` and the train GT database.

    Splits whose ImageSets file is missing are skipped (logged); ``test`` is skipped when
    ``testing/`` does not exist. Returns ``{split: path}`` of the files written.
    """
    save_path = save_path or data_path
    os.makedirs(save_path, exist_ok=True)
    written, infos = {}, {}
    for split in splits:
        split_file = os.path.join(data_path, 'ImageSets', f'{split}.txt')
        split_dir = 'testing' if split == 'test' else 'training'
        if not os.path.isfile(split_file):
            logger.warning('skipping split %s: %s not found', split, split_file)
            continue
        if not os.path.isdir(os.path.join(data_path, split_dir)):
            logger.warning('skipping split %s: folder %s not found', split, os.path.join(data_path, split_dir))
            continue
        ids = read_split(split_file)
        infos[split] = get_infos(data_path, split_dir, ids, has_label=split != 'test', workers=workers,
                                 desc=f'kitti infos {split}')
        path = os.path.join(save_path, f'kitti_infos_{split}.pkl')
        save_pickle(infos[split], path)
        written[split] = path
        logger.info('wrote %s (%d frames)', path, len(infos[split]))
    if 'train' in infos and 'val' in infos:
        path = os.path.join(save_path, 'kitti_infos_trainval.pkl')
        save_pickle(infos['train'] + infos['val'], path)
        written['trainval'] = path
    if with_gt_database and 'train' in infos:
        written['dbinfos_train'] = create_groundtruth_database(data_path, infos['train'], split='train',
                                                               save_path=save_path)
    return written
