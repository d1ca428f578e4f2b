"""Sim-to-real: a detector trained on synthetic frames, run on real KITTI frames, and the measured ways in which
the synthetic scenes differ from them.

    python benchmarks/sim_to_real.py --ckpt RUN/ckpt/checkpoint_epoch_2.pth [--cfg cfgs/kitti_models/pdm_ssd_cpu.yaml] \
        [--split tests/data/kitti_real] [--data output/accuracy/data/...] [--out output/sim_to_real]
    python benchmarks/sim_to_real.py --zoo [--zoo-dir DIR --section NAME --title TEXT]   # docs/sim_to_real.md
    python benchmarks/sim_to_real.py --compare zoo=model_zoo/ia_ssd_cpu.pth new=RUN/ckpt/checkpoint_epoch_16.pth \
        [--synthetic-frames 120] [--section NAME --title TEXT]      # side by side (into the doc's section NAME)

:func:`evaluate_split` runs a checkpoint on every frame of the real validation split (``tests/data/kitti_real``,
docs/data.md): the KITTI metric over the split (moderate AP_R40, 3D and BEV, IoU 0.7 and 0.5 for Car) with each
class's AP ceiling, per labelled object the best IoU and its score, and the confident false positives per frame.
``benchmarks/accuracy.py`` runs :func:`probe` (one frame, 000008) and :func:`compare_scenes` with its best main run
and puts the result into docs/results.md. Frames are read through the one KITTI reader (``get_frame_info``,
``read_points``) and keep the camera field of view only, as the KITTI configs (``FOV_POINTS_ONLY``) do.
"""
import argparse
import json
import os
import sys

import numpy as np

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
sys.path.insert(0, REPO)
sys.path.insert(0, BENCH)

# the frames and their scene statistics (re-exported: realism.py, model_zoo.py and the tests use them from here)
from scene_stats import (REAL_FRAME, REAL_ROOT, STATS, _objects, compare_scenes, ground_mask,  # noqa: E402,F401
                         load_frame, scene_stats)

REAL_SPLIT = os.path.join(REPO, 'tests', 'data', 'kitti_real')     # the real validation split (docs/data.md)
# The real frames that calibrated a convention of the synthetic world (the road height and slope under the sensor,
# where a Car label's bottom lies: ``benchmarks/realism.py --calibrate``): the two frames of the real split with the
# most labelled Cars within 30 m, named before any AP or offset was looked at. The zoo report leaves them out.
CALIBRATION_FRAMES = ('000008', '000010')
ZOO_DIR = os.path.join(REPO, 'model_zoo')
ZOO_MODELS = (('IA-SSD', 'ia_ssd_cpu'), ('PDM-SSD(A)', 'pdm_ssd_aux_cpu'), ('PDM-SSD(J)', 'pdm_ssd_cpu'))
DOC = os.path.join(REPO, 'docs', 'sim_to_real.md')
PAIR_BEV = 0.5           # a labelled Car and its predicted Car of highest BEV IoU form a pair from this IoU on
TIGHT = 0.7              # the Car threshold of the metric
SIDE_MARGIN = 1.0        # metres: the sensor this far outside a Car's side plane sees its side (length slope)
SIDE_RANGE = 25.0        # metres: ... and the Car nearer than this
END_RANGE = 30.0         # metres: the near / far end errors count the Cars nearer than this
SYNTH_FRAMES = 40        # synthetic frames beside the real split in the zoo report's box errors
SYNTH_SEED = 7           # their data seed: the zoo trained and chose nothing on it (it trained on seed 0)


def match_frame(det, root, frame, out_dir=None, score_thresh=0.3):
    """Detections of ``det`` (an ``api.Detector``) on the FOV points of ``frame`` under ``root``: for every labelled
    object (DontCare excluded) the best 3D and BEV IoU with any detection and that detection's score and class;
    the detections no object explains (BEV IoU < 0.1 with all); pictures into ``out_dir`` when given.
    Returns ``(JSON-ready dict, KITTI prediction annos, GT annos)``."""
    import torch
    from pdmssd.datasets.kitti.eval.matching import MIN_HEIGHT
    from pdmssd.datasets.kitti.eval.submission import lidar_predictions_to_annos
    from pdmssd.ops.iou3d_nms import boxes_iou3d, boxes_iou_bev
    pts, info, calib, image = load_frame(root, frame)
    names, boxes, counts = _objects(info['annos'])
    difficulty = info['annos']['difficulty'][info['annos']['name'] != 'DontCare']
    pred = det.predict(pts, frame_id=frame)
    pb = torch.from_numpy(pred['boxes'].astype(np.float32))
    gb = torch.from_numpy(boxes.astype(np.float32))
    iou3 = boxes_iou3d(gb, pb).numpy() if len(pb) and len(gb) else np.zeros((len(gb), len(pb)))
    ioub = boxes_iou_bev(gb, pb).numpy() if len(pb) and len(gb) else np.zeros((len(gb), len(pb)))
    objects = []
    same = np.asarray(pred['names']).astype(str)[None, :] == names.astype(str)[:, None] if len(pb) else None
    for g in range(len(gb)):
        j = int(iou3[g].argmax()) if len(pb) else None
        k = int(np.where(same[g], ioub[g], -1.0).argmax()) if len(pb) and same[g].any() else None
        objects.append({'name': str(names[g]), 'difficulty': int(difficulty[g]), 'points': int(counts[g]),
                        'distance': float(np.linalg.norm(boxes[g, :2])),
                        'best_iou3d': float(iou3[g, j]) if j is not None else 0.0,
                        'best_iou_bev': float(ioub[g].max()) if len(pb) else 0.0,
                        'score': float(pred['scores'][j]) if j is not None else None,
                        'pred_class': str(pred['names'][j]) if j is not None else None,
                        # the same-class detection of highest BEV IoU (the box-error pairs)
                        'pair': None if k is None else {
                            'iou_bev': float(ioub[g, k]), 'iou3d': float(iou3[g, k]),
                            'score': float(pred['scores'][k]), 'gt_box': [float(v) for v in boxes[g, :7]],
                            'pred_box': [float(v) for v in pred['boxes'][k, :7]]}})
    matched = (ioub.max(axis=0) >= 0.1) if len(gb) and len(pb) else np.zeros(len(pb), bool)
    dt = lidar_predictions_to_annos(pred['boxes'], pred['scores'], pred['labels'], det.class_names, calib,
                                    info['image']['image_shape'], frame_id=frame)
    heights = dt['bbox'][:, 3] - dt['bbox'][:, 1] if len(pb) else np.zeros(0)
    # 'moderate': the detection's image box is tall enough for the moderate metric to count it as a FP (lower
    # ones are ignored there, as far cars are)
    unexplained = [{'score': float(s), 'class': str(n), 'distance': float(np.linalg.norm(b[:2])),
                    'bbox_height': float(h), 'moderate': bool(h >= MIN_HEIGHT[1])}
                   for s, n, b, h, m in zip(pred['scores'], pred['names'], pred['boxes'], heights, matched) if not m]
    confident = [u for u in unexplained if u['score'] >= score_thresh]
    pics = {}
    if out_dir is not None:
        from pdmssd.vis.pictures import save_frame_pictures
        pics = save_frame_pictures(out_dir, frame, pts, pred, det.class_names, det.point_cloud_range,
                                   gt_boxes=boxes, image=image, calib=calib, score_thresh=score_thresh,
                                   title=f'real KITTI {frame}: {len(pred["boxes"])} detections, '
                                         f'score >= {score_thresh:g} drawn, GT green')
    res = {'frame': frame, 'fov_points': int(len(pts)), 'detections': int(len(pred['boxes'])),
           f'detections_score_{score_thresh:g}': int((pred['scores'] >= score_thresh).sum()), 'objects': objects,
           'unexplained': unexplained,
           'confident_false_positives': len(confident),
           'confident_false_positives_by_class': {c: sum(u['class'] == c for u in confident)
                                                  for c in det.class_names},
           'confident_car_false_positives_moderate': sum(u['class'] == 'Car' and u['moderate'] for u in confident),
           'pictures': pics}
    return res, dt, info['annos']


def probe(ckpt, out_dir, cfg_file=None, set_list=None, real_root=REAL_ROOT, real_frame=REAL_FRAME):
    """:func:`match_frame` of the checkpoint (None: random weights, for tests) on one real frame, with pictures.
    Returns its JSON-ready dict."""
    from pdmssd.api import Detector
    det = Detector(cfg_file, ckpt=ckpt, device='cpu', set_list=set_list)
    return match_frame(det, real_root, real_frame, out_dir)[0]


def ap_r40_ceiling(n):
    """Highest AP_R40 (percent) a class with ``n`` positives can reach: R40 averages the precision at recall
    positions 1/40 ... 40/40, and ``n`` positives give at most ``n`` of the 41 positions (0 included) a value, so a
    perfect detector scores (n - 1) / 40 below 41 positives."""
    return 100.0 * min(max(int(n) - 1, 0), 40) / 40


AP_KEYS = [   # (label, metric key of pdmssd.datasets.kitti.eval.evaluate; {c}: class)
    ('3D strict', '{c}_3d/moderate_R40'), ('BEV strict', '{c}_bev/moderate_R40'),
    ('3D loose', '{c}_3d/moderate_R40_loose'), ('BEV loose', '{c}_bev/moderate_R40_loose'),
]


def evaluate_split(ckpt, out_dir=None, cfg_file=None, set_list=None, root=REAL_SPLIT, split='val', frames=None,
                   score_thresh=0.3, detector=None):
    """A checkpoint (None: random weights, for tests) on every frame of ``root``'s ``ImageSets/<split>.txt`` (or
    the ids ``frames``): the KITTI metric over the split (moderate AP_R40, 3D and BEV, strict and loose IoU
    sets: Car 0.7 / 0.5, Pedestrian and Cyclist 0.5 / 0.25), the AP ceiling of each class, and
    :func:`match_frame` per frame (pictures into ``out_dir`` when given). ``detector``: an ``api.Detector`` to
    use instead of building one. Returns a JSON-ready dict."""
    import warnings
    from pdmssd.api import Detector
    from pdmssd.datasets.kitti.eval import KittiEvalWarning, evaluate
    from pdmssd.datasets.kitti.kitti_readers import read_split
    det = detector or Detector(cfg_file, ckpt=ckpt, device='cpu', set_list=set_list)
    ids = list(frames) if frames is not None else read_split(os.path.join(root, 'ImageSets', f'{split}.txt'))
    per, dts, gts = [], [], []
    for f in ids:
        r, dt, gt = match_frame(det, root, f, out_dir, score_thresh)
        per.append(r)
        dts.append(dt)
        gts.append(gt)
    classes = [c for c in det.class_names if c in ('Car', 'Pedestrian', 'Cyclist')]
    with warnings.catch_warnings():          # classes without positives: reported as n = 0 below
        warnings.simplefilter('ignore', KittiEvalWarning)
        res = evaluate(gts, dts, classes=classes, frame_ids=ids)
    ap = {c: {'moderate_positives': int(res.num_gt[c]['moderate']),
              'ap_ceiling': ap_r40_ceiling(res.num_gt[c]['moderate']),
              **{label: res.metrics[key.format(c=c)] for label, key in AP_KEYS}} for c in classes}
    return {'root': os.path.relpath(os.path.abspath(root), REPO), 'frames': ids, 'score_thresh': score_thresh,
            'ap': ap, 'per_frame': per,
            'confident_false_positives': {r['frame']: r['confident_false_positives'] for r in per},
            'confident_false_positives_by_class': {r['frame']: r['confident_false_positives_by_class'] for r in per},
            'confident_car_false_positives_moderate': {r['frame']: r['confident_car_false_positives_moderate']
                                                       for r in per}}


def box_error_row(result, pair_iou=PAIR_BEV, tight=TIGHT):
    """Car box errors of an :func:`evaluate_split` result: every labelled Car paired with its predicted Car of
    highest BEV IoU, pairs with BEV IoU >= ``pair_iou``; medians over the pairs of the bottom offset (predicted
    bottom minus labelled, cm), the length / width / height errors (predicted minus labelled, cm) and the absolute
    heading error (degrees, modulo 180: the IoU cannot tell a box from its flip); ``length_slope``, the
    least-squares slope of the predicted on the labelled length (1: the boxes follow the cars' lengths, 0: one
    length for every car, which a median error near 0 can hide; None below 3 pairs or without spread) and
    ``length_slope_side`` over the ``side_pairs`` pairs whose car shows its side to the sensor (which alone shows
    the length) within ``SIDE_RANGE``;
    ``near_end_cm`` / ``far_end_cm``: over the ``end_pairs`` pairs within ``END_RANGE`` whose sensor lies beyond one
    end of the labelled box, medians of how far the predicted box reaches beyond the label's end nearer the sensor
    and beyond its far end (cm, along the label's length axis, positive outward; None without such pairs);
    ``tight_bev`` pairs at BEV IoU >= ``tight`` and ``loose_3d`` of them below ``tight`` in 3D; confident false
    positives per frame, of all classes, per class (``fp_per_frame_by_class``) and the Cars among them whose image
    box the moderate metric counts (``car_fp_moderate_per_frame``)."""
    from pdmssd.utils.box_utils import limit_period
    pairs = [o['pair'] for r in result['per_frame'] for o in r['objects']
             if o['name'] == 'Car' and o['pair'] is not None and o['pair']['iou_bev'] >= pair_iou]
    cars = sum(o['name'] == 'Car' for r in result['per_frame'] for o in r['objects'])
    fp = list(result['confident_false_positives'].values())
    row = {'cars': int(cars), 'pairs': len(pairs), 'fp_per_frame': float(np.mean(fp)) if fp else 0.0}
    by_class = list(result.get('confident_false_positives_by_class', {}).values())
    if by_class:
        row['fp_per_frame_by_class'] = {c: float(np.mean([f.get(c, 0) for f in by_class]))
                                        for c in ('Car', 'Pedestrian', 'Cyclist')}
    car_mod = list(result.get('confident_car_false_positives_moderate', {}).values())
    if car_mod:
        row['car_fp_moderate_per_frame'] = float(np.mean(car_mod))
    if not pairs:
        return row
    g = np.array([p['gt_box'] for p in pairs])
    d = np.array([p['pred_box'] for p in pairs])
    bottom = (d[:, 2] - d[:, 5] / 2) - (g[:, 2] - g[:, 5] / 2)
    head = np.abs(limit_period(d[:, 6] - g[:, 6], 0.5, np.pi))
    # the sensor (the origin) more than SIDE_MARGIN outside a side plane of the labelled box, within SIDE_RANGE:
    # the car shows a side, whose extent gives its length (a car seen end-on shows none)
    lateral = np.abs(g[:, 0] * np.sin(g[:, 6]) - g[:, 1] * np.cos(g[:, 6])) - g[:, 4] / 2
    side = (lateral > SIDE_MARGIN) & (np.hypot(g[:, 0], g[:, 1]) < SIDE_RANGE)
    # the ends along the label's length axis u: the sensor's coordinate on it (from the box centre) beyond half the
    # length puts one end nearer the sensor. A detector that sees only that end must guess where the far one is,
    # so the two tell a misplaced visible end from a guessed length. The prediction's ends are the midpoints of its
    # two faces that face along u (its end faces, or its sides if it is turned by more than 45 degrees), so that a
    # heading error does not count as length the way its corners would.
    u = np.stack([np.cos(g[:, 6]), np.sin(g[:, 6])], axis=1)
    sensor = -np.sum(g[:, :2] * u, axis=1)
    toward = np.sum((d[:, :2] - g[:, :2]) * u, axis=1) * np.sign(sensor)   # prediction's shift toward the sensor
    cos, sin = np.abs(np.cos(d[:, 6] - g[:, 6])), np.abs(np.sin(d[:, 6] - g[:, 6]))
    reach = np.where(cos >= sin, cos * d[:, 3], sin * d[:, 4]) / 2
    ends = (np.abs(sensor) > g[:, 3] / 2) & (np.hypot(g[:, 0], g[:, 1]) < END_RANGE)
    near, far = (reach + toward - g[:, 3] / 2)[ends], (reach - toward - g[:, 3] / 2)[ends]
    tight_bev = np.array([p['iou_bev'] >= tight for p in pairs])
    loose = np.array([p['iou3d'] < tight for p in pairs])
    row.update({'bottom_cm': float(np.median(bottom) * 100), 'dl_cm': float(np.median(d[:, 3] - g[:, 3]) * 100),
                'dw_cm': float(np.median(d[:, 4] - g[:, 4]) * 100), 'dh_cm': float(np.median(d[:, 5] - g[:, 5]) * 100),
                'heading_deg': float(np.degrees(np.median(head))), 'tight_bev': int(tight_bev.sum()),
                'loose_3d': int((tight_bev & loose).sum()),
                'length_slope': length_slope(g, d),
                'length_slope_side': length_slope(g[side], d[side]), 'side_pairs': int(side.sum()),
                'near_end_cm': float(np.median(near) * 100) if ends.any() else None,
                'far_end_cm': float(np.median(far) * 100) if ends.any() else None, 'end_pairs': int(ends.sum())})
    return row


def length_slope(g, d):
    """Least-squares slope of the predicted on the labelled length of (K, 7) box pairs; None below 3 pairs or
    without spread."""
    return float(np.polyfit(g[:, 3], d[:, 3], 1)[0]) if len(g) >= 3 and np.ptp(g[:, 3]) > 0 else None


def zoo_report(zoo_dir=ZOO_DIR, root=REAL_SPLIT, log=print, synthetic_root=None):
    """Every zoo model (``ZOO_MODELS``) of ``zoo_dir``: :func:`report_rows`."""
    return report_rows([(model, os.path.join(zoo_dir, f'{name}.yaml'), os.path.join(zoo_dir, f'{name}.pth'))
                        for model, name in ZOO_MODELS], root, log, synthetic_root)


def report_rows(models, root=REAL_SPLIT, log=print, synthetic_root=None):
    """Each ``(label, cfg or None, ckpt)`` of ``models`` on the real split less ``CALIBRATION_FRAMES``: ``[{model,
    file, frames, ap (Car moderate AP_R40: 3D / BEV at 0.7 and 0.5, positives, ceiling), errors
    (:func:`box_error_row`)}]``; with ``synthetic_root`` (a KITTI-layout synthetic val split) also
    ``synthetic_errors`` and ``synthetic_ap``, the same there, and its ``generator_version``."""
    from pdmssd.api import Detector
    from pdmssd.datasets.kitti.kitti_readers import read_split
    from pdmssd.datasets.synthetic.generate import dataset_generator_version
    ids = [f for f in read_split(os.path.join(root, 'ImageSets', 'val.txt')) if f not in CALIBRATION_FRAMES]
    version = dataset_generator_version(synthetic_root) if synthetic_root is not None else None
    rows = []
    for model, cfg, ckpt in models:
        det = Detector(cfg, ckpt=ckpt, device='cpu')
        res = evaluate_split(None, root=root, frames=ids, detector=det)
        rows.append({'model': model, 'file': os.path.splitext(os.path.basename(ckpt))[0], 'frames': ids,
                     'ap': res['ap']['Car'], 'errors': box_error_row(res)})
        if synthetic_root is not None:
            synth = evaluate_split(None, root=synthetic_root, detector=det)
            rows[-1].update(synthetic_errors=box_error_row(synth), synthetic_ap=synth['ap']['Car'],
                            synthetic_frames=len(synth['frames']), generator_version=version)
        log(f"{model}: Car 3D @0.7 {res['ap']['Car']['3D strict']:.1f}, BEV @0.5 {res['ap']['Car']['BEV loose']:.1f}")
    return rows


def synthetic_split(out, frames=SYNTH_FRAMES, seed=SYNTH_SEED):
    """``frames`` fresh synthetic val frames (the generator of this tree, data seed ``seed``) under ``out``, with
    their infos: scenes the zoo never trained on (it trained on data seed 0). Returns ``out``."""
    from pdmssd.datasets.synthetic.generate import generate_dataset
    generate_dataset(out, 0, frames, seed=seed, workers=1, log=lambda *a: None)
    return out


def zoo_lines(rows, title):
    """Markdown lines of :func:`zoo_report`'s rows under the heading line ``title``."""
    a0 = rows[0]['ap']
    L = [title, '', f"{len(rows[0]['frames'])} frames of `tests/data/kitti_real` ({', '.join(rows[0]['frames'])}; "
         f"the calibration frames {', '.join(CALIBRATION_FRAMES)} left out), camera field of view, Car moderate "
         f"AP_R40 in %: {a0['moderate_positives']} moderate Cars, ceiling (n − 1)/40 = {a0['ap_ceiling']:.1f}.", '',
         '| model | Car 3D @0.7 | Car BEV @0.7 | Car 3D @0.5 | Car BEV @0.5 |', '|---|---|---|---|---|']
    for r in rows:
        a = r['ap']
        L.append(f"| {r['model']} | {a['3D strict']:.1f} | {a['BEV strict']:.1f} | {a['3D loose']:.1f} | "
                 f"{a['BEV loose']:.1f} |")
    L += ['', f'Box errors: every labelled Car paired with the predicted Car of highest BEV IoU, pairs at BEV IoU ≥ '
              f'{PAIR_BEV:g}; medians over the pairs (predicted minus labelled); "BEV-tight, 3D-loose": pairs at BEV '
              f'IoU ≥ {TIGHT:g} that stay below {TIGHT:g} in 3D; confident false positives: detections with score '
              f'≥ 0.3 that overlap no labelled object (BEV IoU < 0.1), per frame, of every class and per class, and '
              f'the Cars among them whose image box is tall enough (≥ 25 px) for the moderate Car AP to count them '
              f'(lower ones, far away, it ignores); length slope: the least-squares '
              f'slope of the predicted on the labelled length over the pairs (1: the boxes follow the cars\' '
              f'lengths; 0: one length for all), over all pairs and over the pairs whose car shows a side to the '
              f'sensor (the sensor more than {SIDE_MARGIN:g} m outside its side plane), which alone shows the '
              f'length; near / far end: over the pairs within {END_RANGE:g} m whose sensor lies beyond one end of '
              f'the labelled box, how far the predicted box reaches beyond the label\'s end nearer the sensor and '
              f'beyond its far end (cm, along the car\'s length, positive outward; a detector that sees one end only '
              f'must guess the other).', '',
          *error_table(rows, 'errors')]
    if 'synthetic_errors' in rows[0]:
        L += ['', f'The same box errors on {rows[0]["synthetic_frames"]} synthetic val frames of this tree\'s '
                  f'generator (version '
                  f'{rows[0]["generator_version"]}, data seed {SYNTH_SEED}, on which no zoo trained): how the boxes '
                  'fit scans like those the zoo of that version trained on.', '',
              *error_table(rows, 'synthetic_errors')]
    return L


def error_table(rows, key):
    """The box-error table lines of ``rows[i][key]`` (:func:`box_error_row` results)."""
    def fmt(v):
        return '–' if v is None else f'{round(v, 2) + 0.0:.2f}'   # + 0.0: no -0.00
    L = ['| model | pairs / Cars | bottom (cm) | length (cm) | length slope | length slope, side in view '
         f'(< {SIDE_RANGE:g} m) | near / far end (cm) | width (cm) | height (cm) | heading (deg) | BEV-tight, '
         '3D-loose | confident FPs per frame: all (Car / Ped. / Cyc.) | confident Car FPs the moderate metric counts, '
         'per frame |', '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        e = r[key]
        fp = f"{e['fp_per_frame']:.1f}"
        if 'fp_per_frame_by_class' in e:
            fp += ' (' + ' / '.join(f'{v:.1f}' for v in e['fp_per_frame_by_class'].values()) + ')'
        fp += ' | ' + ('–' if 'car_fp_moderate_per_frame' not in e else f"{e['car_fp_moderate_per_frame']:.1f}")
        if not e['pairs']:
            L.append(f"| {r['model']} | 0 / {e['cars']} |" + ' – |' * 9 + f" {fp} |")
            continue
        side = '–' if 'side_pairs' not in e else f"{fmt(e['length_slope_side'])} ({e['side_pairs']} pairs)"
        end = ('–' if e.get('near_end_cm') is None else
               f"{e['near_end_cm']:+.1f} / {e['far_end_cm']:+.1f} ({e['end_pairs']} pairs)")
        L.append(f"| {r['model']} | {e['pairs']} / {e['cars']} | {e['bottom_cm']:+.1f} | {e['dl_cm']:+.1f} | "
                 f"{fmt(e.get('length_slope'))} | {side} | {end} | {e['dw_cm']:+.1f} | {e['dh_cm']:+.1f} | "
                 f"{e['heading_deg']:.1f} | {e['loose_3d']} of {e['tight_bev']} | {fp} |")
    return L


def split_lines(result):
    """Plain-text summary of :func:`evaluate_split`: AP per class with its ceiling, worst matches, FPs."""
    L = [f"{len(result['frames'])} frames of {result['root']}: moderate AP_R40 (percent), IoU strict: Car 0.7, "
         f"Pedestrian and Cyclist 0.5; loose: Car 0.5, Pedestrian and Cyclist 0.25"]
    for c, a in result['ap'].items():
        vals = ', '.join(f'{label} {a[label]:.2f}' for label, _ in AP_KEYS)
        L.append(f"  {c}: {vals}; {a['moderate_positives']} moderate positives, ceiling "
                 f"(n-1)/40 = {a['ap_ceiling']:.1f}")
    L.append('per labelled object (frame, class, distance, points): best 3D / BEV IoU, its score')
    for r in result['per_frame']:
        for o in r['objects']:
            score = '-' if o['score'] is None else f"{o['score']:.2f}"
            L.append(f"  {r['frame']} {o['name']:<10} {o['distance']:5.1f} m {o['points']:5d} pts: "
                     f"{o['best_iou3d']:.2f} / {o['best_iou_bev']:.2f}, {score}")
    fp = result['confident_false_positives']
    L.append(f"confident false positives (score >= {result['score_thresh']:g}, BEV IoU < 0.1 with every object) "
             f"per frame: " + ', '.join(f'{k} {v}' for k, v in fp.items()) + f'; total {sum(fp.values())}')
    return L


def zoo_main(args):
    """``--zoo``: the report of one zoo into the doc's section ``--section`` (markers ``<!-- sim-to-real: NAME
    -->`` ... ``<!-- end of sim-to-real: NAME -->``, written by this script only) and ``<out>/zoo_NAME.json``."""
    from doc_tables import write_between_markers
    import tempfile
    args.section = args.section or 'after'
    with tempfile.TemporaryDirectory() as tmp:
        rows = zoo_report(args.zoo_dir, synthetic_root=synthetic_split(tmp, frames=args.synthetic_frames))
    lines = zoo_lines(rows, f'{args.title} (`{os.path.relpath(os.path.abspath(args.zoo_dir), REPO)}`, written by '
                            f'`python benchmarks/sim_to_real.py --zoo --section {args.section}`)')
    write_between_markers(args.doc, f'<!-- sim-to-real: {args.section} -->',
                          f'<!-- end of sim-to-real: {args.section} -->', lines)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f'zoo_{args.section}.json'), 'w') as f:
        json.dump(rows, f, indent=1)
    print('\n'.join(lines))
    return rows


def compare_main(args):
    """``--compare LABEL=CKPT ...``: the zoo report's tables for the given checkpoints side by side, on the same
    real frames and the same ``--synthetic-frames`` fresh synthetic val frames (data seed ``SYNTH_SEED``), with the
    Car AP there; printed, saved as ``<out>/compare.json`` and, with ``--section``, written into that section of
    ``--doc``."""
    import tempfile
    models = []
    for item in args.compare:
        label, sep, ckpt = item.rpartition('=')
        if not sep or not label or not os.path.isfile(ckpt):
            raise SystemExit(f'--compare: {item!r} is not LABEL=CHECKPOINT of an existing file')
        models.append((label, args.cfg, ckpt))
    with tempfile.TemporaryDirectory() as tmp:
        rows = report_rows(models, synthetic_root=synthetic_split(tmp, frames=args.synthetic_frames))
    lines = zoo_lines(rows, f'{args.title}, written by `python benchmarks/sim_to_real.py --compare`') + [
        '', f"Car moderate AP_R40 on the {rows[0]['synthetic_frames']} synthetic frames:", '',
        '| model | Car 3D @0.7 | Car BEV @0.7 | Car 3D @0.5 | Car BEV @0.5 |', '|---|---|---|---|---|']
    for r in rows:
        a = r['synthetic_ap']
        lines.append(f"| {r['model']} | {a['3D strict']:.1f} | {a['BEV strict']:.1f} | {a['3D loose']:.1f} | "
                     f"{a['BEV loose']:.1f} |")
    if args.section:
        from doc_tables import write_between_markers
        write_between_markers(args.doc, f'<!-- sim-to-real: {args.section} -->',
                              f'<!-- end of sim-to-real: {args.section} -->', lines)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, 'compare.json'), 'w') as f:
        json.dump(rows, f, indent=1)
    print('\n'.join(lines))
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--zoo', action='store_true', help='report every zoo model (--zoo-dir) on the real split less '
                                                      'the calibration frames, into --doc section --section')
    p.add_argument('--zoo-dir', default=ZOO_DIR, help='folder with the zoo .pth / .yaml pairs (default model_zoo)')
    p.add_argument('--section', default=None, help='the doc section that --zoo writes (default after; before, v4) '
                                                   'or, given, --compare writes')
    p.add_argument('--title', default='The zoo', help='heading line of the --zoo / --compare section')
    p.add_argument('--doc', default=DOC, help='markdown file with the section markers (default docs/sim_to_real.md)')
    p.add_argument('--compare', nargs='+', default=None, metavar='LABEL=CKPT',
                   help='the zoo tables for these checkpoints side by side (same frames); into --doc with --section')
    p.add_argument('--synthetic-frames', type=int, default=SYNTH_FRAMES,
                   help=f'fresh synthetic val frames (data seed {SYNTH_SEED}) of --zoo / --compare')
    p.add_argument('--ckpt', default=None, help='checkpoint of a synthetic-trained model')
    p.add_argument('--cfg', default=None, help='model config (default: the one stored in the checkpoint)')
    p.add_argument('--split', default=REAL_SPLIT, help='KITTI-format folder with ImageSets/val.txt (default: the '
                                                       'real validation split)')
    p.add_argument('--frames', nargs='+', default=None, help='only these frame ids')
    p.add_argument('--data', default=None, help='synthetic KITTI-format folder to compare the scenes with')
    p.add_argument('--scene-frames', type=int, default=50, help='synthetic val frames in the comparison')
    p.add_argument('--no-pictures', action='store_true', help='no pictures')
    p.add_argument('--out', default=os.path.join(REPO, 'output', 'sim_to_real'), help='pictures and JSON')
    args = p.parse_args(argv)
    if args.zoo:
        return zoo_main(args)
    if args.compare:
        return compare_main(args)
    if args.ckpt is None:
        p.error('--ckpt is required (or --zoo, --compare)')
    out = {'split': evaluate_split(args.ckpt, None if args.no_pictures else args.out, args.cfg, root=args.split,
                                   frames=args.frames)}
    if args.data:
        out['scenes'] = compare_scenes(args.data, frames=args.scene_frames)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, 'sim_to_real.json'), 'w') as f:
        json.dump(out, f, indent=1)
    print('\n'.join(split_lines(out['split'])))
    return out


if __name__ == '__main__':
    main()
