"""KITTI result / submission files and conversion of LiDAR predictions to camera annos.

* :func:`lidar_predictions_to_annos`: model output (LiDAR boxes) -> annos (camera boxes, 2D box, alpha).
* :func:`write_predictions` / :func:`read_predictions`: one 16-column ``NNNNNN.txt`` per frame.
* :func:`read_labels`, :func:`read_split`, :func:`gt_annos_from_infos`: ground truth for evaluation.
"""
import os
import pickle
import warnings
from collections import Counter

import numpy as np

from .. import kitti_readers
from ..kitti_label import empty_annos, read_label, write_label


def _np(x):
    if hasattr(x, 'detach'):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def kitti_observation_angle(boxes_lidar, rotation_y):
    """KITTI ``alpha`` of LiDAR boxes: ``rotation_y`` minus the viewing angle of the box centre seen from the
    LiDAR, ``ry + atan2(y, x)`` (equivalently ``ry - atan2(x_cam, z_cam)`` about the LiDAR origin), in [-pi, pi).
    This is how the KITTI labels' alpha relates to their rotation_y (frame 000008 to within the 2 printed
    decimals; measured about the rectified camera origin instead it is off by up to 0.03 rad)."""
    from pdmssd.utils import box_utils
    boxes = np.asarray(boxes_lidar, np.float64).reshape(-1, 7)
    return box_utils.limit_period(np.asarray(rotation_y, np.float64) + np.arctan2(boxes[:, 1], boxes[:, 0]))


def lidar_boxes_to_kitti_annos(boxes_lidar, names, scores, calib, image_shape=None, lidar_only=False):
    """The one LiDAR -> KITTI-camera conversion of predictions (tools/test.py, the API and tools/demo.py).

    Args:
        boxes_lidar: (K, 7) x, y, z (centre), dx, dy, dz, heading. names: (K,) class names. scores: (K,).
        calib: Calibration of the frame. image_shape: (H, W) the projected 2D box is clipped to (None: not
            clipped). lidar_only: no camera image; ``bbox`` is the fixed ``0 0 50 50`` (taller than the metric's
            25 px minimum, so no detection is dropped for its 2D height).
    Returns:
        annos: name, truncated 0, occluded 0 (unknown for predictions; result files write -1), alpha
        (:func:`kitti_observation_angle`), bbox (K, 4), dimensions l h w, location (bottom centre, rect),
        rotation_y in [-pi, pi), score.
    """
    from pdmssd.utils import box_utils
    boxes = np.asarray(boxes_lidar, np.float64).reshape(-1, 7)
    n = len(boxes)
    annos = empty_annos()
    if n == 0:
        annos['score'] = np.zeros(0)
        return annos
    cam = box_utils.boxes3d_lidar_to_kitti_camera(boxes, calib)
    cam[:, 6] = box_utils.limit_period(cam[:, 6])
    if lidar_only:
        bbox = np.tile(np.array([0.0, 0.0, 50.0, 50.0]), (n, 1))
    else:
        bbox = np.asarray(box_utils.boxes3d_kitti_camera_to_imageboxes(cam, calib, image_shape=image_shape),
                          np.float64)
    annos.update({'name': np.asarray(names).astype(str).reshape(-1), 'truncated': np.zeros(n),
                  'occluded': np.zeros(n), 'alpha': kitti_observation_angle(boxes, cam[:, 6]),
                  'bbox': bbox.reshape(-1, 4), 'dimensions': cam[:, 3:6], 'location': cam[:, 0:3],
                  'rotation_y': cam[:, 6], 'score': np.asarray(scores, np.float64).reshape(-1)})
    return annos


def lidar_predictions_to_annos(pred_boxes, pred_scores, pred_labels, class_names, calib, image_shape,
                               points=None, frame_id=None):
    """Convert one frame of predictions to a KITTI annos dict (OpenPCDet ``generate_prediction_dicts``).

    Args:
        pred_boxes: (K,7) LiDAR boxes x, y, z (centre), dx, dy, dz, heading (numpy or torch).
        pred_scores: (K,). pred_labels: (K,) 1-based indices into ``class_names``.
        calib: pdmssd.datasets.kitti.calibration.Calibration of the frame.
        image_shape: (H, W) of image_2; projected 2D boxes are clipped to [0, W-1] x [0, H-1].
        points: optional (N,3+) LiDAR points; when given, ``num_points_in_det`` (K,) counts the
            field-of-view points inside each box (closed hull, the infos ``num_points_in_gt`` rule),
            which lets the points breakdown assign unmatched detections to a bin.
        frame_id: stored as ``frame_id`` when given.
    Returns:
        the annos of :func:`lidar_boxes_to_kitti_annos` plus boxes_lidar (K,7).
    """
    from pdmssd.utils import box_utils  # lazy: DATA's module, only needed for this conversion

    boxes = _np(pred_boxes).astype(np.float64)
    scores = _np(pred_scores).astype(np.float64).reshape(-1)
    labels = _np(pred_labels).reshape(-1)
    where = f'frame {frame_id}' if frame_id is not None else 'predictions'
    if boxes.size == 0:
        boxes = boxes.reshape(0, 7)
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f'{where}: pred_boxes must have shape (K, 7), got {boxes.shape}')
    if not (len(scores) == len(labels) == len(boxes)):
        raise ValueError(f'{where}: {len(boxes)} boxes, {len(scores)} scores, {len(labels)} labels')
    if len(labels) and (labels.min() < 1 or labels.max() > len(class_names)):
        raise ValueError(f'{where}: pred_labels must be 1-based indices into {list(class_names)}, '
                         f'got values in [{labels.min()}, {labels.max()}]')
    if not np.all(np.isfinite(boxes[:, :7])):
        raise ValueError(f'{where}: pred_boxes contain NaN/inf')
    annos = empty_annos()
    annos['boxes_lidar'] = boxes[:, :7].copy()
    if frame_id is not None:
        annos['frame_id'] = frame_id
    if points is not None:
        annos['num_points_in_det'] = np.zeros(0, np.int64)
    if len(boxes) == 0:
        return annos
    names = np.array(class_names)[labels.astype(np.int64) - 1]
    annos.update(lidar_boxes_to_kitti_annos(boxes[:, :7], names, scores, calib, image_shape))
    if points is not None:
        pts = _np(points)[:, :3].astype(np.float64)
        pts = pts[calib.fov_flag(pts, image_shape)]
        annos['num_points_in_det'] = box_utils.points_in_boxes_hull_count(pts, boxes[:, :7]).astype(np.int64)
    return annos


def _frame_ids(annos_list, frame_ids):
    if frame_ids is None:
        frame_ids = [a.get('frame_id') for a in annos_list]
        if any(f is None for f in frame_ids):
            raise ValueError('write_predictions needs frame ids: pass frame_ids or set "frame_id" in every annos')
    frame_ids = [str(f) for f in frame_ids]
    if len(frame_ids) != len(annos_list):
        raise ValueError(f'{len(frame_ids)} frame ids for {len(annos_list)} prediction frames')
    if len(set(frame_ids)) != len(frame_ids):
        raise ValueError('duplicate frame ids in the predictions')
    return frame_ids


def write_predictions(out_dir, dt_annos, frame_ids=None, score_thresh=None):
    """Write ``out_dir/<frame_id>.txt`` per frame: 16 columns, truncated/occluded written as -1
    (as the KITTI server expects), 4 decimals. Frames without detections get an empty file.

    score_thresh: drop detections with score < score_thresh before writing (None keeps all).
    Returns the list of written paths.
    """
    frame_ids = _frame_ids(list(dt_annos), frame_ids)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for fid, a in zip(frame_ids, dt_annos):
        if 'score' not in a:
            raise ValueError(f'frame {fid}: predictions need a "score" array')
        keep = np.ones(len(a['name']), bool)
        if score_thresh is not None:
            keep = np.asarray(a['score']).reshape(-1) >= score_thresh
        out = {k: np.asarray(a[k])[keep] for k in ('name', 'alpha', 'bbox', 'dimensions', 'location',
                                                   'rotation_y', 'score')}
        out['truncated'] = -np.ones(int(keep.sum()))
        out['occluded'] = -np.ones(int(keep.sum()))
        path = os.path.join(out_dir, f'{fid}.txt')
        write_label(path, out, with_score=True)
        paths.append(path)
    return paths


def read_split(path):
    """Frame ids of an ImageSets split file (blank lines ignored; duplicates are an error)."""
    ids = kitti_readers.read_split(path)
    dup = sorted(i for i, n in Counter(ids).items() if n > 1)
    if dup:
        raise ValueError(f'{path}: duplicate frame ids {dup[:10]}')
    if not ids:
        raise ValueError(f'{path}: the split file lists no frames')
    return ids


def list_frames(label_dir):
    """Sorted frame ids of the ``*.txt`` files in a folder."""
    if not os.path.isdir(label_dir):
        raise FileNotFoundError(f'label folder not found: {label_dir}')
    ids = sorted(f[:-4] for f in os.listdir(label_dir) if f.endswith('.txt'))
    if not ids:
        raise ValueError(f'{label_dir}: no *.txt label files')
    return ids


def read_labels(label_dir, frame_ids):
    """GT annos per frame id; a missing label file is an error naming the frames."""
    missing = [f for f in frame_ids if not os.path.isfile(os.path.join(label_dir, f'{f}.txt'))]
    if missing:
        raise FileNotFoundError(f'{len(missing)} label file(s) missing in {label_dir}: {missing[:10]}')
    out = []
    for f in frame_ids:
        a = read_label(os.path.join(label_dir, f'{f}.txt'))
        a['frame_id'] = f
        out.append(a)
    return out


class PredictionFolderError(ValueError):
    """A prediction folder cannot be evaluated as it is (no file for any frame, rows without a score)."""


def read_predictions(pred_dir, frame_ids, warn=True, missing_score=None):
    """Prediction annos per frame id. A missing file means "no detections" (empty annos).

    Args:
        missing_score: what a 15-column row (no score) means. None (default): an error, because the metric ranks
            detections by score and an unscored row would silently rank last; a number: use it as the score of
            every such row (warning with the row count; all those rows then tie).
    Returns (annos_list, missing_ids); with ``warn`` a KittiEvalWarning reports the count of missing files.
    Raises :class:`PredictionFolderError` when no listed frame has a prediction file (a wrong or empty folder),
    or when rows have no score and ``missing_score`` is None.
    """
    from .kitti_eval import KittiEvalWarning
    if not os.path.isdir(pred_dir):
        raise FileNotFoundError(f'prediction folder not found: {pred_dir}')
    out, missing, unscored = [], [], {}
    for f in frame_ids:
        path = os.path.join(pred_dir, f'{f}.txt')
        if os.path.isfile(path):
            a = read_label(path)
            no_score = a['score'] == -1.0          # read_label's mark of a 15-column row
            if no_score.any():
                unscored[path] = int(no_score.sum())
                if missing_score is not None:
                    a['score'] = np.where(no_score, float(missing_score), a['score'])
        else:
            a = empty_annos()
            missing.append(f)
        a['frame_id'] = f
        out.append(a)
    if frame_ids and len(missing) == len(frame_ids):
        raise PredictionFolderError(f'{pred_dir}: none of the {len(frame_ids)} frames has a prediction file '
                                    f'<frame_id>.txt (e.g. {missing[0]}.txt): wrong or empty folder?')
    if unscored:
        rows, first = sum(unscored.values()), next(iter(unscored))
        what = (f'{pred_dir}: {rows} prediction rows in {len(unscored)} files have 15 columns, i.e. no score '
                f'(e.g. {first})')
        if missing_score is None:
            raise PredictionFolderError(what + '; KITTI predictions need the 16th (score) column. To evaluate '
                                               'score-less files anyway give them one score (kitti_eval.py '
                                               '--missing-score 1.0)')
        warnings.warn(what + f'; they are scored {missing_score} (all tie, so AP has one operating point)',
                      KittiEvalWarning, stacklevel=2)
    if missing and warn:
        warnings.warn(f'{len(missing)} of {len(frame_ids)} frames have no prediction file in {pred_dir} '
                      f'(treated as no detections), e.g. {missing[:5]}', KittiEvalWarning, stacklevel=2)
    return out, missing


def gt_annos_from_infos(info_path, frame_ids=None):
    """GT annos (with ``num_points_in_gt``) from an OpenPCDet-style infos pkl, optionally restricted
    to / ordered by ``frame_ids``."""
    with open(info_path, 'rb') as f:
        infos = pickle.load(f)
    by_id = {}
    for k, info in enumerate(infos):
        if 'annos' not in info:
            raise ValueError(f'{info_path}: entry {k} has no "annos" (a test-split infos file?)')
        fid = str(info.get('image', {}).get('image_idx', info.get('point_cloud', {}).get('lidar_idx', k)))
        a = dict(info['annos'])
        a['frame_id'] = fid
        by_id[fid] = a
    if frame_ids is None:
        return list(by_id.values())
    missing = [f for f in frame_ids if f not in by_id]
    if missing:
        raise ValueError(f'{info_path}: {len(missing)} frame(s) of the split are not in the infos: {missing[:10]}')
    return [by_id[f] for f in frame_ids]
