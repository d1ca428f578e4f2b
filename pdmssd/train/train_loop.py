"""The training loop: one optimizer step per ``GRAD_ACCUMULATION`` batches, in IA-SSD's order of operations.

Per optimizer step t (global, from 0):
``scheduler.step(t)`` -> ``zero_grad`` -> for each accumulated batch: forward + loss, NaN check, backward
(loss / #batches) -> unscale (AMP) -> clip the total gradient norm -> NaN check of the norm -> ``optimizer.step``
(decoupled decay first, inside ``AdamDecoupledWD.step``).

The loop can stop after ``max_iters`` global steps or ``max_minutes`` of wall time, or on SIGTERM / SIGINT (it
finishes the step in progress first); it then writes a mid-epoch checkpoint (``checkpoint_iter_<t>.pth``) from
which ``--ckpt`` (or auto-resume) continues exactly. Epoch checkpoints are written
every ``ckpt_save_interval`` epochs (and after the last), keeping the newest ``max_ckpt_save_num``.
"""
import contextlib
import math
import os
import resource
import signal
import threading
import time

import torch
from torch.nn.utils import clip_grad_norm_

from pdmssd.train import checkpoint as ckpt_utils
from pdmssd.train import dist as dist_utils
from pdmssd.utils.common_utils import get_rng_state


STOP_REASONS = (None, 'max_iters', 'max_minutes', 'SIGINT', 'SIGTERM')   # ascending priority


class StopSignals:
    """While active (``with``, main thread only), SIGTERM and SIGINT do not kill the process: they only record
    ``received`` (the first signal's name) for the loop to stop at the next step boundary. Further signals are
    counted in ``ignored`` (the step and the checkpoint write finish; the write is atomic either way)."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.received, self.ignored, self._previous = None, 0, {}

    def _handle(self, signum, frame):
        if self.received is None:
            self.received = signal.Signals(signum).name
        else:
            self.ignored += 1

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


class TrainState:
    """Position in training: epochs completed, global optimizer steps, batches of the current epoch consumed."""

    def __init__(self, epoch=0, it=0, batch_in_epoch=0):
        self.epoch, self.it, self.batch_in_epoch = int(epoch), int(it), int(batch_in_epoch)

    def __repr__(self):
        return f'TrainState(epoch={self.epoch}, it={self.it}, batch_in_epoch={self.batch_in_epoch})'


def iters_per_epoch(num_batches, accumulation):
    """Optimizer steps per epoch (the last step of an epoch may accumulate fewer batches)."""
    return math.ceil(num_batches / int(accumulation))


def _peak_memory_mb(device):
    if device is not None and device.type == 'cuda':
        return torch.cuda.max_memory_allocated(device) / 2 ** 20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # Linux: KiB


def gather_rng_state():
    """RNG state of this rank, or the list of every rank's state under DDP (rank r resumes entry r)."""
    state = get_rng_state()
    if dist_utils.is_dist():
        states = [None] * torch.distributed.get_world_size()
        torch.distributed.all_gather_object(states, state)
        return {'per_rank': states}
    return state


class Trainer:
    """Runs epochs over a :func:`pdmssd.datasets.dataloader.build_loader` loader.

    Args:
        model: detector (possibly DDP-wrapped); train forward returns (ret_dict, tb_dict, disp_dict).
        optimizer, scheduler: from :mod:`pdmssd.train.optimization`.
        loader, sampler: from ``build_loader`` (sampler must be a ``ResumableSampler``).
        optim_cfg: the resolved ``OPTIMIZATION`` section.
        to_device: ``fn(batch_dict, device)`` converting numpy entries to tensors in place.
        nan_guard: :class:`pdmssd.train.nan_guard.NanGuard`.
        cfg: resolved root config (stored in checkpoints).
        ckpt_dir: where checkpoints go (rank 0 writes).
        tb_log: tensorboardX SummaryWriter or None; logger: logging.Logger.
        scaler: ``torch.amp.GradScaler`` for AMP, or None.
        compile: run the training forward / backward through ``torch.compile`` (``tools/train.py --compile``).
    """

    def __init__(self, model, optimizer, scheduler, loader, sampler, optim_cfg, to_device, nan_guard, cfg,
                 ckpt_dir, logger, tb_log=None, device=torch.device('cpu'), scaler=None,
                 ckpt_save_interval=1, max_ckpt_save_num=30, log_interval=20, progress=True, compile=False):
        self.model, self.optimizer, self.scheduler = model, optimizer, scheduler
        # --compile: only the training forward (and, through AOTAutograd, its backward) runs compiled; parameters,
        # buffers, no_sync and checkpoints stay those of ``model`` itself, so a checkpoint has the plain names.
        self.step_model = torch.compile(model) if compile else model
        self.loader, self.sampler = loader, sampler
        self.optim_cfg, self.to_device, self.guard, self.cfg = optim_cfg, to_device, nan_guard, cfg
        self.ckpt_dir, self.logger, self.tb_log, self.device, self.scaler = ckpt_dir, logger, tb_log, device, scaler
        self.ckpt_save_interval = max(1, int(ckpt_save_interval))
        self.max_ckpt_save_num = max_ckpt_save_num
        self.log_interval = max(1, int(log_interval))
        self.progress = progress
        self.rank, self.world_size = dist_utils.get_dist_info()
        self.accum = int(optim_cfg.GRAD_ACCUMULATION)
        self.batch_size = int(loader.batch_size)
        self.batches_per_epoch = math.ceil(sampler.per_rank / self.batch_size)
        self.steps_per_epoch = iters_per_epoch(self.batches_per_epoch, self.accum)
        self.history = []   # (it, loss, {terms}, stepped) of every optimizer step, for tests and summaries
        self.last_saved = (None, None)   # (global step, path) of the newest checkpoint written
        self.stop_signals = StopSignals()  # replaced by the active one during train()

    # ------------------------------------------------------------------------------------- checkpoints
    def save(self, state, name):
        rng = gather_rng_state()   # collective under DDP: every rank must call save()
        if self.rank != 0:
            return None
        data_state = dict(self.sampler.state_dict(), start=state.batch_in_epoch * self.batch_size)
        ckpt = ckpt_utils.build_checkpoint(
            self.model, self.optimizer, self.scheduler, self.scaler, epoch=state.epoch, it=state.it,
            batch_in_epoch=state.batch_in_epoch, rng_state=rng, data_state=data_state,
            nan_guard=self.guard.state_dict(), cfg=self.cfg, world_size=self.world_size)
        ckpt['batch_size_per_gpu'] = self.batch_size
        path = ckpt_utils.atomic_torch_save(ckpt, os.path.join(self.ckpt_dir, name))
        removed = ckpt_utils.enforce_retention(self.ckpt_dir, self.max_ckpt_save_num, keep=[path])
        self.logger.info(f'saved {path}' + (f' (removed {len(removed)} old)' if removed else ''))
        self.last_saved = (state.it, path)
        return path

    # ------------------------------------------------------------------------------------- one step
    def _forward(self, batch):
        self.to_device(batch, self.device)
        amp = self.scaler is not None
        ctx = torch.autocast(self.device.type, dtype=torch.float16) if amp else contextlib.nullcontext()
        with ctx:
            ret_dict, tb_dict, disp_dict = self.step_model(batch)
        inner = ckpt_utils.unwrap_model(self.model)
        if hasattr(inner, 'update_global_step'):
            inner.update_global_step()
        loss = ret_dict['loss']
        return loss.float().mean() if torch.is_tensor(loss) else loss, tb_dict or {}, disp_dict or {}

    def _optimizer_step(self, data_iter, n_micro, it):
        """Consume ``n_micro`` batches for step ``it``.

        Returns (mean loss, mean tb terms, stepped, grad_norm before clipping, data seconds, lr).
        """
        lr = self.scheduler.step(it)
        self.optimizer.zero_grad(set_to_none=True)
        skip, loss_sum, terms, data_time, grad_norm = False, 0.0, {}, 0.0, None
        # BN running statistics are updated by the forward itself: keep a copy so that a skipped (non-finite)
        # step cannot leave NaN statistics behind (they would poison every later evaluation).
        buffers = [(b, b.detach().clone()) for n, b in self.model.named_buffers()
                   if not n.endswith('global_step')]
        for m in range(n_micro):
            t0 = time.perf_counter()
            batch = next(data_iter)
            data_time += time.perf_counter() - t0
            if skip:
                continue   # still consume the batch so the data order stays that of an unskipped run
            last = m == n_micro - 1
            sync = contextlib.nullcontext() if last or not hasattr(self.model, 'no_sync') else self.model.no_sync()
            with sync:
                loss, tb_dict, _ = self._forward(batch)
                if not self.guard.check_loss(loss, tb_dict, batch, it):
                    skip = True
                    continue
                scaled = loss / n_micro
                (self.scaler.scale(scaled) if self.scaler is not None else scaled).backward()
            loss_sum += float(loss.detach()) / n_micro
            for k, v in tb_dict.items():
                fv = float(v.detach()) if torch.is_tensor(v) and v.numel() == 1 else v
                if isinstance(fv, (int, float)):
                    terms[k] = terms.get(k, 0.0) + float(fv) / n_micro
        stepped = False
        if not skip:
            if self.scaler is not None:
                self.scaler.unscale_(self.optimizer)
            # model order (not param-group order): the float sum of the norm is order dependent
            params = [p for p in self.model.parameters() if p.grad is not None]
            clip = self.optim_cfg.GRAD_NORM_CLIP
            if clip:
                grad_norm = clip_grad_norm_(params, float(clip))
            else:
                grads = [p.grad.detach().norm() for p in params]
                grad_norm = torch.stack(grads).norm() if grads else torch.zeros(())
            if self.scaler is not None:
                # AMP: an inf/NaN gradient is the scaler's normal overflow signal (it skips the step and lowers the
                # scale), not a diverging model, so it does not go through the NaN guard.
                scale = self.scaler.get_scale()
                self.scaler.step(self.optimizer)
                self.scaler.update()
                stepped = self.scaler.get_scale() >= scale
                if stepped:
                    self.guard.step_ok()
            elif self.guard.check_grad_norm(grad_norm, terms, batch, it):
                self.optimizer.step()
                self.guard.step_ok()
                stepped = True
        if not stepped:
            self.optimizer.zero_grad(set_to_none=True)
            with torch.no_grad():
                for b, saved in buffers:
                    b.copy_(saved)
        return loss_sum, terms, stepped, grad_norm, data_time, lr

    def _log_step(self, it, loss, terms, lr, grad_norm, stepped, dt, data_time, epoch):
        self.history.append((it, loss, dict(terms), stepped))
        log_line = it % self.log_interval == 0
        if self.rank != 0 or (self.tb_log is None and not log_line):
            return
        peak_mb = _peak_memory_mb(self.device)
        if self.tb_log is not None:
            self.tb_log.add_scalar('train/loss', loss, it)
            for k, v in terms.items():
                self.tb_log.add_scalar(f'train/{k}', v, it)
            self.tb_log.add_scalar('meta_data/learning_rate', lr, it)
            betas = self.optimizer.param_groups[0].get('betas')
            if betas is not None:
                self.tb_log.add_scalar('meta_data/beta1', betas[0], it)
            if grad_norm is not None:
                self.tb_log.add_scalar('train/grad_norm', float(grad_norm), it)
            self.tb_log.add_scalar('meta_data/iter_time_s', dt, it)
            self.tb_log.add_scalar('meta_data/data_time_s', data_time, it)
            self.tb_log.add_scalar('meta_data/peak_memory_mb', peak_mb, it)
        if log_line:
            gn = f'{float(grad_norm):.3f}' if grad_norm is not None else '-'
            term_str = ' '.join(f'{k}={v:.4g}' for k, v in terms.items())
            self.logger.info(f'epoch {epoch + 1} it {it}: loss={loss:.4f} lr={lr:.3e} grad_norm={gn} '
                             f'time={dt:.2f}s data={data_time:.2f}s peak_mem={peak_mb:.0f}MB '
                             f'{"" if stepped else "[skipped] "}{term_str}')

    # ------------------------------------------------------------------------------------- epochs
    def train(self, state, total_epochs, max_iters=None, max_minutes=None, eval_fn=None, stop_signals=None):
        """Train from ``state`` until ``total_epochs`` (or a bound). Returns (final TrainState, reason).

        ``reason`` is 'done', 'max_iters', 'max_minutes', 'SIGTERM' or 'SIGINT' (every stop but 'done' writes a
        checkpoint of the position reached). ``eval_fn(epoch)`` runs after each saved epoch. ``stop_signals``: a
        caller's signal handling entered instead of a new :class:`StopSignals` (same ``received`` / ``ignored``;
        a signal it received before training starts stops at the first step boundary).
        """
        with (StopSignals() if stop_signals is None else stop_signals) as self.stop_signals:
            return self._train(state, total_epochs, max_iters, max_minutes, eval_fn)

    def _agreed(self, reason):
        """Under DDP every rank must stop at the same step (a signal may reach one rank only, clocks differ): the
        highest-priority reason of any rank."""
        if not dist_utils.is_dist():
            return reason
        code = torch.tensor([STOP_REASONS.index(reason)], device=dist_utils.collective_device())
        torch.distributed.all_reduce(code, op=torch.distributed.ReduceOp.MAX)
        return STOP_REASONS[int(code.item())]

    def _train(self, state, total_epochs, max_iters, max_minutes, eval_fn):
        t_start = time.time()
        tqdm = None
        if self.progress and self.rank == 0:
            from tqdm import tqdm
        self.logger.info(f'training: world_size={self.world_size} batch/gpu={self.batch_size} '
                         f'accumulation={self.accum} total batch={self.batch_size * self.world_size * self.accum} '
                         f'batches/epoch/rank={self.batches_per_epoch} steps/epoch={self.steps_per_epoch} '
                         f'from {state}')
        def bound():
            reason = self.stop_signals.received
            if reason is None and max_iters is not None and state.it >= max_iters:
                reason = 'max_iters'
            if reason is None and max_minutes is not None and (time.time() - t_start) / 60.0 >= max_minutes:
                reason = 'max_minutes'
            return self._agreed(reason)

        while state.epoch < total_epochs:
            reason = bound()
            if reason:
                return self._stop(state, reason, None)
            epoch = state.epoch
            self.sampler.set_epoch(epoch)
            self.sampler.set_start(state.batch_in_epoch * self.batch_size)
            dataset = getattr(self.loader.dataset, 'dataset', self.loader.dataset)
            if hasattr(dataset, 'set_epoch'):
                dataset.set_epoch(epoch)
            self.model.train()
            data_iter = iter(self.loader)
            first_step = state.batch_in_epoch // self.accum
            bar = tqdm(total=self.steps_per_epoch, initial=first_step, desc=f'epoch {epoch + 1}/{total_epochs}',
                       leave=False, dynamic_ncols=True) if tqdm else None
            while state.batch_in_epoch < self.batches_per_epoch:
                reason = bound()
                if reason:
                    return self._stop(state, reason, bar)
                n_micro = min(self.accum, self.batches_per_epoch - state.batch_in_epoch)
                t0 = time.perf_counter()
                loss, terms, stepped, gn, data_time, lr = self._optimizer_step(data_iter, n_micro, state.it)
                self._log_step(state.it, loss, terms, lr, gn, stepped, time.perf_counter() - t0, data_time, epoch)
                state.it += 1
                state.batch_in_epoch += n_micro
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f'{loss:.3f}', lr=f'{lr:.2e}')
            if bar is not None:
                bar.close()
            state.epoch += 1
            state.batch_in_epoch = 0
            if state.epoch % self.ckpt_save_interval == 0 or state.epoch == total_epochs:
                self.save(state, f'checkpoint_epoch_{state.epoch}.pth')
                if eval_fn is not None:
                    eval_fn(state.epoch)
        return state, 'done'

    def _stop(self, state, reason, bar):
        if bar is not None:
            bar.close()
        self.logger.info(f'stopping early ({reason}) at {state}')
        if not (state.batch_in_epoch == 0 and self.last_saved[0] == state.it):   # else the epoch ckpt is it
            self.save(state, f'checkpoint_iter_{state.it}.pth')
        if self.stop_signals.ignored:
            self.logger.warning(f'{self.stop_signals.ignored} further signal(s) arrived while stopping: ignored, '
                                f'the step and the checkpoint were finished')
        return state, reason
