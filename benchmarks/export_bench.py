"""Latency of the exported detector (tools/export.py: AOTInductor package) against the eager fused model.

    python benchmarks/export_bench.py --write-docs          # both CPU configs, 2 threads -> docs/deploy.md

Per config: seeded random weights (``--seed``; latency does not depend on the weight values), the bundled KITTI
frame 000008 sampled as ``Detector.predict`` samples it, then, batch 1, one interleaved series of

* ``eager``: ``Detector.inference_model`` (BatchNorm folded) on the collated batch, post-processing included;
* ``package``: the AOTInductor package (``aoti_load_package``) on the same points.

Medians over ``--repeats`` rounds after ``--warmup``; the machine load (1-minute load average) is read before
and after. The table also gives the export and compile seconds and the package's largest deviation from
``Detector.predict`` on that frame. ``--write-docs`` writes it between the markers in docs/deploy.md.
"""
import argparse
import os
import sys
import tempfile
import time
import warnings

import numpy as np
import torch

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
sys.path[:0] = [REPO, BENCH]

from doc_tables import write_between_markers  # noqa: E402
from model_bench import interleaved  # noqa: E402
from model_bench_report import machine_line  # noqa: E402
from tool_modules import load_tool  # noqa: E402

export_tool = load_tool('export')   # tools/export.py

DOC = os.path.join(REPO, 'docs', 'deploy.md')
TABLE_BEGIN = '<!-- export latency table: written by benchmarks/export_bench.py, do not edit by hand -->'
TABLE_END = '<!-- end of export latency table -->'
FRAME = os.path.join(REPO, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
CONFIGS = ['ia_ssd_cpu', 'pdm_ssd_cpu']


def load_average():
    return os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')


def bench_config(name, folder, repeats, warmup, seed):
    """One config: export + package, then the interleaved eager / package series. Returns the table row dict."""
    from pdmssd.api import Detector
    from pdmssd.models import load_data_to_device
    torch.manual_seed(seed)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', UserWarning)     # random initial weights: on purpose
        det = Detector(os.path.join(REPO, 'cfgs', 'kitti_models', f'{name}.yaml'))
    points = export_tool.sampled_points(det, FRAME, '000008')
    t0 = time.perf_counter()
    program = export_tool.export_program(det, points)
    t1 = time.perf_counter()
    path = export_tool.save_package(program, os.path.join(folder, f'{name}.pt2'))
    t2 = time.perf_counter()
    run = torch._inductor.aoti_load_package(path)
    ref = det.predict(FRAME, frame_id='000008')
    boxes, scores, labels = (t.numpy() for t in run(points))
    same = boxes.shape == ref['boxes'].shape and np.array_equal(labels, ref['labels'])
    batch = det.frames.template.collate_batch([det.frames.prepare(det.load_points(FRAME), '000008')])
    load_data_to_device(batch, det.device)

    def eager():
        with torch.no_grad():
            det.inference_model(dict(batch))

    times = interleaved({'eager': eager, 'package': lambda: run(points)}, repeats, warmup)
    return {'config': name, 'points': len(points), 'boxes': len(ref['boxes']), 'eager_ms': 1e3 * times['eager'],
            'package_ms': 1e3 * times['package'], 'export_s': t1 - t0, 'compile_s': t2 - t1,
            'box_diff': float(np.abs(boxes - ref['boxes']).max()) if same and len(boxes) else None,
            'score_diff': float(np.abs(scores - ref['scores']).max()) if same and len(scores) else None,
            'labels_equal': bool(same), 'size_mb': os.path.getsize(path) / 2 ** 20}


def table(rows, threads, repeats, loads):
    def diff(v):
        return 'count differs' if v is None else f'{v:.1e}'
    lines = [f'Measured {time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())} on {machine_line()}; {threads} threads, '
             f'batch 1, median of {repeats} interleaved rounds; 1-minute load average {loads[0]:.1f} before, '
             f'{loads[1]:.1f} after, on {os.cpu_count()} cores (the benchmark itself accounts for up to '
             f'{threads}; more means other programs shared the cores).', '',
             '| config | points | boxes | eager fused model (ms) | .pt2 package (ms) | speed-up | export (s) | '
             'AOTInductor compile (s) | package (MB) | max abs diff boxes / scores vs predict | labels equal |',
             '|---|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f'| {r["config"]} | {r["points"]} | {r["boxes"]} | {r["eager_ms"]:.1f} | {r["package_ms"]:.1f} | '
                     f'{r["eager_ms"] / r["package_ms"]:.2f}x | {r["export_s"]:.1f} | {r["compile_s"]:.0f} | '
                     f'{r["size_mb"]:.1f} | {diff(r["box_diff"])} / {diff(r["score_diff"])} | '
                     f'{"yes" if r["labels_equal"] else "NO"} |')
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--configs', nargs='+', choices=CONFIGS, default=CONFIGS)
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--repeats', type=int, default=20)
    p.add_argument('--warmup', type=int, default=3)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--write-docs', action='store_true', help=f'write the table into {os.path.relpath(DOC, REPO)}')
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    load_start = load_average()
    with tempfile.TemporaryDirectory() as folder:
        rows = [bench_config(name, folder, args.repeats, args.warmup, args.seed) for name in args.configs]
    lines = table(rows, args.threads, args.repeats, (load_start, load_average()))
    print('\n'.join(lines))
    if args.write_docs:
        write_between_markers(DOC, TABLE_BEGIN, TABLE_END, lines)
        print(f'wrote {DOC}')
    return rows


if __name__ == '__main__':
    main()
