"""Inference latency of this tree against a baseline git revision, in fresh processes, interleaved round by round.

    python benchmarks/infer_bench.py --baseline HEAD~1 [--configs ia_ssd pdm_ssd_aux pdm_ssd] [--repeats 5]

The baseline is a temporary ``git worktree``. Its compiled ops are this tree's library when ``csrc/`` is the same
at both revisions; otherwise they are built there (``setup.py build_ext --inplace``, a few minutes), so a change of
the C++ ops is measured too. Each round runs, per config, one child process per variant, one after the other,
never two at once; a child builds the model of the config with random weights (``model_bench_inputs.build``, seed
0), fuses it as the tools do (``fuse_for_inference``, rows layout, batch 1, ``keep_freed_memory``), and times
``CALLS`` calls (after 2 warm-up calls) on the bundled real frame 000008 and on a synthetic frame of 16384 points.
The table gives the median over rounds of the children's medians, the ratio, and the largest difference of the two
variants' boxes and scores (each detection paired with the nearest of the other variant, ``model_bench.pair_delta``).
"""
import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
CONFIGS = ['ia_ssd', 'pdm_ssd_aux', 'pdm_ssd']
INPUTS = ('real', 'synthetic')
POINTS = 16384
CALLS = 7


def child(root, config, threads, out):
    """In this process, with ``root``'s code: {input: median seconds per call}; the predictions go to ``out``."""
    sys.path[:0] = [root, os.path.join(root, 'benchmarks')]
    from pdmssd.utils import common_utils
    if hasattr(common_utils, 'keep_freed_memory'):   # the tools call it (a baseline before it has none)
        common_utils.keep_freed_memory()
    import numpy as np
    import torch
    torch.set_num_threads(threads)
    from model_bench import canonical, predictor
    from model_bench_inputs import build, make_batch, real_frame_batch
    from pdmssd.models.model_utils.fuse import fuse_for_inference
    model, _, n_feat = build(config)
    fused = fuse_for_inference(model.eval())
    times, preds = {}, {}
    for what in INPUTS:
        batch = real_frame_batch(POINTS, n_feat) if what == 'real' else make_batch(POINTS, 1, n_feat)
        fn = predictor(fused, batch, 'rows')
        fn()
        pred = fn()
        t = []
        for _ in range(CALLS):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
        times[what] = statistics.median(t)
        boxes, scores, labels = canonical(pred[0])
        preds.update({f'{what}_boxes': boxes.numpy(), f'{what}_scores': scores.numpy(),
                      f'{what}_labels': labels.numpy()})
    np.savez(out, **preds)
    return times


def run_child(root, config, threads, out):
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    res = subprocess.run([sys.executable, os.path.abspath(__file__), '--child', root, config, out,
                          '--threads', str(threads)], env=env, capture_output=True, text=True, cwd=root)
    if res.returncode != 0:
        raise RuntimeError(f'infer_bench: child {root} {config} failed (exit {res.returncode}):\n'
                           f'{res.stderr[-3000:]}')
    return json.loads(res.stdout.strip().splitlines()[-1])


def prediction_delta(a, b):
    """(max abs box difference, max abs score difference) of two children's predictions per input, detections
    paired as ``model_bench.pair_delta`` pairs them; None where the two give different numbers of boxes or
    labels."""
    import torch
    sys.path.insert(0, BENCH)
    from model_bench import pair_delta
    out = {}
    for what in INPUTS:
        d = pair_delta(*(torch.as_tensor(p[f'{what}_{k}']) for p in (a, b) for k in ('boxes', 'scores', 'labels')))
        out[what] = None if d[0] is None else d
    return out


def baseline_tree(rev, tmp, log=print):
    """A worktree of ``rev`` under ``tmp`` with compiled ops: this tree's library when csrc/ is unchanged, else
    built there. Returns its path."""
    base = os.path.join(tmp, 'baseline')
    subprocess.run(['git', '-C', REPO, 'worktree', 'add', '--detach', base, rev], check=True, capture_output=True)
    same = subprocess.run(['git', '-C', REPO, 'diff', '--quiet', rev, '--', 'csrc']).returncode == 0
    libs = [f for f in os.listdir(os.path.join(REPO, 'pdmssd', 'ops')) if f.startswith('_ext') and f.endswith('.so')]
    if same and libs:
        for f in libs:
            shutil.copy(os.path.join(REPO, 'pdmssd', 'ops', f), os.path.join(base, 'pdmssd', 'ops', f))
        return base
    log(f'infer_bench: csrc/ differs at {rev}: building its ops (setup.py build_ext --inplace)')
    res = subprocess.run([sys.executable, 'setup.py', 'build_ext', '--inplace'], cwd=base, capture_output=True,
                         text=True)
    if res.returncode != 0:
        raise RuntimeError(f'infer_bench: building the ops of {rev} failed:\n{res.stderr[-3000:]}')
    return base


def table_lines(rows, meta):
    """Markdown lines: ``rows`` {config: {'baseline': [times per round], 'this tree': [...], 'delta': ...}}."""
    L = [f"Each cell: the median over {meta['repeats']} interleaved rounds of a fresh process's median of {CALLS} "
         f"calls (inference path, batch 1, {POINTS} points); {meta['threads']} threads; {meta['machine']}; load "
         f"average {meta['load']:.1f} before the runs (`python benchmarks/infer_bench.py --baseline "
         f"{meta['baseline']}`).", '',
         f"| config | input | baseline {meta['baseline']} (ms) | this tree (ms) | speed-up | max abs delta boxes / "
         "scores |", '|---|---|---|---|---|---|']
    for config, r in rows.items():
        for what in INPUTS:
            b = statistics.median(t[what] for t in r['baseline']) * 1e3
            n = statistics.median(t[what] for t in r['this tree']) * 1e3
            d = r['delta'][what]
            delta = 'different boxes' if d is None else f'{d[0]:.1e} / {d[1]:.1e}'
            L.append(f'| {config} | {what} | {b:.0f} | {n:.0f} | {b / n:.2f}x | {delta} |')
    return L


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--baseline', default='HEAD~1', help='git revision to compare with (default HEAD~1)')
    p.add_argument('--configs', nargs='+', default=CONFIGS, help='shipped config names')
    p.add_argument('--repeats', type=int, default=5, help='interleaved rounds (median)')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--child', nargs=3, metavar=('ROOT', 'CONFIG', 'OUT'), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        root, config, out = args.child
        print(json.dumps(child(root, config, args.threads, out)))
        return 0
    import numpy as np
    sys.path.insert(0, BENCH)
    from model_bench_report import machine_line
    rev = subprocess.run(['git', '-C', REPO, 'rev-parse', '--short', args.baseline], capture_output=True,
                         text=True, check=True).stdout.strip()
    load = os.getloadavg()[0]
    tmp = tempfile.mkdtemp(prefix='infer_bench_')
    rows = {c: {'baseline': [], 'this tree': []} for c in args.configs}
    try:
        roots = {'baseline': baseline_tree(rev, tmp), 'this tree': REPO}
        for r in range(args.repeats):
            for config in args.configs:
                for name, root in roots.items():
                    out = os.path.join(tmp, f'{config}_{name[:4]}.npz')
                    rows[config][name].append(run_child(root, config, args.threads, out))
            print(f'infer_bench: round {r + 1} of {args.repeats} done', file=sys.stderr, flush=True)
        for config in args.configs:
            a, b = (np.load(os.path.join(tmp, f'{config}_{n}.npz')) for n in ('base', 'this'))
            rows[config]['delta'] = prediction_delta(a, b)
    finally:
        subprocess.run(['git', '-C', REPO, 'worktree', 'remove', '--force', os.path.join(tmp, 'baseline')],
                       capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    lines = table_lines(rows, {'repeats': args.repeats, 'threads': args.threads, 'machine': machine_line(),
                               'load': load, 'baseline': rev})
    print('\n'.join(lines))
    return 0


if __name__ == '__main__':
    sys.exit(main())
