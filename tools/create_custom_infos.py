#!/usr/bin/env python
"""Create custom-dataset infos pkls and the GT database (format: docs/custom_dataset.md).

Example::

    python tools/create_custom_infos.py --data-path data/custom --num-features 4

Writes custom_infos_{train,val,test}.pkl (for each ImageSets/<split>.txt present), gt_database/*.bin
and custom_dbinfos_train.pkl into --save-path (default: --data-path). Run tools/validate_dataset.py first.
"""
import argparse
import logging
import os
import sys


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--data-path', required=True, help='root with ImageSets/, points/, labels/')
    p.add_argument('--num-features', type=int, default=4,
                   help='columns per point on disk (3 + C; .bin files are read with this width)')
    p.add_argument('--save-path', default=None, help='output folder (default: --data-path)')
    p.add_argument('--workers', type=int, default=4, help='threads for reading frames')
    p.add_argument('--splits', nargs='+', default=['train', 'val', 'test'], help='splits to process')
    p.add_argument('--no-gt-database', action='store_true', help='skip the GT database')
    args = p.parse_args(argv)
    if args.num_features < 3:
        p.error('--num-features must be >= 3 (x, y, z first)')
    if not os.path.isdir(args.data_path):
        p.error(f'--data-path {args.data_path} is not a folder')
    return args


def main(argv=None):
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(message)s')
    from pdmssd.datasets.custom.custom_infos import create_custom_infos
    try:
        written = create_custom_infos(args.data_path, num_features=args.num_features, save_path=args.save_path,
                                      workers=args.workers, splits=tuple(args.splits),
                                      with_gt_database=not args.no_gt_database)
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
