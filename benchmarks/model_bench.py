"""Model benchmark: inference latency against the machine's FLOP floor, batch / thread / input-size scaling and
training throughput, side by side in one run; writes docs/performance.md.

    python benchmarks/model_bench.py                       # full run (several minutes), writes docs/performance.md
    python benchmarks/model_bench.py --quick --out /tmp/p.md cfgs/kitti_models/ia_ssd_cpu.yaml   # smoke run

Input: deterministic synthetic frames (~30 box-shaped objects on a ground plane, KITTI-like extent, with GT boxes
for training), the same frames for every config. Random weights with non-trivial BatchNorm statistics.

Sections (each interleaves its variants run by run, so that load drifts on a shared machine hit all alike;
medians are reported):
  * machine: fp32 ``matmul`` 2048 x 2048 rate at each thread count, timed as one more interleaved variant of
    the inference runs (so it sees the same load);
  * inference, batch 1: the reference path (unfused model, channels-first shared MLPs = the code before the
    inference path) and the inference path (``fuse_for_inference``: BatchNorm folded, rows layout, compact rows
    in sparse balls); latency, latency / FLOP floor (floor = the model's dense FLOPs / matmul rate) and max
    |delta| of boxes and scores between the two; and the inference path on the bundled real frame 000008 (field
    of view, 16384 of its points), whose dense neighbourhoods leave less to skip than the synthetic frames;
  * per-stage latency of the inference path (forward hooks);
  * throughput at batch 4, and latency versus input size (4096 / 16384 / 65536 points);
  * training step (forward + backward + AdamW step) frames/s: the reference code, channels first, the rows layout
    (the default), compiled, and the default with its data pipeline in the loop.

FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` over one forward pass counts the dense aten ops (1 multiply-add
= 2 FLOPs). "dense GFLOPs" is the model's (reference path); the inference path executes fewer (its first MLP layer
of each scale transforms the N source points instead of the M*K grouped copies), shown as "executed GFLOPs".
The point ops outside aten (FPS, ball query, grouping) are not in either count; FPS and ball query are estimated
from the shapes seen at run time ("point-op GFLOPs", ~9 N npoint for D-FPS, ~8 N M per ball-query radius).

The markdown is written by ``model_bench_report.py`` from the rows measured here.
"""
import argparse
import copy
import os
import statistics
import sys
import time

import numpy as np
import torch
from torch.profiler import record_function

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from pdmssd.config import load_config  # noqa: E402
import pdmssd.models as M  # noqa: E402
from pdmssd.models.model_utils import pointwise  # noqa: E402
from pdmssd.models.model_utils.fuse import fuse_for_inference  # noqa: E402
from model_bench_inputs import build, cfg_path, make_batch, real_frame_batch  # noqa: E402
from model_bench_report import allocator_section, fmt_delta, machine_line, report  # noqa: E402
from model_profile import PHASE, isolated_rates, profile_call  # noqa: E402
from pdmssd.utils.common_utils import keep_freed_memory  # noqa: E402

SHIPPED = ['ia_ssd', 'pdm_ssd_aux', 'pdm_ssd']
CPU_SIZED = ['ia_ssd_cpu', 'pdm_ssd_cpu']


# ------------------------------------------------------------------------------------------------ measuring
MATMUL_N = 2048


def matmul_call(n=MATMUL_N):
    """One fp32 n x n matmul (2 n^3 FLOPs), to be timed alongside the models."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return lambda: a @ b


def dense_flops(model, batch, layout):
    """Matmul FLOPs of one forward: torch's FlopCounterMode for the aten ops, plus those of ops.group_mlp_max
    (one kernel, invisible to it) from the rows it computes: each ball's distinct neighbours (one row for an
    empty ball) through the xyz columns of the first layer and the further layers."""
    from torch.utils.flop_counter import FlopCounterMode
    from pdmssd import ops
    counter, extra, orig = FlopCounterMode(display=False), [0.0], ops.group_mlp_max

    def counted(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases):
        rows = float(count.clamp(1, idx.shape[1]).sum())
        extra[0] += 2.0 * rows * (w_xyz.numel() + sum(w.numel() for w in weights))
        return orig(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases)
    ops.group_mlp_max = counted
    try:
        with counter, torch.no_grad(), pointwise.use_layout(layout), pointwise.onednn_fusion(False):
            model(copy.copy(batch))
    finally:
        ops.group_mlp_max = orig
    return counter.get_total_flops() + extra[0]


def ops_flops_estimate(model, batch):
    """FLOP estimate of the point ops outside aten from the shapes of one forward: D-FPS ~ 9 N npoint (3 sub,
    3 mul, 2 add, 1 min per point and step), ball query ~ 8 N M per radius (distance + compare)."""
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


def interleaved(fns, repeats, warmup=1):
    """Run every callable of ``fns`` (name -> fn) ``warmup`` times, then ``repeats`` rounds, one call of each per
    round. Returns name -> median seconds."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def predictor(model, batch, layout):
    def run():
        with torch.no_grad(), pointwise.use_layout(layout):
            return model(copy.copy(batch))[0]
    return run


def canonical(pred):
    """A frame's predictions sorted by (score desc, x, y): equal sets compare equal whatever the order of ties."""
    b, sc = pred['pred_boxes'].double(), pred['pred_scores'].double()
    order = np.lexsort((b[:, 1].numpy(), b[:, 0].numpy(), -sc.numpy())) if len(sc) else np.zeros(0, np.int64)
    order = torch.from_numpy(order)
    return pred['pred_boxes'][order], pred['pred_scores'][order], pred['pred_labels'][order]


def pair_delta(ba, sa, la, bb, sb, lb):
    """(max |delta| of boxes, of scores) of two detection sets of one frame, each detection paired with the
    nearest one of the other set (greedily, by the largest box-parameter difference): two detections whose scores
    are a rounding apart may swap places in any score order. (None, None) where the counts, or the labels of a
    pair, differ."""
    if ba.shape != bb.shape:
        return None, None
    if not ba.numel():
        return 0.0, 0.0
    dist = (ba.double()[:, None, :] - bb.double()[None, :, :]).abs().amax(-1)
    free_a, free_b, db, ds = set(range(len(ba))), set(range(len(bb))), 0.0, 0.0
    for flat in torch.argsort(dist.flatten(), stable=True).tolist():
        i, j = divmod(flat, len(bb))
        if i in free_a and j in free_b:
            if la[i] != lb[j]:
                return None, None
            free_a.discard(i)
            free_b.discard(j)
            db, ds = max(db, float(dist[i, j])), max(ds, abs(float(sa[i]) - float(sb[j])))
            if not free_a:
                break
    return db, ds


def max_delta(ref, new):
    """Max |delta| of boxes and scores over all frames (:func:`pair_delta`); None where the detections differ in
    count or labels."""
    db = ds = 0.0
    for a, b in zip(ref, new):
        d = pair_delta(*canonical(a), *canonical(b))
        if d[0] is None:
            return None, None
        db, ds = max(db, d[0]), max(ds, d[1])
    return db, ds


class StageTimer:
    """Forward hooks recording the wall time of named modules / wrapped methods (one list of seconds per name)."""

    def __init__(self):
        self.times, self._t0, self.handles = {}, {}, []

    def add(self, name, module):
        def pre(_m, _inp):
            self._t0[name] = time.perf_counter()

        def post(_m, _inp, _out):
            self.times.setdefault(name, []).append(time.perf_counter() - self._t0[name])
        self.handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    def wrap(self, name, obj, attr):
        fn = getattr(obj, attr)

        def timed(*a, **kw):
            t0 = time.perf_counter()
            out = fn(*a, **kw)
            self.times.setdefault(name, []).append(time.perf_counter() - t0)
            return out
        setattr(obj, attr, timed)


def stage_times(model, batch, repeats):
    """Median ms per stage of the inference path: each backbone layer, neck, head, post-processing."""
    model = copy.deepcopy(model)
    timer = StageTimer()
    bb = model.backbone_3d
    layers = getattr(bb, 'SA_modules', None) or getattr(bb, 'layers')
    for k, layer in enumerate(layers):
        timer.add('Vote' if type(layer).__name__ == 'VoteLayer' else f'SA{k}', layer)
    for name, module in model.named_children():
        if module is not bb:
            timer.add(name, module)
    timer.wrap('post_processing', model, 'post_processing')
    run = predictor(model, batch, 'rows')
    run()
    timer.times = {}
    for _ in range(repeats):
        run()
    return {k: statistics.median(v) * 1e3 for k, v in timer.times.items()}


def train_points(cfg):
    """Points per training frame of the config's ``sample_points`` processor (16384 when it has none)."""
    for proc in cfg.DATA_CONFIG.get('DATA_PROCESSOR', []):
        if proc.get('NAME') == 'sample_points':
            n = proc.NUM_POINTS
            return int(n['train'] if isinstance(n, dict) else n)
    return 16384


TRAIN_VARIANTS = ('reference', 'channels_first', 'default', 'compiled', 'with_data')
BASE_VARIANTS = ('reference', 'channels_first', 'default')   # the others: CPU-sized configs, most threads
BENCH_DATA = os.path.join(ROOT, 'output', 'model_bench_data')


def training_batches(cfg, batch_size, root=BENCH_DATA, frames=16):
    """Endless training batches of config ``cfg``'s data pipeline (reading, GT sampling, augmentation, point
    sampling, collation) over ``frames`` synthetic frames generated once into ``root``, loaded in the main
    process (``--workers 0``, as benchmarks/accuracy.py trains)."""
    import logging
    from synthetic_frames import make_frames
    from pdmssd.datasets.dataloader import build_loader
    from pdmssd.train.runs import build_dataset
    make_frames(root, frames, 0)
    dataset = build_dataset(cfg, True, logging.getLogger('pdmssd'), root)
    loader, sampler = build_loader(dataset, batch_size, shuffle=True, seed=0, drop_last=True)
    epoch = 0
    while True:
        sampler.set_epoch(epoch)
        yield from loader
        epoch += 1


def train_stepper(name, n_points, batch_size, variant, data=None):
    """One training step (forward + backward + the config's optimizer) of config ``name``.

    ``variant``: 'reference' = channels-first MLPs and the optimizer updating one parameter at a time (the code
    before the speed work); 'channels_first' = channels first with the multi-tensor optimizer (the default before
    the rows layout; bitwise the reference); 'default' = what ``tools/train.py`` runs by default (rows layout,
    multi-tensor optimizer); 'compiled' = the default through ``torch.compile`` (``tools/train.py --compile``;
    compiled here, before timing); 'with_data' = the default plus fetching the batch from the config's training
    data pipeline (:func:`training_batches`; ``data``: its (root, frames)). The others step on one fixed synthetic
    batch.
    """
    from pdmssd.train.optimization import build_optimizer
    model, cfg, n_feat = build(name)
    model.train()
    batch = make_batch(n_points, batch_size, n_feat, with_boxes=True)
    opt = build_optimizer(model, cfg.OPTIMIZATION)
    if variant == 'reference':
        for group in opt.param_groups:
            group['foreach'] = False
    layout = 'channels_first' if variant in ('reference', 'channels_first') else 'auto'   # auto: the default's
    step_model = torch.compile(model) if variant == 'compiled' else model
    batches = training_batches(cfg, batch_size, *(data or ())) if variant == 'with_data' else None

    def step():
        # the phases are what benchmarks/model_profile.py splits a profiled step into (free when not profiling)
        with pointwise.use_layout(layout):
            with record_function(PHASE + 'data'):
                if batches is None:
                    inputs = copy.copy(batch)
                else:
                    inputs = next(batches)
                    M.load_data_to_device(inputs, torch.device('cpu'))
            with record_function(PHASE + 'forward'):
                ret, _, _ = step_model(inputs)
            with record_function(PHASE + 'backward'):
                opt.zero_grad(set_to_none=True)
                ret['loss'].backward()
            with record_function(PHASE + 'optimizer'):
                if variant == 'reference':
                    with torch.no_grad():   # the decoupled decay as a per-parameter loop, as before
                        for group in opt.param_groups:
                            for p in group['params'] if group.get('decoupled_wd') else ():
                                p.mul_(1.0 - group['lr'] * group['decoupled_wd'])
                    torch.optim.Adam.step(opt) if isinstance(opt, torch.optim.Adam) else opt.step()
                else:
                    opt.step()
    if variant == 'compiled':
        t0 = time.perf_counter()
        step()
        step()   # a second call may still specialise (e.g. on a now-known scalar); neither is timed
        step.compile_s = time.perf_counter() - t0
    return step


# ------------------------------------------------------------------------------------------------ sections
def bench_inference(configs, threads_list, points, repeats):
    rows = []
    for threads in threads_list:
        torch.set_num_threads(threads)
        # the matmul is one more interleaved variant: its rate is measured under the same load as the models
        fns, meta = {'matmul': matmul_call()}, {}
        for name in configs:
            model, cfg, n_feat = build(name)
            batch = make_batch(points, 1, n_feat)
            fused = fuse_for_inference(model)
            real = real_frame_batch(points, n_feat)
            ref_run, new_run = predictor(model, batch, 'channels_first'), predictor(fused, batch, 'rows')
            db, ds = max_delta(ref_run(), new_run())
            meta[name] = dict(dense=dense_flops(model, batch, 'channels_first') / 1e9,
                              executed=dense_flops(fused, batch, 'rows') / 1e9, db=db, ds=ds,
                              ops=ops_flops_estimate(fused, batch) / 1e9,
                              real_dense=dense_flops(model, real, 'channels_first') / 1e9,
                              real_executed=dense_flops(fused, real, 'rows') / 1e9)
            fns[(name, 'ref')], fns[(name, 'new')] = ref_run, new_run
            fns[(name, 'real')] = predictor(fused, real, 'rows')
        med = interleaved(fns, repeats)
        rate = 2 * MATMUL_N ** 3 / med['matmul'] / 1e9
        for name in configs:
            m = meta[name]
            floor = m['dense'] / rate
            rows.append(dict(config=name, threads=threads, rate=rate, dense=m['dense'], executed=m['executed'],
                             ops=m['ops'],
                             ref_ms=med[(name, 'ref')] * 1e3, new_ms=med[(name, 'new')] * 1e3,
                             ref_x=med[(name, 'ref')] / floor, new_x=med[(name, 'new')] / floor,
                             real_dense=m['real_dense'], real_executed=m['real_executed'],
                             real_ms=med[(name, 'real')] * 1e3, real_x=med[(name, 'real')] / (m['real_dense'] / rate),
                             db=m['db'], ds=m['ds']))
    return rows


def bench_batch(configs, threads_list, points, repeats, batch_size):
    rows = []
    for threads in threads_list:
        torch.set_num_threads(threads)
        fns = {}
        for name in configs:
            model, cfg, n_feat = build(name)
            fused = fuse_for_inference(model)
            fns[(name, 1)] = predictor(fused, make_batch(points, 1, n_feat), 'rows')
            fns[(name, batch_size)] = predictor(fused, make_batch(points, batch_size, n_feat), 'rows')
        med = interleaved(fns, repeats)
        for name in configs:
            rows.append(dict(config=name, threads=threads, b1_ms=med[(name, 1)] * 1e3,
                             bn_fps=batch_size / med[(name, batch_size)], b1_fps=1 / med[(name, 1)]))
    return rows


def bench_sizes(configs, threads, sizes, repeats):
    torch.set_num_threads(threads)
    fns = {}
    for name in configs:
        model, cfg, n_feat = build(name)
        fused = fuse_for_inference(model)
        for n in sizes:
            fns[(name, n)] = predictor(fused, make_batch(n, 1, n_feat), 'rows')
    med = interleaved(fns, repeats)
    return {name: {n: med[(name, n)] * 1e3 for n in sizes} for name in configs}


def bench_train(configs, threads_list, batch_size, steps, quick_points=None, data=None):
    """Training frames/s of every variant (:func:`train_stepper`), interleaved; the CPU-sized configs at every
    thread count, the shipped ones at the largest only. 'compiled' and 'with_data' run for the CPU-sized configs
    at the largest thread count (where the target is set); elsewhere they are None. ``--quick`` skips 'compiled'
    (minutes of compile time; tests/test_train_compile.py covers it) and ``data`` = (root, frames) of 'with_data'."""
    rows = []
    for threads in threads_list:
        names = [c for c in configs if c in CPU_SIZED or threads == max(threads_list) or quick_points]
        if not names:
            continue
        torch.set_num_threads(threads)
        fns, pts, compile_s = {}, {}, {}
        for name in names:
            n = quick_points or train_points(load_config(cfg_path(name)))
            pts[name] = n
            full = name in CPU_SIZED and threads == max(threads_list)
            for variant in TRAIN_VARIANTS if full else BASE_VARIANTS:
                if variant == 'compiled' and quick_points:
                    continue
                fns[(name, variant)] = train_stepper(name, n, batch_size, variant, data)
                if variant == 'compiled':
                    compile_s[name] = fns[(name, variant)].compile_s
        med = interleaved(fns, steps)
        rows += [dict(config=name, threads=threads, points=pts[name], compile_s=compile_s.get(name),
                      **{f'{v}_fps': batch_size / med[(name, v)] if (name, v) in med else None
                         for v in TRAIN_VARIANTS}) for name in names]
    return rows


def bench_profiles(train_configs, infer_configs, threads, points, batch_size, data, repeats):
    """Where the time goes (benchmarks/model_profile.py): the fused inference forward of every inference config
    (batch 1) and one ``tools/train.py``-default training step with its data (phases data / forward / backward /
    optimizer) of every CPU-sized training config; each beside its unprofiled median wall time, and the top
    matmul shapes of each re-timed alone beside the 2048^2 rate. Returns {title: profile}."""
    torch.set_num_threads(threads)
    fns = {}
    for name in infer_configs:
        model, cfg, n_feat = build(name)
        fns[f'inference {name} (fused, batch 1)'] = predictor(fuse_for_inference(model),
                                                              make_batch(points, 1, n_feat), 'rows')
    for name in train_configs:
        fns[f'training step {name} (default, batch {batch_size}, data in the main process)'] = train_stepper(
            name, train_points(load_config(cfg_path(name))), batch_size, 'with_data', data)
    wall = interleaved(fns, repeats)
    out = {}
    for title, fn in fns.items():
        prof = profile_call(fn)
        rate, isolated = isolated_rates(prof['all']['matmuls'])
        out[title] = dict(prof, wall_unprofiled_ms=wall[title] * 1e3, rate_2048=rate, isolated=isolated)
    return out


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('configs', nargs='*', default=SHIPPED, help='inference configs (names or yaml paths)')
    ap.add_argument('--train-configs', nargs='*', default=None, help='training configs (default: shipped + CPU-sized)')
    ap.add_argument('--points', type=int, default=16384)
    ap.add_argument('--repeats', type=int, default=7)
    ap.add_argument('--threads', type=int, nargs='*', default=[1, 2])
    ap.add_argument('--batch', type=int, default=4, help='throughput batch size')
    ap.add_argument('--sizes', type=int, nargs='*', default=[4096, 16384, 65536])
    ap.add_argument('--train-batch', type=int, default=2)
    ap.add_argument('--train-steps', type=int, default=3)
    ap.add_argument('--train-data', default=BENCH_DATA, help='synthetic frames of the with-data training variant '
                    '(generated there once)')
    ap.add_argument('--quick', action='store_true', help='1 run per variant, 1 thread, one size, 1 training step, '
                    'training at --points (smoke test of the script)')
    ap.add_argument('--out', default=os.path.join(ROOT, 'docs', 'performance.md'))
    args = ap.parse_args(argv)
    args.argv = argv
    configs = list(args.configs)
    train_configs = args.train_configs if args.train_configs is not None else \
        (configs if args.quick else SHIPPED + CPU_SIZED)
    quick_points = None
    if args.quick:
        args.repeats, args.threads, args.sizes, args.train_steps = 1, args.threads[:1], [args.points], 1
        quick_points = args.points
    top = max(args.threads)
    keep_freed_memory()   # as tools/test.py, tools/train.py and the API run (the allocator section of the report)
    load_start = os.getloadavg()[0] if hasattr(os, 'getloadavg') else 0.0
    print(f'model_bench: {machine_line()}; load average {load_start:.1f}')
    inf = bench_inference(configs, args.threads, args.points, args.repeats)
    for r in inf:
        print(f'  {r["config"]:<14} {r["threads"]} thr  matmul {r["rate"]:.0f} GFLOP/s  dense {r["dense"]:.2f} '
              f'GFLOP  reference {r["ref_ms"]:.0f} ms ({r["ref_x"]:.2f}x floor)  inference {r["new_ms"]:.0f} ms '
              f'({r["new_x"]:.2f}x floor)  real frame {r["real_ms"]:.0f} ms ({r["real_x"]:.2f}x)  '
              f'max|d| boxes {fmt_delta(r["db"])} scores {fmt_delta(r["ds"])}')
    torch.set_num_threads(top)
    stages = {}
    for name in configs:
        model, cfg, n_feat = build(name)
        stages[name] = stage_times(fuse_for_inference(model), make_batch(args.points, 1, n_feat), args.repeats)
    batch = bench_batch(configs, args.threads, args.points, args.repeats, args.batch)
    sizes = bench_sizes(configs, top, args.sizes, args.repeats)
    data = (args.train_data, 2 if args.quick else 16)
    train = bench_train(train_configs, args.threads, args.train_batch, args.train_steps, quick_points, data) \
        if train_configs else []
    for r in train:
        print(f'  train {r["config"]:<14} {r["threads"]} thr {r["points"]} pts  reference {r["reference_fps"]:.2f} '
              'frames/s; ' + '  '.join(f'{v} {r[v + "_fps"]:.2f} ({r[v + "_fps"] / r["reference_fps"]:.2f}x)'
                                       for v in TRAIN_VARIANTS[1:] if r[v + '_fps'] is not None))
    cpu_sized = [c for c in train_configs if c in CPU_SIZED] or train_configs or configs
    profiles = bench_profiles(cpu_sized, configs, top, args.points, args.train_batch, data,
                              1 if args.quick else args.repeats)
    args.load = (load_start, os.getloadavg()[0] if hasattr(os, 'getloadavg') else 0.0)
    text = report(args, inf, batch, sizes, train, stages, profiles, CPU_SIZED)
    text += '\n'.join(allocator_section(args.out))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, 'w') as f:
            f.write(text)
        print(f'wrote {args.out}')
    return dict(inference=inf, batch=batch, sizes=sizes, train=train, stages=stages, profiles=profiles)


if __name__ == '__main__':
    main()
