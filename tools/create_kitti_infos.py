#!/usr/bin/env python
"""Create KITTI infos pkls and the GT database (OpenPCDet structure; see docs/data.md).

Example::

    python tools/create_kitti_infos.py --data-path data/kitti --workers 4

Writes kitti_infos_{train,val,trainval,test}.pkl (test only if testing/ and ImageSets/test.txt exist),
gt_database/*.bin and kitti_dbinfos_train.pkl into --save-path (default: --data-path).
"""
import argparse
import logging
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--data-path', required=True, help='KITTI root with ImageSets/, training/ [, testing/]')
    p.add_argument('--save-path', default=None, help='output folder (default: --data-path)')
    p.add_argument('--workers', type=int, default=4, help='threads for reading frames')
    p.add_argument('--splits', nargs='+', default=['train', 'val', 'test'], help='splits to process')
    p.add_argument('--no-gt-database', action='store_true', help='skip the GT database')
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error('--workers must be >= 1')
    if not os.path.isdir(args.data_path):
        p.error(f'--data-path {args.data_path} is not a folder')
    return args


def main(argv=None):
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(message)s')
    from pdmssd.datasets.kitti.kitti_infos import create_kitti_infos
    try:
        written = create_kitti_infos(args.data_path, save_path=args.save_path, workers=args.workers,
                                     splits=tuple(args.splits), with_gt_database=not args.no_gt_database)
    except (FileNotFoundError, ValueError) as err:
        print(f'error: {err}', file=sys.stderr)
        return 1
    if not written:
        print('error: nothing written (no ImageSets/<split>.txt found)', file=sys.stderr)
        return 1
    for name, path in written.items():
        print(f'{name}: {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
