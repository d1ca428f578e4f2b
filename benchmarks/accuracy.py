"""Synthetic accuracy benchmark: IA-SSD, PDM-SSD(A) and PDM-SSD(J) trained under one recipe, with the ablations.

    python benchmarks/accuracy.py                          # full run (resumable), writes docs/results.md
    python benchmarks/accuracy.py --budget-minutes 100     # stops cleanly after ~100 min; run it again to go on
    python benchmarks/accuracy.py --quick                  # ~2 min smoke run, report in <out>/quick_*/

Every training is a ``tools/train.py`` run folder (resumed from its newest checkpoint); every evaluation is
cached as JSON next to it, so running the command again skips finished work and continues unfinished runs.
The run plan (scale, model variants, recipe, run folders, cached records) is in ``accuracy_plan.py``;
evaluation, cost and sim-to-real are in ``accuracy_eval.py``; the report (tables: ``accuracy_report.py``; learning
curves: ``accuracy_curves.py``) is always rewritten from the cached results.
See docs/benchmark.md.
"""
import argparse
import contextlib
import datetime
import math
import os
import sys
import time

STARTED = time.time()   # before the imports below: the command line's wall time counts them too

from accuracy_eval import evaluate_run, update_cost, update_sim_to_real  # noqa: E402
from accuracy_plan import (CONVERGENCE, HEADLINE, MAIN, REPO, Ctx, all_progress, all_specs,  # noqa: E402
                           check_same_recipe, convergence_ctx, make_ctx, quiet, read_json, recipe_sets,
                           steps_reached, train_record, with_convergence, write_json)
from accuracy_report import metric, per_seed, stat, write_report  # noqa: E402
from stopping import Stopped, active, install, run_processes  # noqa: E402
from tool_modules import load_tool  # noqa: E402

from pdmssd.utils.provenance import git_commit  # noqa: E402

_TOOLS = {}


def tool(name):
    """``tools/<name>.py`` as a module, imported once."""
    if name not in _TOOLS:
        _TOOLS[name] = load_tool(name)
    return _TOOLS[name]


# ------------------------------------------------------------------------------------------------ data
def retire_old_generator_runs(ctx):
    """Runs trained on data of an older synthetic generator do not count: when ``ctx.data_dir`` was made by
    another generator version, move ``ctx.work`` aside (kept, named after that version; :func:`make_data` then
    regenerates the data). Returns the new folder or None."""
    from pdmssd.datasets.synthetic.generate import dataset_generator_version, stale_reason
    if not (os.path.isdir(ctx.data_dir) and os.path.isdir(ctx.work)):
        return None
    why = stale_reason(ctx.data_dir)
    if why is None:
        return None
    old, k = f'{ctx.work}_generator_v{dataset_generator_version(ctx.data_dir)}', 1
    while os.path.exists(old if k == 1 else f'{old}_{k}'):
        k += 1
    old = old if k == 1 else f'{old}_{k}'
    os.rename(ctx.work, old)
    print(f'{why}: its runs moved from {ctx.work} to {old}; the data is regenerated and the runs start again',
          flush=True)
    return old


def make_data(ctx):
    """Synthetic train/val frames with infos and the GT database, generated once (stamped)."""
    s = ctx.scale
    stamp_path = os.path.join(ctx.data_dir, 'benchmark_stamp.json')
    stamp = {'train': s.train_frames, 'val': s.val_frames, 'seed': s.data_seed, 'columns': s.lidar_columns}
    have = read_json(stamp_path, {})
    from pdmssd.datasets.synthetic.generate import generate_dataset, stale_reason
    if all(have.get(k) == v for k, v in stamp.items()):
        why = stale_reason(ctx.data_dir)
        if why is None:
            return False
        print(f'  data: {why}: regenerating it', flush=True)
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


# ------------------------------------------------------------------------------------------------ training
def train_argv(ctx, spec, seed):
    return ['--cfg_file', spec.cfg_file, '--data_path', ctx.data_dir, '--output_dir', os.path.join(ctx.work, 'train'),
            '--extra_tag', ctx.run_id(spec, seed), '--batch_size', str(ctx.batch), '--epochs', str(ctx.epochs),
            '--workers', '0', '--seed', str(seed), '--device', ctx.args.device, '--skip_eval', '--no_progress',
            '--log_interval', '50', '--ckpt_save_interval', str(ctx.epochs), '--max_ckpt_save_num', '1000'] \
        + (['--compile'] if getattr(ctx.args, 'compile', False) else [])


def train_run(ctx, spec, seed):
    """Train one run to the step budget in segments that end at its curve steps (one checkpoint each).
    Returns True when the run is finished, False when the time budget stopped it.

    Each segment is recorded in ``train.json`` (steps reached, minutes, the commit its training process ran), also
    one that a signal stopped: its checkpoint is written, and :class:`stopping.Stopped` is raised once the record
    is."""
    path = os.path.join(ctx.result_dir(spec, seed), 'train.json')
    rec = train_record(ctx, spec, seed)
    if rec['done']:
        return True
    train_tool = tool('train')
    sets = recipe_sets() + list(spec.sets)
    stop = active()
    for target in ctx.curve_steps(spec):
        if steps_reached(rec) >= target:
            continue
        left = ctx.minutes_left()
        if left <= 0:
            return False
        argv = train_argv(ctx, spec, seed) + ['--max_iters', str(target)]
        if math.isfinite(left):
            argv += ['--max_minutes', f'{left:.3f}']
        with stop or contextlib.nullcontext():   # a signal from here on stops the training, then is raised
            t0 = time.time()
            with quiet(os.path.join(ctx.train_dir(spec, seed), 'console.txt')):
                ret = train_tool.main(argv + ['--set', *sets], stop_signals=stop)
            it = int(ret['state'].it)
            import torch
            rec['segments'].append({'it': it, 'minutes': (time.time() - t0) / 60, 'reason': ret['reason'],
                                    'checkpoint': os.path.basename(ret['last_ckpt'] or ''),
                                    'commit': ret['code_version'],
                                    'jobs': max(1, ctx.args.jobs), 'threads': torch.get_num_threads()})
            rec['done'] = it >= ctx.total_steps
            write_json(path, rec)
            print(f'    {ctx.run_id(spec, seed)}: step {it}/{ctx.total_steps} '
                  f'({rec["segments"][-1]["minutes"]:.1f} min, {ret["reason"]})', flush=True)
        if stop is None:       # called without main's handlers: the training's own stopped it
            train_tool.stop_if_signalled(ret)
        if it < target:
            return False
    return rec['done']


# ------------------------------------------------------------------------------------------------ main
def work_order(ctx, specs):
    """[(ctx, spec, seed)], seed-major: every main model of seed 0, then of seed 1, ..., then the convergence run,
    then the ablations seed-major; so that a budget-stopped benchmark has the main comparison first."""
    main = [(ctx, s, seed) for seed in ctx.scale.seeds for s in specs if s.group == 'main']
    conv = [(convergence_ctx(ctx), CONVERGENCE, ctx.scale.seeds[0])] if with_convergence(ctx) else []
    abl = [(ctx, s, seed) for seed in ctx.scale.seeds for s in specs if s.group != 'main' and seed in ctx.seeds(s)]
    return main + conv + abl


def do_run(ctx, spec, seed):
    """Train and evaluate one run; False when the budget stopped it."""
    ok = train_run(ctx, spec, seed) and evaluate_run(ctx, spec, seed)
    if not ok:
        print(f'  time budget reached at {ctx.run_id(spec, seed)}; run the same command again to continue',
              flush=True)
    return ok


BUDGET_STOPPED = 3   # exit status of a worker whose run the time budget stopped (0: finished)


def _worker(payload):
    """One run in a worker process (:func:`stopping.run_processes`): its exit status."""
    ctx, spec, seed, threads = payload     # ctx without its caches (they stay in the parent)
    import torch
    torch.set_num_threads(threads)
    return 0 if do_run(ctx, spec, seed) else BUDGET_STOPPED


def do_runs(ctx, order):
    """All runs in ``order``: one after the other in this process, or ``--jobs`` at a time, each in its own worker
    process with its share of the CPU threads. Returns True when every run finished.

    A signal stops the training in progress (checkpointed and recorded, every worker's) and starts no further run;
    the workers are waited for, then :class:`stopping.Stopped` is raised (exit status 143 / 130)."""
    jobs = max(1, ctx.args.jobs)
    if jobs == 1:
        for run_ctx, spec, seed in order:
            if not do_run(run_ctx, spec, seed):
                return False                                            # stops at the first budget stop
            record_invocation(ctx)
        return True
    threads = max(1, (os.cpu_count() or 1) // jobs)

    def bare(c):
        return Ctx(c.args, c.scale, c.out, c.data_dir, c.work, c.report, c.curves_png, c.deadline, c.batch)
    codes = run_processes(_worker, [(bare(c), spec, seed, threads) for c, spec, seed in order], jobs, active(),
                          ok=(0, BUDGET_STOPPED), on_exit=lambda i, code: record_invocation(ctx))
    signalled = sorted({c for c in codes if c in (130, 143)})
    if signalled:       # a worker was signalled on its own: the invocation stops as if it had been
        raise Stopped('SIGTERM' if 143 in signalled else 'SIGINT')
    failed = [(ctx.run_id(spec, seed), c) for (_, spec, seed), c in zip(order, codes)
              if c not in (None, 0, BUDGET_STOPPED)]
    if failed:
        raise SystemExit('accuracy: ' + ', '.join(f'run {r} failed (worker exit status {c})' for r, c in failed) +
                         '; its error is printed above')
    return all(c == 0 for c in codes)


def record_invocation(ctx):
    """Write this invocation's entry of ``invocations.json`` (start, minutes so far, commit, command, threads).
    Called at the start, after every run and on the way out (also after a signal), so that a stopped invocation
    counts in the wall time. The entry is created once, with the commit the invocation started on (the code it
    runs, not the checkout's later state); later calls only update its minutes, and other entries are never
    touched."""
    t0 = ctx.cache.setdefault('t0', time.time())
    path = os.path.join(ctx.work, 'invocations.json')
    inv = read_json(path, [])
    if 'invocation' not in ctx.cache:
        ctx.cache['invocation'] = len(inv)
        inv.append({'started': datetime.datetime.fromtimestamp(t0).isoformat(timespec='seconds'), 'minutes': 0.0,
                    'commit': git_commit(), 'argv': ctx.args.argv,
                    'omp_threads': os.environ.get('OMP_NUM_THREADS'), 'jobs': ctx.args.jobs})
    inv[ctx.cache['invocation']]['minutes'] = (time.time() - t0) / 60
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
    p.add_argument('--compile', action='store_true', help='train with tools/train.py --compile (torch.compile; '
                   'off by default, docs/training.md)')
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


def main(argv=None, started=None):
    """The benchmark; returns a dict (finished, report, done, total). A SIGTERM / SIGINT ends it cleanly (see
    :func:`do_runs`) with :class:`stopping.Stopped`, a ``SystemExit`` of status 143 / 130. ``started``: when the
    invocation began (default: now), for its wall time."""
    args = parse_args(argv)
    t0 = time.time() if started is None else started
    stop = install()
    try:
        return run_benchmark(args, t0, stop)
    except Stopped as err:
        print(f'\nstopped by {err.signal_name}: every training in progress wrote its checkpoint and was recorded; '
              f'run the same command again to continue', flush=True)
        raise
    finally:
        stop.uninstall()


def run_benchmark(args, t0, stop):
    ctx = make_ctx(args)
    ctx.cache['t0'] = t0
    specs = all_specs(ctx.scale, args.models)
    check_same_recipe(specs)
    if not args.report_only:
        retire_old_generator_runs(ctx)
        if with_convergence(ctx):
            retire_old_generator_runs(convergence_ctx(ctx))
    order = work_order(ctx, specs)
    done, total, lines, left = all_progress(ctx, specs)
    conv = f' (the convergence run {2 * ctx.total_steps})' if with_convergence(ctx) else ''
    print(f'accuracy benchmark ({ctx.scale.name}): {len(specs)} variants, {len(order)} runs, '
          f'{ctx.total_steps} steps each{conv}; {done}/{total} runs done, ~{left:.0f} min of training left (summed '
          f'over runs); work in {ctx.work}', flush=True)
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
        with stop:      # a signal now waits until the invocation's record and the report are written
            if not args.report_only:
                record_invocation(ctx)      # before the report (its header gives the wall time) and after
            path = write_report(ctx, specs)
            if not args.report_only:
                record_invocation(ctx)
    done, total, _, left = all_progress(ctx, specs)
    print(f'\n{done}/{total} runs done' + ('' if done == total else f', ~{left:.0f} min of training left') +
          f'; this invocation {(time.time() - t0) / 60:.1f} min; report: {path}')
    for spec in MAIN:
        print(f'  {spec.label:<12} {HEADLINE} {stat(per_seed(ctx, spec, metric(HEADLINE)))}   '
              f'recall@0.7 {stat(per_seed(ctx, spec, metric("recall/rcnn_0.7")), 100)}')
    return {'finished': finished and done == total, 'report': path, 'done': done, 'total': total}


def cli_main(argv):
    """The command line: exit status 0 (finished or stopped by the budget), 143 / 130 (stopped by SIGTERM /
    SIGINT), 1 with one ``error:`` line."""
    main(argv, started=STARTED)
    return 0


if __name__ == '__main__':
    from pdmssd.utils import cli
    cli.run_main(cli_main)
