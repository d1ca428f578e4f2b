"""Predict API: run a trained (or freshly initialised) detector on raw point clouds, no dataset infos needed.

    from pdmssd.api import Detector
    det = Detector('cfgs/kitti_models/pdm_ssd.yaml', ckpt='output/.../checkpoint_epoch_80.pth', device='cpu')
    out = det.predict(points)            # (N, 3+C) numpy array, or a .bin / .npy / .pcd path
    out['boxes'], out['scores'], out['labels'], out['names']

Test-time processing is the dataset's own (``DATA_CONFIG``): point feature selection, the point-cloud-range
mask and the deterministic sampling to the configured point count, run through DATA's
``DatasetTemplate.prepare_data`` with the per-frame test RNG (``TEST_SEED`` + crc32 of the frame id), so a
frame gives the same boxes here, in ``tools/test.py`` and on every call.
"""
import logging
import os
import warnings

import numpy as np
import torch

from pdmssd.config import ConfigError, apply_set_list, load_config, resolve_config
from pdmssd.utils.common_utils import keep_freed_memory, numpy_blas_limit
from pdmssd.utils.point_io import check_input_cloud, read_points

__all__ = ['Detector', 'empty_prediction', 'prediction_to_kitti_annos', 'lidar_only_calibration']

logger = logging.getLogger('pdmssd.api')


def empty_prediction(frame_id='000000', num_points=0):
    """A prediction dict with K = 0 (same keys and dtypes as :meth:`Detector.predict`)."""
    return {'boxes': np.zeros((0, 7), np.float32), 'scores': np.zeros(0, np.float32),
            'labels': np.zeros(0, np.int64), 'names': np.zeros(0, dtype='<U16'), 'frame_id': str(frame_id),
            'num_points': int(num_points)}


class _InferenceFrames:
    """DATA's test-time pipeline for in-memory frames: a ``DatasetTemplate`` without infos or files.

    The dataset class named by ``DATA_CONFIG.DATASET`` is asked for its ``CONFIG_KEYS`` so that its
    whole ``DATA_CONFIG`` validates, but only the template's ``prepare_data`` (encode -> process) runs.
    """

    def __init__(self, data_cfg, class_names):
        from pdmssd.datasets.dataset_template import DatasetTemplate
        from pdmssd.registry import DATASETS
        dataset_cls = DATASETS.get(data_cfg['DATASET'])
        keys = dataset_cls.CONFIG_KEYS
        self.intensity_range = getattr(dataset_cls, 'INTENSITY_RANGE', None)   # of the data the model was trained on

        class Frames(DatasetTemplate):
            CONFIG_KEYS = keys

        cfg = dict(data_cfg)
        # A frame with no point in range must reach us as an error (then: 0 predictions), not as a dummy point.
        cfg['EMPTY_FRAME_POLICY'] = 'error'
        self.template = Frames(cfg, class_names, training=False, root_path=os.getcwd())

    def prepare(self, points, frame_id, gt_boxes=None, gt_names=None):
        """Returns the processed per-frame dict, or None when no point is left in range."""
        t = self.template
        data = {'frame_id': str(frame_id), 'points': points}
        if gt_boxes is not None:
            data['gt_boxes'] = np.asarray(gt_boxes, np.float32).reshape(-1, 7)
            data['gt_names'] = np.asarray(gt_names).astype(str)
        try:
            with numpy_blas_limit(1):   # as DatasetTemplate.__getitem__: numpy's BLAS threads would spin
                return t.prepare_data(data, t.frame_rng(frame_id))
        except ValueError as err:
            if 'no point left' in str(err):
                return None
            raise


class Detector:
    """A detector ready for inference.

    Making one lets glibc's malloc keep freed memory in the process (``common_utils.keep_freed_memory``: faster
    passes, the resident memory stays at its peak; ``PDMSSD_KEEP_FREED_MEMORY=0`` leaves malloc alone).

    Args:
        cfg_file: model YAML (``cfgs/kitti_models/*.yaml``). None: use the config stored in ``ckpt``.
        ckpt: checkpoint written by ``tools/train.py`` or by OpenPCDet (``model_state``; a bare state dict works
            too).
            None: random initial weights (for tests / smoke runs), with a warning.
        device: ``'cpu'``, ``'cuda'`` or ``'cuda:N'``.
        set_list: ``--set`` style overrides, e.g. ``['MODEL.POST_PROCESSING.SCORE_THRESH', '0.3']``.
        score_thresh: extra score threshold applied after the model's post-processing (None: keep all).
        fuse: predict with ``fuse_for_inference(model)`` (BatchNorm folded into the weights: same predictions up
            to float rounding, faster); False = run the model as trained.
        allow_unsafe_checkpoint: True = read a trusted checkpoint that needs a full unpickle (None: refuse unless
            ``PDMSSD_ALLOW_UNSAFE_CKPT=1``; see ``load_checkpoint_file``).
        allow_imports: with ``cfg_file=None``, True = import the ``CUSTOM_IMPORTS`` modules the checkpoint's config
            names (this runs their code: only for a checkpoint you trust). False: a module not imported yet is a
            ``ConfigError`` naming the modules. A ``cfg_file`` of yours is always imported from.

    Attributes: ``cfg``, ``model`` (eval mode, as trained), ``inference_model`` (what predicts: the fused copy, or
    ``model`` itself with ``fuse=False``), ``class_names``, ``point_cloud_range`` (6,) float32,
    ``num_point_features``, ``src_num_features`` (columns an input array should have).
    """

    def __init__(self, cfg_file=None, ckpt=None, device='cpu', set_list=None, score_thresh=None, fuse=True,
                 allow_unsafe_checkpoint=None, allow_imports=False):
        from pdmssd.models import build_detector
        from pdmssd.models.model_utils.fuse import fuse_for_inference
        from pdmssd.train.checkpoint import load_checkpoint_file, load_model_state, model_state_of
        keep_freed_memory()   # freed activations stay in the heap for the next frame (no page faults per frame)
        self.device = self._check_device(device)
        if score_thresh is not None and not 0.0 <= float(score_thresh) <= 1.0:   # also refuses nan
            raise ValueError(f'Detector: score_thresh {score_thresh!r} must be a number in [0, 1] (or None)')
        state = ckpt_cfg = None
        if ckpt is not None:
            blob = load_checkpoint_file(os.fspath(ckpt), allow_unsafe=allow_unsafe_checkpoint)
            state = model_state_of(blob)
            if not isinstance(state, dict):
                raise ValueError(f'{ckpt}: not a checkpoint (no model_state dict)')
            ckpt_cfg = blob.get('cfg') if isinstance(blob, dict) else None
        if cfg_file is not None:
            self.cfg = load_config(os.fspath(cfg_file), set_list)
        elif ckpt_cfg is not None:
            self.cfg = resolve_config(ckpt_cfg, source=os.fspath(ckpt), allow_imports=allow_imports)
            if set_list:
                self.cfg = resolve_config(apply_set_list(self.cfg, set_list), source=os.fspath(ckpt),
                                          allow_imports=allow_imports)
        else:
            raise ConfigError('Detector: give cfg_file, or a checkpoint that stores its config (cfg; an OpenPCDet '
                              'checkpoint does not: pass its model config file as cfg_file)')
        self.class_names = list(self.cfg.CLASS_NAMES)
        self.frames = _InferenceFrames(self.cfg.DATA_CONFIG, self.class_names)
        tpl = self.frames.template
        self.point_cloud_range = tpl.point_cloud_range
        self.num_point_features = tpl.num_point_features
        self.src_num_features = tpl.point_feature_encoder.src_num_features
        self.src_feature_list = list(tpl.point_feature_encoder.src_feature_list)
        self.model = build_detector(self.cfg.MODEL, num_class=len(self.class_names), dataset=None,
                                    num_point_features=self.num_point_features,
                                    point_cloud_range=self.point_cloud_range, class_names=self.class_names)
        if state is not None:
            load_model_state(self.model, state, strict_shapes=True, source=os.fspath(ckpt))
        else:
            warnings.warn('Detector: no checkpoint given, the model has random initial weights', stacklevel=2)
        self.checkpoint = None if ckpt is None else os.fspath(ckpt)
        self.model.to(self.device).eval()
        self.inference_model = fuse_for_inference(self.model) if fuse else self.model
        self.score_thresh = score_thresh

    @staticmethod
    def _check_device(device):
        dev = torch.device(device)
        if dev.type == 'cuda' and not torch.cuda.is_available():
            raise RuntimeError(f"Detector: device {device!r} requested but torch has no CUDA here "
                               f"(torch {torch.__version__}); use device='cpu'")
        return dev

    # ------------------------------------------------------------------------------------------- input
    def load_points(self, source):
        """A file path or an (N, 3+C) array -> (N, src_num_features) float32 (columns adapted, see below).

        Fewer columns than the dataset's ``src_feature_list`` (e.g. an x, y, z-only .pcd): the missing
        features are filled with 0 and a warning says so. More columns: the extra ones are dropped, with a
        warning. Rows with NaN/inf are dropped (warning). A file that cannot be read raises the reader's
        ``PointFileError`` naming it. More than ``LARGE_CLOUD_POINTS`` points, or intensities outside the range of
        the training data (KITTI: [0, 1]), give a warning (see ``check_input_cloud``).
        """
        if isinstance(source, (str, os.PathLike)):
            name = os.fspath(source)
            pts = read_points(name, num_features=self.src_num_features)
        else:
            name = 'points'
            pts = source.detach().cpu().numpy() if hasattr(source, 'detach') else np.asarray(source)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f'{name}: expected points of shape (N, 3+C), got {pts.shape}')
        if not np.issubdtype(pts.dtype, np.number):
            raise ValueError(f'{name}: expected a numeric array, got dtype {pts.dtype}')
        pts = np.asarray(pts, dtype=np.float32)
        want = self.src_num_features
        if pts.shape[1] < want:
            warnings.warn(f'{name}: {pts.shape[1]} columns, the model reads {want} ({self.src_feature_list}); '
                          f'filling {self.src_feature_list[pts.shape[1]:]} with 0', stacklevel=2)
            pts = np.concatenate([pts, np.zeros((len(pts), want - pts.shape[1]), np.float32)], axis=1)
        elif pts.shape[1] > want:
            warnings.warn(f'{name}: {pts.shape[1]} columns, the model reads the first {want} '
                          f'({self.src_feature_list}); dropping the rest', stacklevel=2)
            pts = pts[:, :want]
        finite = np.isfinite(pts).all(axis=1)
        if not finite.all():
            warnings.warn(f'{name}: dropped {int((~finite).sum())} of {len(pts)} points with NaN/inf', stacklevel=2)
            pts = pts[finite]
        return np.ascontiguousarray(check_input_cloud(pts, name, self.src_feature_list, self.frames.intensity_range))

    # ------------------------------------------------------------------------------------------- predict
    def predict(self, points, frame_id=None, gt_boxes=None, gt_names=None, return_batch_dict=False):
        """Detect objects in one point cloud.

        Args:
            points: (N, 3+C) array (LiDAR frame, x forward) or a ``.bin``/``.npy``/``.pcd`` path.
            frame_id: name of the frame (seeds the test-time sampling; default: file stem or ``'000000'``).
            gt_boxes, gt_names: optional (M, 7) LiDAR GT boxes and names, only carried into the batch_dict
                (for pictures: the PDM-SSD GT heatmap); they do not change the predictions.
            return_batch_dict: also return the model's batch_dict (tensors, e.g. the PDM neck's maps).
        Returns:
            dict of numpy arrays ``boxes`` (K, 7) LiDAR x, y, z, dx, dy, dz, heading; ``scores`` (K,);
            ``labels`` (K,) int64, 1-based into ``class_names``; ``names`` (K,) str; plus ``frame_id`` and
            ``num_points`` (points in range). Sorted by descending score. ``(pred, batch_dict)`` with
            ``return_batch_dict`` (batch_dict None when no point is in range).
        """
        if frame_id is None:
            frame_id = (os.path.splitext(os.path.basename(os.fspath(points)))[0]
                        if isinstance(points, (str, os.PathLike)) else '000000')
        out = self._run([(points, frame_id, gt_boxes, gt_names)], return_batch_dict)
        return out[0] if return_batch_dict else out[0][0]

    def predict_batch(self, items, frame_ids=None, batch_size=4):
        """Predict a list of point clouds (arrays or paths), ``batch_size`` frames per forward pass.

        Returns a list of prediction dicts (see :meth:`predict`), in input order.
        """
        items = list(items)
        if frame_ids is None:
            frame_ids = [os.path.splitext(os.path.basename(os.fspath(p)))[0] if isinstance(p, (str, os.PathLike))
                         else f'{i:06d}' for i, p in enumerate(items)]
        if len(frame_ids) != len(items):
            raise ValueError(f'predict_batch: {len(items)} point clouds but {len(frame_ids)} frame ids')
        if int(batch_size) < 1:
            raise ValueError(f'predict_batch: batch_size must be >= 1, got {batch_size}')
        results = []
        for s in range(0, len(items), int(batch_size)):
            chunk = [(p, f, None, None) for p, f in zip(items[s:s + batch_size], frame_ids[s:s + batch_size])]
            results += [r for r, _ in self._run(chunk, False)]
        return results

    @torch.no_grad()
    def _run(self, frames, keep_batch):
        from pdmssd.models import load_data_to_device
        prepared, counts = [], []
        for points, frame_id, gt_boxes, gt_names in frames:
            pts = self.load_points(points)
            data = self.frames.prepare(pts, frame_id, gt_boxes, gt_names)
            if data is None:
                warnings.warn(f'frame {frame_id}: no point inside the point cloud range '
                              f'{self.point_cloud_range.tolist()} ({len(pts)} points given): 0 predictions',
                              stacklevel=4)
            prepared.append(data)
            counts.append(0 if data is None else self._points_in_range(pts))
        live = [i for i, d in enumerate(prepared) if d is not None]
        results = [(empty_prediction(f[1]), None) for f in frames]
        if not live:
            return results
        batch = self.frames.template.collate_batch([prepared[i] for i in live])
        load_data_to_device(batch, self.device)
        pred_dicts, _ = self.inference_model(batch)
        for j, i in enumerate(live):
            res = self._to_numpy_prediction(pred_dicts[j], frames[i][1], counts[i])
            results[i] = (res, batch if keep_batch else None)
        return results

    def _points_in_range(self, pts):
        """Points kept by the config's own range mask processor (reported as ``num_points``)."""
        proc = self.frames.template.data_processor
        if 'mask_points_and_boxes_outside_range' not in proc.names:
            return len(pts)
        mask = proc.processors[proc.names.index('mask_points_and_boxes_outside_range')]
        try:
            return len(mask({'points': pts, 'frame_id': 'count'}, None)['points'])
        except ValueError:           # EMPTY_FRAME_POLICY 'error': nothing in range
            return 0

    def _to_numpy_prediction(self, pd, frame_id, num_points):
        boxes = pd['pred_boxes'].detach().cpu().numpy().reshape(-1, 7).astype(np.float32)
        scores = pd['pred_scores'].detach().cpu().numpy().reshape(-1).astype(np.float32)
        labels = pd['pred_labels'].detach().cpu().numpy().reshape(-1).astype(np.int64)
        keep = np.ones(len(scores), bool) if self.score_thresh is None else scores >= self.score_thresh
        order = np.argsort(-scores[keep], kind='stable')
        boxes, scores, labels = boxes[keep][order], scores[keep][order], labels[keep][order]
        if len(labels) and (labels.min() < 1 or labels.max() > len(self.class_names)):
            raise RuntimeError(f'frame {frame_id}: model returned labels outside 1..{len(self.class_names)}: '
                               f'{np.unique(labels).tolist()}')
        names = np.array(self.class_names)[labels - 1] if len(labels) else np.zeros(0, dtype='<U16')
        return {'boxes': boxes, 'scores': scores, 'labels': labels, 'names': names.astype(str),
                'frame_id': str(frame_id), 'num_points': int(num_points)}

    # ------------------------------------------------------------------------------------------- PDM maps
    def pdm_maps(self, batch_dict, index=0):
        """The PDM-SSD figure grids of frame ``index`` from a batch_dict returned with ``return_batch_dict``.

        Adds the sparse GT heatmap (computed by the neck's own target code) when the batch carries GT boxes.
        Returns None for models without a neck output (IA-SSD; PDM-SSD in auxiliary mode at inference).
        """
        from pdmssd.vis.pdm_figure import PDM_BATCH_KEYS, pdm_maps_from_batch
        if batch_dict is None:
            return None
        neck = getattr(self.model, 'neck', None)
        if neck is not None and hasattr(neck, 'heatmap_targets') and 'gt_boxes' in batch_dict \
                and PDM_BATCH_KEYS['coverage'] in batch_dict:
            with torch.no_grad():
                batch_dict[PDM_BATCH_KEYS['gt_heatmap']] = neck.heatmap_targets(batch_dict)
        return pdm_maps_from_batch(batch_dict, index)


# ----------------------------------------------------------------------------------------- KITTI output
def lidar_only_calibration():
    """Calibration for frames without one: rect camera = LiDAR axes swapped (x_cam = -y, y_cam = -z,
    z_cam = x), identity R0, and a P2 with KITTI-like intrinsics (only used for the 2D box columns)."""
    from pdmssd.datasets.kitti.calibration import Calibration
    v2c = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], dtype=np.float64)
    p2 = np.array([[721.5, 0, 609.6, 0], [0, 721.5, 172.9, 0], [0, 0, 1, 0]], dtype=np.float64)
    return Calibration(p2, np.eye(3), v2c, source='<lidar-only>')


def prediction_to_kitti_annos(pred, calib=None, image_shape=None):
    """Prediction dict -> KITTI label annos (``kitti_label.write_label`` input, with scores).

    With ``calib`` (a KITTI frame): boxes go to the rectified camera frame, the 2D ``bbox`` is the projected
    box clipped to ``image_shape`` (H, W). Without (``LiDAR-only form``): :func:`lidar_only_calibration`
    defines the camera frame, and ``bbox`` is written as ``0 0 50 50`` (the KITTI metric drops boxes lower
    than 25 px, so a fixed tall box keeps every detection in a LiDAR-only evaluation); truncation and
    occlusion are 0. The conversion is the one of tools/test.py
    (:func:`pdmssd.datasets.kitti.eval.submission.lidar_boxes_to_kitti_annos`).
    """
    from pdmssd.datasets.kitti.eval.submission import lidar_boxes_to_kitti_annos
    return lidar_boxes_to_kitti_annos(pred['boxes'], pred['names'], pred['scores'], calib or lidar_only_calibration(),
                                      image_shape, lidar_only=calib is None)
