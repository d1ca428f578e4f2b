"""Evaluate checkpoints with the KITTI metric (OpenPCDet-style command line).

    python tools/test.py --cfg_file cfgs/kitti_models/pdm_ssd.yaml --ckpt output/pdm_ssd/default/ckpt/checkpoint_epoch_80.pth
    python tools/test.py --cfg_file cfgs/kitti_models/pdm_ssd.yaml --eval_all [--wait --max_waiting_mins 60]
    python tools/test.py --cfg_file ... --ckpt ... --save_to_file          # KITTI txt files in final_result/data/
    python tools/test.py --cfg_file ... --ckpt ... --infer_time --batch_size 8   # bs-1 latency + bs-8 throughput

Output: <output_dir>/<cfg name>/<extra_tag>/eval/epoch_<E>/<split>/<eval_tag>/{result.pkl, final_result/data/,
log_eval_<time>.txt, infer_time.json}. See docs/training.md.
"""
import argparse
import glob
import json
import os
import re
import sys
import time

from pdmssd.train import runs  # run folder, device, dataset and model builders shared with tools/train.py
from pdmssd.utils import cli

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--cfg_file', required=True, help='model config YAML (the run\'s cfg.yaml works too)')
    p.add_argument('--ckpt', default=None, help='checkpoint to evaluate')
    p.add_argument('--eval_all', action='store_true', help='evaluate every checkpoint_epoch_*.pth of the run')
    p.add_argument('--ckpt_dir', default=None, help='with --eval_all: folder to scan (default: the run\'s ckpt/)')
    p.add_argument('--start_epoch', type=cli.non_negative_int, default=0,
                   help='with --eval_all: skip epochs below this')
    p.add_argument('--wait', action='store_true', help='with --eval_all: keep polling for new checkpoints')
    p.add_argument('--max_waiting_mins', type=cli.finite_float, default=30.0,
                   help='stop waiting after this long without one')
    p.add_argument('--poll_seconds', type=cli.finite_float, default=30.0, help='polling period of --wait')
    p.add_argument('--batch_size', type=cli.positive_int, default=None,
                   help='total batch (default BATCH_SIZE_PER_GPU x world)')
    p.add_argument('--workers', type=cli.non_negative_int, default=4, help='dataloader workers')
    p.add_argument('--extra_tag', type=cli.run_tag, default='default',
                   help='run name: a folder under <output_dir>/<cfg name>/ (no absolute path, no "..")')
    p.add_argument('--eval_tag', default='default', help='name of this evaluation under eval/epoch_<E>/<split>/')
    p.add_argument('--output_dir', default=os.path.join(REPO_ROOT, 'output'), help='root of the run folders')
    p.add_argument('--data_path', '--data-path', dest='data_path', default=None, help='dataset root')
    p.add_argument('--save_to_file', action='store_true', help='write KITTI-format prediction txt files')
    p.add_argument('--infer_time', action='store_true',
                   help='report batch-1 latency and throughput at --batch_size (warm-up, cuda sync, medians)')
    p.add_argument('--infer_frames', type=cli.positive_int, default=50, help='timed frames for --infer_time')
    p.add_argument('--infer_warmup', type=cli.non_negative_int, default=5, help='warm-up batches for --infer_time')
    p.add_argument('--skip_eval', action='store_true', help='with --infer_time: timing only, no metric')
    p.add_argument('--set', dest='set_cfgs', default=None, nargs=argparse.REMAINDER, help='config overrides')
    p.add_argument('--launcher', choices=['none', 'pytorch'], default='none')
    p.add_argument('--dist_backend', choices=['nccl', 'gloo'], default=None)
    p.add_argument('--dist_timeout', type=cli.finite_float, default=30.0)
    p.add_argument('--device', default=None, help="'cpu' or 'cuda' (default: cuda when available)")
    p.add_argument('--seed', type=int, default=0, help='seed of the (deterministic) evaluation data pipeline')
    p.add_argument('--allow_unsafe_checkpoint', action='store_true', default=None,
                   help='load checkpoints that only a full unpickle can read: this runs code the file may hold, '
                        'so only for files you trust (same as PDMSSD_ALLOW_UNSAFE_CKPT=1; default: refuse)')
    p.add_argument('--no_fuse', action='store_true',
                   help='evaluate the model as trained, without folding BatchNorm into the weights (the fused '
                        'inference path gives the same predictions up to float rounding, faster)')
    cli.add_debug_flag(p)
    return p.parse_args(argv)


_EPOCH_RE = re.compile(r'checkpoint_epoch_(\d+)\.pth$')


def _epoch_of(path, ckpt):
    m = _EPOCH_RE.search(os.path.basename(path))
    if m:
        return m.group(1)
    if isinstance(ckpt, dict) and ckpt.get('epoch') is not None:
        tag = str(ckpt['epoch'])
        return tag if not ckpt.get('batch_in_epoch') else f'{tag}_it{ckpt.get("it")}'
    return 'no_number'


def main(argv=None):
    """Evaluate; returns {checkpoint path: result_dict} (plus 'infer_time' when timed)."""
    args = parse_args(argv)
    if not args.ckpt and not args.eval_all:
        raise SystemExit('give --ckpt PATH or --eval_all')
    import torch
    from pdmssd.utils.common_utils import keep_freed_memory
    keep_freed_memory()   # freed activations stay in the heap for the next frame (no page faults per frame)
    from pdmssd.config import load_config
    from pdmssd.train import checkpoint as ckpt_utils
    from pdmssd.train.checkpoint_compat import describe_checkpoint
    from pdmssd.train import dist as dist_utils
    from pdmssd.datasets.dataloader import build_loader
    from pdmssd.train.eval_loop import eval_one_epoch, measure_inference_time
    from pdmssd.models.model_utils.fuse import fuse_for_inference
    from pdmssd.utils import common_utils

    cfg = load_config(args.cfg_file, args.set_cfgs)
    rank, world, device = runs.init_device(args)
    per_gpu = int(cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU) if args.batch_size is None else args.batch_size // world
    if per_gpu < 1:
        raise SystemExit(f'--batch_size {args.batch_size} is smaller than the number of processes ({world})')
    run = runs.run_dir(args)
    split = str(cfg.DATA_CONFIG.get('DATA_SPLIT', {}).get('test', 'test'))
    log_dir = os.path.join(run, 'eval', 'eval_all_' + args.eval_tag if args.eval_all else '')
    logger = common_utils.create_logger(runs.new_log_file(log_dir, 'log_eval') if rank == 0 else None, rank=rank)
    logger.info(f'command: {" ".join(sys.argv)}; device {device}; world size {world}; torch {torch.__version__}')

    try:
        test_set = runs.build_dataset(cfg, False, logger, args.data_path)
        loader, _ = build_loader(test_set, per_gpu, shuffle=False, seed=args.seed, rank=rank, world_size=world,
                                 workers=args.workers, pin_memory=device.type == 'cuda')
        model = runs.build_model(cfg, test_set).to(device)
        to_device = runs.get_to_device()
        eval_metric = cfg.MODEL.get('POST_PROCESSING', {}).get('EVAL_METRIC')
        results = {}

        def evaluate(path):
            ckpt = ckpt_utils.load_checkpoint_file(path, logger, args.allow_unsafe_checkpoint)
            logger.info(f'{path}: {describe_checkpoint(ckpt)}')
            ckpt_utils.load_model_state(model, ckpt_utils.model_state_of(ckpt), strict_shapes=True, logger=logger,
                                        source=path)
            eval_model = model if args.no_fuse else fuse_for_inference(model)
            epoch = _epoch_of(path, ckpt)
            out_dir = os.path.join(run, 'eval', f'epoch_{epoch}', split, args.eval_tag)
            logger.info(f'evaluating {path} (epoch {epoch}) -> {out_dir}')
            if args.infer_time and rank == 0:
                def make_loader(bs):
                    return build_loader(test_set, bs, shuffle=False, seed=args.seed, workers=0)[0]
                timing = measure_inference_time(eval_model, make_loader, to_device, device,
                                                batch_size=per_gpu, warmup=args.infer_warmup,
                                                frames=args.infer_frames, logger=logger)
                os.makedirs(out_dir, exist_ok=True)
                with open(os.path.join(out_dir, 'infer_time.json'), 'w') as f:
                    json.dump(timing, f, indent=1)
                results['infer_time'] = timing
            if args.skip_eval:
                return None
            _, result, _ = eval_one_epoch(eval_model, loader, test_set, cfg.CLASS_NAMES, to_device, device,
                                          output_dir=out_dir, save_to_file=args.save_to_file, logger=logger,
                                          inference_mode=True, eval_metric=eval_metric, progress=True)
            results[path] = result
            if args.save_to_file and rank == 0:   # what exactly produced these txt files (KITTI submissions)
                info = {'checkpoint': os.path.abspath(path), 'epoch': epoch, 'split': split,
                        'class_names': list(cfg.CLASS_NAMES), 'frames': len(test_set),
                        'score_thresh': cfg.MODEL.get('POST_PROCESSING', {}).get('SCORE_THRESH'),
                        'cfg_file': os.path.abspath(args.cfg_file), 'cfg_hash': ckpt_utils.config_hash(cfg),
                        'trained_cfg_hash': ckpt.get('cfg_hash') if isinstance(ckpt, dict) else None,
                        'code_version': ckpt_utils.code_version()}
                with open(os.path.join(out_dir, 'final_result', 'submission_info.json'), 'w') as f:
                    json.dump(info, f, indent=1)
            return epoch, result

        if not args.eval_all:
            evaluate(args.ckpt)
            return results

        ckpt_dir = args.ckpt_dir or os.path.join(run, 'ckpt')
        record = os.path.join(run, 'eval', 'eval_all_' + args.eval_tag, f'eval_list_{split}.txt')
        done = set()
        if os.path.isfile(record):
            with open(record) as f:
                done = {ln.strip() for ln in f if ln.strip()}
        tb_log = None
        if rank == 0:
            from tensorboardX import SummaryWriter
            tb_log = SummaryWriter(logdir=os.path.join(run, 'eval', 'eval_all_' + args.eval_tag, 'tensorboard'))
        last_new = time.time()
        while True:
            todo = []
            for path in glob.glob(os.path.join(ckpt_dir, 'checkpoint_epoch_*.pth')):
                e = int(_EPOCH_RE.search(path).group(1))
                if e >= args.start_epoch and os.path.basename(path) not in done:
                    todo.append((e, path))
            for e, path in sorted(todo):
                done.add(os.path.basename(path))
                try:
                    out = evaluate(path)
                except ckpt_utils.CheckpointError as err:   # one bad file must not end the whole evaluation
                    logger.error(f'cannot evaluate {path}: {err}')
                    results.setdefault('failed', {})[path] = str(err)
                    continue                                 # not recorded as done: a later run retries it
                if rank == 0:
                    with open(record, 'a') as f:
                        f.write(os.path.basename(path) + '\n')
                    for k, v in ((out or (None, {}))[1] or {}).items():
                        if isinstance(v, (int, float)) and tb_log is not None:
                            tb_log.add_scalar(k, v, e)
                last_new = time.time()
            if not args.wait or (time.time() - last_new) / 60.0 > args.max_waiting_mins:
                break
            logger.info(f'waiting for new checkpoints in {ckpt_dir} ({(time.time() - last_new) / 60:.1f} of '
                        f'{args.max_waiting_mins} min)')
            time.sleep(args.poll_seconds)
        if not done:
            logger.warning(f'no checkpoint_epoch_*.pth found in {ckpt_dir}')
        if results.get('failed'):
            logger.warning(f'{len(results["failed"])} checkpoint(s) could not be evaluated: '
                           + ', '.join(sorted(results['failed'])))
        if tb_log is not None:
            tb_log.close()
        return results
    finally:
        dist_utils.destroy()


if __name__ == '__main__':
    # exit status 1 also when --eval_all went past unreadable checkpoints
    cli.run_main(lambda argv: 1 if main(argv).get('failed') else 0)
