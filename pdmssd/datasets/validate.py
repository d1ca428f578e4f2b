"""Dataset checks behind ``tools/validate_dataset.py`` (custom LiDAR-only layout or KITTI layout).

Reports per-axis coordinate ranges of points and boxes, per-class box counts, frames with no points
or no boxes, boxes containing no point (``points_in_boxes_cpu`` rule), boxes whose centre is outside
an optional point-cloud range, and every unreadable / malformed file (KITTI: also a calibration whose
P2 or R0_rect . Tr_velo_to_cam is degenerate). Errors make the dataset
unusable (missing or corrupt files, bad label lines); warnings are worth a look but not fatal.
"""
import os

import numpy as np

from pdmssd.utils import box_utils

__all__ = ['detect_format', 'validate_dataset', 'format_report']


def detect_format(root):
    """'kitti' when ``training/velodyne`` exists, 'custom' when ``points/`` exists, else None."""
    if os.path.isdir(os.path.join(root, 'training', 'velodyne')):
        return 'kitti'
    if os.path.isdir(os.path.join(root, 'points')):
        return 'custom'
    return None


def _frame_lists(root, fmt):
    """{split: [ids]} from ImageSets; without ImageSets every point file is one 'all' split."""
    from .kitti.kitti_readers import read_split
    sets = os.path.join(root, 'ImageSets')
    out = {}
    if os.path.isdir(sets):
        for name in sorted(os.listdir(sets)):
            if name.endswith('.txt'):
                out[name[:-4]] = read_split(os.path.join(sets, name))
    if not out:
        folder = os.path.join(root, 'training', 'velodyne') if fmt == 'kitti' else os.path.join(root, 'points')
        ids = sorted({os.path.splitext(f)[0] for f in os.listdir(folder) if f.endswith(('.bin', '.npy'))})
        out['all'] = ids
    return out


def _load_frame(root, fmt, split, fid, num_features):
    """-> (points (N,3+), boxes (M,7), names (M,)) ; boxes None for unlabelled frames."""
    if fmt == 'custom':
        from .custom.custom_io import find_point_file, read_custom_label, read_custom_points
        pts = read_custom_points(find_point_file(root, fid), num_features, nonfinite='error')
        label = os.path.join(root, 'labels', f'{fid}.txt')
        if split == 'test' and not os.path.isfile(label):
            return pts, None, None
        boxes, names = read_custom_label(label)
        return pts, boxes, names
    from .kitti.calibration import Calibration
    from .kitti.kitti_infos import annos_to_lidar_boxes, frame_paths
    from .kitti.kitti_label import read_label
    from pdmssd.utils.point_io import read_points_bin
    paths = frame_paths(root, 'testing' if split == 'test' else 'training', fid)
    pts = read_points_bin(paths['velodyne'], num_features, nonfinite='error')
    calib = Calibration.from_file(paths['calib'])      # the test split's too: its 2D result boxes need P2
    if split == 'test':
        return pts, None, None
    annos = read_label(paths['label'])
    names = np.asarray(annos['name']).astype(str)
    return pts, annos_to_lidar_boxes(annos, calib), names[names != 'DontCare']


def validate_dataset(root, fmt='auto', num_features=4, point_cloud_range=None, max_listed=20):
    """Check every frame of every split. Returns a report dict (see :func:`format_report`)."""
    fmt = detect_format(root) if fmt == 'auto' else fmt
    rep = {'root': root, 'format': fmt, 'errors': [], 'warnings': [], 'splits': {}, 'num_frames': 0,
           'point_range': None, 'box_center_range': None, 'class_counts': {}, 'empty_frames': [],
           'frames_without_boxes': [], 'boxes_without_points': [], 'boxes_outside_range': [],
           'points_per_frame': None}
    if fmt not in ('custom', 'kitti'):
        rep['errors'].append(f'{root}: neither points/ (custom layout) nor training/velodyne/ (KITTI layout) found')
        return rep
    lo, hi, clo, chi, counts = np.full(3, np.inf), np.full(3, -np.inf), np.full(3, np.inf), np.full(3, -np.inf), []
    pcr = None if point_cloud_range is None else np.asarray(point_cloud_range, np.float64)
    seen, shared = {}, []
    for split, ids in _frame_lists(root, fmt).items():
        rep['splits'][split] = len(ids)
        dup = len(ids) - len(set(ids))
        if dup:
            rep['warnings'].append(f'split {split}: {dup} duplicate frame ids')
        for fid in ids:
            # each file is checked once; KITTI's test split lives in testing/, the others in training/
            key = ('testing' if fmt == 'kitti' and split == 'test' else 'training', fid)
            if key in seen:
                if seen[key] != split:
                    shared.append(f'{fid} ({seen[key]}, {split})')
                continue
            seen[key] = split
            try:
                pts, boxes, names = _load_frame(root, fmt, split, fid, num_features)
            except (FileNotFoundError, ValueError) as err:
                rep['errors'].append(f'{split}/{fid}: {err}')
                continue
            rep['num_frames'] += 1
            counts.append(len(pts))
            if len(pts) == 0:
                rep['empty_frames'].append(f'{split}/{fid}')
            else:
                lo, hi = np.minimum(lo, pts[:, :3].min(0)), np.maximum(hi, pts[:, :3].max(0))
            if boxes is None:
                continue
            if len(boxes) == 0:
                rep['frames_without_boxes'].append(f'{split}/{fid}')
                continue
            clo, chi = np.minimum(clo, boxes[:, :3].min(0)), np.maximum(chi, boxes[:, :3].max(0))
            for n in names:
                rep['class_counts'][str(n)] = rep['class_counts'].get(str(n), 0) + 1
            inside = box_utils.points_in_boxes_mask(pts, boxes).sum(axis=1)
            for i in np.flatnonzero(inside == 0):
                rep['boxes_without_points'].append(f'{split}/{fid} box {i} ({names[i]})')
            if pcr is not None:
                out = ~np.all((boxes[:, :3] >= pcr[:3]) & (boxes[:, :3] <= pcr[3:]), axis=1)
                for i in np.flatnonzero(out):
                    rep['boxes_outside_range'].append(f'{split}/{fid} box {i} ({names[i]})')
    if np.all(np.isfinite(lo)):
        rep['point_range'] = {'min': lo.round(3).tolist(), 'max': hi.round(3).tolist()}
    if np.all(np.isfinite(clo)):
        rep['box_center_range'] = {'min': clo.round(3).tolist(), 'max': chi.round(3).tolist()}
    if counts:
        c = np.asarray(counts)
        rep['points_per_frame'] = {'min': int(c.min()), 'median': float(np.median(c)), 'max': int(c.max())}
    if shared:
        rep['warnings'].append(f'{len(shared)} frames are listed in several splits: {", ".join(shared[:max_listed])}')
    if rep['num_frames'] == 0 and not rep['errors']:
        rep['errors'].append('no frames found')
    for key, what in (('empty_frames', 'frames with no points'), ('frames_without_boxes', 'labelled frames with no box'),
                      ('boxes_without_points', 'boxes containing no point'),
                      ('boxes_outside_range', 'boxes with centre outside the point cloud range')):
        if rep[key]:
            shown = ', '.join(rep[key][:max_listed]) + (' ...' if len(rep[key]) > max_listed else '')
            rep['warnings'].append(f'{len(rep[key])} {what}: {shown}')
    return rep


def format_report(rep):
    """Human-readable text of a :func:`validate_dataset` report."""
    lines = [f"dataset {rep['root']} (format: {rep['format']}): {rep['num_frames']} distinct frames readable",
             '  splits: ' + (', '.join(f'{k}={v}' for k, v in rep['splits'].items()) or 'none')]
    if rep['points_per_frame']:
        p = rep['points_per_frame']
        lines.append(f"  points per frame: min {p['min']}, median {p['median']:.0f}, max {p['max']}")
    for key, title in (('point_range', 'point xyz range'), ('box_center_range', 'box centre range')):
        if rep[key]:
            lines.append(f"  {title}: min {rep[key]['min']}  max {rep[key]['max']}")
    if rep['class_counts']:
        lines.append('  boxes per class: ' + ', '.join(f'{k}: {v}' for k, v in sorted(rep['class_counts'].items())))
    for w in rep['warnings']:
        lines.append(f'WARNING: {w}')
    for e in rep['errors']:
        lines.append(f'ERROR: {e}')
    lines.append(f"{len(rep['errors'])} error(s), {len(rep['warnings'])} warning(s)")
    return '\n'.join(lines)
