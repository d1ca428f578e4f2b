#!/usr/bin/env python
"""Create KITTI infos pkls and the GT database (OpenPCDet structure; see docs/data.md).

Example::

    python tools/create_kitti_infos.py --data-path data/kitti --workers 4

Writes kitti_infos_{train,val,trainval,test}.pkl (test only if testing/ and ImageSets/test.txt exist),
gt_database/*.bin and kitti_dbinfos_train.pkl into --save-path (default: --data-path).
"""
from pdmssd.utils import cli
from pdmssd.datasets.infos_cli import check_infos_args, infos_arg_parser, run_infos


def parse_args(argv=None):
    p = infos_arg_parser(__doc__.splitlines()[0], 'KITTI root with ImageSets/, training/ [, testing/]')
    return check_infos_args(p, p.parse_args(argv))


def main(argv=None):
    args = parse_args(argv)
    from pdmssd.datasets.kitti.kitti_infos import create_kitti_infos
    return run_infos(create_kitti_infos, args)


if __name__ == '__main__':
    cli.run_main(main)
