"""Evaluate a folder of KITTI-format predictions against a folder of labels (CPU only).

    python tools/kitti_eval.py --label-dir data/kitti/training/label_2 --pred-dir output/.../final_result/data \
        [--split-file data/kitti/ImageSets/val.txt] [--classes Car Pedestrian Cyclist] [--json out.json]

Without --split-file every ``*.txt`` in --label-dir is evaluated. A listed frame without a
prediction file counts as "no detections" (a warning gives the count); a missing label file is an
error, and so are a prediction folder without a file for any listed frame, prediction rows without
a score (15 columns; --missing-score S evaluates them with score S) and a negative box size in a GT or
prediction row (named by file and line). Class names the metric does not know (``Cars``, ``Automobile``)
are ignored by it, as by the devkit, with a warning counting them per name. Prints the official result blocks
followed by the distance / point-count breakdowns.
"""
import argparse
import warnings

from pdmssd.datasets.kitti.eval import evaluate
from pdmssd.datasets.kitti.eval.breakdown import BreakdownConfig
from pdmssd.datasets.kitti.eval.submission import (gt_annos_from_infos, list_frames, read_labels,
                                                   read_predictions, read_split)
from pdmssd.utils import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--label-dir', help='folder with GT NNNNNN.txt (label_2)')
    p.add_argument('--infos', help='OpenPCDet-style infos pkl to take the GT from instead of --label-dir '
                                   '(carries num_points_in_gt for the points breakdown)')
    p.add_argument('--pred-dir', required=True, help='folder with prediction NNNNNN.txt (16 columns)')
    p.add_argument('--split-file', help='ImageSets file listing the frames to evaluate')
    p.add_argument('--classes', nargs='+', default=['Car', 'Pedestrian', 'Cyclist'],
                   help='any of Car Pedestrian Cyclist Van Person_sitting Truck')
    p.add_argument('--json', help='write all metrics, entries and breakdown tables to this JSON file')
    p.add_argument('--score-thresh', type=cli.finite_float, default=None,
                   help='ignore predictions with a lower score (default: keep all)')
    p.add_argument('--distance-cuts', type=float, nargs='*', default=[20.0, 40.0],
                   help='distance bin edges in m: bins [0,a), [a,b), ..., [last,inf)')
    p.add_argument('--points-cuts', type=float, nargs='*', default=[50, 200],
                   help='point-count bin edges (bins <=a, a<n<=b, ..., >last); needs --infos')
    p.add_argument('--no-breakdown', action='store_true', help='print only the official tables')
    p.add_argument('--missing-score', type=cli.finite_float, default=None,
                   help='score for 15-column prediction rows (no score); default: such rows are an error')
    cli.add_debug_flag(p)
    args = p.parse_args(argv)
    if bool(args.label_dir) == bool(args.infos):
        p.error('give exactly one of --label-dir and --infos')
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.split_file:
        frame_ids = read_split(args.split_file)
    elif args.label_dir:
        frame_ids = list_frames(args.label_dir)
    else:
        frame_ids = None
    if args.infos:
        gt = gt_annos_from_infos(args.infos, frame_ids)
        frame_ids = [a['frame_id'] for a in gt]
    else:
        gt = read_labels(args.label_dir, frame_ids)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        dt, missing = read_predictions(args.pred_dir, frame_ids, warn=False, missing_score=args.missing_score)
        if args.score_thresh is not None:
            for a in dt:
                keep = a['score'] >= args.score_thresh
                for k in ('name', 'truncated', 'occluded', 'alpha', 'bbox', 'dimensions', 'location',
                          'rotation_y', 'score'):
                    a[k] = a[k][keep]
        breakdown = None
        if not args.no_breakdown:
            # the points breakdown appears when the GT carries num_points_in_gt (--infos)
            breakdown = BreakdownConfig(distance_cuts=tuple(args.distance_cuts),
                                        points_cuts=tuple(args.points_cuts), points=None)
        res = evaluate(gt, dt, args.classes, breakdown=breakdown)
    print(res.text, end='')
    if missing:
        print(f'WARNING: {len(missing)} of {len(frame_ids)} frames have no prediction file in '
              f'{args.pred_dir} and were evaluated as "no detections" (e.g. {missing[:5]})')
    for w in caught:
        if str(w.message) not in res.warnings:          # those are already in res.text
            print(f'WARNING: {w.message}')
    if res.headline is not None:
        print(f'Headline {res.headline:.4f} = Car 3D AP_R40 moderate (IoU 0.70), {len(frame_ids)} frames')
    if args.json:
        res.extra['missing_prediction_files'] = missing
        res.extra['frames'] = len(frame_ids)
        print(f'metrics written to {res.to_json(args.json)}')
    return 0


if __name__ == '__main__':
    cli.run_main(main)   # bad folders / files: one line naming them; the traceback only with --debug
