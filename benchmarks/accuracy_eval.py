"""Evaluation side of the accuracy benchmark (``benchmarks/accuracy.py``): KITTI metric of a checkpoint with the
points / distance breakdowns and the neck diagnostic, the evaluations of a finished run (cached as JSON), the
metric's ceiling, the sim-to-real probe and the model cost (Table 8)."""
import copy
import math
import os
import time
import warnings

import numpy as np

from accuracy_plan import (DISTANCE_CUTS, HEADLINE, MAIN, NMS_KEY, NMS_VALUES, POINT_CUTS, REACH_RADIUS, cfg_get,
                           checkpoints, clean_metrics, quiet, read_json, recipe_sets, spec_cfg, train_record,
                           write_json)
from metric_ceiling import gt_as_detections

# ------------------------------------------------------------------------------------------------ evaluation
def val_dataset(ctx, cfg, frames=None):
    """The synthetic val split (its first ``frames`` frames), built once per size."""
    key = ('val', frames)
    if key not in ctx.cache:
        import logging
        from pdmssd.train.runs import build_dataset
        ds = build_dataset(cfg, False, logging.getLogger('pdmssd.accuracy'), ctx.data_dir)
        if frames is not None and frames < len(ds.infos):
            ds.infos = ds.infos[:frames]
        ctx.cache[key] = ds
    return ctx.cache[key]


def load_model(cfg, dataset, ckpt_path):
    """Model of ``cfg`` with the weights of a training checkpoint, in eval mode (not fused)."""
    from pdmssd.train import checkpoint as ckpt_utils
    from pdmssd.train.runs import build_model
    model = build_model(cfg, dataset)
    ckpt = ckpt_utils.load_checkpoint_file(ckpt_path)
    ckpt_utils.load_model_state(model, ckpt_utils.model_state_of(ckpt), strict_shapes=True)
    return model.eval(), int(ckpt.get('it', -1))


class CentreReach:
    """Forward hook on the detection head: for every GT box, whether its centre cell lies in the dilated BEV map
    (``pdm_bev_mask``), and whether a unique top-K pseudo centre / a vote lies within ``radius`` (BEV distance).

    For PDM-SSD(A), whose inference skips the neck, the hook runs the neck to get the map (pseudo centres exist only
    in joint mode). ``frames[frame_id]`` = dict of (M,) bool arrays (None where not applicable), in GT row order.
    """

    def __init__(self, model, radius=REACH_RADIUS):
        self.model, self.radius, self.frames = model, radius, {}

    def __call__(self, module, args, output):
        bd = args[0]
        neck = getattr(self.model, 'neck', None)
        if neck is not None and 'pdm_bev_mask' not in bd:
            neck(bd)
        for b in range(int(bd['batch_size'])):
            gt = bd['gt_boxes'][b]
            gt = gt[gt[:, 7] > 0]
            xy = gt[:, :2]
            rec = {'vote': self._near(xy, bd['vote_xyz'][b]), 'covered': None, 'pseudo': None}
            if neck is not None:
                ix, iy, inside = neck.grid.cell_of(xy)
                rec['covered'] = (bd['pdm_bev_mask'][b][iy.long(), ix.long()] & inside).cpu().numpy()
            if 'pdm_pseudo_centers' in bd:
                keep = bd['pdm_pseudo_unique'][b]
                rec['pseudo'] = self._near(xy, bd['pdm_pseudo_centers'][b][keep])
            self.frames[str(bd['frame_id'][b])] = rec

    def _near(self, xy, centres):
        if len(xy) == 0:
            return np.zeros(0, bool)
        if len(centres) == 0:
            return np.zeros(len(xy), bool)
        import torch
        d = torch.cdist(xy.double(), centres[:, :2].double())
        return (d.min(dim=1).values <= self.radius).cpu().numpy()


def reach_table(dataset, frames, class_names):
    """Per points-in-box bin: GT count and the fractions covered / reached by a pseudo centre / by a vote.
    GT: the three classes, KITTI difficulty easy to hard (level >= 0)."""
    from pdmssd.datasets.kitti.eval.breakdown import points_bins
    pts, cols = [], {'covered': [], 'pseudo': [], 'vote': []}
    for info in dataset.infos:
        fid = str(info['point_cloud']['lidar_idx'])
        a = info['annos']
        names = np.asarray(a['name']).astype(str)
        sel = np.isin(names, class_names)
        rec = frames.get(fid)
        if rec is None or len(rec['vote']) != int(sel.sum()):
            continue          # frame not seen, or GT rows that do not line up with the infos: left out
        use = np.asarray(a['difficulty'])[sel] >= 0
        pts.append(np.asarray(a['num_points_in_gt'])[sel][use])
        for k in cols:
            cols[k].append(None if rec[k] is None else np.asarray(rec[k])[use])
    pts = np.concatenate(pts) if pts else np.zeros(0)
    rows = []
    for label, lo, hi in points_bins(POINT_CUTS):
        m = (pts > lo) & (pts <= hi)
        row = {'bin': label, 'num_gt': int(m.sum())}
        for k, parts in cols.items():
            row[k] = None if not parts or any(p is None for p in parts) or not m.any() else \
                float(np.concatenate(parts)[m].mean())
        rows.append(row)
    return rows


def add_points_in_det(dataset, det_annos):
    """``num_points_in_det`` per detection (FOV points in the box hull, the ``num_points_in_gt`` rule), so that the
    points breakdown puts each false positive in its own bin."""
    from pdmssd.utils import box_utils
    for info, d in zip(dataset.infos, det_annos):
        boxes = np.asarray(d.get('boxes_lidar', np.zeros((0, 7))), np.float64).reshape(-1, 7)
        if len(boxes) == 0:
            d['num_points_in_det'] = np.zeros(0, np.int64)
            continue
        idx = str(info['point_cloud']['lidar_idx'])
        pts = dataset.get_lidar(idx)[:, :3].astype(np.float64)
        calib = dataset.get_calib(idx)
        pts = pts[calib.fov_flag(pts, np.asarray(info['image']['image_shape']))]
        d['num_points_in_det'] = box_utils.points_in_boxes_hull_count(pts, boxes).astype(np.int64)


BOX_GROUPS = (('centre', (0, 1)), ('z', (2,)), ('size', (3, 4, 5)), ('heading', (6,)))


def match_iou(class_name, iou_set):
    """The metric's 3D IoU threshold of a class ('strict' or 'loose')."""
    from pdmssd.datasets.kitti.eval import CLASS_NAMES, MIN_OVERLAPS
    return float(MIN_OVERLAPS[0 if iou_set == 'strict' else 1, 2, CLASS_NAMES.index(class_name)])


def box_errors(frames, class_names):
    """What separates the detections from the strict IoU, per class.

    ``frames``: per frame ``(gt_names (M,), gt_boxes (M, 7), gt_level (M,), det_names (N,), det_boxes (N, 7))``,
    LiDAR boxes; GT with level < 0 (no KITTI difficulty) are left out. Each GT box is paired with the detection of
    its class of highest 3D IoU, whatever the score; *matched* = IoU >= the loose threshold. Over the matched pairs:
    ``strict`` the fraction at the strict threshold; ``err_<k>`` the median absolute error of the centre (BEV
    distance), z, l, w, h in metres and the heading in degrees, modulo 180 (the IoU cannot tell a box from its
    flip); ``oracle_<group>`` the fraction at the strict threshold once that group (centre xy, z, size, heading)
    is copied from the GT and the rest kept as predicted. Returns {class: dict}, fractions in [0, 1].
    """
    import torch
    from pdmssd.ops.iou3d_nms import boxes_iou3d
    from pdmssd.utils.box_utils import limit_period

    def iou_pairs(a, b):                       # (K,) IoU of a[k] with b[k]; K is the matches of one frame
        return boxes_iou3d(torch.from_numpy(a), torch.from_numpy(b)).diagonal().numpy()

    out = {}
    for c in class_names:
        strict = match_iou(c, 'strict')
        num_gt, gts, dets, ious = 0, [], [], []
        oracle = {name: [] for name, _ in BOX_GROUPS}
        for gn, gb, lv, dn, db in frames:
            g = np.asarray(gb, np.float32).reshape(-1, 7)[(np.asarray(gn) == c) & (np.asarray(lv) >= 0)]
            d = np.asarray(db, np.float32).reshape(-1, 7)[np.asarray(dn) == c]
            num_gt += len(g)
            if len(g) == 0 or len(d) == 0:
                continue
            iou = boxes_iou3d(torch.from_numpy(g), torch.from_numpy(d)).numpy()
            m = iou.max(1) >= match_iou(c, 'loose')
            if not m.any():
                continue
            g, d, iou = g[m], d[iou.argmax(1)[m]], iou.max(1)[m]
            gts.append(g)
            dets.append(d)
            ious.append(iou)
            for name, cols in BOX_GROUPS:
                fixed = d.copy()
                fixed[:, cols] = g[:, cols]
                oracle[name].append(iou_pairs(g, fixed) >= strict)
        row = {'num_gt': num_gt, 'matched': int(sum(len(x) for x in gts))}
        if row['matched']:
            g, d, iou = np.concatenate(gts), np.concatenate(dets), np.concatenate(ious)
            e = np.abs(d - g).astype(np.float64)
            head = np.abs(limit_period(d[:, 6].astype(np.float64) - g[:, 6], 0.5, np.pi))
            row['strict'] = float((iou >= strict).mean())
            row.update({f'err_{k}': float(np.median(v)) for k, v in (
                ('centre', np.hypot(e[:, 0], e[:, 1])), ('z', e[:, 2]), ('l', e[:, 3]), ('w', e[:, 4]),
                ('h', e[:, 5]), ('heading', np.degrees(head)))})
            row.update({f'oracle_{name}': float(np.concatenate(v).mean()) for name, v in oracle.items()})
        out[c] = row
    return out


def box_error_frames(dataset, annos):
    """``box_errors`` input from the val infos and the eval loop's detections."""
    from pdmssd.datasets.kitti.kitti_infos import annos_to_lidar_boxes
    frames = []
    for info, det in zip(dataset.infos, annos):
        a = info['annos']
        keep = np.asarray(a['name']).astype(str) != 'DontCare'
        calib = dataset.get_calib(str(info['point_cloud']['lidar_idx']))
        frames.append((np.asarray(a['name']).astype(str)[keep], annos_to_lidar_boxes(a, calib),
                       np.asarray(a['difficulty'])[keep], np.asarray(det['name']).astype(str),
                       np.asarray(det.get('boxes_lidar', np.zeros((0, 7))), np.float32).reshape(-1, 7)))
    return frames


def evaluate(ctx, spec, ckpt_path, frames=None, extra_sets=(), breakdown=False, errors=False):
    """KITTI metric of one checkpoint on the val split (or its first ``frames`` frames), through the package's
    eval loop on the fused inference model. With ``breakdown``: AP/recall by points in box and by distance, and
    the centre-reach diagnostic; with ``errors``: the box errors of the matched detections (``box_errors``).
    Returns a JSON-ready dict."""
    import torch
    from pdmssd.datasets.kitti.eval.breakdown import BreakdownConfig
    from pdmssd.models import load_data_to_device
    from pdmssd.models.model_utils.fuse import fuse_for_inference
    from pdmssd.datasets.dataloader import build_loader
    from pdmssd.train.eval_loop import eval_one_epoch
    cfg = spec_cfg(spec, extra_sets)
    dataset = val_dataset(ctx, cfg, frames)
    model, it = load_model(cfg, dataset, ckpt_path)
    model = fuse_for_inference(model)
    hook = CentreReach(model)
    handle = model.point_head.register_forward_hook(hook) if breakdown else None
    loader = build_loader(dataset, ctx.batch, shuffle=False, seed=0, workers=0)[0]
    t0 = time.time()
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        _, res, annos = eval_one_epoch(model, loader, dataset, cfg.CLASS_NAMES, load_data_to_device,
                                       torch.device('cpu'))
        if handle is not None:
            handle.remove()
        out = {'it': it, 'frames': len(dataset), 'metrics': clean_metrics(res),
               'boxes_per_frame': sum(len(a['name']) for a in annos) / max(1, len(annos))}
        if breakdown:
            add_points_in_det(dataset, annos)
            bcfg = BreakdownConfig(distance_cuts=DISTANCE_CUTS, points_cuts=POINT_CUTS, points=True)
            out['breakdown'] = clean_metrics(dataset.evaluation(annos, cfg.CLASS_NAMES, breakdown=bcfg)[1])
            out['reach'] = reach_table(dataset, hook.frames, cfg.CLASS_NAMES)
            n = ctx.scale.curve_val_frames
            if n < len(dataset):
                out['curve_metrics'] = clean_metrics(subset_metrics(dataset, annos, n, cfg.CLASS_NAMES))
        if errors:
            out['box_errors'] = box_errors(box_error_frames(dataset, annos), list(cfg.CLASS_NAMES))
    out['seconds'] = time.time() - t0
    return out


def subset_metrics(dataset, annos, n, class_names):
    """The metric on the first ``n`` frames from detections already made (no forward pass)."""
    sub = copy.copy(dataset)
    sub.infos = dataset.infos[:n]
    return sub.evaluation(annos[:n], class_names)[1]


def cached(path, compute):
    """The JSON at ``path``, computed and written first if missing."""
    val = read_json(path)
    if val is None:
        val = compute()
        write_json(path, val)
    return val


def other_nms(cfg):
    return [v for v in NMS_VALUES if not math.isclose(v, float(cfg_get(cfg, NMS_KEY)))]


def evaluate_run(ctx, spec, seed):
    """Every evaluation of a finished run, cached: final (with breakdowns); for the main runs also the
    learning-curve checkpoints, the other NMS threshold and the box errors of the final checkpoint. Returns False
    when the budget ran out first."""
    rdir = ctx.result_dir(spec, seed)
    ckpts = checkpoints(ctx, spec, seed)
    final = ckpts.get(ctx.total_steps) or (ckpts[max(ckpts)] if ckpts else None)
    if final is None:
        return True
    todo = [('final.json', lambda: evaluate(ctx, spec, final, breakdown=True))]
    if spec.group == 'main':
        todo.append(('box_errors.json', lambda: evaluate(ctx, spec, final, errors=True)))
        todo.append(('real_split.json', lambda: evaluate_real_split(ctx, spec, final)))
        for thr in other_nms(spec_cfg(spec)):
            todo.append((f'nms_{thr:g}.json', lambda thr=thr: evaluate(ctx, spec, final,
                                                                       extra_sets=(NMS_KEY, str(thr)))))
        for it, path in sorted(ckpts.items()):
            if it != ctx.total_steps and it in ctx.curve_steps(spec):   # not the checkpoints of budget stops
                todo.append((f'curve_{it}.json', lambda path=path: evaluate(ctx, spec, path,
                                                                            frames=ctx.scale.curve_val_frames)))
    for name, compute in todo:
        if os.path.isfile(os.path.join(rdir, name)):
            continue
        if ctx.minutes_left() <= 0:
            return False
        val = cached(os.path.join(rdir, name), compute)
        print(f'    {ctx.run_id(spec, seed)}: {name[:-5]} evaluated ({val["seconds"]:.0f} s): '
              f'{HEADLINE} {val["metrics"].get(HEADLINE) or 0.0:.1f}', flush=True)
    return True


def ceiling(ctx):
    """KITTI metric of the val GT boxes as detections: what a perfect detector gets here."""
    def compute():
        cfg = spec_cfg(MAIN[0])
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            return {'metrics': clean_metrics(gt_as_detections(val_dataset(ctx, cfg), list(cfg.CLASS_NAMES)))}
    return cached(os.path.join(ctx.work, 'results', 'ceiling.json'), compute)


# ------------------------------------------------------------------------------------------------ sim-to-real
SCENE_FRAMES = 50        # synthetic val frames the real frame's scene statistics are compared with


def best_main_run(ctx):
    """(spec, seed) of the finished main run with the highest headline AP on the synthetic val split, or None."""
    best = None
    for spec in MAIN:
        for seed in ctx.seeds(spec):
            d = read_json(os.path.join(ctx.result_dir(spec, seed), 'final.json'))
            v = None if d is None else d['metrics'].get(HEADLINE)
            if v is not None and (best is None or v > best[0]):
                best = (v, spec, seed)
    return None if best is None else best[1:]


def evaluate_real_split(ctx, spec, ckpt_path):
    """``sim_to_real.evaluate_split`` of a final checkpoint on the real validation split (tests/data/kitti_real):
    the KITTI metric with its AP ceilings, per-object best IoU and score, confident false positives per frame. The
    real frames only measure: nothing is chosen on them."""
    import sim_to_real
    t0 = time.time()
    with quiet(os.path.join(ctx.work, 'results', 'real_split_log.txt')):
        res = sim_to_real.evaluate_split(ckpt_path, cfg_file=spec.cfg_file, set_list=recipe_sets() + list(spec.sets))
    car = res['ap'].get('Car', {})
    return {'seconds': time.time() - t0, 'metrics': {HEADLINE: car.get('3D strict')}, 'real_split': res}


def update_sim_to_real(ctx):
    """``benchmarks/sim_to_real.py`` with the best main run (chosen on synthetic val, never on the real frame):
    its detections on KITTI 000008 with pictures next to the report, and the scene statistics; cached until the
    best run or the report's name changes (or its pictures are gone)."""
    import sim_to_real
    best = best_main_run(ctx)
    if best is None:
        return
    spec, seed = best
    rid, path = ctx.run_id(spec, seed), os.path.join(ctx.work, 'results', 'sim_to_real.json')
    pictures = os.path.splitext(ctx.report)[0] + '_real'
    have = read_json(path)
    if have is not None and have.get('run') == rid and have.get('pictures_dir') == os.path.basename(pictures) \
            and all(os.path.isfile(os.path.join(os.path.dirname(ctx.report), v))
                    for v in have['probe'].get('pictures', {}).values()):
        return
    t0 = time.time()
    with quiet(os.path.join(ctx.work, 'results', 'sim_to_real_log.txt')):
        probe = sim_to_real.probe(checkpoints(ctx, spec, seed)[ctx.total_steps], pictures, cfg_file=spec.cfg_file,
                                  set_list=recipe_sets() + list(spec.sets))
    here = os.path.dirname(ctx.report)
    probe['pictures'] = {k: os.path.relpath(v, here) for k, v in probe['pictures'].items()}   # next to the report
    scenes = sim_to_real.compare_scenes(ctx.data_dir, frames=SCENE_FRAMES)
    write_json(path, {'run': rid, 'label': spec.label, 'probe': probe, 'scenes': scenes,
                      'pictures_dir': os.path.basename(pictures)})
    print(f'  sim-to-real probe with {rid} in {time.time() - t0:.0f} s', flush=True)


# ------------------------------------------------------------------------------------------------ cost (Table 8)
def inference_params(model):
    """Parameters used at inference (PDM-SSD(A) leaves its neck out)."""
    total = sum(p.numel() for p in model.parameters())
    neck = getattr(model, 'neck', None)
    if neck is not None and getattr(model, 'pdm_mode', 'joint') == 'auxiliary':
        total -= sum(p.numel() for p in neck.parameters())
    return total


def measure_cost(ctx, runs):
    """Params, dense FLOPs and CPU batch-1 latency (fused inference path) of trained models, interleaved run by
    run (model_bench's method) on the first val frames."""
    import torch
    import model_bench as mb
    from pdmssd.models import load_data_to_device
    from pdmssd.models.model_utils.fuse import fuse_for_inference
    from pdmssd.datasets.dataloader import build_loader
    fns, info = {}, {}
    for spec, seed in runs:
        cfg = spec_cfg(spec)
        dataset = val_dataset(ctx, cfg)
        model, _ = load_model(cfg, dataset, checkpoints(ctx, spec, seed)[ctx.total_steps])
        fused = fuse_for_inference(model)
        loader = build_loader(dataset, 1, shuffle=False, seed=0, workers=0)[0]
        batches = []
        for i, batch in enumerate(loader):
            if i >= ctx.scale.latency_frames:
                break
            load_data_to_device(batch, torch.device('cpu'))
            batch.pop('gt_boxes', None)
            batches.append(batch)
        rid = ctx.run_id(spec, seed)
        info[rid] = {'params_train': sum(p.numel() for p in model.parameters()),
                     'params_inference': inference_params(model),
                     'gflops': mb.dense_flops(model, batches[0], 'channels_first') / 1e9}
        for i, b in enumerate(batches):
            fns[(rid, i)] = mb.predictor(fused, b, 'rows')
    med = mb.interleaved(fns, ctx.scale.latency_repeats)
    for rid in info:
        info[rid]['latency_ms'] = 1e3 * float(np.mean([v for (r, _), v in med.items() if r == rid]))
    return {'runs': sorted(info), 'threads': torch.get_num_threads(), 'cost': info}


def update_cost(ctx):
    """Table 8 data of the finished main runs, (re-)measured when that set of runs changed."""
    runs = [(s, seed) for s in MAIN for seed in ctx.scale.seeds if train_record(ctx, s, seed)['done']]
    path = os.path.join(ctx.work, 'results', 'cost.json')
    have = read_json(path)
    want = sorted(ctx.run_id(s, seed) for s, seed in runs)
    if runs and (have is None or have['runs'] != want) and ctx.minutes_left() > 0:
        t0 = time.time()
        write_json(path, measure_cost(ctx, runs))
        print(f'  cost (Table 8) measured for {len(runs)} model(s) in {time.time() - t0:.0f} s', flush=True)
