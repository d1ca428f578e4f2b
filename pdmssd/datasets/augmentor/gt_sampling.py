"""``gt_sampling``: GT-database copy-paste (OpenPCDet ``DataBaseSampler`` semantics).

Per training frame, for each ``SAMPLE_GROUPS`` entry ``Class:n`` in order:
1. k = n - (#scene GT of that class) with ``LIMIT_WHOLE_SCENE``, else n; skip if k <= 0.
2. Take the next k entries of the class's shuffled list (re-shuffled with the dataset RNG when exhausted;
   may return fewer than k near the end of a permutation). Under per-frame seeding (``stateless``) k
   entries are drawn without replacement from the whole class list instead.
3. Reject every candidate whose BEV rectangle overlaps (area > 0, i.e. rotated BEV IoU > 0) a scene box
   of *any* class, an already accepted box, or another candidate of the same draw (both rejected).
Accepted objects are (optionally) put on the road plane, the scene points inside them are removed
(``points_in_boxes_cpu`` rule, boxes enlarged by ``REMOVE_EXTRA_WIDTH``), their points are put in front
of the scene points and their boxes appended after the scene's target-class boxes.
"""
import logging
import os
import pickle

import numpy as np

from pdmssd.config import Key
from pdmssd.registry import AUGMENTORS
from pdmssd.utils import box_utils
from pdmssd.utils.point_io import read_points_bin

__all__ = ['DataBaseSampler', 'parse_class_numbers']

logger = logging.getLogger('pdmssd.datasets')


def parse_class_numbers(items, where):
    """['Car:5', 'Pedestrian:15'] -> [('Car', 5), ('Pedestrian', 15)]; ValueError naming ``where``."""
    out = []
    for item in items:
        name, sep, num = str(item).partition(':')
        try:
            if not sep or not name.strip():
                raise ValueError
            out.append((name.strip(), int(num)))
        except ValueError:
            raise ValueError(f"{where}: entries must look like 'Car:5', got {item!r}") from None
    return out


@AUGMENTORS.register('gt_sampling')
class DataBaseSampler:
    """GT database sampler.

    Args:
        cfg: resolved config (keys below).
        root_path: data root; ``DB_INFO_PATH`` and the dbinfo ``path`` entries are relative to it.
        class_names: the detected classes; only their db entries and groups are used.
    """
    CONFIG_KEYS = {
        'DB_INFO_PATH': Key(['kitti_dbinfos_train.pkl'], 'dbinfos pkl files, relative to the data root'),
        'PREPARE': Key(schema={
            'filter_by_min_points': Key([], "keep db entries with >= k points, e.g. ['Car:5']"),
            'filter_by_difficulty': Key([], 'drop db entries whose (infos) difficulty is listed, e.g. [-1]'),
        }, doc='filters applied once to the database'),
        'SAMPLE_GROUPS': Key(['Car:20', 'Pedestrian:15', 'Cyclist:15'], "target objects per class, e.g. 'Car:20'"),
        'NUM_POINT_FEATURES': Key(4, 'columns per point in the database files (= scene src features)'),
        'DATABASE_WITH_FAKELIDAR': Key(False, 'legacy fake-LiDAR box format; only False is supported'),
        'REMOVE_EXTRA_WIDTH': Key([0.0, 0.0, 0.0], 'enlargement (dx, dy, dz) of pasted boxes for removing scene points'),
        'LIMIT_WHOLE_SCENE': Key(True, 'sample n minus the number of same-class GT already in the scene'),
        'USE_ROAD_PLANE': Key(False, 'put pasted boxes on the road plane (needs planes/*.txt and calib)'),
        'POINT_CACHE_MB': Key(256, 'database points kept in memory after their first read, per process '
                                   '(0: read the file at every draw)', types=(int, float)),
    }

    def __init__(self, cfg, root_path=None, class_names=None, logger=None, **kwargs):
        self.cfg = cfg
        self.root_path = os.fspath(root_path or '.')
        self.class_names = list(class_names or [])
        self.log = logger or globals()['logger']
        if cfg['DATABASE_WITH_FAKELIDAR']:
            raise ValueError('gt_sampling.DATABASE_WITH_FAKELIDAR: only False is supported (rebuild the database)')
        self.num_point_features = int(cfg['NUM_POINT_FEATURES'])
        self.use_road_plane = bool(cfg['USE_ROAD_PLANE'])
        self.limit_whole_scene = bool(cfg['LIMIT_WHOLE_SCENE'])
        self.extra_width = np.asarray(cfg['REMOVE_EXTRA_WIDTH'], dtype=np.float32)
        # Every frame pastes tens of objects; reading and checking their small files cost about as much as the
        # scene itself. Cached arrays are read-only (the paste copies them), so the cache cannot change a draw.
        self._cache, self._cache_bytes = {}, 0
        self._cache_limit = int(float(cfg['POINT_CACHE_MB']) * 2 ** 20)
        # False: OpenPCDet's per-class permutation walked across frames (state of this worker's copy).
        # True (set by DatasetTemplate.set_sample_seed): each frame draws an independent subset, so a
        # frame's augmentation depends only on its seed (worker count / resume invariant).
        self.stateless = False
        self.db_infos = {name: [] for name in self.class_names}
        for rel in cfg['DB_INFO_PATH']:
            path = os.path.join(self.root_path, rel)
            if not os.path.isfile(path):
                raise FileNotFoundError(f'gt_sampling: database info {path} not found (create it with '
                                        f'tools/create_kitti_infos.py, or remove gt_sampling from AUG_CONFIG_LIST)')
            with open(path, 'rb') as f:
                infos = pickle.load(f)
            for name in self.class_names:
                self.db_infos[name].extend(infos.get(name, []))
        prep = cfg['PREPARE']
        for name, k in parse_class_numbers(prep['filter_by_min_points'], 'gt_sampling.PREPARE.filter_by_min_points'):
            if k > 0 and name in self.db_infos:
                before = len(self.db_infos[name])
                self.db_infos[name] = [d for d in self.db_infos[name] if d['num_points_in_gt'] >= k]
                self.log.info('gt_sampling: %s filter_by_min_points %d: %d -> %d', name, k, before,
                              len(self.db_infos[name]))
        drop = set(int(d) for d in prep['filter_by_difficulty'])
        if drop:
            for name in self.db_infos:
                self.db_infos[name] = [d for d in self.db_infos[name] if int(d['difficulty']) not in drop]
        self.groups = []
        for name, n in parse_class_numbers(cfg['SAMPLE_GROUPS'], 'gt_sampling.SAMPLE_GROUPS'):
            if name not in self.class_names:
                continue
            if not self.db_infos[name] and n > 0:
                self.log.warning('gt_sampling: the database has no usable %s objects; that group is skipped', name)
            # pointer = len: the first draw shuffles (OpenPCDet)
            self.groups.append({'name': name, 'sample_num': n, 'pointer': len(self.db_infos[name]),
                                'indices': np.arange(len(self.db_infos[name]))})

    # -------------------------------------------------------------- drawing
    def _draw(self, group, k, rng):
        entries = self.db_infos[group['name']]
        if not entries:
            return []
        if self.stateless:   # per-frame seeding: a fresh subset, independent of earlier frames
            return [entries[i] for i in rng.choice(len(entries), min(k, len(entries)), replace=False)]
        if group['pointer'] >= len(entries):
            group['indices'] = rng.permutation(len(entries))
            group['pointer'] = 0
        sel = group['indices'][group['pointer']:group['pointer'] + k]
        group['pointer'] += k
        return [entries[i] for i in sel]

    def _load_points(self, entry):
        """(n, NUM_POINT_FEATURES) read-only points of one database object (from the cache when present)."""
        path = os.path.join(self.root_path, entry['path'])
        pts = self._cache.get(path)
        if pts is not None:
            return pts
        try:
            pts = read_points_bin(path, self.num_point_features)
        except (FileNotFoundError, ValueError) as err:   # name the sampler and its key
            raise type(err)(f'gt_sampling (NUM_POINT_FEATURES={self.num_point_features}): {err}') from None
        if len(pts) != int(entry['num_points_in_gt']):
            raise ValueError(f'gt_sampling: {path} holds {len(pts)} points but its dbinfo says '
                             f"{entry['num_points_in_gt']}; the database is stale, rebuild it")
        pts.flags.writeable = False
        if self._cache_bytes + pts.nbytes <= self._cache_limit:
            self._cache[path] = pts
            self._cache_bytes += pts.nbytes
        return pts

    def _put_on_road_plane(self, boxes, plane, calib):
        """Move boxes (K,7) so their bottom lies on the plane; returns (boxes, z shift mv (K,))."""
        centers_rect = calib.lidar_to_rect(boxes[:, :3].astype(np.float64))
        a, b, c, d = plane
        centers_rect[:, 1] = (-d - a * centers_rect[:, 0] - c * centers_rect[:, 2]) / b
        z_plane = calib.rect_to_lidar(centers_rect)[:, 2]
        mv = (boxes[:, 2] - boxes[:, 5] / 2) - z_plane
        boxes = boxes.copy()
        boxes[:, 2] -= mv
        return boxes, mv

    # -------------------------------------------------------------- call
    def __call__(self, data_dict, rng):
        gt_boxes = np.asarray(data_dict['gt_boxes'], dtype=np.float32).reshape(-1, 7)
        gt_names = np.asarray(data_dict['gt_names']).astype(str)
        points = data_dict['points']
        frame = data_dict.get('frame_id')
        if points.shape[1] != self.num_point_features:
            raise ValueError(f'gt_sampling: frame {frame} has {points.shape[1]} point columns but '
                             f'NUM_POINT_FEATURES is {self.num_point_features}')
        existed = gt_boxes[:, :7]
        accepted_entries, accepted_boxes = [], []
        for group in self.groups:
            k = group['sample_num']
            if self.limit_whole_scene:
                k -= int((gt_names == group['name']).sum())
            if k <= 0:
                continue
            cand = self._draw(group, k, rng)
            if not cand:
                continue
            boxes = np.stack([np.asarray(e['box3d_lidar'], dtype=np.float32)[:7] for e in cand])
            hit_scene = box_utils.boxes_bev_overlap(boxes, existed).any(axis=1)
            self_ov = box_utils.boxes_bev_overlap(boxes, boxes)
            np.fill_diagonal(self_ov, False)
            valid = ~(hit_scene | self_ov.any(axis=1))
            if valid.any():
                existed = np.concatenate([existed, boxes[valid]], axis=0)
                accepted_boxes.append(boxes[valid])
                accepted_entries.extend(e for e, v in zip(cand, valid) if v)
        if accepted_entries:
            data_dict = self._add_to_scene(data_dict, np.concatenate(accepted_boxes), accepted_entries)
        return data_dict

    def _add_to_scene(self, data_dict, boxes, entries):
        frame = data_dict.get('frame_id')
        mask = data_dict.get('gt_boxes_mask')
        gt_boxes = np.asarray(data_dict['gt_boxes'], dtype=np.float32)
        gt_names = np.asarray(data_dict['gt_names']).astype(str)
        if mask is not None:
            gt_boxes, gt_names = gt_boxes[mask], gt_names[mask]
        mv = np.zeros(len(boxes), dtype=np.float32)
        if self.use_road_plane:
            plane, calib = data_dict.get('road_plane'), data_dict.get('calib')
            if plane is None or calib is None:
                raise ValueError(f'gt_sampling: frame {frame}: USE_ROAD_PLANE is True but the frame has no '
                                 f'road plane / calibration (planes/{frame}.txt); set USE_ROAD_PLANE: False')
            boxes, mv = self._put_on_road_plane(boxes, plane, calib)
        obj_points = []
        for i, e in enumerate(entries):
            pts = self._load_points(e).copy()
            pts[:, :3] += np.asarray(e['box3d_lidar'], dtype=np.float32)[:3]
            pts[:, 2] -= mv[i]
            obj_points.append(pts)
        obj_points = np.concatenate(obj_points, axis=0).astype(np.float32)
        big = box_utils.enlarge_box3d(boxes, self.extra_width)
        inside = box_utils.points_in_boxes_owner(data_dict['points'], big) >= 0
        data_dict['points'] = np.concatenate([obj_points, data_dict['points'][~inside]], axis=0)
        data_dict['gt_boxes'] = np.concatenate([gt_boxes, boxes.astype(np.float32)], axis=0)
        data_dict['gt_names'] = np.concatenate([gt_names, np.array([e['name'] for e in entries])], axis=0)
        if mask is not None:
            data_dict['gt_boxes_mask'] = np.ones(len(data_dict['gt_boxes']), dtype=bool)
        return data_dict
