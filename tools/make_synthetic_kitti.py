#!/usr/bin/env python
"""Write a synthetic, ray-cast KITTI-format dataset (see docs/synthetic.md).

Example::

    python tools/make_synthetic_kitti.py --out data/synthetic_kitti --num-train 80 --num-val 20 --seed 0 --workers 2
"""
import argparse
import os
from pdmssd.utils import cli


def parse_args(argv=None):
    from pdmssd.datasets.synthetic.sensor import NUM_COLUMNS    # imports torch: after main's OMP_NUM_THREADS
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', required=True, help='output root (gets training/, testing/, ImageSets/)')
    p.add_argument('--num-train', type=int, required=True, help='frames listed in ImageSets/train.txt')
    p.add_argument('--num-val', type=int, required=True, help='frames listed in ImageSets/val.txt')
    p.add_argument('--num-test', type=int, default=0, help='frames in testing/ (no labels), ImageSets/test.txt')
    p.add_argument('--seed', type=int, default=0, help='dataset seed; frame i depends only on (seed, split, i)')
    p.add_argument('--workers', type=int, default=1, help='worker processes')
    p.add_argument('--azimuth-columns', type=int, default=NUM_COLUMNS,
                   help=f'LiDAR azimuth steps per revolution ({NUM_COLUMNS}: the mean 0.167 deg step measured on '
                        'KITTI 000008, the HDL-64E at 10 Hz; 4500 = 0.08 deg, 5 Hz mode)')
    p.add_argument('--quiet', action='store_true', help='no per-frame progress lines')
    cli.add_debug_flag(p)
    args = p.parse_args(argv)
    for name in ('num_train', 'num_val', 'num_test'):
        if getattr(args, name) < 0:
            p.error(f'--{name.replace("_", "-")} must be >= 0')
    if args.workers < 1:
        p.error('--workers must be >= 1')
    if args.azimuth_columns < 16:
        p.error('--azimuth-columns must be >= 16')
    return args


def main(argv=None):
    os.environ.setdefault('OMP_NUM_THREADS', '1')
    args = parse_args(argv)
    from pdmssd.datasets.synthetic.generate import GENERATOR_VERSION, generate_dataset

    total = args.num_train + args.num_val + args.num_test

    def log(r):
        if not args.quiet:
            split, idx, n, n_fov, n_lab, sec = r
            print(f'{split}/{idx:06d}: {n} points ({n_fov} in FOV), {n_lab} label rows, {sec:.2f} s', flush=True)

    stats = generate_dataset(args.out, args.num_train, args.num_val, seed=args.seed, num_test=args.num_test,
                             workers=args.workers, num_columns=args.azimuth_columns, log=log)
    print(f'wrote {stats["frames"]}/{total} frames (generator version {GENERATOR_VERSION}) to {args.out} in {stats["seconds"]:.1f} s '
          f'({stats["seconds"] / max(stats["frames"], 1):.3f} s/frame, {args.workers} worker(s)); '
          f'mean {stats["mean_points"]:.0f} points/frame, {stats["mean_points_fov"]:.0f} in the camera FOV; '
          f'{stats["labels"]} label rows')
    return 0


if __name__ == '__main__':
    cli.run_main(main)
