"""Train a detector (OpenPCDet-style command line).

    python tools/train.py --cfg_file cfgs/kitti_models/pdm_ssd.yaml [--batch_size 16] [--epochs 80]
    torchrun --nproc_per_node=4 tools/train.py --launcher pytorch --cfg_file cfgs/kitti_models/pdm_ssd.yaml
    python tools/train.py --cfg_file cfgs/kitti_models/pdm_ssd_cpu.yaml --max_minutes 10 --workers 0

Output: <output_dir>/<cfg name>/<extra_tag>/{ckpt/, tensorboard/, eval/, log_train_<time>.txt, cfg.yaml}.
An existing run folder is resumed from its newest checkpoint unless --no_auto_resume (or --ckpt names one).
See docs/training.md.
"""
import argparse
import contextlib
import os
import signal
import sys
import time

# the builders live in the package (tools/test.py and the benchmarks use them too); re-exported for scripts
from pdmssd.train.runs import build_dataset, build_model, get_to_device, init_device, run_dir  # noqa: F401
from pdmssd.utils import cli

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--cfg_file', required=True, help='model config YAML')
    p.add_argument('--batch_size', type=cli.positive_int, default=None,
                   help='TOTAL frames per forward over all processes (default: BATCH_SIZE_PER_GPU x world size)')
    p.add_argument('--epochs', type=cli.positive_int, default=None, help='override OPTIMIZATION.NUM_EPOCHS')
    p.add_argument('--workers', type=cli.non_negative_int, default=4, help='dataloader worker processes per rank')
    p.add_argument('--extra_tag', type=cli.run_tag, default='default',
                   help='run name: a folder under <output_dir>/<cfg name>/ (no absolute path, no "..")')
    p.add_argument('--output_dir', default=os.path.join(REPO_ROOT, 'output'), help='root of the run folders')
    p.add_argument('--data_path', '--data-path', dest='data_path', default=None,
                   help='dataset root (overrides DATA_CONFIG.DATA_PATH, which is relative to the working folder)')
    p.add_argument('--ckpt', default=None, help='training checkpoint to resume EXACTLY (model, optimizer, '
                                                'schedule, RNG, data position)')
    p.add_argument('--no_auto_resume', action='store_true', help='do not resume from the run folder\'s newest ckpt')
    p.add_argument('--overwrite_run', action='store_true',
                   help='with --no_auto_resume: train afresh in a run folder that already holds checkpoints '
                        '(they are overwritten / deleted by retention); without it that is refused')
    p.add_argument('--pretrained_model', default=None,
                   help='weights to start from; tensors with other names/shapes (e.g. another class count) '
                        'are skipped with a warning; matching fewer than half of the model\'s tensors is an error')
    p.add_argument('--allow_partial_pretrained', action='store_true',
                   help='with --pretrained_model: go on even if it matches fewer than half of the model\'s tensors')
    p.add_argument('--allow_unsafe_checkpoint', action='store_true', default=None,
                   help='load checkpoints that only a full unpickle can read: this runs code the file may hold, '
                        'so only for files you trust (same as PDMSSD_ALLOW_UNSAFE_CKPT=1; default: refuse)')
    p.add_argument('--allow_schedule_change', action='store_true',
                   help='resume even if NUM_EPOCHS / batch / LR settings changed the schedule (warns)')
    p.add_argument('--set', dest='set_cfgs', default=None, nargs=argparse.REMAINDER,
                   help='config overrides: --set OPTIMIZATION.LR 0.005 MODEL.NECK.SH_DEGREE 2')
    p.add_argument('--launcher', choices=['none', 'pytorch'], default='none', help="'pytorch' = started by torchrun")
    p.add_argument('--dist_backend', choices=['nccl', 'gloo'], default=None, help='default: nccl with CUDA, else gloo')
    p.add_argument('--dist_timeout', type=cli.finite_float, default=30.0,
                   help='minutes before a stuck collective fails')
    p.add_argument('--sync_bn', action='store_true', help='SyncBatchNorm under DDP')
    p.add_argument('--find_unused_parameters', action='store_true', help='DDP: for models with unused branches')
    p.add_argument('--fix_random_seed', action='store_true', help='seed 666 (OpenPCDet) unless --seed is given')
    p.add_argument('--seed', type=int, default=None, help='random seed (implies a fixed seed)')
    p.add_argument('--deterministic', action='store_true', help='torch.use_deterministic_algorithms(True)')
    p.add_argument('--ckpt_save_interval', type=cli.positive_int, default=1, help='save a checkpoint every N epochs')
    p.add_argument('--max_ckpt_save_num', type=cli.keep_count, default=30,
                   help='keep the newest N checkpoints (-1: keep all)')
    p.add_argument('--eval_after_epoch', action='store_true', help='evaluate after every saved epoch')
    p.add_argument('--skip_eval', action='store_true', help='no evaluation at all (default: evaluate at the end)')
    p.add_argument('--max_iters', type=cli.positive_int, default=None,
                   help='stop at this global optimizer step (schedule unchanged; writes a resumable checkpoint)')
    p.add_argument('--max_minutes', type=cli.finite_float, default=None,
                   help='stop after this many minutes of training')
    p.add_argument('--stop_on_nan', action='store_true', help='stop at the first non-finite loss (else NAN_POLICY)')
    p.add_argument('--use_amp', action='store_true', help='mixed precision (CUDA only)')
    p.add_argument('--compile', action='store_true',
                   help='torch.compile the training forward/backward (off by default: not faster yet on the CPU '
                        'configs, and the first steps pay the compile time; docs/training.md)')
    p.add_argument('--mlp_layout', choices=('rows', 'channels_first'), default=None,
                   help="layout of the backbone's shared MLPs (default: rows, or env PDMSSD_MLP_LAYOUT); "
                        "channels_first reproduces runs made before rows became the default bit for bit")
    p.add_argument('--device', default=None, help="'cpu' or 'cuda' (default: cuda when available)")
    p.add_argument('--log_interval', type=cli.positive_int, default=20, help='log a line every N steps')
    p.add_argument('--no_progress', action='store_true', help='no tqdm bars')
    cli.add_debug_flag(p)
    return p.parse_args(argv)


def refuse_overwrite(args, ckpt_dir):
    """--no_auto_resume in a run folder with checkpoints would overwrite that run (retention may delete its
    files): a ResumeError unless --overwrite_run says so."""
    from pdmssd.train.checkpoint import ResumeError, list_checkpoints
    if not args.no_auto_resume or args.ckpt or args.overwrite_run or not os.path.isdir(ckpt_dir):
        return
    found = list_checkpoints(ckpt_dir)
    if found:
        raise ResumeError(f'{os.path.dirname(ckpt_dir)} already holds {len(found)} checkpoint(s) (newest '
                          f'{os.path.basename(found[-1])}); --no_auto_resume would train afresh over them. Use '
                          f'another --extra_tag / --output_dir, resume (drop --no_auto_resume), or pass '
                          f'--overwrite_run to overwrite this run.')


def setup(args):
    """Config, distributed init, seeding, output folders, logger. Returns a dict of the pieces."""
    from pdmssd.config import load_config
    from pdmssd.train import dist as dist_utils
    from pdmssd.train.runs import RunLock, RunLockError
    from pdmssd.utils import common_utils

    cfg = load_config(args.cfg_file, args.set_cfgs)
    rank, world, device = init_device(args)
    if args.batch_size is not None:
        if args.batch_size % world:
            raise SystemExit(f'--batch_size {args.batch_size} is the total batch; it must be divisible by the '
                             f'number of processes ({world})')
        cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU = args.batch_size // world
    if args.epochs is not None:
        cfg.OPTIMIZATION.NUM_EPOCHS = args.epochs
    if args.use_amp and device.type != 'cuda':
        raise SystemExit('--use_amp needs a CUDA device (CPU training runs in float32)')
    seed = args.seed if args.seed is not None else (666 if args.fix_random_seed else None)
    if seed is None:   # still reproducible afterwards: the drawn seed is logged and stored in checkpoints
        seed = int.from_bytes(os.urandom(4), 'little')
    seed = int(dist_utils.broadcast_object(seed))
    common_utils.set_random_seed(seed + rank)
    if args.deterministic:
        common_utils.set_deterministic(True)

    out = run_dir(args)
    lock, lock_error = None, None
    if rank == 0:   # one training per run folder: only rank 0 locks, the others learn the outcome by broadcast
        try:
            lock = RunLock(out).acquire()
        except RunLockError as err:
            lock_error = err
    lock_error = dist_utils.broadcast_object(lock_error)
    if lock_error is not None:
        raise lock_error
    try:
        s = _setup_locked(args, cfg, rank, world, device, seed, out)
        if lock is not None and lock.took_over:
            s['logger'].warning(lock.took_over)
        return dict(s, lock=lock)
    except BaseException:
        if lock is not None:
            lock.release()
        raise


def _setup_locked(args, cfg, rank, world, device, seed, out):
    """The part of :func:`setup` that writes into the run folder (rank 0 holds its lock)."""
    import torch
    from pdmssd.config import save_config
    from pdmssd.train.runs import new_log_file
    from pdmssd.utils import common_utils
    ckpt_dir = os.path.join(out, 'ckpt')
    refuse_overwrite(args, ckpt_dir)
    os.makedirs(ckpt_dir, exist_ok=True)
    logger = common_utils.create_logger(new_log_file(out, 'log_train') if rank == 0 else None, rank=rank)
    logger.info(f'command: {" ".join(sys.argv)}')
    logger.info(f'run folder: {out}; device {device}; world size {world}; seed {seed}; '
                f'deterministic {args.deterministic}; torch {torch.__version__}')
    for k, v in sorted(vars(args).items()):
        logger.info(f'{k:22s} {v}')
    common_utils.log_config_to_file(cfg, logger)
    if rank == 0:
        save_config(cfg, os.path.join(out, 'cfg.yaml'))
    tb_log = None
    if rank == 0:
        from tensorboardX import SummaryWriter
        tb_log = SummaryWriter(logdir=os.path.join(out, 'tensorboard'))
    return dict(cfg=cfg, rank=rank, world=world, device=device, seed=seed, out=out, ckpt_dir=ckpt_dir,
                logger=logger, tb_log=tb_log)


def main(argv=None, stop_signals=None):
    """Train; returns a dict (state, reason, signal, run_dir, last_ckpt, eval, history, model, code_version) for
    scripted use. ``stop_signals``: an in-process caller's own SIGTERM / SIGINT handling, used by the training loop
    instead of its :class:`~pdmssd.train.train_loop.StopSignals` (it has ``received`` / ``ignored`` and is entered
    while training; benchmarks/stopping.py)."""
    args = parse_args(argv)
    import torch
    from pdmssd.utils.common_utils import keep_freed_memory
    keep_freed_memory()   # freed activations stay in the heap for the next step (no page faults per step)
    from pdmssd.train import checkpoint as ckpt_utils
    from pdmssd.train import dist as dist_utils
    from pdmssd.datasets.dataloader import build_loader
    from pdmssd.train.eval_loop import eval_one_epoch
    from pdmssd.train.nan_guard import NanGuard, NonFiniteLossError
    from pdmssd.train.optimization import build_optimizer, build_scheduler, total_batch_size
    from pdmssd.train.train_loop import StopSignals, Trainer, TrainState, iters_per_epoch

    s = setup(args)
    cfg, rank, world, device, logger = s['cfg'], s['rank'], s['world'], s['device'], s['logger']
    version = ckpt_utils.code_version()   # asked before training: the code this process runs (in every checkpoint)
    logger.info(f'code version {version}')
    optim_cfg = cfg.OPTIMIZATION
    held_signals = {}   # handlers replaced while a signalled stop finishes; restored on the way out
    every_rank_done = False
    from pdmssd.models.model_utils import pointwise
    layout = contextlib.ExitStack()   # --mlp_layout holds for this run only (in-process callers keep theirs)
    try:
        if args.mlp_layout:
            layout.enter_context(pointwise.use_layout(args.mlp_layout))
        logger.info(f'shared MLP layout: {pointwise.current_layout(training=True)}')
        train_set = build_dataset(cfg, True, logger, args.data_path)
        loader, sampler = build_loader(train_set, int(optim_cfg.BATCH_SIZE_PER_GPU), shuffle=True, seed=s['seed'],
                                       rank=rank, world_size=world, workers=args.workers,
                                       pin_memory=device.type == 'cuda')
        model = build_model(cfg, train_set).to(device)
        n_params = sum(p.numel() for p in model.parameters() if p.requires_grad)
        logger.info(f'model {type(model).__name__}: {n_params:,} trainable parameters; {len(train_set)} training '
                    f'frames; total batch {total_batch_size(optim_cfg, world)} '
                    f'({optim_cfg.BATCH_SIZE_PER_GPU}/gpu x {world} x accumulation {optim_cfg.GRAD_ACCUMULATION})')
        if args.pretrained_model:
            ckpt_utils.load_pretrained(model, args.pretrained_model, logger=logger,
                                       allow_unsafe=args.allow_unsafe_checkpoint,
                                       allow_partial=args.allow_partial_pretrained)

        optimizer = build_optimizer(model, optim_cfg, world)
        batches = -(-sampler.per_rank // int(optim_cfg.BATCH_SIZE_PER_GPU))
        steps_per_epoch = iters_per_epoch(batches, optim_cfg.GRAD_ACCUMULATION)
        scheduler = build_scheduler(optimizer, optim_cfg, steps_per_epoch, world)
        scaler = torch.amp.GradScaler('cuda') if args.use_amp else None
        policy = 'stop' if args.stop_on_nan else optim_cfg.NAN_POLICY
        guard = NanGuard(policy, optim_cfg.NAN_MAX_CONSECUTIVE, logger)

        ckpt_path, ckpt, load_error = None, None, None
        if rank == 0:   # only rank 0 reads the file; the others get it (or the error) by broadcast
            for stale in ckpt_utils.remove_stale_temp_files(s['ckpt_dir'], s['lock']):
                logger.info(f'removed {stale}, left by a checkpoint write that was killed')
            try:
                if args.ckpt is not None:
                    ckpt_path = args.ckpt
                    ckpt = ckpt_utils.load_checkpoint_file(ckpt_path, logger, args.allow_unsafe_checkpoint)
                elif not args.no_auto_resume:
                    ckpt_path, ckpt = ckpt_utils.load_newest_checkpoint(s['ckpt_dir'], logger,
                                                                        args.allow_unsafe_checkpoint)
                    if ckpt_path:
                        logger.info(f'auto-resume from {ckpt_path}, the newest readable checkpoint of the run '
                                    f'folder (--no_auto_resume to start afresh)')
            except (ckpt_utils.CheckpointError, FileNotFoundError) as err:
                load_error = err
        ckpt_path, ckpt, load_error = dist_utils.broadcast_object((ckpt_path, ckpt, load_error))
        if load_error is not None:
            raise load_error

        if world > 1:
            model = dist_utils.wrap_ddp(model, device, sync_bn=args.sync_bn,
                                        find_unused_parameters=args.find_unused_parameters)
        state = TrainState()
        if ckpt is not None:   # last: nothing may consume the restored RNG streams before training
            state = TrainState(*ckpt_utils.restore_training_state(
                ckpt, model, optimizer, scheduler, sampler=sampler, batch_size=int(optim_cfg.BATCH_SIZE_PER_GPU),
                scaler=scaler, nan_guard=guard, cfg=cfg, allow_schedule_change=args.allow_schedule_change,
                rank=rank, world_size=world, logger=logger, source=ckpt_path))

        to_device = get_to_device()
        eval_state = {}

        def evaluate(epoch_tag, step):
            if 'loader' not in eval_state:
                test_set = build_dataset(cfg, False, logger, args.data_path)
                eval_state['set'] = test_set
                eval_state['loader'] = build_loader(test_set, int(optim_cfg.BATCH_SIZE_PER_GPU), shuffle=False,
                                                    seed=s['seed'], rank=rank, world_size=world,
                                                    workers=args.workers)[0]
            out_dir = os.path.join(s['out'], 'eval', f'epoch_{epoch_tag}')
            _, result, _ = eval_one_epoch(model, eval_state['loader'], eval_state['set'], cfg.CLASS_NAMES,
                                          to_device, device, output_dir=out_dir, logger=logger,
                                          inference_mode=False,
                                          eval_metric=cfg.MODEL.get('POST_PROCESSING', {}).get('EVAL_METRIC'))
            if s['tb_log'] is not None:
                for k, v in (result or {}).items():
                    if isinstance(v, (int, float)):
                        s['tb_log'].add_scalar(f'eval/{k}', v, step)
            eval_state['last'] = result
            return result

        trainer = Trainer(model, optimizer, scheduler, loader, sampler, optim_cfg, to_device, guard, cfg,
                          s['ckpt_dir'], logger, tb_log=s['tb_log'], device=device, scaler=scaler,
                          ckpt_save_interval=args.ckpt_save_interval, max_ckpt_save_num=args.max_ckpt_save_num,
                          log_interval=args.log_interval, progress=not args.no_progress, compile=args.compile)
        t0 = time.time()

        def trainer_state_it():
            return trainer.history[-1][0] + 1 if trainer.history else 0

        per_epoch_eval = args.eval_after_epoch and not args.skip_eval
        eval_fn = (lambda e: evaluate(e, trainer_state_it())) if per_epoch_eval else None
        state, reason = trainer.train(state, int(optim_cfg.NUM_EPOCHS), max_iters=args.max_iters,
                                      max_minutes=args.max_minutes, eval_fn=eval_fn, stop_signals=stop_signals)
        logger.info(f'training stopped ({reason}) at {state} after {(time.time() - t0) / 60:.1f} min')
        signalled = reason if reason in SIGNAL_EXIT_CODES else None   # agreed by every rank (a signal may reach one)
        if signalled:   # the checkpoint is written and we are on the way out: a repeated signal must not kill us
            held_signals = {sig: signal.signal(sig, signal.SIG_IGN) for sig in StopSignals.SIGNALS}
            logger.warning(f'stopped by {signalled}: {trainer.last_saved[1]} holds step {state.it}; run the same '
                           f'command again to resume (exit status {SIGNAL_EXIT_CODES[signalled]})')
        elif not args.skip_eval and not (args.eval_after_epoch and reason == 'done'):
            evaluate(state.epoch if state.batch_in_epoch == 0 else f'{state.epoch}_it{state.it}', state.it)
        found = ckpt_utils.list_checkpoints(s['ckpt_dir'])
        every_rank_done = True   # the stop was agreed by all ranks: the teardown may wait for the others
        return {'state': state, 'reason': reason, 'signal': signalled, 'run_dir': s['out'],
                'last_ckpt': found[-1] if found else None, 'eval': eval_state.get('last'), 'history': trainer.history,
                'model': ckpt_utils.unwrap_model(model), 'code_version': version}
    except NonFiniteLossError as err:
        logger.error(str(err))
        raise
    finally:
        if s['tb_log'] is not None:
            s['tb_log'].close()
        if s['lock'] is not None:
            s['lock'].release()
        model = trainer = None   # the DDP wrapper holds the process group: let it go before the group is destroyed
        dist_utils.destroy(wait_for_all=every_rank_done)
        layout.close()
        for sig, handler in held_signals.items():   # a caller in the same process (quickstart, benchmarks) gets
            signal.signal(sig, handler)              # its own handlers back: Ctrl-C works there again


SIGNAL_EXIT_CODES = {'SIGTERM': 143, 'SIGINT': 130}   # 128 + signal number, as a shell reports a killed process


def stop_if_signalled(result):
    """For callers of :func:`main` in their own process: a run stopped by SIGTERM / SIGINT (its checkpoint is
    written) ends the caller too, as ``SystemExit`` with the command line's exit status (143 / 130)."""
    if result.get('signal'):
        raise SystemExit(SIGNAL_EXIT_CODES[result['signal']])
    return result


def cli_main(argv=None):
    """The command line's exit status: 0 done / bounded stop, 3 non-finite loss with --stop_on_nan / NAN_POLICY
    stop, 143 / 130 stopped by SIGTERM / SIGINT after writing a checkpoint."""
    from pdmssd.train.nan_guard import NonFiniteLossError
    try:
        result = main(argv)
    except NonFiniteLossError:
        return 3               # already logged with frame ids and loss terms
    return SIGNAL_EXIT_CODES.get(result['signal'], 0)


if __name__ == '__main__':
    cli.run_main(cli_main)
