"""Model benchmark: parameters, FLOPs and per-stage median latency of one or more detector configs, side by side.

    python benchmarks/model_bench.py cfgs/kitti_models/ia_ssd.yaml cfgs/kitti_models/pdm_ssd_aux.yaml \
        cfgs/kitti_models/pdm_ssd.yaml [--quick] [--points 16384] [--repeats 10] [--threads 1] [--device cpu]

Input: one deterministic synthetic frame (batch 1) of ``--points`` points (object surfaces on a ground plane, with
intensity), the same frame for every config. Models run in eval mode under ``torch.no_grad``.

Latency: wall time of every stage measured with forward pre/post hooks (``time.perf_counter``; CUDA is synchronised
in the hooks): each backbone layer (SA0.., Vote), every other top-level module (neck, point_head), post-processing,
and "backbone other" (input split and bookkeeping = time in the backbone's encode/vote/aggregate minus its
layers). One warm-up run per config, then ``--repeats`` runs interleaved across the configs (so that load changes on
a shared machine hit all of them alike); medians are reported. ``total`` is the whole ``model(batch_dict)`` call.

FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` over one forward pass counts the dense aten ops (convolutions,
linear layers, matmuls; 1 multiply-add = 2 FLOPs). The point ops outside aten (FPS, ball query, grouping) are not
in that count; they are estimated separately as ``ops_est``: D-FPS ~ 9 * N * npoint (3 sub, 3 mul, 2 add, 1 min per
point and step), ball query ~ 8 * N * M per radius (distance + compare), both counted from the layer shapes seen at
run time.
"""
import argparse
import copy
import os
import statistics
import sys
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from pdmssd.config import load_config  # noqa: E402
import pdmssd.models as M  # noqa: E402


def synthetic_frame(n_points, seed=0):
    """(n, 5) points [0, x, y, z, intensity]: ~30 box-shaped objects on a ground plane, KITTI-like extent."""
    rng = np.random.default_rng(seed)
    n_obj = 30
    per = n_points // 3 // n_obj
    parts = []
    for _ in range(n_obj):
        c = rng.uniform([3, -30, -1.0], [65, 30, -0.6])
        size = rng.uniform([0.6, 0.5, 1.4], [4.5, 1.9, 1.8])
        u = rng.uniform(-0.5, 0.5, (per, 3))
        face = rng.integers(0, 5, per)
        for f, (axis, v) in enumerate([(0, 0.5), (0, -0.5), (1, 0.5), (1, -0.5), (2, 0.5)]):
            u[face == f, axis] = v
        parts.append(c + u * size)
    n_ground = n_points - per * n_obj
    parts.append(rng.uniform([0, -40, -1.75], [70.4, 40, -1.6], (n_ground, 3)))
    xyz = np.concatenate(parts)[rng.permutation(n_points)]
    inten = rng.uniform(0, 1, (n_points, 1))
    return np.concatenate([np.zeros((n_points, 1)), xyz, inten], 1).astype(np.float32)


def num_point_features(cfg):
    enc = cfg.get('DATA_CONFIG', {}).get('POINT_FEATURE_ENCODING', {})
    used = enc.get('used_feature_list', None) if isinstance(enc, dict) else None
    return len(used) if used else 4


class StageTimer:
    """Forward hooks recording the wall time of named modules (one list of seconds per name)."""

    def __init__(self, device):
        self.sync = torch.cuda.synchronize if device.type == 'cuda' else (lambda: None)
        self.times, self._t0, self.handles = {}, {}, []

    def add(self, name, module):
        def pre(_m, _inp):
            self.sync()
            self._t0[name] = time.perf_counter()

        def post(_m, _inp, _out):
            self.sync()
            self.times.setdefault(name, []).append(time.perf_counter() - self._t0[name])
        self.handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    def wrap(self, name, obj, attr):
        fn = getattr(obj, attr)

        def timed(*a, **kw):
            self.sync()
            t0 = time.perf_counter()
            out = fn(*a, **kw)
            self.sync()
            self.times.setdefault(name, []).append(time.perf_counter() - t0)
            return out
        setattr(obj, attr, timed)

    def reset(self):
        self.times = {}


def ops_flops_estimate(model, batch):
    """FPS and ball-query FLOP estimate from the shapes seen in one forward (see the module docstring)."""
    from pdmssd import ops
    total = [0.0]
    orig_fps, orig_bq = ops.furthest_point_sample, ops.ball_query

    def fps(xyz, npoint):
        total[0] += 9.0 * xyz.shape[0] * xyz.shape[1] * npoint
        return orig_fps(xyz, npoint)

    def bq(radius, nsample, xyz, new_xyz, *a, **kw):
        total[0] += 8.0 * xyz.shape[0] * xyz.shape[1] * new_xyz.shape[1]
        return orig_bq(radius, nsample, xyz, new_xyz, *a, **kw)
    ops.furthest_point_sample, ops.ball_query = fps, bq
    try:
        with torch.no_grad():
            model(copy.copy(batch))
    finally:
        ops.furthest_point_sample, ops.ball_query = orig_fps, orig_bq
    return total[0]


def dense_flops(model, batch):
    from torch.utils.flop_counter import FlopCounterMode
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        model(copy.copy(batch))
    return counter.get_total_flops()


class ConfigBench:
    """One config: model, input, FLOP counts and stage hooks. ``run()`` times one forward pass."""

    def __init__(self, path, points, device):
        cfg = load_config(path)
        n_feat = num_point_features(cfg)
        self.model = M.build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), num_point_features=n_feat,
                                      class_names=list(cfg.CLASS_NAMES),
                                      point_cloud_range=cfg.DATA_CONFIG.get('POINT_CLOUD_RANGE', None))
        self.model = self.model.to(device).eval()
        self.batch = {'points': torch.from_numpy(points[:, :1 + n_feat]).to(device), 'batch_size': 1,
                      'frame_id': np.array(['bench'])}
        self.res = {'params': sum(p.numel() for p in self.model.parameters() if p.requires_grad),
                    'dense_gflops': dense_flops(self.model, self.batch) / 1e9,
                    'ops_gflops': ops_flops_estimate(self.model, self.batch) / 1e9}
        self.timer = StageTimer(device)
        self.bb = getattr(self.model, 'backbone_3d', None)
        if self.bb is not None:
            # PDM-SSD calls encode/vote/aggregate directly, so the backbone is timed through those three methods.
            for stage in ('encode', 'vote', 'aggregate'):
                self.timer.wrap(f'_bb_{stage}', self.bb, stage)
            for k, layer in enumerate(self.bb.layers):
                self.timer.add('Vote' if type(layer).__name__ == 'VoteLayer' else f'SA{k}', layer)
        for name, module in self.model.named_children():
            if module is not self.bb:
                self.timer.add(name, module)
        self.timer.wrap('post_processing', self.model, 'post_processing')
        self.totals = []

    def run(self):
        with torch.no_grad():
            t0 = time.perf_counter()
            self.model(copy.copy(self.batch))
            self.timer.sync()
            self.totals.append(time.perf_counter() - t0)

    def reset(self):
        self.timer.reset()
        self.totals = []

    def result(self):
        times = dict(self.timer.times)
        if self.bb is not None:  # per run: backbone total minus its layers, then the median
            layers = [k for k in times if k.startswith('SA') or k == 'Vote']
            parts = [times.pop(f'_bb_{stage}') for stage in ('encode', 'vote', 'aggregate')]
            whole = [sum(run) for run in zip(*parts)]
            times['backbone other'] = [w - sum(times[k][i] for k in layers) for i, w in enumerate(whole)]
        med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
        med['total'] = statistics.median(self.totals) * 1e3
        return dict(self.res, ms=med)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('configs', nargs='*', default=[os.path.join(ROOT, f'cfgs/kitti_models/{n}.yaml')
                                                   for n in ('ia_ssd', 'pdm_ssd_aux', 'pdm_ssd')])
    ap.add_argument('--points', type=int, default=16384, help='points in the frame (default 16384)')
    ap.add_argument('--repeats', type=int, default=10, help='timed runs per config (median reported)')
    ap.add_argument('--quick', action='store_true', help='3 timed runs (smoke test of the script)')
    ap.add_argument('--threads', type=int, default=None, help='torch intra-op threads (default: torch default)')
    ap.add_argument('--device', default='cpu')
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    repeats = 3 if args.quick else args.repeats
    device = torch.device(args.device)
    from pdmssd import ops
    points = synthetic_frame(args.points)
    print(f'model_bench: batch 1, {args.points} points, {repeats} timed runs (median), device {device}, '
          f'ops backend {ops.BACKEND}, torch threads {torch.get_num_threads()}')
    benches = {os.path.basename(p): ConfigBench(p, points, device) for p in args.configs}
    for b in benches.values():  # warm-up
        b.run()
        b.reset()
    for _ in range(repeats):  # interleaved, so that machine load drifts hit every config alike
        for b in benches.values():
            b.run()
    results = {name: b.result() for name, b in benches.items()}
    names = list(results)
    stages = []
    for r in results.values():
        stages += [s for s in r['ms'] if s not in stages and s != 'total']
    stages.append('total')
    w = max(14, *(len(n) for n in names))
    line = lambda label, vals: print(f'{label:<20}' + ''.join(f'{v:>{w + 2}}' for v in vals))  # noqa: E731
    line('', names)
    line('params', [f'{r["params"]:,}' for r in results.values()])
    line('GFLOPs dense', [f'{r["dense_gflops"]:.2f}' for r in results.values()])
    line('GFLOPs ops_est', [f'{r["ops_gflops"]:.2f}' for r in results.values()])
    for s in stages:
        line(f'{s} [ms]', [f'{r["ms"][s]:.1f}' if s in r['ms'] else '-' for r in results.values()])
    base = results[names[0]]['ms']['total']
    line('total / first', [f'{r["ms"]["total"] / base:.2f}x' for r in results.values()])
    return results


if __name__ == '__main__':
    main()
