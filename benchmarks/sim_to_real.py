"""Sim-to-real probe: a detector trained on synthetic frames, run on the real KITTI frame 000008, and the measured
ways in which the synthetic scenes differ from that frame.

    python benchmarks/sim_to_real.py --ckpt RUN/ckpt/checkpoint_epoch_2.pth --data output/accuracy/data/... \
        [--cfg cfgs/kitti_models/pdm_ssd_cpu.yaml] [--out output/sim_to_real]

``benchmarks/accuracy.py`` runs :func:`probe` and :func:`compare_scenes` with its best main run and puts the
result into docs/results.md. Both read frames through the one KITTI reader (``get_frame_info``, ``read_points``)
and keep the camera field of view only, as the KITTI configs (``FOV_POINTS_ONLY``) do in training and testing.
"""
import argparse
import json
import os
import sys

import numpy as np

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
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


def probe(ckpt, out_dir, cfg_file=None, set_list=None, real_root=REAL_ROOT, real_frame=REAL_FRAME):
    """Detections of the checkpoint (None: random weights, for tests) on the real frame: for every labelled object (DontCare excluded) the best 3D and
    BEV IoU with any detection and that detection's score and class; the detections no object explains; pictures.
    Returns a JSON-ready dict."""
    import torch
    from pdmssd.api import Detector
    from pdmssd.ops.iou3d_nms import boxes_iou3d, boxes_iou_bev
    from pdmssd.vis.pictures import save_frame_pictures
    pts, info, calib, image = load_frame(real_root, real_frame)
    names, boxes, counts = _objects(info['annos'])
    difficulty = info['annos']['difficulty'][info['annos']['name'] != 'DontCare']
    det = Detector(cfg_file, ckpt=ckpt, device='cpu', set_list=set_list)
    pred = det.predict(pts, frame_id=real_frame)
    pb = torch.from_numpy(pred['boxes'].astype(np.float32))
    gb = torch.from_numpy(boxes.astype(np.float32))
    iou3 = boxes_iou3d(gb, pb).numpy() if len(pb) and len(gb) else np.zeros((len(gb), len(pb)))
    ioub = boxes_iou_bev(gb, pb).numpy() if len(pb) and len(gb) else np.zeros((len(gb), len(pb)))
    objects = []
    for g in range(len(gb)):
        j = int(iou3[g].argmax()) if len(pb) else None
        objects.append({'name': str(names[g]), 'difficulty': int(difficulty[g]), 'points': int(counts[g]),
                        'distance': float(np.linalg.norm(boxes[g, :2])),
                        'best_iou3d': float(iou3[g, j]) if j is not None else 0.0,
                        'best_iou_bev': float(ioub[g].max()) if len(pb) else 0.0,
                        'score': float(pred['scores'][j]) if j is not None else None,
                        'pred_class': str(pred['names'][j]) if j is not None else None})
    matched = (ioub.max(axis=0) >= 0.1) if len(gb) and len(pb) else np.zeros(len(pb), bool)
    unexplained = [{'score': float(s), 'class': str(n), 'distance': float(np.linalg.norm(b[:2]))}
                   for s, n, b, m in zip(pred['scores'], pred['names'], pred['boxes'], matched) if not m]
    pics = save_frame_pictures(out_dir, real_frame, pts, pred, det.class_names, det.point_cloud_range,
                               gt_boxes=boxes, image=image, calib=calib, score_thresh=0.3,
                               title=f'real KITTI {real_frame}: {len(pred["boxes"])} detections, '
                                     f'score >= 0.3 drawn, GT green')
    return {'frame': real_frame, 'fov_points': int(len(pts)), 'detections': int(len(pred['boxes'])),
            'detections_score_0.3': int((pred['scores'] >= 0.3).sum()), 'objects': objects,
            'unexplained': unexplained, 'pictures': pics}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--ckpt', required=True, help='checkpoint of a synthetic-trained model')
    p.add_argument('--cfg', default=None, help='model config (default: the one stored in the checkpoint)')
    p.add_argument('--data', default=None, help='synthetic KITTI-format folder to compare the scenes with')
    p.add_argument('--frames', type=int, default=50, help='synthetic val frames in the comparison')
    p.add_argument('--out', default=os.path.join(REPO, 'output', 'sim_to_real'), help='pictures and JSON')
    args = p.parse_args(argv)
    out = {'probe': probe(args.ckpt, args.out, args.cfg)}
    if args.data:
        out['scenes'] = compare_scenes(args.data, frames=args.frames)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, 'sim_to_real.json'), 'w') as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out, indent=1))
    return out


if __name__ == '__main__':
    main()
