"""What ``common_utils.keep_freed_memory`` (glibc's malloc keeps freed memory in the heap) changes, side by side.

    python benchmarks/malloc_bench.py [--threads 2] [--repeats 3] [--doc docs/performance.md]

The setting is process-wide and glibc's default (an adaptive mmap threshold) cannot be restored once changed, so
each measurement runs in a fresh child process, with the default allocator or with ``keep_freed_memory()``, the
two interleaved round by round. Per case the child times the inference path (``fuse_for_inference``, rows layout,
batch 1, as benchmarks/model_bench.py) on the bundled real frame 000008 and on a synthetic frame of 16384 points,
and a training step of the CPU-sized configs (batch 2 at their points per frame, one fixed synthetic batch); each
child reports its median, the table the median over rounds. ``--doc`` writes the table between the markers of
docs/performance.md.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
sys.path.insert(0, BENCH)
sys.path.insert(0, REPO)
from model_bench_report import MALLOC_BEGIN, MALLOC_END  # noqa: E402

CASES = [('ia_ssd', 'real'), ('pdm_ssd_aux', 'real'), ('pdm_ssd', 'real'), ('ia_ssd', 'synthetic'),
         ('pdm_ssd', 'synthetic'), ('ia_ssd_cpu', 'train'), ('pdm_ssd_cpu', 'train')]
MODES = ('default', 'keep')
POINTS = 16384
CALLS = 7            # timed calls per child (after 2 warm-up calls)


def child(mode, config, what, threads):
    """Median seconds of one call of ``what`` for ``config`` in this process, allocator as ``mode``."""
    if mode == 'keep':
        from pdmssd.utils.common_utils import keep_freed_memory
        if not keep_freed_memory():
            raise SystemExit('malloc_bench: keep_freed_memory() changed nothing here (not glibc, or MALLOC_* / '
                             'GLIBC_TUNABLES / PDMSSD_KEEP_FREED_MEMORY=0 in the environment)')
    import torch
    torch.set_num_threads(threads)
    from model_bench import predictor, train_points, train_stepper
    from model_bench_inputs import build, cfg_path, make_batch, real_frame_batch
    from pdmssd.config import load_config
    from pdmssd.models.model_utils.fuse import fuse_for_inference
    if what == 'train':   # at the config's own points per frame, as tools/train.py trains it
        fn = train_stepper(config, train_points(load_config(cfg_path(config))), 2, 'default')
    else:
        model, _, n_feat = build(config)
        model.eval()
        batch = real_frame_batch(POINTS, n_feat) if what == 'real' else make_batch(POINTS, 1, n_feat)
        fn = predictor(fuse_for_inference(model), batch, 'rows')
    fn()
    fn()
    times = []
    for _ in range(CALLS):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_child(mode, config, what, threads):
    from pdmssd.utils.common_utils import MALLOC_ENV
    env = {k: v for k, v in os.environ.items() if k not in MALLOC_ENV}
    env.update(OMP_NUM_THREADS=str(threads), PDMSSD_KEEP_FREED_MEMORY='1')
    res = subprocess.run([sys.executable, __file__, '--child', mode, config, what, '--threads', str(threads)],
                         env=env, capture_output=True, text=True, cwd=REPO)
    if res.returncode != 0:
        raise RuntimeError(f'malloc_bench: child {mode} {config} {what} failed:\n{res.stderr[-3000:]}')
    return json.loads(res.stdout.strip().splitlines()[-1])['s']


def table_lines(rows, meta):
    L = [f'Each cell: the median over {meta["repeats"]} interleaved rounds of a fresh process\'s median of '
         f'{CALLS} calls; {meta["threads"]} threads; {meta["machine"]}; load average {meta["load"]:.1f} before '
         'the runs (`python benchmarks/malloc_bench.py`).', '',
         '| config | what | glibc default (ms) | keep_freed_memory (ms) | speed-up |', '|---|---|---|---|---|']
    names = {'real': 'inference path, real frame 000008', 'synthetic': f'inference path, synthetic {POINTS} points',
             'train': 'training step, batch 2, one fixed batch'}
    for (config, what), t in rows.items():
        L.append(f'| {config} | {names[what]} | {t["default"] * 1e3:.0f} | {t["keep"] * 1e3:.0f} | '
                 f'{t["default"] / t["keep"]:.2f}x |')
    return L


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--repeats', type=int, default=3, help='interleaved rounds (median)')
    p.add_argument('--cases', nargs='*', default=None, help='CONFIG:WHAT pairs (default: all of CASES)')
    p.add_argument('--doc', default=None, help='markdown file with the malloc-bench markers')
    p.add_argument('--child', nargs=3, metavar=('MODE', 'CONFIG', 'WHAT'), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps({'s': child(*args.child, args.threads)}))
        return None
    cases = [tuple(c.split(':')) for c in args.cases] if args.cases else CASES
    load = os.getloadavg()[0]
    runs = {c: {m: [] for m in MODES} for c in cases}
    for r in range(args.repeats):
        for c in cases:
            for m in (MODES if r % 2 == 0 else MODES[::-1]):   # alternate which mode goes first
                runs[c][m].append(run_child(m, *c, args.threads))
            print(f'round {r}: {c[0]} {c[1]}: ' + '  '.join(f'{m} {runs[c][m][-1] * 1e3:.1f} ms' for m in MODES),
                  flush=True)
    rows = {c: {m: statistics.median(v) for m, v in runs[c].items()} for c in cases}
    from model_bench_report import machine_line
    lines = table_lines(rows, {'repeats': args.repeats, 'threads': args.threads, 'machine': machine_line(),
                               'load': load})
    print('\n'.join(lines))
    if args.doc:
        from doc_tables import write_between_markers
        write_between_markers(args.doc, MALLOC_BEGIN, MALLOC_END, lines)
    return rows


if __name__ == '__main__':
    main()
