"""KITTI evaluator speed on a val-sized set (3769 frames, ~10 detections per frame), CPU only.

    python benchmarks/eval_bench.py [--frames 3769] [--repeats 3]

Synthetic but KITTI-like GT / predictions (pdmssd.datasets.kitti.eval.synthetic_annos). Prints the
first call (includes loading or compiling the numba kernels) and the median of the following
calls, for the official tables alone and with the distance / point-count breakdowns. Target: < 60 s.
"""
import argparse
import statistics
import time

from pdmssd.datasets.kitti.eval import evaluate
from pdmssd.datasets.kitti.eval.synthetic_annos import make_dataset


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--frames', type=int, default=3769)
    p.add_argument('--repeats', type=int, default=3)
    args = p.parse_args()
    t0 = time.perf_counter()
    gt, dt = make_dataset(args.frames, seed=0, max_objects=18, num_fp=4)
    n_dt = sum(len(d['name']) for d in dt)
    n_gt = sum(len(g['name']) for g in gt)
    print(f'data: {args.frames} frames, {n_gt / args.frames:.1f} GT rows and {n_dt / args.frames:.1f} '
          f'detections per frame (generated in {time.perf_counter() - t0:.1f} s)')
    classes = ['Car', 'Pedestrian', 'Cyclist']
    for label, bd in (('official tables', None), ('official + breakdowns', True)):
        times = []
        for _ in range(args.repeats + 1):
            t = time.perf_counter()
            res = evaluate(gt, dt, classes, breakdown=bd)
            times.append(time.perf_counter() - t)
        print(f'{label:>22}: first call {times[0]:6.2f} s, median of {args.repeats} more '
              f'{statistics.median(times[1:]):6.2f} s  (target < 60 s; Car 3D moderate R40 = {res.headline:.2f})')


if __name__ == '__main__':
    main()
