"""Run plan of the synthetic accuracy benchmark, shared by the orchestrator (``accuracy.py``), the evaluations
(``accuracy_eval.py``) and the report (``accuracy_report.py``): the benchmark's scale, the model variants and
their common recipe, the run folders of one invocation (:class:`Ctx`) and the JSON records kept in them.

Nothing here trains or evaluates a model. Imports go one way: accuracy_plan <- accuracy_eval <- accuracy_report
<- accuracy."""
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
from pdmssd.datasets.synthetic.sensor import NUM_COLUMNS  # noqa: E402  (the LiDAR measured on KITTI 000008)

CFG_DIR = os.path.join(REPO, 'cfgs', 'kitti_models')
CLASSES = ('Car', 'Pedestrian', 'Cyclist')
DIFFS = ('easy', 'moderate', 'hard')
HEADLINE = 'Car_3d/moderate_R40'
POINT_CUTS = (50, 150, 400)
DISTANCE_CUTS = (20.0, 40.0)
REACH_RADIUS = 1.0       # metres (BEV) between a GT centre and the nearest pseudo centre / vote
NMS_KEY = 'MODEL.POST_PROCESSING.NMS_CONFIG.NMS_THRESH'
NMS_VALUES = (0.01, 0.1)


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


# The converged benchmark's budget (docs/benchmark.md, "Budget"): 21600 steps = 36 epochs, the largest multiple of
# 2400 at which 3 seeds of the main models, 2 of the ablations and the 2x convergence run fit in about 15 hours of
# the 2-core machine at today's measured step times (benchmarks/budget_rule.py; 9600 with those of 2026-12-21).
FULL = Scale('full', train_frames=1200, val_frames=300, curve_val_frames=100, steps=21600, seeds=(0, 1, 2),
             ablation_seeds=2, curve_points=6, lidar_columns=NUM_COLUMNS, ablation_values=None, latency_frames=5,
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
CONVERGENCE = MAIN[2]    # trained once more (first seed) for twice the steps: the proof of convergence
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


def run_seeds(scale, spec):
    """Training seeds of ``spec``: all for the main models, the first ``ablation_seeds`` for an ablation."""
    return scale.seeds if spec.group == 'main' else scale.seeds[:max(1, scale.ablation_seeds)]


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
        return run_seeds(self.scale, spec)

    def run_id(self, spec, seed):
        return f'{spec.name}_seed{seed}'

    def result_dir(self, spec, seed):
        return os.path.join(self.work, 'results', self.run_id(spec, seed))

    def train_dir(self, spec, seed, work=None):
        """The tools/train.py run folder (in ``work`` instead of this context's work folder when given)."""
        return os.path.join(work or self.work, 'train', spec.cfg, self.run_id(spec, seed))


def make_ctx(args):
    scale = QUICK if args.quick else FULL
    override = {k: v for k, v in (('steps', args.steps), ('seeds', tuple(args.seeds or ())),
                                  ('ablation_seeds', args.ablation_seeds)) if v}
    if override:
        scale = Scale(**{**scale.__dict__, **override})
    out = os.path.abspath(args.out)
    data_tag = f'synthetic_{scale.train_frames}t_{scale.val_frames}v_seed{scale.data_seed}_{scale.lidar_columns}col'
    work = work_folder(out, scale)
    to_docs = args.write_docs or not args.quick
    report = args.report or os.path.join(os.path.join(REPO, 'docs') if to_docs else work, 'results.md')
    budget = args.budget_minutes if args.budget_minutes is not None else float('inf')
    batch = int(spec_cfg(MAIN[0]).OPTIMIZATION.BATCH_SIZE_PER_GPU)   # the CPU configs' (one for all: the recipe)
    stem = os.path.splitext(os.path.abspath(report))[0]
    return Ctx(args, scale, out, os.path.join(out, 'data', data_tag), work, stem + '.md', stem + '_curves.png',
               time.time() + budget * 60.0, batch)


def work_folder(out, scale):
    """The run folders and cached results of one scale and step budget."""
    return os.path.join(out, f'{scale.name}_{scale.train_frames}f_{scale.steps}steps')


def convergence_ctx(ctx):
    """The convergence run's context: :data:`CONVERGENCE` with the first seed for twice ``ctx``'s steps, on the
    same data and deadline, in the work folder that ``--steps 2N`` uses (the budget table finds it there)."""
    scale = Scale(**{**ctx.scale.__dict__, 'steps': 2 * ctx.total_steps, 'seeds': ctx.scale.seeds[:1]})
    return Ctx(ctx.args, scale, ctx.out, ctx.data_dir, work_folder(ctx.out, scale), ctx.report, ctx.curves_png,
               ctx.deadline, ctx.batch)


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


# ------------------------------------------------------------------------------------------------ run records
def train_record(ctx, spec, seed):
    return read_json(os.path.join(ctx.result_dir(spec, seed), 'train.json'), {'segments': [], 'done': False})


def steps_reached(rec):
    return max([s['it'] for s in rec['segments']], default=0)


def run_invocations(work, train_dir):
    """The ``invocations.json`` entries of ``work`` during which the run of ``train_dir`` trained (by the start
    times of its ``log_train_<stamp>.txt`` files); all of them when none lines up."""
    inv = read_json(os.path.join(work, 'invocations.json'), [])
    stamps = [re.match(r'log_train_(\d{8}-\d{6})', name) for name in
              (os.listdir(train_dir) if os.path.isdir(train_dir) else [])]
    logs = [datetime.datetime.strptime(m.group(1), '%Y%m%d-%H%M%S') for m in stamps if m]
    slack = datetime.timedelta(minutes=1)

    def spans(r):
        if 'started' not in r:
            return False
        t0 = datetime.datetime.fromisoformat(r['started'])
        return any(t0 - slack <= t <= t0 + datetime.timedelta(minutes=r['minutes']) + slack for t in logs)
    used = [r for r in inv if spans(r)] or inv
    return [{k: r.get(k) for k in ('started', 'minutes', 'commit', 'jobs', 'omp_threads', 'argv')} for r in used]


def thread_layouts(rec, invocations):
    """['<jobs>×<threads>', ...] of a run's training segments (jobs: trainings at once; threads: torch threads of
    each). Segments written by older versions of the script do not record it: for those, the jobs and
    OMP_NUM_THREADS of ``invocations`` (:func:`run_invocations`)."""
    segs = rec['segments']
    found = {f"{s['jobs']}×{s['threads']}" for s in segs if 'threads' in s}
    if not segs or any('threads' not in s for s in segs):
        found |= {f"{r.get('jobs') or 1}×{r.get('omp_threads') or 'unset'}" for r in invocations}
    return sorted(found)


def segment_commits(rec):
    """The code versions (``<pdmssd version>+<commit>[-dirty]``, as each training process recorded it) of a run's
    segments, in order of first use; ``'not recorded'`` for segments written before the script recorded it."""
    return list(dict.fromkeys(s.get('commit', 'not recorded') for s in rec['segments']))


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


def step_rates(ctx, specs):
    """{spec name: [training minutes per step of each started run]}."""
    rates = {}
    for spec in specs:
        for seed in ctx.seeds(spec):
            rec = train_record(ctx, spec, seed)
            if rec['segments']:
                rates.setdefault(spec.name, []).append(sum(s['minutes'] for s in rec['segments']) /
                                                       max(1, steps_reached(rec)))
    return rates


def progress(ctx, specs, rates=None):
    """(finished runs, all runs, lines describing what is done / left, estimated minutes left). ``rates``: the
    :func:`step_rates` to estimate with (default: those of ``specs`` in ``ctx``)."""
    done, lines, left_min = 0, [], 0.0
    rates = step_rates(ctx, specs) if rates is None else rates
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


def with_convergence(ctx):
    """The full benchmark (no ``--models``) also trains the convergence run (:func:`convergence_ctx`)."""
    return not ctx.args.models


def all_progress(ctx, specs):
    """:func:`progress` of the benchmark's runs and of the convergence run, summed (lines of both)."""
    done, total, lines, left = progress(ctx, specs)
    if with_convergence(ctx):
        cctx = convergence_ctx(ctx)
        own = step_rates(cctx, [CONVERGENCE])       # until it has started: the rate of the same model at B
        d, t, more, m = progress(cctx, [CONVERGENCE], own or step_rates(ctx, [CONVERGENCE]))
        done, total, left = done + d, total + t, left + m
        lines += [f'{ln}  ({cctx.total_steps} steps: the convergence run)' for ln in more]
    return done, total, lines, left
