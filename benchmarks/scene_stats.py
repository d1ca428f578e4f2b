"""The frames of the sim-to-real comparison and what their scenes look like: reading a KITTI-layout frame (its
camera field of view, through the one KITTI reader) and the statistics that tell a synthetic scene from a real one
(ground share, clutter, intensities, points on cars). ``benchmarks/sim_to_real.py`` re-exports them."""
import os
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

REAL_ROOT = os.path.join(REPO, 'tests', 'data', 'kitti')
REAL_FRAME = '000008'
GROUND_CELL = 4.0        # metres: BEV cell whose lowest point is taken as the local ground height
GROUND_BAND = 0.25       # metres above the local ground that still count as ground
DIST_CUTS = (20.0, 40.0)


def load_frame(root, idx):
    """(FOV points (N, 4), info with annos, Calibration, image path or None) of frame ``idx`` under ``root``."""
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_infos import frame_paths, get_frame_info
    from pdmssd.utils.point_io import read_points
    paths = frame_paths(root, 'training', idx)
    info = get_frame_info(root, 'training', idx, has_label=True, count_points=True)
    calib = Calibration.from_info(info['calib'], source=paths['calib'])
    pts = read_points(paths['velodyne'], num_features=4)
    pts = pts[calib.fov_flag(pts, info['image']['image_shape'])]
    return pts, info, calib, (paths['image'] if os.path.isfile(paths['image']) else None)


def _objects(annos):
    keep = annos['name'] != 'DontCare'
    return annos['name'][keep], annos['gt_boxes_lidar'], annos['num_points_in_gt'][keep]


def ground_mask(points):
    """(N,) bool: points within ``GROUND_BAND`` of the lowest point of their ``GROUND_CELL`` BEV cell."""
    if len(points) == 0:
        return np.zeros(0, bool)
    cell = np.floor(points[:, :2] / GROUND_CELL).astype(np.int64)
    _, inv = np.unique(cell, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    low = np.full(inv.max() + 1, np.inf)
    np.minimum.at(low, inv, points[:, 2])
    return points[:, 2] - low[inv] < GROUND_BAND


def scene_stats(points, annos):
    """Numbers that describe one frame's FOV cloud and labels (see the ``STATS`` table for their meaning)."""
    from pdmssd.utils.box_utils import points_in_boxes_mask
    names, boxes, counts = _objects(annos)
    rng = np.linalg.norm(points[:, :2], axis=1)
    ground = ground_mask(points)
    in_box = points_in_boxes_mask(points[:, :3], boxes).any(axis=0) if len(boxes) else np.zeros(len(points), bool)
    inten = points[:, 3]
    car = names == 'Car'
    car_dist = np.linalg.norm(boxes[car, :2], axis=1) if car.any() else np.zeros(0)
    near, far = car_dist < DIST_CUTS[0], (car_dist >= DIST_CUTS[0]) & (car_dist < DIST_CUTS[1])
    med = lambda a: float(np.median(a)) if len(a) else None  # noqa: E731
    return {
        'fov_points': int(len(points)),
        'range_median': med(rng),
        'beyond_40m': float((rng > DIST_CUTS[1]).mean()),
        'intensity_mean': float(inten.mean()),
        'intensity_p10': float(np.percentile(inten, 10)),
        'intensity_p50': float(np.percentile(inten, 50)),
        'intensity_p90': float(np.percentile(inten, 90)),
        'intensity_zero': float((inten <= 0.0).mean()),
        'ground_fraction': float(ground.mean()),
        'object_fraction': float(in_box.mean()),
        'clutter_fraction': float((~ground & ~in_box).mean()),
        'ground_height_median': med(points[ground, 2]),
        'cars': int(car.sum()),
        'pedestrians': int((names == 'Pedestrian').sum()),
        'cyclists': int((names == 'Cyclist').sum()),
        'other_objects': int((~np.isin(names, ['Car', 'Pedestrian', 'Cyclist'])).sum()),
        'car_points_0_20m': med(counts[car][near]),
        'car_points_20_40m': med(counts[car][far]),
    }


STATS = [   # (key, meaning)
    ('fov_points', 'LiDAR points in the camera field of view'),
    ('range_median', 'median BEV range of those points (m)'),
    ('beyond_40m', 'fraction of the points beyond 40 m'),
    ('intensity_mean', 'mean intensity (reflectance, 0–1)'),
    ('intensity_p10', 'intensity 10th percentile'),
    ('intensity_p50', 'intensity median'),
    ('intensity_p90', 'intensity 90th percentile'),
    ('intensity_zero', 'fraction of points with intensity 0'),
    ('ground_fraction', f'fraction of points on the ground (≤ {GROUND_BAND} m above the lowest point of their '
                        f'{GROUND_CELL:g} m cell)'),
    ('object_fraction', 'fraction of points inside a labelled box'),
    ('clutter_fraction', 'fraction of points neither ground nor in a labelled box (walls, trees, poles, ...)'),
    ('ground_height_median', 'median z of the ground points (m, LiDAR frame)'),
    ('cars', 'labelled cars'),
    ('pedestrians', 'labelled pedestrians'),
    ('cyclists', 'labelled cyclists'),
    ('other_objects', 'other labelled objects (Van, Truck, Misc, ...)'),
    ('car_points_0_20m', 'median points in a car box, cars 0–20 m away'),
    ('car_points_20_40m', 'median points in a car box, cars 20–40 m away'),
]


def compare_scenes(data_dir, split='val', frames=50, real_root=REAL_ROOT, real_frame=REAL_FRAME):
    """Each statistic on the real frame next to its distribution over the first ``frames`` synthetic frames of
    ``split``. Returns ``{'frames': n, 'rows': [{key, meaning, real, synthetic_median, synthetic_p10,
    synthetic_p90, ratio}]}`` where ratio = real / synthetic median."""
    from pdmssd.datasets.kitti.kitti_readers import read_split
    ids = read_split(os.path.join(data_dir, 'ImageSets', f'{split}.txt'))[:frames]
    synth = [scene_stats(pts, info['annos']) for pts, info, _, _ in (load_frame(data_dir, i) for i in ids)]
    pts, info, _, _ = load_frame(real_root, real_frame)
    real = scene_stats(pts, info['annos'])
    rows = []
    for key, meaning in STATS:
        vals = np.array([s[key] for s in synth if s[key] is not None], float)
        med = float(np.median(vals)) if len(vals) else None
        rows.append({'key': key, 'meaning': meaning, 'real': real[key], 'synthetic_median': med,
                     'synthetic_p10': float(np.percentile(vals, 10)) if len(vals) else None,
                     'synthetic_p90': float(np.percentile(vals, 90)) if len(vals) else None,
                     'ratio': (real[key] / med) if real[key] is not None and med else None})
    return {'frames': len(synth), 'split': split, 'rows': rows}
