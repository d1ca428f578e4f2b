"""Synthetic accuracy benchmark: IA-SSD, PDM-SSD(A) and PDM-SSD(J) trained under one recipe, with the ablations.

    python benchmarks/accuracy.py                          # full run (resumable), writes docs/results.md
    python benchmarks/accuracy.py --budget-minutes 100     # stops cleanly after ~100 min; run it again to go on
    python benchmarks/accuracy.py --quick                  # ~2 min smoke run, report in <out>/quick_*/

Every training is a ``tools/train.py`` run folder (resumed from its newest checkpoint); every evaluation is
cached as JSON next to it, so running the command again skips finished work and continues unfinished runs.
Evaluation, cost and sim-to-real are in ``accuracy_eval.py``; the report (tables, learning curves;
``accuracy_report.py``) is always rewritten from the cached results.
See docs/benchmark.md.
"""
import argparse
import contextlib
import datetime
import json
import math
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
sys.path.insert(0, REPO)
sys.path.insert(0, BENCH)

from overfit_ap import git_commit, load_tool  # noqa: E402

CFG_DIR = os.path.join(REPO, 'cfgs', 'kitti_models')
CLASSES = ('Car', 'Pedestrian', 'Cyclist')
DIFFS = ('easy', 'moderate', 'hard')
HEADLINE = 'Car_3d/moderate_R40'
POINT_CUTS = (50, 150, 400)
DISTANCE_CUTS = (20.0, 40.0)
REACH_RADIUS = 1.0       # metres (BEV) between a GT centre and the nearest pseudo centre / vote
NMS_KEY = 'MODEL.POST_PROCESSING.NMS_CONFIG.NMS_THRESH'
NMS_VALUES = (0.01, 0.1)
_TOOLS = {}


def tool(name):
    """``tools/<name>.py`` as a module, imported once."""
    if name not in _TOOLS:
        _TOOLS[name] = load_tool(name)
    return _TOOLS[name]


# ------------------------------------------------------------------------------------------------ scale
@dataclass(frozen=True)
class Scale:
    """Benchmark size: data, training budget per run, seeds, evaluation extent."""
    name: str
    train_frames: int
    val_frames: int
    curve_val_frames: int    # val frames (the first ones) the learning-curve checkpoints are evaluated on
    steps: int               # optimizer steps per run (the one-cycle schedule ends there)
    seeds: tuple             # training seeds of the main runs
    ablation_seeds: int      # how many of them (the first ones) each ablation variant is trained with
    curve_points: int        # checkpoints per main run (evenly spaced in steps; the last is the final one)
    lidar_columns: int       # azimuth columns of the synthetic LiDAR
    ablation_values: int     # non-default values per ablation (None = all)
    latency_frames: int
    latency_repeats: int
    data_seed: int = 0


FULL = Scale('full', train_frames=1200, val_frames=300, curve_val_frames=100, steps=1200, seeds=(0, 1),
             ablation_seeds=1, curve_points=6, lidar_columns=2048, ablation_values=None, latency_frames=5,
             latency_repeats=5)
QUICK = Scale('quick', train_frames=6, val_frames=3, curve_val_frames=3, steps=4, seeds=(0,), ablation_seeds=1,
              curve_points=2, lidar_columns=1024, ablation_values=1, latency_frames=1, latency_repeats=2)


# ------------------------------------------------------------------------------------------------ runs
@dataclass(frozen=True)
class Spec:
    """One model variant: a shipped CPU config plus ``--set`` overrides."""
    name: str
    label: str
    cfg: str
    sets: tuple = ()
    group: str = 'main'

    @property
    def cfg_file(self):
        return os.path.join(CFG_DIR, f'{self.cfg}.yaml')


MAIN = (Spec('ia_ssd', 'IA-SSD', 'ia_ssd_cpu'),
        Spec('pdm_a', 'PDM-SSD(A)', 'pdm_ssd_cpu', ('MODEL.NECK.MODE', 'auxiliary')),
        Spec('pdm_j', 'PDM-SSD(J)', 'pdm_ssd_cpu'))
ABLATION_BASE = MAIN[2]
_RES, _ANCHOR = 'MODEL.POINT_HEAD.LOSS_CONFIG.REFERENCE_RES_LOSS', 'MODEL.POINT_HEAD.LOSS_CONFIG.CORNER_LOSS_ANCHOR'
# table -> [(row label, {config key: value})]; the row matching the base config is the main PDM-SSD(J) run
ABLATIONS = {
    'sh': [(f'degree {d}', {'MODEL.NECK.SH_DEGREE': d}) for d in (2, 3, 4)],
    'fusion': [(f, {'MODEL.NECK.FUSION': f}) for f in ('split', 'straight')],
    'loss': [('reference', {_RES: True, _ANCHOR: 'predicted'}), ('fixed', {_RES: False, _ANCHOR: 'gt'})],
}
ABLATION_TITLES = {'sh': 'SH degree (Table 5, joint)', 'fusion': 'Fusion (Table 6, joint)',
                   'loss': 'Loss switches (joint)'}


def cfg_get(cfg, dotted):
    for part in dotted.split('.'):
        cfg = cfg[int(part)] if isinstance(cfg, list) else cfg[part]
    return cfg


def set_value(v):
    """A ``--set`` string for a Python value."""
    return json.dumps(v) if isinstance(v, (list, tuple)) else str(v)


def ablation_rows(scale):
    """{table: [(row label, Spec)]}: the base run for the row of the base config's values, new specs otherwise."""
    from pdmssd.config import load_config
    base_cfg = load_config(ABLATION_BASE.cfg_file, list(ABLATION_BASE.sets))
    tables = {}
    for table, rows in ABLATIONS.items():
        out, extra = [], 0
        for label, settings in rows:
            if all(cfg_get(base_cfg, k) == v for k, v in settings.items()):
                out.append((label, ABLATION_BASE))
                continue
            if scale.ablation_values is not None and extra >= scale.ablation_values:
                continue
            extra += 1
            sets = tuple(x for k, v in settings.items() for x in (k, set_value(v)))
            slug = re.sub(r'[^a-z0-9]+', '_', label.lower()).strip('_')
            out.append((label, Spec(f'{ABLATION_BASE.name}_{table}_{slug}', f'{ABLATION_BASE.label} {label}',
                                    ABLATION_BASE.cfg, ABLATION_BASE.sets + sets, table)))
        tables[table] = out
    return tables


def all_specs(scale, models=None):
    """Main specs first, then every ablation spec that is not a main run; ``models``: only these main specs (by
    name) and no ablations."""
    if models:
        return [s for s in MAIN if s.name in models]
    specs = list(MAIN)
    for rows in ablation_rows(scale).values():
        specs += [s for _, s in rows if s not in specs]
    return specs


# ------------------------------------------------------------------------------------------------ context
@dataclass
class Ctx:
    """Paths, scale, deadline and caches of one invocation."""
    args: argparse.Namespace
    scale: Scale
    out: str
    data_dir: str
    work: str
    report: str
    curves_png: str
    deadline: float
    batch: int
    cache: dict = field(default_factory=dict)

    @property
    def steps_per_epoch(self):
        return -(-self.scale.train_frames // self.batch)

    @property
    def epochs(self):
        return -(-self.scale.steps // self.steps_per_epoch)

    @property
    def total_steps(self):
        """The step budget of every run: whole epochs, so that the one-cycle schedule ends with the run."""
        return self.epochs * self.steps_per_epoch

    def curve_steps(self, spec):
        if spec.group != 'main':
            return [self.total_steps]
        c = max(1, self.scale.curve_points)
        return sorted({max(1, round(self.total_steps * k / c)) for k in range(1, c + 1)})

    def minutes_left(self):
        return (self.deadline - time.time()) / 60.0

    def seeds(self, spec):
        """Training seeds of ``spec``: all for the main models, the first ``ablation_seeds`` for an ablation."""
        return self.scale.seeds if spec.group == 'main' else self.scale.seeds[:max(1, self.scale.ablation_seeds)]

    def run_id(self, spec, seed):
        return f'{spec.name}_seed{seed}'

    def result_dir(self, spec, seed):
        return os.path.join(self.work, 'results', self.run_id(spec, seed))

    def train_dir(self, spec, seed):
        return os.path.join(self.work, 'train', spec.cfg, self.run_id(spec, seed))


def make_ctx(args):
    scale = QUICK if args.quick else FULL
    override = {k: v for k, v in (('steps', args.steps), ('seeds', tuple(args.seeds or ())),
                                  ('ablation_seeds', args.ablation_seeds)) if v}
    if override:
        scale = Scale(**{**scale.__dict__, **override})
    out = os.path.abspath(args.out)
    data_tag = f'synthetic_{scale.train_frames}t_{scale.val_frames}v_seed{scale.data_seed}_{scale.lidar_columns}col'
    work = os.path.join(out, f'{scale.name}_{scale.train_frames}f_{scale.steps}steps')
    to_docs = args.write_docs or not args.quick
    report = args.report or os.path.join(os.path.join(REPO, 'docs') if to_docs else work, 'results.md')
    budget = args.budget_minutes if args.budget_minutes is not None else float('inf')
    batch = int(spec_cfg(MAIN[0]).OPTIMIZATION.BATCH_SIZE_PER_GPU)   # the CPU configs' (one for all: the recipe)
    stem = os.path.splitext(os.path.abspath(report))[0]
    return Ctx(args, scale, out, os.path.join(out, 'data', data_tag), work, stem + '.md', stem + '_curves.png',
               time.time() + budget * 60.0, batch)


# ------------------------------------------------------------------------------------------------ json cache
def read_json(path, default=None):
    if not os.path.isfile(path):
        return default
    with open(path) as f:
        return json.load(f)


def write_json(path, obj):
    """Atomic write (a kill leaves the old file or the new one, never half of one)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(obj, f, indent=1, default=_json_default)
    os.replace(tmp, path)


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v).__name__)


def clean_metrics(d):
    """Numbers only (NaN -> None), for the JSON cache."""
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, (int, float, np.generic)) and not isinstance(v, bool):
            v = float(v)
            out[k] = v if math.isfinite(v) else None
    return out


# ------------------------------------------------------------------------------------------------ data
def make_data(ctx):
    """Synthetic train/val frames with infos and the GT database, generated once (stamped)."""
    s = ctx.scale
    stamp_path = os.path.join(ctx.data_dir, 'benchmark_stamp.json')
    stamp = {'train': s.train_frames, 'val': s.val_frames, 'seed': s.data_seed, 'columns': s.lidar_columns}
    have = read_json(stamp_path, {})
    if all(have.get(k) == v for k, v in stamp.items()):
        return False
    from pdmssd.datasets.synthetic.generate import generate_dataset
    t0 = time.time()
    stats = generate_dataset(ctx.data_dir, s.train_frames, s.val_frames, seed=s.data_seed,
                             workers=max(1, os.cpu_count() or 1), num_columns=s.lidar_columns)
    with quiet(os.path.join(ctx.data_dir, 'infos_log.txt')):
        load_tool('create_kitti_infos').main(['--data-path', ctx.data_dir, '--workers', '1',
                                              '--splits', 'train', 'val'])
    write_json(stamp_path, {**stamp, 'stats': stats, 'minutes': (time.time() - t0) / 60})
    print(f'  data: {stats["frames"]} frames, {stats["mean_points"]:.0f} points/frame, {stats["labels"]} labels '
          f'in {(time.time() - t0) / 60:.1f} min -> {ctx.data_dir}', flush=True)
    return True


@contextlib.contextmanager
def quiet(log_path):
    """Send what the tools print (loggers, progress bars, warnings) to ``log_path`` instead of the console."""
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    import logging
    with open(log_path, 'a') as f:
        try:
            with contextlib.redirect_stdout(f), contextlib.redirect_stderr(f), warnings.catch_warnings():
                warnings.simplefilter('ignore')
                yield
        finally:   # the tools' loggers hold handlers on this file: drop them before it closes
            for name in ('', *logging.root.manager.loggerDict):
                lg = logging.getLogger(name or None)
                for h in list(getattr(lg, 'handlers', [])):
                    if getattr(h, 'stream', None) is f:
                        lg.removeHandler(h)


# ------------------------------------------------------------------------------------------------ recipe
def recipe_sets():
    """Overrides that give every model the same recipe: IA-SSD's GT-sampling groups (the PDM configs paste 15 cars
    instead of 20); batch, optimizer and schedule are already shared by the CPU configs (checked by
    :func:`check_same_recipe`)."""
    from pdmssd.config import load_config
    cfg = load_config(MAIN[0].cfg_file)
    augs = cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST
    i = [a.NAME for a in augs].index('gt_sampling')
    return [f'DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST.{i}.SAMPLE_GROUPS', json.dumps(list(augs[i].SAMPLE_GROUPS))]


def spec_cfg(spec, extra=()):
    from pdmssd.config import load_config
    return load_config(spec.cfg_file, recipe_sets() + list(spec.sets) + list(extra))


def check_same_recipe(specs):
    """Fail unless every spec resolves to the same data pipeline, optimization and post-processing (the recipe)."""
    from pdmssd.config import to_plain
    ref = None
    for spec in specs:
        cfg = spec_cfg(spec)
        recipe = {'DATA_CONFIG': to_plain(cfg.DATA_CONFIG), 'OPTIMIZATION': to_plain(cfg.OPTIMIZATION),
                  'MODEL.POST_PROCESSING': to_plain(cfg.MODEL.POST_PROCESSING)}
        if ref is None:
            ref = (spec, recipe)
        elif recipe != ref[1]:
            diff = [k for k in recipe if recipe[k] != ref[1][k]]
            raise SystemExit(f'{spec.name} and {ref[0].name} differ in {diff}: the comparison needs one recipe')


# ------------------------------------------------------------------------------------------------ training
def train_record(ctx, spec, seed):
    return read_json(os.path.join(ctx.result_dir(spec, seed), 'train.json'), {'segments': [], 'done': False})


def steps_reached(rec):
    return max([s['it'] for s in rec['segments']], default=0)


def train_argv(ctx, spec, seed):
    return ['--cfg_file', spec.cfg_file, '--data_path', ctx.data_dir, '--output_dir', os.path.join(ctx.work, 'train'),
            '--extra_tag', ctx.run_id(spec, seed), '--batch_size', str(ctx.batch), '--epochs', str(ctx.epochs),
            '--workers', '0', '--seed', str(seed), '--device', ctx.args.device, '--skip_eval', '--no_progress',
            '--log_interval', '50', '--ckpt_save_interval', str(ctx.epochs), '--max_ckpt_save_num', '1000']


def train_run(ctx, spec, seed):
    """Train one run to the step budget in segments that end at its curve steps (one checkpoint each).
    Returns True when the run is finished, False when the time budget stopped it."""
    path = os.path.join(ctx.result_dir(spec, seed), 'train.json')
    rec = train_record(ctx, spec, seed)
    if rec['done']:
        return True
    train_tool = tool('train')
    sets = recipe_sets() + list(spec.sets)
    for target in ctx.curve_steps(spec):
        if steps_reached(rec) >= target:
            continue
        left = ctx.minutes_left()
        if left <= 0:
            return False
        t0 = time.time()
        argv = train_argv(ctx, spec, seed) + ['--max_iters', str(target)]
        if math.isfinite(left):
            argv += ['--max_minutes', f'{left:.3f}']
        with quiet(os.path.join(ctx.train_dir(spec, seed), 'console.txt')):
            ret = train_tool.main(argv + ['--set', *sets])
        it = int(ret['state'].it)
        rec['segments'].append({'it': it, 'minutes': (time.time() - t0) / 60, 'reason': ret['reason'],
                                'checkpoint': os.path.basename(ret['last_ckpt'] or '')})
        rec['done'] = it >= ctx.total_steps
        write_json(path, rec)
        print(f'    {ctx.run_id(spec, seed)}: step {it}/{ctx.total_steps} '
              f'({rec["segments"][-1]["minutes"]:.1f} min, {ret["reason"]})', flush=True)
        if it < target:
            return False
    return rec['done']


def minutes_at(rec):
    """{step: cumulative wall minutes of the training calls} at the end of each segment."""
    out, total = {}, 0.0
    for s in rec['segments']:
        total += s['minutes']
        out[s['it']] = total
    return out


def checkpoints(ctx, spec, seed):
    """{step: checkpoint path} of a run folder (iteration checkpoints by name, epoch ones by epoch x steps)."""
    ckpt_dir = os.path.join(ctx.train_dir(spec, seed), 'ckpt')
    found = {}
    for name in sorted(os.listdir(ckpt_dir)) if os.path.isdir(ckpt_dir) else []:
        m = re.fullmatch(r'checkpoint_(epoch|iter)_(\d+)\.pth', name)
        if m:
            it = int(m.group(2)) * (ctx.steps_per_epoch if m.group(1) == 'epoch' else 1)
            found[it] = os.path.join(ckpt_dir, name)
    return found


def progress(ctx, specs):
    """(finished runs, all runs, lines describing what is done / left, estimated minutes left)."""
    done, lines, left_min = 0, [], 0.0
    rates = {}
    for spec in specs:
        for seed in ctx.seeds(spec):
            rec = train_record(ctx, spec, seed)
            if rec['segments']:
                rates.setdefault(spec.name, []).append(sum(s['minutes'] for s in rec['segments']) /
                                                       max(1, steps_reached(rec)))
    fallback = float(np.median([r for v in rates.values() for r in v])) if rates else 1.0 / 60
    n_runs = 0
    for spec in specs:
        for seed in ctx.seeds(spec):
            n_runs += 1
            rec = train_record(ctx, spec, seed)
            it = steps_reached(rec)
            evaluated = os.path.isfile(os.path.join(ctx.result_dir(spec, seed), 'final.json'))
            done += rec['done'] and evaluated
            state = 'done' if rec['done'] and evaluated else ('trained, evaluation left' if rec['done'] else
                                                              f'step {it}/{ctx.total_steps}' if it else 'not started')
            lines.append(f'{ctx.run_id(spec, seed):<28} {state}')
            rate = float(np.mean(rates[spec.name])) if spec.name in rates else fallback
            left_min += (ctx.total_steps - min(it, ctx.total_steps)) * rate
    return done, n_runs, lines, left_min


# ------------------------------------------------------------------------------------------------ main
def work_order(ctx, specs):
    """Seed-major: every main model of seed 0, then of seed 1, ..., then the ablations the same way; so that a
    budget-stopped run has the main comparison first."""
    main = [(s, seed) for seed in ctx.scale.seeds for s in specs if s.group == 'main']
    abl = [(s, seed) for seed in ctx.scale.seeds for s in specs if s.group != 'main' and seed in ctx.seeds(s)]
    return main + abl


def do_run(ctx, spec, seed):
    """Train and evaluate one run; False when the budget stopped it."""
    from accuracy_eval import evaluate_run
    ok = train_run(ctx, spec, seed) and evaluate_run(ctx, spec, seed)
    if not ok:
        print(f'  time budget reached at {ctx.run_id(spec, seed)}; run the same command again to continue',
              flush=True)
    return ok


def _pool_item(payload):
    ctx, spec, seed, threads = payload
    import torch
    torch.set_num_threads(threads)
    return do_run(ctx, spec, seed)


def do_runs(ctx, order):
    """All runs in ``order``: one after the other, or ``--jobs`` at a time in worker processes (each with its share
    of the CPU threads). Returns True when every run finished."""
    jobs = max(1, ctx.args.jobs)
    if jobs == 1:
        for spec, seed in order:
            if not do_run(ctx, spec, seed):
                return False                                            # stops at the first budget stop
            record_invocation(ctx)
        return True
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    threads = max(1, (os.cpu_count() or 1) // jobs)
    bare = Ctx(ctx.args, ctx.scale, ctx.out, ctx.data_dir, ctx.work, ctx.report, ctx.curves_png, ctx.deadline,
               ctx.batch)
    results = []
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context('spawn')) as pool:
        for ok in pool.map(_pool_item, [(bare, spec, seed, threads) for spec, seed in order]):
            results.append(ok)
            record_invocation(ctx)
    return all(results)


def record_invocation(ctx):
    """Write this invocation's entry of ``invocations.json`` (start, minutes so far, commit, command, threads).
    Called at the start and after every run, so that a killed invocation still counts in the wall time."""
    t0 = ctx.cache.setdefault('t0', time.time())
    path = os.path.join(ctx.work, 'invocations.json')
    inv = read_json(path, [])
    entry = {'started': datetime.datetime.fromtimestamp(t0).isoformat(timespec='seconds'),
             'minutes': (time.time() - t0) / 60, 'commit': git_commit(), 'argv': ctx.args.argv,
             'omp_threads': os.environ.get('OMP_NUM_THREADS'), 'jobs': ctx.args.jobs}
    if 'invocation' not in ctx.cache:
        ctx.cache['invocation'] = len(inv)
        inv.append(entry)
    else:
        inv[ctx.cache['invocation']] = entry
    write_json(path, inv)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--quick', action='store_true', help='tiny data, few steps, 1 seed, one value per ablation '
                   '(~2 min); writes <out>/quick_*/results.md unless --write-docs')
    p.add_argument('--budget-minutes', type=float, default=None,
                   help='stop starting new work after this many minutes (training stops mid-run with a '
                        'resumable checkpoint); run the command again to continue')
    p.add_argument('--out', default=os.path.join(REPO, 'output', 'accuracy'), help='data, runs and cached results')
    p.add_argument('--write-docs', action='store_true', help='write docs/results.md also for --quick')
    p.add_argument('--steps', type=int, default=None, help='override the optimizer steps per run (new run folders)')
    p.add_argument('--seeds', type=int, nargs='+', default=None, help='override the training seeds')
    p.add_argument('--ablation-seeds', type=int, default=None,
                   help='train each ablation variant with the first N seeds (default 1); a larger N adds runs to '
                        'the same work folder')
    p.add_argument('--device', default='cpu', help="training device ('cpu' or 'cuda'); evaluation and latency "
                   "are always measured on the CPU")
    p.add_argument('--jobs', type=int, default=1, help='runs trained at the same time (worker processes sharing '
                   'the CPU threads); minutes in the curves are then those of a shared machine')
    p.add_argument('--report-only', action='store_true', help='only rewrite the report from the cached results')
    p.add_argument('--models', nargs='+', choices=[s.name for s in MAIN], default=None,
                   help='train and evaluate only these main models, no ablations (e.g. a longer run with --steps)')
    p.add_argument('--report', default=None, help='the report file (default docs/results.md; the learning curves and '
                   'the sim-to-real pictures go next to it as <name>_curves.png and <name>_real/)')
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return args


def main(argv=None):
    from accuracy_eval import update_cost, update_sim_to_real
    from accuracy_report import metric, per_seed, stat, write_report
    args = parse_args(argv)
    t0 = time.time()
    ctx = make_ctx(args)
    ctx.cache['t0'] = t0
    specs = all_specs(ctx.scale, args.models)
    check_same_recipe(specs)
    order = work_order(ctx, specs)
    done, total, lines, left = progress(ctx, specs)
    print(f'accuracy benchmark ({ctx.scale.name}): {len(specs)} variants, {len(order)} runs, '
          f'{ctx.total_steps} steps each; {done}/{total} runs done, ~{left:.0f} min of training left; work in '
          f'{ctx.work}', flush=True)
    for ln in lines:
        print('  ' + ln)
    finished = True
    try:
        if not args.report_only:
            record_invocation(ctx)
            make_data(ctx)
            finished = do_runs(ctx, order)
            if finished:
                update_cost(ctx)
                update_sim_to_real(ctx)
    finally:
        if not args.report_only:
            record_invocation(ctx)
        path = write_report(ctx, specs)
    done, total, _, left = progress(ctx, specs)
    print(f'\n{done}/{total} runs done' + ('' if done == total else f', ~{left:.0f} min of training left') +
          f'; this invocation {(time.time() - t0) / 60:.1f} min; report: {path}')
    for spec in MAIN:
        print(f'  {spec.label:<12} {HEADLINE} {stat(per_seed(ctx, spec, metric(HEADLINE)))}   '
              f'recall@0.7 {stat(per_seed(ctx, spec, metric("recall/rcnn_0.7")), 100)}')
    return {'finished': finished and done == total, 'report': path, 'done': done, 'total': total}


if __name__ == '__main__':
    import accuracy   # one module instance: accuracy_report imports this file by its name
    accuracy.main()
