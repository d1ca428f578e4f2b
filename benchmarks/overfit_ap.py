"""Memorisation check: train on a few synthetic frames, evaluate on the SAME frames with the KITTI metric.

    python benchmarks/overfit_ap.py [--cfg_file cfgs/kitti_models/ia_ssd_cpu.yaml ...] [--frames 16] [--steps 1200]
    python benchmarks/overfit_ap.py --quick            # 3 frames, ~1.5 minutes per model, used by the test suite
    python benchmarks/overfit_ap.py --report docs/memorisation.md   # also write the table (appends rows)

A detector whose targets, box coder, losses, decoding and NMS are right must detect its own training frames almost
perfectly. Augmentation is off; the model's own recipe (optimizer, one-cycle schedule, losses) is used, with the
schedule stretched to ``--steps``. Training and evaluation go through ``tools/train.py`` and the package's eval loop.

Two input modes:

* ``frozen`` (default, the sanity floor): every frame is reduced once to the points the model sees at test time
  (FOV, range mask, ``sample_points`` with its per-frame test seed), and training and evaluation use exactly those
  points in that order (no resampling, no shuffling). The model is asked to reproduce what it was shown.
* ``resample`` (``--resample``): the config's own processors, i.e. a new random subset of the frame (4096 of about
  24000 FOV points for the CPU configs) and a new point order in every epoch. This is point dropout of about 83 %,
  so it measures learning under that noise, not memorisation.

The official KITTI AP_R40 has a ceiling: a perfect detector reaches 100 only with at least 41 valid GT boxes of a
class and difficulty (one score threshold is added per true positive; docs/evaluation.md). On 16 frames the ceiling
for moderate cars is around 70, so the script evaluates the GT boxes themselves as detections (the *ceiling*) and
prints the model's AP next to it, the ratio AP / ceiling, and the GT recall at 3-D IoU 0.7 and 0.5.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

BENCH = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(BENCH)
sys.path[:0] = [REPO, BENCH]
from metric_ceiling import gt_as_detections  # noqa: E402
from synthetic_frames import make_frames  # noqa: E402
from tool_modules import load_tool  # noqa: E402

from pdmssd.utils.provenance import git_commit  # noqa: E402
CLASS_IOU = {'Car': 0.7, 'Pedestrian': 0.5, 'Cyclist': 0.5}
HEADLINE = [('Car', '3d'), ('Car', 'bev'), ('Pedestrian', '3d'), ('Cyclist', '3d')]


def overfit_sets(cfg_file):
    """``--set`` overrides: no augmentation, evaluation on the training split."""
    from pdmssd.config import load_config
    cfg = load_config(cfg_file)
    augs = [a.NAME for a in cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST]
    return ['DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG_LIST', json.dumps(augs),
            'DATA_CONFIG.DATA_SPLIT.test', 'train',
            'DATA_CONFIG.INFO_PATH.test', json.dumps(['kitti_infos_train.pkl'])]


def freeze_frames(cfg_file, data_dir, frozen_dir):
    """Copy of ``data_dir`` whose LiDAR files hold only the points the model sees at test time (in that order).

    The points come from the config's own test pipeline (FOV, range mask, ``sample_points`` seeded by frame id).
    Returns the frozen data folder; infos are rebuilt there so that point counts in boxes match the files."""
    import logging
    import shutil
    from pdmssd.config import load_config
    from pdmssd.train.runs import build_dataset
    stamp = os.path.join(frozen_dir, 'frozen_from.json')
    want = {'data': data_dir, 'cfg': cfg_file}
    if os.path.isfile(stamp) and json.load(open(stamp)) == want:
        return frozen_dir
    if os.path.isdir(frozen_dir):
        shutil.rmtree(frozen_dir)
    shutil.copytree(data_dir, frozen_dir, ignore=shutil.ignore_patterns('*.pkl', 'gt_database*', 'overfit_stamp.json'))
    cfg = load_config(cfg_file, overfit_sets(cfg_file))
    dataset = build_dataset(cfg, False, logging.getLogger('pdmssd'), data_dir)
    for i in range(len(dataset)):
        item = dataset[i]
        pts = item['points'][:, :4].astype(np.float32)
        pts.tofile(os.path.join(frozen_dir, 'training', 'velodyne', f"{item['frame_id']}.bin"))
    load_tool('create_kitti_infos').main(['--data-path', frozen_dir, '--workers', '1'])
    json.dump(want, open(stamp, 'w'))
    return frozen_dir


def frozen_config(cfg_file, out_dir):
    """Config file: ``cfg_file`` with its point processors kept but sampling and shuffling switched off."""
    from pdmssd.config import load_config
    cfg = load_config(cfg_file)
    procs = []
    for proc in cfg.DATA_CONFIG.DATA_PROCESSOR:
        proc = dict(proc)
        if proc['NAME'] == 'sample_points':
            proc['NUM_POINTS'] = {'train': -1, 'test': -1}
        if proc['NAME'] == 'shuffle_points':
            proc['SHUFFLE_ENABLED'] = {'train': False, 'test': False}
        procs.append(proc)
    import yaml
    name = os.path.splitext(os.path.basename(cfg_file))[0]
    path = os.path.join(out_dir, f'{name}_frozen.yaml')
    os.makedirs(out_dir, exist_ok=True)
    with open(path, 'w') as f:
        f.write(f'# Written by benchmarks/overfit_ap.py: {cfg_file} on frozen frames (no sampling, no shuffling).\n')
        yaml.safe_dump({'_BASE_CONFIG_': cfg_file, 'DATA_CONFIG': {'DATA_PROCESSOR': procs}}, f, sort_keys=False)
    return path


def run_one(cfg_file, data_dir, out_dir, args):
    """Train ``cfg_file`` on the frames and evaluate on them. Returns a result row (dict)."""
    import torch
    from pdmssd.config import load_config
    from pdmssd.models import load_data_to_device
    from pdmssd.train.eval_loop import eval_one_epoch
    from pdmssd.datasets.dataloader import build_loader
    from pdmssd.train.optimization import scaled_lr
    train_tool = load_tool('train')
    sets = overfit_sets(cfg_file) + list(args.set or [])
    cfg = load_config(cfg_file, sets)
    bs = args.batch_size or int(cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU)
    steps_per_epoch = -(-args.frames // bs)
    epochs = max(1, -(-args.steps // steps_per_epoch))
    name = os.path.splitext(os.path.basename(cfg_file))[0].replace('_frozen', '')
    argv = ['--cfg_file', cfg_file, '--data_path', data_dir, '--output_dir', out_dir, '--extra_tag',
            f'seed{args.seed}', '--batch_size', str(bs), '--epochs', str(epochs), '--workers', '0',
            '--seed', str(args.seed), '--skip_eval', '--no_progress', '--log_interval', str(args.log_interval),
            '--ckpt_save_interval', str(epochs), '--max_ckpt_save_num', '1', '--set', *sets]
    t0 = time.time()
    ret = train_tool.stop_if_signalled(train_tool.main(argv))
    minutes = (time.time() - t0) / 60
    model = ret['model']
    logger = __import__('logging').getLogger('pdmssd')
    test_set = train_tool.build_dataset(cfg, False, logger, data_dir)
    loader = build_loader(test_set, 2, shuffle=False, seed=args.seed, rank=0, world_size=1, workers=0)[0]
    _, res, annos = eval_one_epoch(model, loader, test_set, cfg.CLASS_NAMES, load_data_to_device,
                                   torch.device('cpu'))
    ceiling = gt_as_detections(test_set, cfg.CLASS_NAMES)
    row = {'config': name, 'input': 'resample' if args.resample else 'frozen', 'lr': scaled_lr(cfg.OPTIMIZATION),
           'seed': args.seed, 'steps': int(ret['state'].it), 'minutes': round(minutes, 2),
           'boxes_per_frame': round(sum(len(a['name']) for a in annos) / max(1, len(annos)), 2),
           'recall_0.7': res.get('recall/rcnn_0.7'), 'recall_0.5': res.get('recall/rcnn_0.5')}
    for cls, kind in HEADLINE:
        key = f'{cls}_{kind}/moderate_R40'
        row[key] = res.get(key)
        row[key + ' ceiling'] = ceiling.get(key)
    return row


def fmt(v):
    return '-' if v is None else (f'{v:.1f}' if isinstance(v, float) else str(v))


def table_lines(rows):
    """The result rows as a markdown table."""
    lines = ['| model | input | peak LR | seed | steps | min | ' +
             ' | '.join(f'{c} {k} AP_R40 mod (ceiling, ratio)' for c, k in HEADLINE) +
             ' | recall@0.7 | recall@0.5 | boxes/frame |', '|' + '---|' * (len(HEADLINE) + 9)]
    for r in rows:
        cells = []
        for cls, kind in HEADLINE:
            k = f'{cls}_{kind}/moderate_R40'
            ap, ceil = r.get(k), r.get(k + ' ceiling')
            ratio = ap / ceil if ap is not None and ceil else None
            cells.append(f'{fmt(ap)} ({fmt(ceil)}, {fmt(ratio and ratio * 100)} %)')
        lr = r.get('lr')
        lines.append(f"| {r['config']} | {r['input']} | {'-' if lr is None else f'{lr:.4g}'} | {r.get('seed', '-')} | "
                     f"{r['steps']} | {r['minutes']} | " + ' | '.join(cells) +
                     f" | {fmt(r['recall_0.7'] and r['recall_0.7'] * 100)} | "
                     f"{fmt(r['recall_0.5'] and r['recall_0.5'] * 100)} | {r['boxes_per_frame']} |")
    return lines


def print_table(rows):
    print('\n' + '\n'.join(table_lines(rows)))


def write_report(path, rows, argv):
    """Append this invocation's rows to ``path`` (kept as JSON next to it) and rewrite the markdown table, with
    command, commit and machine of every invocation; nothing in that file is written by hand."""
    import datetime
    import torch
    from pdmssd.datasets.synthetic.generate import GENERATOR_VERSION
    from pdmssd.models.model_utils import pointwise
    store = os.path.splitext(path)[0] + '.json'
    runs = json.load(open(store)) if os.path.isfile(store) else []
    commit = git_commit()
    runs.append({'command': 'python benchmarks/overfit_ap.py ' + ' '.join(argv), 'commit': commit,
                 'when': datetime.datetime.now().isoformat(timespec='minutes'),
                 'machine': f'{os.cpu_count()} CPUs, torch {torch.__version__}, '
                            f'OMP_NUM_THREADS={os.environ.get("OMP_NUM_THREADS", "unset")}, training MLP layout '
                            f'{pointwise.current_layout(training=True)}, generator version {GENERATOR_VERSION}',
                 'rows': rows})
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(store, 'w') as f:
        json.dump(runs, f, indent=1)
    lines = ['# Memorisation check results', '',
             '_Written by `benchmarks/overfit_ap.py --report`; do not edit by hand. What it measures: '
             'docs/benchmark.md, "The memorisation check"._', '']
    for i, r in enumerate(runs, 1):
        lines.append(f'{i}. `{r["command"]}` — commit {r["commit"]}, {r["when"]}, {r["machine"]}')
    lines += ['', '| run |' + table_lines([])[0][1:], '|---' + table_lines([])[1]]
    for i, r in enumerate(runs, 1):
        lines += [f'| {i} ' + ln for ln in table_lines(r['rows'])[2:]]
    with open(path, 'w') as f:
        f.write('\n'.join(lines) + '\n')


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--cfg_file', nargs='+', default=[os.path.join(REPO, 'cfgs/kitti_models/ia_ssd_cpu.yaml'),
                                                     os.path.join(REPO, 'cfgs/kitti_models/pdm_ssd_cpu.yaml')])
    p.add_argument('--frames', type=int, default=16)
    p.add_argument('--steps', type=int, default=1200, help='optimizer steps (the one-cycle schedule ends there)')
    p.add_argument('--batch_size', type=int, default=None, help='default: the config\'s BATCH_SIZE_PER_GPU')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out_dir', default=os.path.join(REPO, 'output', 'overfit'))
    p.add_argument('--log_interval', type=int, default=50)
    p.add_argument('--quick', action='store_true', help='3 frames, 240 steps, frozen input (~1.5 min per model)')
    p.add_argument('--resample', action='store_true', help="train on the config's random point subsets (see above)")
    p.add_argument('--json', default=None, help='also write the rows here')
    p.add_argument('--report', default=None, help='append the rows to this markdown table (e.g. docs/memorisation.md; '
                   'its runs are kept in the .json next to it)')
    p.add_argument('--set', nargs='+', default=None, help='extra config overrides for every model')
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.steps = 3, 240
    data_dir = os.path.join(args.out_dir, f'data_{args.frames}f_seed{args.seed}')
    make_frames(data_dir, args.frames, args.seed)
    rows = []
    mode = 'resample' if args.resample else 'frozen'
    for cfg_file in args.cfg_file:
        cfg_file = os.path.abspath(cfg_file)
        run_dir = os.path.join(args.out_dir, f'runs_{args.frames}f_{args.steps}s_{mode}')
        frames = data_dir
        if not args.resample:
            name = os.path.splitext(os.path.basename(cfg_file))[0]
            frames = freeze_frames(cfg_file, data_dir, f'{data_dir}_frozen_{name}')
            cfg_file = frozen_config(cfg_file, run_dir)
        rows.append(run_one(cfg_file, frames, run_dir, args))
        print_table(rows)
    import torch
    print(f'\ntorch {torch.__version__}, {os.cpu_count()} CPUs, OMP_NUM_THREADS={os.environ.get("OMP_NUM_THREADS")}')
    if args.json:
        json.dump(rows, open(args.json, 'w'), indent=1)
    if args.report:
        write_report(args.report, rows, list(sys.argv[1:] if argv is None else argv))
    return rows


if __name__ == '__main__':
    main()
