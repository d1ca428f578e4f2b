#!/usr/bin/env python
"""Check a LiDAR dataset (custom layout or KITTI layout) before creating infos or training.

Example::

    python tools/validate_dataset.py --data-path data/custom --num-features 4 --point-cloud-range -70.4 -40 -3 70.4 40 1

Prints coordinate ranges, per-class box counts, empty frames, boxes with no points and every
unreadable file. Exit code 0: no error; 1: errors (or warnings with --strict); 2: bad arguments.
"""
import argparse
import json
import os
from pdmssd.utils import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--data-path', required=True, help='dataset root')
    p.add_argument('--format', choices=['auto', 'custom', 'kitti'], default='auto',
                   help='layout (auto: training/velodyne -> kitti, points/ -> custom)')
    p.add_argument('--num-features', type=int, default=4, help='columns per point in .bin files (3 + C)')
    p.add_argument('--point-cloud-range', type=float, nargs=6, default=None,
                   metavar=('XMIN', 'YMIN', 'ZMIN', 'XMAX', 'YMAX', 'ZMAX'),
                   help='also report boxes whose centre is outside this range')
    p.add_argument('--json', default=None, help='also write the report as JSON here')
    p.add_argument('--strict', action='store_true', help='warnings count as errors for the exit code')
    cli.add_debug_flag(p)
    args = p.parse_args(argv)
    if args.num_features < 3:
        p.error('--num-features must be >= 3')
    if not os.path.isdir(args.data_path):
        p.error(f'--data-path {args.data_path} is not a folder')
    return args


def main(argv=None):
    args = parse_args(argv)
    from pdmssd.datasets.validate import format_report, validate_dataset
    rep = validate_dataset(args.data_path, fmt=args.format, num_features=args.num_features,
                           point_cloud_range=args.point_cloud_range)
    print(format_report(rep))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(rep, f, indent=1)
    bad = rep['errors'] or (args.strict and rep['warnings'])
    return 1 if bad else 0


if __name__ == '__main__':
    cli.run_main(main)
