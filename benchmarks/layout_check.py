"""Does training on the rows layout learn what the channels-first layout learns? Side by side, same recipe.

    python benchmarks/layout_check.py                 # IA-SSD, 1200 steps, seeds 0 1, both layouts; writes
                                                      # docs/layout_check.md (resumable: run it again to go on)
    python benchmarks/layout_check.py --report-only   # rewrite the table from the finished runs

The rows layout (the default since it is faster, docs/performance.md) computes the same maths as the original
channels-first shared MLPs with other float rounding, and rounding alone moves a training trajectory by about as
much as a seed does. So the check is a benchmark run per layout, not a tolerance: ``benchmarks/accuracy.py
--models M --steps S --seeds ...`` once with ``PDMSSD_MLP_LAYOUT=channels_first`` and once with ``rows``, on the
same data (one folder, linked), with the same jobs x threads, and the final synthetic-val and real-split APs of
every run in one table with each layout's mean and range over seeds. Budget, seeds and models are fixed before
the runs (the defaults here); nothing is chosen on the results.
"""
import argparse
import json
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAYOUTS = ('channels_first', 'rows')
KEYS = [('Car 3D mod @0.7', 'Car_3d/moderate_R40'), ('Car BEV mod @0.7', 'Car_bev/moderate_R40'),
        ('Car 3D mod @0.5', 'Car_3d/moderate_R40_loose'), ('Ped 3D mod', 'Pedestrian_3d/moderate_R40'),
        ('Cyc 3D mod', 'Cyclist_3d/moderate_R40')]
REAL_KEYS = ('3D strict', 'BEV loose')   # Car AP_R40 moderate on the real split: 3D @0.7, BEV @0.5


def accuracy_argv(args, layout):
    return ['--models', *args.models, '--steps', str(args.steps), '--seeds', *map(str, args.seeds),
            '--jobs', str(args.jobs), '--out', os.path.join(args.out, layout),
            '--report', os.path.join(args.out, layout, 'results.md')]


def run_layout(args, layout):
    """benchmarks/accuracy.py for one layout (its own resumable work folder; the data folder is shared)."""
    out = os.path.join(args.out, layout)
    os.makedirs(out, exist_ok=True)
    shared, mine = os.path.join(args.out, 'data'), os.path.join(out, 'data')
    os.makedirs(shared, exist_ok=True)
    if not os.path.lexists(mine):
        os.symlink(os.path.relpath(shared, out), mine)
    env = {**os.environ, 'PDMSSD_MLP_LAYOUT': layout}
    cmd = [sys.executable, os.path.join(REPO, 'benchmarks', 'accuracy.py')] + accuracy_argv(args, layout)
    print(f'layout_check: PDMSSD_MLP_LAYOUT={layout} {" ".join(cmd[1:])}', flush=True)
    return subprocess.run(cmd, env=env).returncode


def finished_runs(args, layout):
    """[(model, seed, synthetic-val metrics, real-split Car APs (REAL_KEYS), minutes)] of the finished runs of
    ``layout``."""
    out = os.path.join(args.out, layout)
    works = sorted(d for d in os.listdir(out) if d.endswith(f'_{args.steps}steps')) if os.path.isdir(out) else []
    rows = []
    for work in works:
        for model in args.models:
            for seed in args.seeds:
                res = os.path.join(out, work, 'results', f'{model}_seed{seed}')
                final, real, train = (read(os.path.join(res, n)) for n in ('final.json', 'real_split.json',
                                                                            'train.json'))
                if final is None:
                    continue
                minutes = sum(s['minutes'] for s in (train or {}).get('segments', []))
                car = {} if real is None else real['real_split']['ap'].get('Car', {})
                rows.append((model, seed, final['metrics'], [car.get(k) for k in REAL_KEYS], minutes))
    return rows


def read(path):
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def fmt(v):
    return '-' if v is None else f'{v:.1f}'


def spread(vals):
    vals = [v for v in vals if v is not None]
    if not vals:
        return '-'
    return f'{sum(vals) / len(vals):.1f} ({min(vals):.1f}–{max(vals):.1f})'


def table(args):
    head = ['layout', 'model', 'seed'] + [k for k, _ in KEYS] + ['real Car 3D mod @0.7', 'real Car BEV mod @0.5',
                                                                  'train min']
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for layout in LAYOUTS:
        runs = finished_runs(args, layout)
        for model, seed, m, real, minutes in runs:
            lines.append(f'| {layout} | {model} | {seed} | ' + ' | '.join(fmt(m.get(k)) for _, k in KEYS) +
                         ' | ' + ' | '.join(fmt(v) for v in real) + f' | {minutes:.1f} |')
        if runs:
            lines.append(f'| **{layout}** | mean (min–max) | {len(runs)} runs | ' +
                         ' | '.join(spread([r[2].get(k) for r in runs]) for _, k in KEYS) +
                         ' | ' + ' | '.join(spread([r[3][i] for r in runs]) for i in range(len(REAL_KEYS))) +
                         f' | {spread([r[4] for r in runs])} |')
    return lines


def invocations(args, layout):
    """'started, minutes, commit, OMP_NUM_THREADS x jobs' of every benchmarks/accuracy.py call of ``layout``."""
    out, found = os.path.join(args.out, layout), []
    for work in sorted(os.listdir(out)) if os.path.isdir(out) else []:
        for inv in read(os.path.join(out, work, 'invocations.json')) or []:
            found.append(f'{inv["started"]}, {inv["minutes"]:.1f} min, commit {inv["commit"]}, OMP_NUM_THREADS='
                         f'{inv.get("omp_threads") or "unset"} x {inv.get("jobs")} jobs')
    return found


def write_doc(args, lines):
    import torch
    cmds = [f'`PDMSSD_MLP_LAYOUT={layout} python benchmarks/accuracy.py {" ".join(accuracy_argv(args, layout))}`'
            .replace(REPO + os.sep, '') for layout in LAYOUTS]
    text = ['# Layout check: training on rows against channels first', '',
            '_Written by `benchmarks/layout_check.py`; do not edit by hand._', '',
            '- command: `python benchmarks/layout_check.py` (it runs the two below, then writes this table)',
            '- runs: ' + '; '.join(cmds)]
    text += [f'- {layout} invocations: ' + ('; '.join(invocations(args, layout)) or 'none') for layout in LAYOUTS]
    data = os.path.join(args.out, 'data')
    for tag in sorted(os.listdir(data)) if os.path.isdir(data) else []:
        stamp = read(os.path.join(data, tag, 'synthetic_generator.json')) or {}
        text.append(f'- data (shared by both layouts): {tag}, synthetic generator version '
                    f'{stamp.get("generator_version", "unknown")}')
    text += [f'- table written by `{" ".join(["python benchmarks/layout_check.py"] + args.argv)}` with torch '
             f'{torch.__version__} on {os.cpu_count()} CPUs',
            f'- budget, seeds and models fixed before the runs: {args.steps} steps, seeds '
            f'{" ".join(map(str, args.seeds))}, {" ".join(args.models)}', '',
            'Final checkpoints, KITTI AP_R40 moderate on the synthetic val split (strict IoU unless stated) and Car '
            'on the real validation split (tests/data/kitti_real; 17 moderate Cars: AP ceiling 40.0). Rounding alone moves a trajectory by about a '
            'seed\'s spread, so read the layouts against each other through their ranges over seeds.', ''] + lines
    with open(args.doc, 'w') as f:
        f.write('\n'.join(text) + '\n')
    print(f'wrote {args.doc}')


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--models', nargs='+', default=['ia_ssd'])
    p.add_argument('--steps', type=int, default=1200)
    p.add_argument('--seeds', type=int, nargs='+', default=[0, 1])
    p.add_argument('--jobs', type=int, default=2)
    p.add_argument('--out', default=os.path.join(REPO, 'output', 'layout_check'))
    p.add_argument('--doc', default=os.path.join(REPO, 'docs', 'layout_check.md'))
    p.add_argument('--report-only', action='store_true')
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    status = 0
    if not args.report_only:
        for layout in LAYOUTS:
            status = status or run_layout(args, layout)
    lines = table(args)
    print('\n'.join(lines))
    write_doc(args, lines)
    return status


if __name__ == '__main__':
    sys.exit(main())
