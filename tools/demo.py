"""Run a detector on raw point-cloud files and save the detections and pictures.

    python tools/demo.py --cfg_file cfgs/kitti_models/pdm_ssd.yaml --ckpt CKPT.pth \\
        --data_path FILE_OR_DIR [--ext .bin] [--out_dir output/demo] [--save_json] [--save_kitti] [--vis]

``--data_path`` is one ``.bin``/``.npy``/``.pcd`` file or a folder of them (``--ext`` picks one extension).
A file inside a KITTI layout (``.../velodyne/<id>.bin`` with sibling ``calib/``, ``image_2/``, ``label_2/``)
also gets its calibration (camera-frame KITTI txt, image picture) and GT boxes (drawn green).

Outputs under ``--out_dir``: ``json/<frame>.json`` (LiDAR boxes, scores, labels, names), ``kitti/<frame>.txt``
(KITTI label format with a 16th score column; camera frame from the calibration when there is one, else the
LiDAR-only form of :func:`pdmssd.api.prediction_to_kitti_annos`), ``vis/<frame>_{bev,image,pdm}.png``.
"""
import argparse
import json
import os
import re
import sys
import time

import numpy as np

from pdmssd.utils import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--cfg_file', default=None, help='model config (default: the one stored in --ckpt)')
    p.add_argument('--ckpt', default=None, help='checkpoint of tools/train.py (omit: random weights, for testing)')
    p.add_argument('--data_path', required=True, help='a .bin/.npy/.pcd file or a folder of them')
    p.add_argument('--ext', default=None, help='extension to take from a folder (.bin, .npy, .pcd; default all)')
    p.add_argument('--out_dir', default='output/demo', help='where the outputs go')
    p.add_argument('--save_json', action='store_true', help='write json/<frame>.json')
    p.add_argument('--save_kitti', action='store_true', help='write kitti/<frame>.txt (KITTI label + score)')
    p.add_argument('--vis', action='store_true', help='write vis/<frame>_*.png pictures')
    p.add_argument('--vis_thresh', type=cli.score_threshold, default=0.3,
                   help='pictures draw predictions with at least this score')
    p.add_argument('--show', action='store_true', help='open the interactive Open3D viewer (needs open3d)')
    p.add_argument('--no_fuse', action='store_true', help='run the model as trained (no BatchNorm folding)')
    p.add_argument('--score_thresh', '--score-thresh', type=cli.score_threshold, default=None,
                   help='extra score threshold on the detections, in [0, 1]')
    p.add_argument('--device', default='cpu', help="'cpu' or 'cuda'")
    p.add_argument('--batch_size', type=cli.positive_int, default=1, help='frames per forward pass')
    p.add_argument('--set', dest='set_cfgs', nargs='+', default=None, help='config overrides KEY VALUE ...')
    p.add_argument('--allow_unsafe_checkpoint', action='store_true', default=None,
                   help='load checkpoints that only a full unpickle can read: this runs code the file may hold, '
                        'so only for files you trust (same as PDMSSD_ALLOW_UNSAFE_CKPT=1; default: refuse)')
    p.add_argument('--quiet', action='store_true', help='one line per frame instead of every box')
    cli.add_ckpt_imports_flag(p)
    cli.add_debug_flag(p)
    return p.parse_args(argv)


def kitti_layout_extras(path):
    """For ``<root>/velodyne/<id>.ext``: the calibration, image path and LiDAR GT boxes/names that exist."""
    extras = {'calib': None, 'image': None, 'gt_boxes': None, 'gt_names': None, 'image_shape': None}
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.basename(folder) != 'velodyne':
        return extras
    root, stem = os.path.dirname(folder), os.path.splitext(os.path.basename(path))[0]
    calib_file = os.path.join(root, 'calib', f'{stem}.txt')
    if not os.path.isfile(calib_file):
        return extras
    from pdmssd.datasets.kitti.calibration import Calibration
    extras['calib'] = Calibration.from_file(calib_file)
    for ext in ('.png', '.jpg'):
        img = os.path.join(root, 'image_2', stem + ext)
        if os.path.isfile(img):
            extras['image'] = img
            from pdmssd.datasets.kitti.kitti_readers import read_image_shape
            extras['image_shape'] = read_image_shape(img) if ext == '.png' else None
            break
    label = os.path.join(root, 'label_2', f'{stem}.txt')
    if os.path.isfile(label):
        from pdmssd.datasets.kitti.kitti_infos import annos_to_lidar_boxes
        from pdmssd.datasets.kitti.kitti_label import read_label
        annos = read_label(label)
        extras['gt_boxes'] = annos_to_lidar_boxes(annos, extras['calib'])
        extras['gt_names'] = annos['name'][annos['name'] != 'DontCare']
    return extras


def fov_filter(det, points, extras):
    """KITTI configs with ``FOV_POINTS_ONLY`` train on the camera field of view only: apply the same filter
    to a KITTI-layout frame (calibration + image size known); raw clouds are used whole."""
    if not det.cfg.DATA_CONFIG.get('FOV_POINTS_ONLY', False) or extras['calib'] is None \
            or extras['image_shape'] is None:
        return points
    return points[extras['calib'].fov_flag(points, extras['image_shape'])]


def prediction_to_json(pred, class_names, cfg_file=None, ckpt=None):
    """JSON-serialisable dict of one frame's prediction."""
    return {
        'frame_id': pred['frame_id'], 'num_points_in_range': pred['num_points'],
        'box_format': 'LiDAR frame: x, y, z (box centre), dx, dy, dz, heading (rad, from +x towards +y)',
        'class_names': list(class_names),
        'boxes_lidar': np.round(pred['boxes'].astype(np.float64), 4).tolist(),
        'scores': np.round(pred['scores'].astype(np.float64), 4).tolist(),
        'labels': pred['labels'].astype(int).tolist(), 'names': [str(n) for n in pred['names']],
        'config': cfg_file, 'checkpoint': ckpt,
    }


def dumps_compact(obj):
    """JSON with one line per box: indented, but lists of numbers (a box, the scores) kept on one line."""
    text = json.dumps(obj, indent=1)
    return re.sub(r'\[\s+([-+0-9.eE,\s]+?)\s+\]', lambda m: '[' + ' '.join(m.group(1).split()) + ']', text) + '\n'


def format_prediction(pred):
    """Human-readable lines for the console."""
    lines = [f"frame {pred['frame_id']}: {len(pred['boxes'])} detections ({pred['num_points']} points in range)"]
    for b, s, n in zip(pred['boxes'], pred['scores'], pred['names']):
        lines.append(f'  {n:<12s} {s:.3f}  x={b[0]:7.2f} y={b[1]:7.2f} z={b[2]:6.2f}  '
                     f'dx={b[3]:5.2f} dy={b[4]:5.2f} dz={b[5]:5.2f}  heading={b[6]:6.2f}')
    return lines


class DemoResults(list):
    """``(prediction dict, {output kind: path})`` per frame that ran; ``failed``: ``(file, error)`` per bad file."""

    def __init__(self):
        super().__init__()
        self.failed = []


def frame_ids_of(files):
    """Frame id (output name) per file: the stem, or stem_ext where two files share a stem (x.bin and x.npy
    would otherwise write one x.json)."""
    stems = [os.path.splitext(os.path.basename(f))[0] for f in files]
    return [st if stems.count(st) == 1 else f'{st}_{os.path.splitext(f)[1].lstrip(".").lower()}'
            for st, f in zip(stems, files)]


def main(argv=None):
    """Run the demo. Returns :class:`DemoResults`: a list of ``(prediction dict, {output kind: path})`` per frame,
    and ``.failed``, the files that could not be read (a folder run goes on past them; a single bad file
    raises)."""
    args = parse_args(argv)
    from pdmssd.api import Detector, prediction_to_kitti_annos
    from pdmssd.utils.point_io import list_point_files

    files = list_point_files(args.data_path, args.ext)
    det = Detector(args.cfg_file, ckpt=args.ckpt, device=args.device, set_list=args.set_cfgs,
                   score_thresh=args.score_thresh, fuse=not args.no_fuse,
                   allow_unsafe_checkpoint=args.allow_unsafe_checkpoint, allow_imports=args.allow_ckpt_imports)
    cfg_name = args.cfg_file or '(stored in checkpoint)'
    print(f'pdmssd demo: {len(files)} file(s), model {det.cfg.MODEL.NAME} from {cfg_name}, '
          f'checkpoint {args.ckpt or "none (random weights)"}, device {args.device}')
    os.makedirs(args.out_dir, exist_ok=True)
    results = DemoResults()
    ids_of = dict(zip(files, frame_ids_of(files)))
    t0 = time.perf_counter()
    for s in range(0, len(files), max(1, args.batch_size)):
        loaded = []                       # (file, extras, points) of the chunk's readable files
        for f in files[s:s + max(1, args.batch_size)]:
            try:
                e = kitti_layout_extras(f)
                loaded.append((f, e, fov_filter(det, det.load_points(f), e)))
            except (OSError, ValueError) as err:          # PointFileError, bad calib/label: skip, report at the end
                if len(files) == 1:
                    raise
                print(f'skipping {f}: {err}', file=sys.stderr)
                results.failed.append((f, str(err)))
        if not loaded:
            continue
        extras = [e for _, e, _ in loaded]
        if len(loaded) == 1 or args.vis:
            # One frame per pass when pictures are wanted: the PDM maps and GT heatmap come from its batch_dict.
            preds = []
            for f, e, pts in loaded:
                pred, batch = det.predict(pts, frame_id=ids_of[f], gt_boxes=e['gt_boxes'], gt_names=e['gt_names'],
                                          return_batch_dict=True)
                preds.append((pred, batch, pts))
        else:
            pts_list = [pts for _, _, pts in loaded]
            ids = [ids_of[f] for f, _, _ in loaded]
            preds = [(p, None, pts) for p, pts in zip(det.predict_batch(pts_list, ids, args.batch_size), pts_list)]
        for (pred, batch, pts), e in zip(preds, extras):
            outputs = {}
            fid = pred['frame_id']
            lines = format_prediction(pred)
            print('\n'.join(lines[:1] if args.quiet else lines))
            if args.save_json:
                path = os.path.join(args.out_dir, 'json', f'{fid}.json')
                os.makedirs(os.path.dirname(path), exist_ok=True)
                with open(path, 'w') as fh:
                    fh.write(dumps_compact(prediction_to_json(pred, det.class_names, args.cfg_file, args.ckpt)))
                outputs['json'] = path
            if args.save_kitti:
                from pdmssd.datasets.kitti.eval.submission import write_predictions
                annos = prediction_to_kitti_annos(pred, e['calib'], e['image_shape'])   # as tools/test.py writes
                outputs['kitti'] = write_predictions(os.path.join(args.out_dir, 'kitti'), [annos], [fid])[0]
            if args.vis:
                from pdmssd.vis.pictures import save_frame_pictures
                maps = det.pdm_maps(batch) if batch is not None else None
                outputs.update(save_frame_pictures(os.path.join(args.out_dir, 'vis'), fid, pts, pred,
                                                   det.class_names, det.point_cloud_range, e['gt_boxes'],
                                                   e['image'], e['calib'], maps, score_thresh=args.vis_thresh))
            if args.show:
                from pdmssd.vis.open3d_viewer import show
                show(pts, pred['boxes'], pred['labels'], e['gt_boxes'], window_name=f'pdmssd {fid}')
            results.append((pred, outputs))
    dt = time.perf_counter() - t0
    written = sorted({os.path.dirname(p) for _, o in results for p in o.values()})
    print(f'done: {len(results)} frame(s) in {dt:.1f} s, {sum(len(r[0]["boxes"]) for r in results)} detections'
          + (f'; outputs in {", ".join(written)}' if written else ''))
    if results.failed:
        print(f'{len(results.failed)} of {len(files)} file(s) could not be read:', file=sys.stderr)
        for f, err in results.failed:
            print(f'  {f}: {err}', file=sys.stderr)
    return results


if __name__ == '__main__':
    cli.run_main(lambda argv: 1 if main(argv).failed else 0)
