"""The README's main command: a complete PDM-SSD run on a CPU, from nothing, in a bounded time.

    python tools/quickstart.py [--minutes 12] [--out_dir output/quickstart] [--smoke]

Stages (everything under ``--out_dir``):

1. ``data/``      a synthetic ray-cast KITTI-format dataset (tools/make_synthetic_kitti.py's generator),
                  then infos pkls and the GT database (tools/create_kitti_infos.py),
2. ``train/``     the zoo's PDM-SSD(J) (model_zoo/pdm_ssd_cpu.pth, its config model_zoo/pdm_ssd_cpu.yaml)
                  fine-tuned on the new frames by tools/train.py (``--from-scratch``: cfgs/kitti_models/
                  pdm_ssd_cpu.yaml from random weights); the number of epochs is chosen from a measured training
                  step so that the one-cycle schedule *finishes* inside the time budget (``--max_minutes`` is only
                  the safety net),
3. evaluation     tools/test.py on the synthetic val split with the KITTI metric (AP_R40 / AP_R11), and the
                  real KITTI frames of tests/data/kitti_real less the calibration frames (benchmarks/sim_to_real.py)
                  before and after the fine-tuning,
4. ``pictures/``  BEV, camera and PDM-figure pictures of val frames and of the real KITTI frame 000008
                  (shipped in tests/data/kitti), with JSON and KITTI-txt detections (tools/demo.py),
5. ``summary.json`` / ``summary.txt``: what was done, how long each stage took, the metrics, where files are.

``--smoke`` is the same pipeline on 6 frames with a smaller model and 2 epochs (about 1-2 minutes); the tests run it.
"""
import argparse
import json
import math
import os
import shutil
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CFG = os.path.join(REPO, 'cfgs', 'kitti_models', 'pdm_ssd_cpu.yaml')
ZOO_CKPT = os.path.join(REPO, 'model_zoo', 'pdm_ssd_cpu.pth')
ZOO_CFG = os.path.join(REPO, 'model_zoo', 'pdm_ssd_cpu.yaml')
ZOO_DATA_SEED = 0          # the zoo trained on the synthetic frames 0-1199 of data seed 0 (docs/model_zoo.md)
FINETUNE_LR_FACTOR = 0.1   # fine-tuning runs the one-cycle schedule at a tenth of the recipe's learning rate
REAL_FRAME_ROOT = os.path.join(REPO, 'tests', 'data', 'kitti')
REAL_FRAME = '000008'
HEADLINE_KEYS = ('Car_3d/moderate_R40', 'Pedestrian_3d/moderate_R40', 'Cyclist_3d/moderate_R40',
                 'Car_bev/moderate_R40', 'Car_3d/moderate_R40_loose', 'Car_bev/moderate_R40_loose')


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--out_dir', default=os.path.join('output', 'quickstart'), help='everything goes here')
    p.add_argument('--minutes', type=float, default=None,
                   help='total time budget in minutes, data generation included (default 12; --smoke: 1.5)')
    p.add_argument('--smoke', action='store_true', help='tiny version of every stage (~1-2 min), used by the tests')
    p.add_argument('--cfg_file', default=None, help='model config (default: the zoo checkpoint\'s own config; '
                                                   'with --from-scratch cfgs/kitti_models/pdm_ssd_cpu.yaml)')
    p.add_argument('--from-scratch', dest='from_scratch', action='store_true',
                   help='train from random weights instead of fine-tuning the zoo\'s PDM-SSD(J)')
    p.add_argument('--train_frames', type=int, default=None, help='synthetic training frames (default 80; smoke 4)')
    p.add_argument('--val_frames', type=int, default=None, help='synthetic val frames (default 16; smoke 2)')
    p.add_argument('--workers', type=int, default=2, help='processes for data generation / info threads')
    p.add_argument('--seed', type=int, default=1, help=f'seed of the data and of training (default 1: the zoo '
                                                       f'trained on seed {ZOO_DATA_SEED}\'s frames, so its val '
                                                       f'frames would not be new to a fine-tuned model)')
    p.add_argument('--device', default='cpu', help="'cpu' or 'cuda'")
    p.add_argument('--vis_thresh', type=float, default=0.1,
                   help="pictures draw predictions with at least this score (0.1 = the model's SCORE_THRESH: a "
                        "few minutes of training give low scores)")
    p.add_argument('--regenerate', action='store_true', help='rebuild the dataset even if an identical one exists')
    p.add_argument('--debug', action='store_true', help='on an error, show the full traceback')
    args = p.parse_args(argv)
    if args.minutes is None:
        args.minutes = 1.5 if args.smoke else 12.0
    if args.train_frames is None:
        args.train_frames = 4 if args.smoke else 80
    if args.val_frames is None:
        args.val_frames = 2 if args.smoke else 16
    if args.minutes <= 0 or args.train_frames < 2 or args.val_frames < 1:
        p.error('--minutes must be > 0, --train_frames >= 2 and --val_frames >= 1')
    if args.cfg_file is None:
        args.cfg_file = DEFAULT_CFG if args.from_scratch else ZOO_CFG
    if not args.from_scratch and not os.path.isfile(ZOO_CKPT):
        p.error(f'the zoo checkpoint {ZOO_CKPT} is missing (use --from-scratch to train from random weights)')
    return args


def load_tool(name, folder='tools'):
    """``<folder>/<name>.py`` of the repository as a module (the tools and benchmarks are scripts)."""
    from pdmssd.utils.scripts import load_script
    return load_script(os.path.join(REPO, folder, f'{name}.py'))


class Clock:
    """Stage timer: prints a header per stage and keeps the durations for the summary."""

    def __init__(self, budget_s):
        self.t0 = time.time()
        self.budget_s = budget_s
        self.stages = {}

    def elapsed(self):
        return time.time() - self.t0

    def left(self):
        return self.budget_s - self.elapsed()

    def stage(self, name, what):
        clock = self

        class _Stage:
            def __enter__(self):
                self.t = time.time()
                print(f'\n[{clock.elapsed() / 60:5.1f} min] == {name}: {what}', flush=True)
                return self

            def __exit__(self, *exc):
                clock.stages[name] = round(time.time() - self.t, 1)
                if exc[0] is None:
                    print(f'[{clock.elapsed() / 60:5.1f} min] == {name} done in {clock.stages[name]:.0f} s', flush=True)
                return False
        return _Stage()


# ----------------------------------------------------------------------------------------- stages
def write_smoke_config(out_dir, base_cfg):
    """A smaller model for --smoke: 1024 points, 256/128/64/32 centres (same modules as the base config)."""
    path = os.path.join(out_dir, 'pdm_ssd_smoke.yaml')
    with open(path, 'w') as f:
        f.write(f"""# Written by tools/quickstart.py --smoke: {os.path.basename(base_cfg)} with fewer points and centres.
_BASE_CONFIG_: {base_cfg}
DATA_CONFIG:
  DATA_PROCESSOR:
    - NAME: mask_points_and_boxes_outside_range
      REMOVE_OUTSIDE_BOXES: True
      USE_CENTER_TO_FILTER: False
      MIN_NUM_CORNERS: 1
      CORNERS_USE_Z: True
    - NAME: sample_points
      NUM_POINTS: {{'train': 1024, 'test': 1024}}
    - NAME: shuffle_points
      SHUFFLE_ENABLED: {{'train': True, 'test': False}}
MODEL:
  BACKBONE_3D:
    SA_CONFIG:
      NPOINT_LIST: [256, 128, 64, 32, -1, -1]
  POINT_HEAD:
    NUM_PSEUDO_CENTERS: 32
""")
    return path


def make_data(data_dir, args):
    """Synthetic KITTI-format frames + infos + GT database; reused when an identical set already exists."""
    stamp_file = os.path.join(data_dir, 'quickstart_stamp.json')
    stamp = {'train': args.train_frames, 'val': args.val_frames, 'seed': args.seed, 'smoke': args.smoke}
    from pdmssd.datasets.synthetic.generate import generate_dataset, stale_reason
    from pdmssd.datasets.synthetic.sensor import NUM_COLUMNS
    if not args.regenerate and os.path.isfile(stamp_file):
        with open(stamp_file) as f:
            same = json.load(f) == stamp and os.path.isfile(os.path.join(data_dir, 'kitti_dbinfos_train.pkl'))
        why = stale_reason(data_dir) if same else None
        if same and why is None:
            print(f'reusing the dataset in {data_dir} (same frames and seed; --regenerate to rebuild)')
            return False
        if why:
            print(f'{why}: regenerating it')
    if os.path.isdir(data_dir):
        shutil.rmtree(data_dir)
    from tqdm import tqdm
    total = args.train_frames + args.val_frames
    with tqdm(total=total, desc='synthetic frames', unit='frame', dynamic_ncols=True) as bar:
        # smoke: 1024 columns (about half the rays) -- the frames only have to exercise the pipeline
        stats = generate_dataset(data_dir, args.train_frames, args.val_frames, seed=args.seed, num_test=0,
                                 workers=max(1, args.workers), num_columns=1024 if args.smoke else NUM_COLUMNS,
                                 log=lambda r: bar.update(1))
    print(f'{stats["frames"]} frames, {stats["mean_points"]:.0f} points/frame on average, '
          f'{stats["labels"]} label rows')
    load_tool('create_kitti_infos').main(['--data-path', data_dir, '--workers', str(max(1, args.workers)),
                                          '--splits', 'train', 'val'])
    with open(stamp_file, 'w') as f:
        json.dump(stamp, f)
    return True


def measure_train_step(cfg_file, data_dir, seed, device='cpu', max_timed=8, max_seconds=20.0):
    """Seconds of one training step (data loading included) and steps per epoch, measured on this machine.

    One warm-up step (it pays one-time costs: allocations, the GT database load), then up to ``max_timed``
    timed steps (fewer if they take more than ``max_seconds``); returns their lower quartile, so that a burst of
    load from other programs during the measurement does not halve the training (if the machine stays slow,
    ``--max_minutes`` still bounds the run). Nothing is saved. Also returns the fraction of the timed steps' thread
    time spent waiting for a CPU (Linux scheduler statistics; near 0 on an idle machine, None where unavailable).
    """
    import torch
    from pdmssd.config import load_config
    from pdmssd.datasets import build_dataloader
    from pdmssd.models import build_detector, load_data_to_device
    cfg = load_config(cfg_file)
    bs = int(cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=bs, root_path=data_dir,
                                          workers=0, training=True, seed=seed)
    model = build_detector(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    times = []
    it = iter(loader)
    t_start = time.perf_counter()
    sched = None
    for step in range(1 + max_timed):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        if step == 1:
            sched = sched_times()
        t = time.perf_counter()
        load_data_to_device(batch, device)
        loss = model(batch)[0]['loss']
        opt.zero_grad()
        loss.backward()
        opt.step()
        if torch.device(device).type == 'cuda':
            torch.cuda.synchronize()
        if step > 0:
            times.append(time.perf_counter() - t)
            if time.perf_counter() - t_start > max_seconds:
                break
    times.sort()
    # Data preparation of a batch is excluded above (next(it)); time it apart and add it: the trainer pays it too.
    t = time.perf_counter()
    for _ in range(bs):
        dataset[0]
    data_s = time.perf_counter() - t
    end = sched_times()
    waiting = None
    if sched is not None and end is not None and sum(end) > sum(sched):
        waiting = (end[1] - sched[1]) / (sum(end) - sum(sched))
    return times[len(times) // 4] + data_s, math.ceil(len(dataset) / bs), bs, waiting


def sched_times():
    """[ns on a CPU, ns runnable but waiting for one] summed over this process's threads (Linux
    ``/proc/self/task/*/schedstat``), or None where the kernel does not provide them."""
    total = [0, 0]
    try:
        tasks = os.listdir('/proc/self/task')
    except OSError:
        return None
    for tid in tasks:
        try:
            with open(f'/proc/self/task/{tid}/schedstat') as f:
                on_cpu, waiting = f.read().split()[:2]
        except (OSError, ValueError):
            continue                      # a thread that ended meanwhile, or no schedstat
        total[0] += int(on_cpu)
        total[1] += int(waiting)
    return total if total[0] else None


BUSY_WAIT = 0.25    # above this fraction of thread time waiting for a CPU, other programs slowed the timed steps


PLAN_MARGIN = 0.8   # plan the schedule for 80 % of the training time: other programs may slow the machine later


def plan_epochs(step_s, steps_per_epoch, train_s, smoke):
    """Epochs whose complete schedule fits ``PLAN_MARGIN * train_s`` (at least 1; smoke: 2)."""
    if smoke:
        return 2
    return max(1, int(PLAN_MARGIN * train_s / (step_s * steps_per_epoch)))


def summarize_history(history):
    """Mean loss of the first and last 10 % of the optimizer steps (shows whether it learned)."""
    losses = [float(h[1]) for h in history if math.isfinite(float(h[1]))]
    if not losses:
        return None
    k = max(1, len(losses) // 10)
    return {'steps': len(losses), 'loss_first': sum(losses[:k]) / k, 'loss_last': sum(losses[-k:]) / k}


def real_split_ap(cfg_file, ckpt, args):
    """Car AP on the real frames of tests/data/kitti_real less the calibration frames (benchmarks/sim_to_real.py):
    ``{'frames', 'positives', 'ceiling', '3D strict', 'BEV strict', '3D loose', 'BEV loose'}``."""
    s2r = load_tool('sim_to_real', 'benchmarks')
    from pdmssd.datasets.kitti.kitti_readers import read_split
    frames = [f for f in read_split(os.path.join(s2r.REAL_SPLIT, 'ImageSets', 'val.txt'))
              if f not in s2r.CALIBRATION_FRAMES]
    from pdmssd.api import Detector
    det = Detector(cfg_file, ckpt=ckpt, device=args.device)
    car = s2r.evaluate_split(None, detector=det, frames=frames)['ap']['Car']
    return {'frames': len(frames), 'positives': car['moderate_positives'], 'ceiling': car['ap_ceiling'],
            **{k: round(float(car[k]), 2) for k in ('3D strict', 'BEV strict', '3D loose', 'BEV loose')}}


def pictures(out_dir, cfg_file, ckpt, data_dir, args):
    """Demo on 2 synthetic val frames and on the real frame 000008. Returns {frame: {kind: path}}."""
    demo = load_tool('demo')
    pics = {}
    from pdmssd.datasets.kitti.kitti_readers import read_split
    val_ids = read_split(os.path.join(data_dir, 'ImageSets', 'val.txt'))[:1 if args.smoke else 2]
    sources = [(f'synthetic_val_{i}', os.path.join(data_dir, 'training', 'velodyne', f'{i}.bin')) for i in val_ids]
    real_bin = os.path.join(REAL_FRAME_ROOT, 'training', 'velodyne', f'{REAL_FRAME}.bin')
    if os.path.isfile(real_bin):
        # A private copy of the KITTI layout (velodyne, calib, image_2, label_2), so demo finds calib/image/labels.
        real_root = os.path.join(out_dir, 'real_kitti_000008')
        for sub, ext in (('velodyne', '.bin'), ('calib', '.txt'), ('image_2', '.png'), ('label_2', '.txt')):
            src = os.path.join(REAL_FRAME_ROOT, 'training', sub, REAL_FRAME + ext)
            if os.path.isfile(src):
                os.makedirs(os.path.join(real_root, 'training', sub), exist_ok=True)
                shutil.copy(src, os.path.join(real_root, 'training', sub, REAL_FRAME + ext))
        sources.append((f'real_kitti_{REAL_FRAME}', os.path.join(real_root, 'training', 'velodyne', REAL_FRAME + '.bin')))
    else:
        print(f'WARNING: the real KITTI frame is missing ({real_bin}); only synthetic frames are drawn')
    for name, path in sources:
        res = demo.main(['--cfg_file', cfg_file, '--ckpt', ckpt, '--data_path', path, '--device', args.device,
                         '--out_dir', os.path.join(out_dir, 'pictures', name), '--save_json', '--save_kitti',
                         '--vis', '--vis_thresh', str(args.vis_thresh), '--quiet'])
        pred, paths = res[0]
        pics[name] = {'detections': int(len(pred['boxes'])), 'max_score': float(pred['scores'].max()) if len(pred['scores']) else None,
                      **paths}
    return pics


def main(argv=None):
    args = parse_args(argv)
    out_dir = os.path.abspath(args.out_dir)
    os.makedirs(out_dir, exist_ok=True)
    clock = Clock(args.minutes * 60.0)
    print(f'pdmssd quickstart: budget {args.minutes:g} min, output in {out_dir}'
          + (' (smoke run)' if args.smoke else ''))
    summary = {'out_dir': out_dir, 'budget_minutes': args.minutes, 'smoke': args.smoke, 'seed': args.seed,
               'start': 'random weights' if args.from_scratch else ZOO_CKPT}
    if not args.from_scratch and args.seed == ZOO_DATA_SEED:
        print(f'WARNING: data seed {args.seed} is the zoo\'s: its val frames are frames the zoo trained on, so the '
              f'synthetic AP of the fine-tuned model is not a held-out number (use another --seed)')
    cfg_file = os.path.abspath(args.cfg_file)
    if args.smoke:
        cfg_file = write_smoke_config(out_dir, cfg_file)
    summary['cfg_file'] = cfg_file
    data_dir = os.path.join(out_dir, 'data', 'kitti_synthetic')

    with clock.stage('data', f'{args.train_frames} train + {args.val_frames} val synthetic frames, infos, GT database'):
        make_data(data_dir, args)
    summary['data_dir'] = data_dir

    with clock.stage('plan', 'measuring one training step on this machine'):
        step_s, steps_per_epoch, bs, cpu_wait = measure_train_step(cfg_file, data_dir, args.seed, args.device,
                                                                   max_timed=2 if args.smoke else 8)
        # Reserve time for tool start-up (train, test), the evaluation (about one forward per val frame), the
        # real frames (nine frames, once or twice) and the pictures (three demo runs).
        reserve = 40 + (args.val_frames + 18) * step_s / bs * 0.6 + 3 * (8 + step_s)
        train_s = max(step_s * 4, clock.left() - reserve)
        epochs = plan_epochs(step_s, steps_per_epoch, train_s, args.smoke)
        print(f'one step (batch {bs}) takes {step_s:.2f} s, {steps_per_epoch} steps per epoch; '
              f'{train_s / 60:.1f} min for training -> {epochs} epoch(s), {epochs * steps_per_epoch} steps')
        if cpu_wait is not None and cpu_wait > BUSY_WAIT:
            print(f'WARNING: the timed steps spent {100 * cpu_wait:.0f} % of their time waiting for a CPU: other '
                  f'programs are busy on this machine. The plan fits fewer steps into the budget, so the model will '
                  f'detect less than on an idle machine (stop the other programs, or raise --minutes)')
        if epochs * steps_per_epoch * step_s > train_s * 1.05:
            print('WARNING: this machine is too slow for one full epoch in the budget; training stops at the time '
                  'limit with an unfinished learning-rate schedule (raise --minutes or lower --train_frames)')
    summary['plan'] = {'step_seconds': round(step_s, 3), 'steps_per_epoch': steps_per_epoch, 'epochs': epochs,
                       'batch_size': bs, 'cpu_wait': None if cpu_wait is None else round(cpu_wait, 3)}

    train_root = os.path.join(out_dir, 'train')
    run_name = os.path.splitext(os.path.basename(cfg_file))[0]
    run = os.path.join(train_root, run_name, 'quickstart')
    if os.path.isdir(run):                 # a quickstart run always starts from its start weights
        shutil.rmtree(run)
    start = []
    if not args.from_scratch:
        from pdmssd.config import load_config
        lr = float(load_config(cfg_file).OPTIMIZATION.LR) * FINETUNE_LR_FACTOR
        start = ['--pretrained_model', ZOO_CKPT, '--set', 'OPTIMIZATION.LR', f'{lr:.6g}']
    what = 'from random weights' if args.from_scratch else f'fine-tuned from {os.path.relpath(ZOO_CKPT, REPO)}'
    with clock.stage('train', f'{run_name} {what} for {epochs} epoch(s) (tools/train.py)'):
        train_tool = load_tool('train')
        res = train_tool.stop_if_signalled(train_tool.main([
            '--cfg_file', cfg_file, '--data_path', data_dir, '--output_dir', train_root, '--extra_tag', 'quickstart',
            '--epochs', str(epochs), '--workers', '0', '--seed', str(args.seed), '--device', args.device,
            '--skip_eval', '--max_minutes', f'{max(train_s, 30) / 60:.3f}', '--ckpt_save_interval', '1',
            '--max_ckpt_save_num', '2'] + start))
    ckpt = res['last_ckpt']
    if ckpt is None:
        raise RuntimeError(f'training wrote no checkpoint in {run}/ckpt')
    summary['train'] = {'run_dir': res['run_dir'], 'checkpoint': ckpt, 'stopped': res['reason'],
                        'loss': summarize_history(res.get('history') or [])}

    with clock.stage('eval', 'KITTI metric on the synthetic val split (tools/test.py)'):
        results = load_tool('test').main(['--cfg_file', cfg_file, '--ckpt', ckpt, '--data_path', data_dir,
                                          '--output_dir', train_root, '--extra_tag', 'quickstart', '--workers', '0',
                                          '--device', args.device])
    metrics = results.get(ckpt) or {}
    summary['eval'] = {'metrics': {k: round(float(metrics[k]), 2) for k in HEADLINE_KEYS if k in metrics},
                       'folder': os.path.join(run, 'eval')}
    with open(os.path.join(out_dir, 'metrics.json'), 'w') as f:
        json.dump({k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}, f, indent=1)

    with clock.stage('real', 'KITTI metric on the real frames of tests/data/kitti_real (calibration frames left out)'):
        summary['real'] = {'trained': real_split_ap(cfg_file, ckpt, args)}
        if not args.from_scratch:
            summary['real']['zoo'] = real_split_ap(cfg_file, ZOO_CKPT, args)

    with clock.stage('pictures', 'detections and pictures: synthetic val frames and the real KITTI frame 000008'):
        summary['pictures'] = pictures(out_dir, cfg_file, ckpt, data_dir, args)

    summary['stage_seconds'] = clock.stages
    summary['total_minutes'] = round(clock.elapsed() / 60, 2)
    with open(os.path.join(out_dir, 'summary.json'), 'w') as f:
        json.dump(summary, f, indent=1)
    text = format_summary(summary)
    with open(os.path.join(out_dir, 'summary.txt'), 'w') as f:
        f.write(text + '\n')
    print('\n' + text)
    return summary


def format_summary(s):
    lines = [f'quickstart finished in {s["total_minutes"]:.1f} min (budget {s["budget_minutes"]:g} min); '
             f'stages: ' + ', '.join(f'{k} {v:.0f} s' for k, v in s['stage_seconds'].items()),
             f'  config      {s["cfg_file"]}',
             f'  data        {s["data_dir"]}  (frames, ImageSets, infos pkls, gt_database)']
    t = s['train']
    loss = t['loss']
    lines.append(f'  training    {t["run_dir"]}  ({s["plan"]["epochs"]} epoch(s), stopped: {t["stopped"]}'
                 + (f'; loss {loss["loss_first"]:.2f} -> {loss["loss_last"]:.2f} over {loss["steps"]} steps'
                    if loss else '') + ')')
    lines.append(f'  checkpoint  {t["checkpoint"]}')
    m = s['eval']['metrics']
    lines.append(f'  start       {s["start"]}')
    lines.append('  KITTI AP_R40 (moderate, synthetic val): '
                 + (', '.join(f'{k} {v:.2f}' for k, v in m.items()) or 'n/a'))
    for key, label in (('trained', 'this model'), ('zoo', 'the zoo model before fine-tuning')):
        r = s.get('real', {}).get(key)
        if r:
            lines.append(f'  KITTI AP_R40 (moderate Car, {r["frames"]} real frames, {label}): 3D @0.7 '
                         f'{r["3D strict"]:.2f}, BEV @0.7 {r["BEV strict"]:.2f}, 3D @0.5 {r["3D loose"]:.2f}, '
                         f'BEV @0.5 {r["BEV loose"]:.2f} ({r["positives"]} moderate Cars: ceiling {r["ceiling"]:.1f})')
    lines.append(f'  eval files  {s["eval"]["folder"]}  (result.pkl, log); all metrics: '
                 f'{os.path.join(s["out_dir"], "metrics.json")}')
    for name, p in s['pictures'].items():
        pics = ', '.join(os.path.basename(v) for k, v in p.items() if k in ('bev', 'image', 'pdm'))
        folder = os.path.dirname(p['bev'])
        lines.append(f'  pictures    {name}: {p["detections"]} detections -> {folder}/ ({pics}; json/, kitti/ beside)')
    lines.append(f'  summary     {os.path.join(s["out_dir"], "summary.json")}')
    return '\n'.join(lines)


if __name__ == '__main__':
    sys.path.insert(0, REPO)
    from pdmssd.utils import cli
    cli.run_main(lambda argv: (main(argv), 0)[1])   # exit status 0; main returns its summary for scripts
