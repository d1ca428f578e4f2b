"""Training data pipeline speed: milliseconds per training frame (read, FOV, GT sampling, augmentation, point
sampling) of this tree against a baseline git revision, with a check that both produce the same frames.

    python benchmarks/data_bench.py                          # vs HEAD, 40 synthetic frames, 5 interleaved rounds
    python benchmarks/data_bench.py --baseline c5b72f8 --data output/accuracy/data/<set> --frames 100

Each round runs one child process per variant (the baseline is a temporary ``git worktree``); a child loads
every frame twice, as training epochs 0 and 1 (epoch 0 reads the GT database from disk, epoch 1 can use what a
process keeps in memory), with the per-frame seeds of the training loader, and reports its times and a hash of
every frame's points, boxes and names. The table gives the medians over rounds and whether the hashes agree.
With ``OMP_NUM_THREADS`` unset the children run with 1 thread, as DataLoader workers do.
"""
import argparse
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def child(args):
    """Time the frames of one variant (the package at ``args.root``); print one JSON line."""
    sys.path.insert(0, args.root)
    import logging
    import numpy as np
    import pdmssd
    if not os.path.abspath(pdmssd.__file__).startswith(os.path.abspath(args.root) + os.sep):
        raise RuntimeError(f'data_bench: imported {pdmssd.__file__}, not the package of {args.root}')
    from pdmssd.config import load_config
    from pdmssd.datasets.dataloader import SeededDataset, build_dataset
    from pdmssd.utils.common_utils import derive_seed
    cfg = load_config(os.path.join(args.root, args.cfg))
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True, root_path=args.data,
                       logger=logging.getLogger('data_bench'))
    n = min(args.frames, len(ds))
    seeded = SeededDataset(ds)
    out = {'epochs': [], 'hash': hashlib.sha256()}
    for epoch in range(2):
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            d = seeded[(i, derive_seed(0, epoch, i))]
            times.append(time.perf_counter() - t0)
            for key in ('points', 'gt_boxes', 'gt_names'):
                out['hash'].update(np.ascontiguousarray(d[key]).tobytes() if key in d else b'-')
        out['epochs'].append(1e3 * sum(times) / n)
    print(json.dumps({'ms': out['epochs'], 'hash': out['hash'].hexdigest(), 'frames': n}))


def run_child(root, args):
    env = dict(os.environ)
    env.setdefault('OMP_NUM_THREADS', '1')
    env['PYTHONPATH'] = root
    cmd = [sys.executable, os.path.abspath(__file__), '--child', '--root', root, '--cfg', args.cfg,
           '--data', args.data, '--frames', str(args.frames)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=root)
    if res.returncode != 0:
        raise RuntimeError(f'data_bench child ({root}) failed:\n{res.stderr[-3000:]}')
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--baseline', default='HEAD', help='git revision to compare with (default HEAD)')
    p.add_argument('--cfg', default='cfgs/kitti_models/ia_ssd_cpu.yaml', help='model config (its DATA_CONFIG)')
    p.add_argument('--data', default=None, help='KITTI-format root with infos and GT database '
                   '(default: output/data_bench, generated)')
    p.add_argument('--make-data', action='store_true', help='generate --frames synthetic frames into --data first')
    p.add_argument('--frames', type=int, default=40)
    p.add_argument('--repeats', type=int, default=5, help='interleaved rounds (median)')
    p.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    p.add_argument('--root', default=REPO, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args)
    if args.data is None or args.make_data:
        sys.path.insert(0, REPO)
        from synthetic_frames import make_frames   # synthetic frames with infos and the GT database
        args.data = args.data or os.path.join(REPO, 'output', 'data_bench')
        make_frames(args.data, args.frames, 0)
    args.data = os.path.abspath(args.data)
    tmp = tempfile.mkdtemp(prefix='data_bench_')
    base = os.path.join(tmp, 'baseline')
    subprocess.run(['git', '-C', REPO, 'worktree', 'add', '--detach', base, args.baseline], check=True,
                   capture_output=True)
    try:
        rounds = {'baseline': [], 'this tree': []}
        for _ in range(args.repeats):
            for name, root in (('baseline', base), ('this tree', REPO)):
                rounds[name].append(run_child(root, args))
    finally:
        subprocess.run(['git', '-C', REPO, 'worktree', 'remove', '--force', base], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    rev = subprocess.run(['git', '-C', REPO, 'rev-parse', '--short', args.baseline], capture_output=True,
                         text=True).stdout.strip()
    load = os.getloadavg()[0]
    print(f'data pipeline, {args.cfg}, {rounds["baseline"][0]["frames"]} frames of {args.data}, '
          f'{args.repeats} interleaved rounds (median), OMP_NUM_THREADS={os.environ.get("OMP_NUM_THREADS", "1")}, '
          f'load average {load:.1f} on {os.cpu_count()} cores')
    print('| variant | epoch 0 ms/frame | epoch 1 ms/frame |')
    print('|---|---|---|')
    med = {}
    for name, rs in rounds.items():
        med[name] = [statistics.median(r['ms'][e] for r in rs) for e in range(2)]
        label = f'baseline ({rev})' if name == 'baseline' else name
        print(f'| {label} | {med[name][0]:.1f} | {med[name][1]:.1f} |')
    ratio = [med['baseline'][e] / med['this tree'][e] for e in range(2)]
    print(f'| speed-up | {ratio[0]:.2f}x | {ratio[1]:.2f}x |')
    hashes = {r['hash'] for rs in rounds.values() for r in rs}
    print('identical frames (points, boxes, names) in every run:', 'yes' if len(hashes) == 1 else
          f'NO ({len(hashes)} different hashes)')
    return 0 if len(hashes) == 1 else 1


if __name__ == '__main__':
    sys.exit(main())
