"""Common dataset machinery: config keys, RNG streams, ``prepare_data`` (augment -> encode -> process).

Subclasses implement ``get_input_dict(index)`` returning ``frame_id``, ``points`` (N, src features)
and, when labelled, ``gt_boxes`` (M,7) LiDAR boxes and ``gt_names`` (M,) of every labelled class
(DontCare removed). Everything else (augmentation, class filtering, processing, empty-frame
handling, determinism) is here. See docs/data.md.

Randomness: every random choice uses a ``np.random.Generator``, never numpy's global RNG.
* Training: one stream per (seed, rank, worker id, epoch), set by :func:`pdmssd.datasets.worker_init_fn`
  in each dataloader worker and by :meth:`set_epoch` in the main process.
* Training under ``pdmssd.train``'s loader: :meth:`set_sample_seed` before each frame (per-frame seeds).
* Test: a fresh generator seeded from ``(TEST_SEED, crc32(frame_id))`` per frame, so evaluation is
  repeatable whatever the worker count or order.
"""
import logging
import os
import zlib

import numpy as np
import torch.utils.data as torch_data

from pdmssd.config import ConfigError, Key, resolve_keys
from pdmssd.errors import did_you_mean
from pdmssd.utils.common_utils import numpy_blas_limit
from .augmentor import DATA_AUGMENTOR_KEYS, DataAugmentor
from .collate import collate_batch
from pdmssd.utils.point_io import NONFINITE_POLICIES
from .point_feature_encoder import POINT_FEATURE_ENCODING_KEYS, PointFeatureEncoder
from .processor import EMPTY_FRAME_POLICIES, DataProcessor

__all__ = ['TEMPLATE_KEYS', 'DatasetTemplate']

TEMPLATE_KEYS = {
    'DATA_PATH': Key('data/kitti', 'data root; a relative path is relative to the working directory '
                                   '(the root_path argument / --data-path override it)'),
    'POINT_CLOUD_RANGE': Key([0, -40, -3, 70.4, 40, 1], 'x_min, y_min, z_min, x_max, y_max, z_max in metres'),
    'DATA_SPLIT': Key(schema={'train': Key('train', 'split used when training'),
                              'test': Key('val', 'split used when testing')}, doc='split names per mode'),
    'INFO_PATH': Key(schema={'train': Key(['kitti_infos_train.pkl'], 'infos pkls (relative to the data root)'),
                             'test': Key(['kitti_infos_val.pkl'], 'infos pkls (relative to the data root)')},
                     doc='infos files per mode'),
    'GET_ITEM_LIST': Key(['points'], "what __getitem__ loads; only 'points' is supported"),
    'POINT_FEATURE_ENCODING': Key(schema=POINT_FEATURE_ENCODING_KEYS, doc='point feature selection'),
    'DATA_AUGMENTOR': Key(schema=DATA_AUGMENTOR_KEYS, doc='training augmentation'),
    'DATA_PROCESSOR': Key([], 'processors applied in train and test, in order', each_module='PROCESSORS'),
    'RESAMPLE_EMPTY_FRAMES': Key(False, 'training only: replace a frame left with 0 GT boxes by a random other '
                                        'frame (logged). Off: such frames are kept (the model must cope)'),
    'EMPTY_FRAME_POLICY': Key('dummy_point', "frame with no point in range: 'dummy_point' (one point at the range's "
                                             "min corner, warning) or 'error'", choices=list(EMPTY_FRAME_POLICIES)),
    'NONFINITE_POINTS': Key('drop', "points with NaN/inf: 'drop' (warning naming the file) or 'error'",
                            choices=list(NONFINITE_POLICIES)),
    'TEST_SEED': Key(0, 'base seed of the per-frame test-time RNG (with crc32 of the frame id)'),
}


def _rank():
    import torch.distributed as dist
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


class DatasetTemplate(torch_data.Dataset):
    """Base class of KittiDataset and CustomDataset.

    Args:
        dataset_cfg: the ``DATA_CONFIG`` mapping (resolved or not; checked against ``CONFIG_KEYS``).
        class_names: detected classes; class id = index + 1.
        training: train mode (augmentation, box filtering, per-mode processor values).
        root_path: data root; overrides ``DATA_PATH``.
        seed: base seed of the training RNG streams (None: fresh entropy, still one stream per worker).
        rank: distributed rank (default: torch.distributed's, else 0).

    Attributes: ``class_names``, ``point_cloud_range`` float32 (6,), ``num_point_features`` (int, incl.
    xyz), ``training``, ``mode``, ``root_path``, ``epoch``.
    """
    CONFIG_KEYS = TEMPLATE_KEYS
    # (lo, hi) of the stored intensity column, so that the predict API can flag an input on another scale
    # (None: not known, not checked)
    INTENSITY_RANGE = None
    # the object types the dataset's label files can hold (case-sensitive); None: those its infos hold
    LABEL_TYPES = None

    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None, seed=None, rank=None):
        super().__init__()
        self.dataset_cfg = resolve_keys(dataset_cfg, self.CONFIG_KEYS, where='DATA_CONFIG', allow=('DATASET',))
        cfg = self.dataset_cfg
        self.logger = logger or logging.getLogger('pdmssd.datasets')
        if not class_names:
            raise ConfigError('CLASS_NAMES is empty')
        self.class_names = list(class_names)
        self.training = bool(training)
        self.mode = 'train' if self.training else 'test'
        self.root_path = os.path.abspath(os.fspath(root_path if root_path is not None else cfg.DATA_PATH))
        unsupported = [k for k in cfg.GET_ITEM_LIST if k != 'points']
        if unsupported or 'points' not in cfg.GET_ITEM_LIST:
            raise ConfigError(f"DATA_CONFIG.GET_ITEM_LIST: only ['points'] is supported, got {list(cfg.GET_ITEM_LIST)}")
        self.point_cloud_range = np.asarray(cfg.POINT_CLOUD_RANGE, dtype=np.float32)
        if self.point_cloud_range.shape != (6,) or np.any(self.point_cloud_range[3:] <= self.point_cloud_range[:3]):
            raise ConfigError(f'DATA_CONFIG.POINT_CLOUD_RANGE must be [x_min, y_min, z_min, x_max, y_max, z_max] '
                              f'with max > min, got {list(cfg.POINT_CLOUD_RANGE)}')
        self.point_feature_encoder = PointFeatureEncoder(cfg.POINT_FEATURE_ENCODING)
        self.num_point_features = self.point_feature_encoder.num_point_features
        self.data_augmentor = (DataAugmentor(cfg.DATA_AUGMENTOR, self.root_path, self.class_names, self.logger)
                               if self.training else None)
        self.data_processor = DataProcessor(cfg.DATA_PROCESSOR, self.point_cloud_range, self.training,
                                            empty_frame_policy=cfg.EMPTY_FRAME_POLICY,
                                            num_point_features=self.num_point_features)
        self.seed = int(np.random.SeedSequence().entropy) if seed is None else int(seed)
        self.rank = _rank() if rank is None else int(rank)
        self.epoch = 0
        self.worker_id = None
        self.infos = []
        self.reseed()

    # ------------------------------------------------------------------ labels
    def label_frames(self):
        """{label name: frame ids whose labels hold it} over the infos' ``annos`` (DontCare left out)."""
        frames = {}
        for info in self.infos:
            if 'annos' in info:
                fid = str(info['point_cloud']['lidar_idx'])
                for name in dict.fromkeys(np.asarray(info['annos']['name']).astype(str).tolist()):
                    if name != 'DontCare':
                        frames.setdefault(name, []).append(fid)
        return frames

    def label_file(self, frame_id):
        """Where a frame's labels are written (named in warnings); subclasses with label files override it."""
        return f'frame {frame_id}'

    def check_class_names(self):
        """Before training: every class name must be a label name, else ConfigError naming the names that exist
        (``[1, 2, 3]`` or a typo ``'Cars'`` would train without one positive). A valid type with no label in these
        infos (a subset without cyclists) and labels of unknown types (``car``: types are case-sensitive, so they
        are not trained on) are warnings, once per dataset, naming the label files."""
        frames = self.label_frames()
        infos = [os.path.join(self.root_path, p) for p in self.dataset_cfg.INFO_PATH[self.mode]]
        types = [t for t in self.LABEL_TYPES or () if t != 'DontCare']
        known = sorted(set(types) | set(frames))
        bad = [c for c in self.class_names if not isinstance(c, str) or c not in known]
        if bad:
            named = ', '.join(f'{c!r}' + (did_you_mean(c, known) if isinstance(c, str) else '') for c in bad)
            counts = ', '.join(f'{n} ({len(f)} frames)' for n, f in sorted(frames.items())) or 'none (no annos)'
            raise ConfigError(f'CLASS_NAMES {list(self.class_names)!r}: no label of the {self.mode} infos {infos} is '
                              f'named {named}; the labels there: {counts}'
                              + (f"; the dataset's types: {types}" if types else ''))
        for c in self.class_names:
            if c not in frames:
                self.logger.warning(f'CLASS_NAMES {c!r}: no label of the {self.mode} infos {infos} has it, so the '
                                    f'model learns no positive of it')
        if types:
            self._warn_unknown_types(frames, types)

    def _warn_unknown_types(self, frames, types):
        """One warning per label name that is neither one of ``types`` nor a class name, naming its label files."""
        for name, fids in sorted(frames.items()):
            if name not in types and name not in self.class_names:
                files = ', '.join(self.label_file(f) for f in fids[:5]) + (', ...' if len(fids) > 5 else '')
                self.logger.warning(f'labels of type {name!r} ({len(fids)} frames: {files}) are not a type of '
                                    f'{type(self).__name__} (types are case-sensitive: {types})'
                                    f'{did_you_mean(name, types)}; they are not trained on')

    # ------------------------------------------------------------------ RNG
    def reseed(self, worker_id=None):
        """(Re)create the training stream from (seed, rank, worker id, epoch); worker None = main process."""
        self.worker_id = worker_id
        wid = 0 if worker_id is None else int(worker_id) + 1
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.rank, wid, self.epoch]))

    def set_epoch(self, epoch):
        """Call before each epoch: new streams for the main process and (at iterator creation) the workers."""
        self.epoch = int(epoch)
        self.reseed(self.worker_id)

    def set_sample_seed(self, seed):
        """Per-frame seeding hook (pdmssd.datasets.dataloader): the next training item uses
        ``default_rng(seed)``, and GT sampling draws independently per frame, so a frame's augmentation is
        a function of ``seed`` alone. Test mode ignores it (frames are seeded from their id)."""
        self.rng = np.random.default_rng(int(seed))
        if self.data_augmentor is not None:
            self.data_augmentor.set_stateless(True)

    def frame_rng(self, frame_id):
        """Deterministic generator of one frame (test mode): seeded from TEST_SEED and crc32(frame_id)."""
        crc = zlib.crc32(str(frame_id).encode('utf-8'))
        return np.random.default_rng(np.random.SeedSequence([int(self.dataset_cfg.TEST_SEED), crc]))

    # ------------------------------------------------------------------ items
    def __len__(self):
        return len(self.infos)

    def get_input_dict(self, index):
        raise NotImplementedError

    def __getitem__(self, index):
        with numpy_blas_limit(1):   # numpy's BLAS threads would spin against torch's (see numpy_blas_limit)
            return self._load(index)

    def _load(self, index):
        tried = 0
        while True:
            input_dict = self.get_input_dict(index)
            rng = self.rng if self.training else self.frame_rng(input_dict['frame_id'])
            data_dict = self.prepare_data(input_dict, rng)
            if (self.training and self.dataset_cfg.RESAMPLE_EMPTY_FRAMES and len(data_dict['gt_boxes']) == 0
                    and len(self) > 1 and tried < 100):
                self.logger.info('frame %s has no GT box after augmentation/filtering; RESAMPLE_EMPTY_FRAMES '
                                 'replaces it by a random frame', data_dict['frame_id'])
                index = int(self.rng.integers(len(self)))
                tried += 1
                continue
            return data_dict

    def prepare_data(self, data_dict, rng):
        """Augment (training), keep target classes and append class ids, encode features, process.

        Input: ``points`` (N, src), optional ``gt_boxes`` (M,7) + ``gt_names`` (M,). Output adds
        ``gt_boxes`` (M', 8) float32 (box + 1-based class id) and ``use_lead_xyz``; drops ``gt_names``.
        """
        frame = data_dict.get('frame_id')
        if self.training:
            if 'gt_boxes' not in data_dict:
                raise ValueError(f'frame {frame}: training needs labels (gt_boxes); is this the test split?')
            names = np.asarray(data_dict['gt_names']).astype(str)
            data_dict['gt_boxes_mask'] = np.isin(names, self.class_names)
            data_dict = self.data_augmentor(data_dict, rng)
        if 'gt_boxes' in data_dict:
            names = np.asarray(data_dict['gt_names']).astype(str)
            sel = np.isin(names, self.class_names)
            boxes = np.asarray(data_dict['gt_boxes'], dtype=np.float32).reshape(-1, 7)[sel]
            classes = np.array([self.class_names.index(n) + 1 for n in names[sel]], dtype=np.float32)
            data_dict['gt_boxes'] = np.concatenate([boxes, classes[:, None]], axis=1).astype(np.float32)
            data_dict['gt_names'] = names[sel]
        data_dict.pop('road_plane', None)
        data_dict = self.point_feature_encoder(data_dict)
        data_dict = self.data_processor(data_dict, rng)
        if len(data_dict['points']) == 0:   # no processor caught it (e.g. empty DATA_PROCESSOR)
            from .processor import handle_empty_points
            data_dict = handle_empty_points(data_dict, self.dataset_cfg.EMPTY_FRAME_POLICY,
                                            self.point_cloud_range, 'prepare_data')
        data_dict.pop('gt_names', None)
        return data_dict

    collate_batch = staticmethod(collate_batch)

    # ------------------------------------------------------------------ predictions
    @staticmethod
    def _to_numpy(x):
        return x.detach().cpu().numpy() if hasattr(x, 'detach') else np.asarray(x)

    def generate_prediction_dicts(self, batch_dict, pred_dicts, class_names, output_path=None):
        """LiDAR-frame prediction annos (one dict per frame): ``name`` (K,), ``score`` (K,),
        ``boxes_lidar`` (K,7), ``pred_labels`` (K,), ``frame_id``. With ``output_path``, writes
        ``<frame_id>.txt`` lines ``x y z dx dy dz heading class score``."""
        annos = []
        names_arr = np.array(class_names)
        for i, pd in enumerate(pred_dicts):
            boxes = self._to_numpy(pd['pred_boxes']).reshape(-1, 7).astype(np.float32)
            scores = self._to_numpy(pd['pred_scores']).reshape(-1).astype(np.float32)
            labels = self._to_numpy(pd['pred_labels']).reshape(-1).astype(np.int64)
            anno = {'name': names_arr[labels - 1] if len(labels) else np.zeros(0, dtype='<U10'),
                    'score': scores, 'boxes_lidar': boxes, 'pred_labels': labels,
                    'frame_id': str(batch_dict['frame_id'][i])}
            annos.append(anno)
            if output_path is not None:
                os.makedirs(output_path, exist_ok=True)
                with open(os.path.join(output_path, f"{anno['frame_id']}.txt"), 'w') as f:
                    for b, n, s in zip(boxes, anno['name'], scores):
                        f.write(' '.join('%.4f' % v for v in b) + f' {n} {s:.4f}\n')
        return annos
