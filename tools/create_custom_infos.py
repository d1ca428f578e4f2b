#!/usr/bin/env python
"""Create custom-dataset infos pkls and the GT database (format: docs/custom_dataset.md).

Example::

    python tools/create_custom_infos.py --data-path data/custom --num-features 4

Writes custom_infos_{train,val,test}.pkl (for each ImageSets/<split>.txt present), gt_database/*.bin
and custom_dbinfos_train.pkl into --save-path (default: --data-path). Run tools/validate_dataset.py first.
"""
from pdmssd.utils import cli
from pdmssd.datasets.infos_cli import check_infos_args, infos_arg_parser, run_infos


def parse_args(argv=None):
    p = infos_arg_parser(__doc__.splitlines()[0], 'root with ImageSets/, points/, labels/')
    p.add_argument('--num-features', type=int, default=4,
                   help='columns per point on disk (3 + C; .bin files are read with this width)')
    args = p.parse_args(argv)
    if args.num_features < 3:
        p.error('--num-features must be >= 3 (x, y, z first)')
    return check_infos_args(p, args)


def main(argv=None):
    args = parse_args(argv)
    from pdmssd.datasets.custom.custom_infos import create_custom_infos
    return run_infos(create_custom_infos, args, num_features=args.num_features)


if __name__ == '__main__':
    cli.run_main(main)
