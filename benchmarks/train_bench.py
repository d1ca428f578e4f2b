"""Training speed with ``tools/train.py`` itself: seconds per step of this tree against a baseline git revision,
measured side by side in interleaved rounds.

    python benchmarks/train_bench.py                                  # vs 68ccd08, ia_ssd_cpu, 3 rounds
    python benchmarks/train_bench.py --baseline HEAD~3 --data output/accuracy/data/<set> --doc docs/performance.md

Each round runs ``tools/train.py --workers 0 --batch_size 2 --max_iters STEPS --skip_eval`` once per variant (the
baseline is a temporary ``git worktree``; each run in a fresh output folder, so nothing resumes), one after the
other, never two at once. A run's speed is its fastest ``--log_interval`` (20-step) interval, read from the
timestamps of its log lines, the first interval (start-up, first batches) left out: the least disturbed stretch of
a run on a shared machine. The table gives every round and the median over rounds, and the loss the log prints at
the last logged step of each variant (the same data and seed; a baseline with another recipe shows another loss).
"""
import argparse
import datetime
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
sys.path.insert(0, BENCH)

from doc_tables import write_between_markers  # noqa: E402

BASELINE = '68ccd08'   # the code of 2026-12-13, the reference of the training-speed target
LOG_INTERVAL = 20      # tools/train.py's default --log_interval: one log line per 20 steps
DOC_BEGIN = '<!-- train bench: written by benchmarks/train_bench.py --doc, do not edit by hand -->'
DOC_END = '<!-- end of train bench -->'
_LINE = re.compile(r'^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) .* it (\d+): loss=([-+0-9.eE]+|nan)')


def step_times(log_text):
    """[(step, seconds per step since the previous log line, loss)] from a tools/train.py log."""
    marks = []
    for line in log_text.splitlines():
        m = _LINE.match(line)
        if m:
            marks.append((int(m.group(2)), datetime.datetime.strptime(m.group(1), '%Y-%m-%d %H:%M:%S,%f'),
                          float(m.group(3))))
    return [(b[0], (b[1] - a[1]).total_seconds() / (b[0] - a[0]), b[2]) for a, b in zip(marks, marks[1:])
            if b[0] > a[0]]


def run_train(root, args, out, threads):
    """Run ``root``'s tools/train.py once at ``threads`` threads; return (fastest interval s/step, last logged
    loss)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=root)
    cmd = [sys.executable, os.path.join(root, 'tools', 'train.py'), '--cfg_file', args.cfg, '--workers', '0',
           '--batch_size', '2', '--data_path', args.data, '--output_dir', out, '--max_iters', str(args.steps),
           '--skip_eval']
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=root)
    logs = [os.path.join(d, f) for d, _, fs in os.walk(out) for f in fs if f.startswith('log_train')]
    if res.returncode != 0 or not logs:
        raise RuntimeError(f'train_bench: {root} tools/train.py failed (exit {res.returncode}):\n'
                           f'{res.stderr[-3000:]}')
    with open(logs[0]) as f:
        times = step_times(f.read())
    if len(times) < 2:
        raise RuntimeError(f'train_bench: {logs[0]} has {len(times) + 1} step lines; raise --steps above '
                           f'{2 * LOG_INTERVAL}')
    return min(t for _, t, _ in times[1:]), times[-1][2]


def table_lines(rounds, meta):
    """Markdown lines of the comparison (``rounds``: {(variant, threads): [(s/step, loss)]}, the baseline's label
    in ``meta['baseline_label']``, the thread counts in ``meta['threads']``, the first being the reference)."""
    med = {k: statistics.median(t for t, _ in v) for k, v in rounds.items()}
    threads = meta['threads']
    L = [f"`tools/train.py --cfg_file {meta['cfg']} --workers 0 --batch_size 2 --max_iters {meta['steps']}` on "
         f"{meta['frames']}, OMP_NUM_THREADS {' and '.join(map(str, threads))}, {meta['repeats']} interleaved "
         f"rounds; per run its fastest {LOG_INTERVAL}-step interval (the first left out); {meta['machine']}; load "
         f"average {meta['load']:.1f} before the runs.", '',
         '| variant | threads | s/step per round | median s/step | loss at the last logged step |',
         '|---|---|---|---|---|']
    for (name, n), v in rounds.items():
        L.append(f"| {name} | {n} | {' · '.join(f'{t:.3f}' for t, _ in v)} | {med[name, n]:.3f} | "
                 f"{' · '.join(f'{loss:.4g}' for _, loss in v)} |")
    L.append('')
    base = meta['baseline_label']
    for n in threads:
        L.append(f"- {n} thread{'s' if n > 1 else ''}: **{med[base, n] / med['this tree', n]:.2f}x** the baseline's "
                 f"speed per step ({med[base, n]:.3f} s -> {med['this tree', n]:.3f} s).")
    if len(threads) > 1:
        best = min(threads, key=lambda n: med['this tree', n])
        L.append(f"- this tree at its fastest thread count ({best}) against the baseline at {threads[0]}: "
                 f"**{med[base, threads[0]] / med['this tree', best]:.2f}x**.")
    return L


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--baseline', default=BASELINE, help=f'git revision to compare with (default {BASELINE})')
    p.add_argument('--cfg', default='cfgs/kitti_models/ia_ssd_cpu.yaml', help='model config, relative to the repo')
    p.add_argument('--data', default=None, help='KITTI-format root with infos and GT database (default: '
                   'output/train_bench, generated)')
    p.add_argument('--make-data', action='store_true', help='generate --frames synthetic frames into --data first')
    p.add_argument('--frames', type=int, default=120, help='frames to generate (no --data, or --make-data)')
    p.add_argument('--steps', type=int, default=140, help='optimizer steps per run (a multiple of 20)')
    p.add_argument('--repeats', type=int, default=3, help='interleaved rounds (median)')
    p.add_argument('--threads', type=int, nargs='+', default=[2], help='OMP_NUM_THREADS of the runs; several: each '
                   'variant runs at each, the first is the reference')
    p.add_argument('--doc', default=None, help='markdown file with the train-bench markers to write the table into')
    args = p.parse_args(argv)
    if args.steps < 3 * LOG_INTERVAL:
        p.error(f'--steps must be at least {3 * LOG_INTERVAL}')
    if args.data is None or args.make_data:
        from synthetic_frames import make_frames   # synthetic frames with infos and the GT database
        args.data = args.data or os.path.join(REPO, 'output', 'train_bench')
        make_frames(args.data, args.frames, 0)
    args.data = os.path.abspath(args.data)
    load = os.getloadavg()[0]
    tmp = tempfile.mkdtemp(prefix='train_bench_')
    base = os.path.join(tmp, 'baseline')
    subprocess.run(['git', '-C', REPO, 'worktree', 'add', '--detach', base, args.baseline], check=True,
                   capture_output=True)
    ext = [f for f in os.listdir(os.path.join(REPO, 'pdmssd', 'ops')) if f.startswith('_ext') and f.endswith('.so')]
    for f in ext:   # the baseline's ops build from the same sources; the compiled library is not in git
        shutil.copy(os.path.join(REPO, 'pdmssd', 'ops', f), os.path.join(base, 'pdmssd', 'ops', f))
    rev = subprocess.run(['git', '-C', REPO, 'rev-parse', '--short', args.baseline], capture_output=True,
                         text=True).stdout.strip()
    label = f'baseline ({rev})'
    rounds = {(name, n): [] for name in (label, 'this tree') for n in args.threads}
    try:
        for r in range(args.repeats):
            for (name, n), runs in rounds.items():
                out = os.path.join(tmp, f'run_{r}_{n}_{name[:4]}')
                runs.append(run_train(base if name == label else REPO, args, out, n))
                shutil.rmtree(out, ignore_errors=True)
    finally:
        subprocess.run(['git', '-C', REPO, 'worktree', 'remove', '--force', base], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    from model_bench_report import machine_line
    meta = {'cfg': args.cfg, 'steps': args.steps, 'threads': args.threads, 'repeats': args.repeats,
            'frames': os.path.relpath(args.data, REPO) if args.data.startswith(REPO) else args.data,
            'machine': machine_line(), 'load': load, 'baseline_label': label}
    lines = table_lines(rounds, meta)
    print('\n'.join(lines))
    if args.doc:
        write_between_markers(args.doc, DOC_BEGIN, DOC_END, lines)
    return 0


if __name__ == '__main__':
    sys.exit(main())
