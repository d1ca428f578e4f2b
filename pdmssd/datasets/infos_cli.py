"""Shared command-line plumbing of the info-creation tools (tools/create_*_infos.py)."""
import argparse
import logging
import os
import sys

from pdmssd.utils import cli


def infos_arg_parser(description, data_help):
    """Parser with the flags every info tool takes: --data-path, --save-path, --workers, --splits, --no-gt-database."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument('--data-path', required=True, help=data_help)
    p.add_argument('--save-path', default=None, help='output folder (default: --data-path)')
    p.add_argument('--workers', type=int, default=4, help='threads for reading frames')
    p.add_argument('--splits', nargs='+', default=['train', 'val', 'test'], help='splits to process')
    p.add_argument('--no-gt-database', action='store_true', help='skip the GT database')
    cli.add_debug_flag(p)
    return p


def check_infos_args(parser, args):
    if args.workers < 1:
        parser.error('--workers must be >= 1')
    if not os.path.isdir(args.data_path):
        parser.error(f'--data-path {args.data_path} is not a folder')
    return args


def run_infos(create, args, **kwargs):
    """Call ``create(data_path, save_path=..., workers=..., splits=..., with_gt_database=..., **kwargs)``,
    print what was written and return the exit code (1 with a one-line error on bad data)."""
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(message)s')
    try:
        written = create(args.data_path, save_path=args.save_path, workers=args.workers, splits=tuple(args.splits),
                         with_gt_database=not args.no_gt_database, **kwargs)
    except (FileNotFoundError, ValueError) as err:
        print(f'error: {err}', file=sys.stderr)
        return 1
    if not written:
        print('error: nothing written (no ImageSets/<split>.txt found)', file=sys.stderr)
        return 1
    for name, path in written.items():
        print(f'{name}: {path}')
    return 0
