"""NaN guard: detect a non-finite loss term (or gradient norm), report the frames, then skip the step or stop.

On a non-finite value the guard logs the iteration, the ``frame_id``s of the batch, every loss term of
``tb_dict``, and point / box statistics of the inputs (count, non-finite count, coordinate range per frame),
so the offending frame can be found. ``policy='skip'`` drops the step (no backward, no optimizer update);
after ``max_consecutive`` consecutive skipped steps training stops anyway, since the weights themselves are then
the likely culprit. ``policy='stop'`` raises :class:`NonFiniteLossError` at once.

Under DistributedDataParallel the decision is all-reduced so every rank skips the same step (otherwise the
ranks would run different numbers of backward passes and the gradient all-reduce would hang).
"""
import math

import numpy as np
import torch

from pdmssd.train import dist as dist_utils


class NonFiniteLossError(RuntimeError):
    """Training stopped on a non-finite loss / gradient (the message names frames and terms)."""


def _as_float(v):
    if torch.is_tensor(v):
        return float(v.detach().float().sum()) if v.numel() else 0.0
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def input_statistics(batch_dict):
    """Short text per frame: points count / non-finite count / xyz range, and the GT box count."""
    if batch_dict is None:
        return 'no batch'
    lines = []
    pts = batch_dict.get('points')
    bs = int(batch_dict.get('batch_size', 1) or 1)
    if pts is not None:
        pts = pts.detach().cpu().numpy() if torch.is_tensor(pts) else np.asarray(pts)
        for b in range(bs):
            p = pts[pts[:, 0] == b, 1:] if pts.ndim == 2 and pts.shape[1] > 3 else pts
            bad = int((~np.isfinite(p)).any(axis=1).sum()) if p.size else 0
            rng = (f'x[{p[:, 0].min():.1f},{p[:, 0].max():.1f}] y[{p[:, 1].min():.1f},{p[:, 1].max():.1f}] '
                   f'z[{p[:, 2].min():.1f},{p[:, 2].max():.1f}]') if len(p) and bad == 0 else ''
            lines.append(f'frame[{b}]: {len(p)} points, {bad} non-finite {rng}')
    gt = batch_dict.get('gt_boxes')
    if gt is not None:
        gt = gt.detach().cpu().numpy() if torch.is_tensor(gt) else np.asarray(gt)
        if gt.ndim == 3:
            counts = (np.abs(gt).sum(axis=2) > 0).sum(axis=1).tolist()
            bad = int((~np.isfinite(gt)).sum())
            lines.append(f'gt boxes per frame: {counts}, non-finite values: {bad}')
    return '; '.join(lines)


class NanGuard:
    """Checks losses before backward and the gradient norm before the optimizer step.

    Args:
        policy: 'skip' or 'stop'.
        max_consecutive: with 'skip', raise after this many consecutive skipped steps.
        logger: where reports go.
    """

    def __init__(self, policy='skip', max_consecutive=20, logger=None):
        if policy not in ('skip', 'stop'):
            raise ValueError(f"NaN policy must be 'skip' or 'stop', got {policy!r}")
        self.policy = policy
        self.max_consecutive = int(max_consecutive)
        self.logger = logger
        self.skipped_total = 0
        self.consecutive = 0
        self.last_report = None

    @staticmethod
    def nonfinite_terms(loss, tb_dict):
        """Names of non-finite entries among the total ``loss`` and the ``tb_dict`` terms."""
        bad = []
        if loss is None or (torch.is_tensor(loss) and not bool(torch.isfinite(loss.detach()).all())):
            bad.append('loss')
        for k, v in (tb_dict or {}).items():
            f = _as_float(v)
            if f is not None and not math.isfinite(f):
                bad.append(k)
        return bad

    def _agree(self, local_ok):
        """All ranks agree (any rank bad -> all skip)."""
        if dist_utils.is_dist():
            flag = torch.tensor([1.0 if local_ok else 0.0], device=dist_utils.collective_device())
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MIN)
            return bool(flag.item() > 0.5)
        return local_ok

    def check_loss(self, loss, tb_dict, batch_dict, step):
        """True if the step may go on; False to skip it (raises with policy 'stop' or too many skips)."""
        bad = self.nonfinite_terms(loss, tb_dict)
        ok = self._agree(not bad)
        if ok:
            return True
        what = ', '.join(bad) if bad else 'another rank'
        return self._report(f'non-finite loss term(s) [{what}]', tb_dict, batch_dict, step)

    def check_grad_norm(self, grad_norm, tb_dict, batch_dict, step):
        """Same decision for the total gradient norm (identical on all ranks after the DDP all-reduce)."""
        g = _as_float(grad_norm)
        if g is None or math.isfinite(g):
            return True
        return self._report(f'non-finite gradient norm ({g})', tb_dict, batch_dict, step)

    def step_ok(self):
        """Call after a successful optimizer step (resets the consecutive counter)."""
        self.consecutive = 0

    def _report(self, what, tb_dict, batch_dict, step):
        frame_ids = batch_dict.get('frame_id') if batch_dict is not None else None
        frames = list(np.asarray(frame_ids).tolist()) if frame_ids is not None else '?'
        terms = {k: _as_float(v) for k, v in (tb_dict or {}).items()}
        msg = (f'NaN guard at step {step}: {what}; frame_id={frames}; terms={terms}; '
               f'inputs: {input_statistics(batch_dict)}')
        self.last_report = msg
        self.skipped_total += 1
        self.consecutive += 1
        if self.policy == 'stop':
            raise NonFiniteLossError(msg + ' (stopping: NAN_POLICY stop / --stop_on_nan)')
        if self.consecutive > self.max_consecutive:
            raise NonFiniteLossError(msg + f' (stopping: {self.consecutive} consecutive skipped steps > '
                                           f'NAN_MAX_CONSECUTIVE={self.max_consecutive})')
        if self.logger is not None:
            self.logger.warning(msg + ' -> step skipped')
        return False

    def state_dict(self):
        return {'skipped_total': self.skipped_total, 'consecutive': self.consecutive}

    def load_state_dict(self, state):
        if state:
            self.skipped_total = int(state.get('skipped_total', 0))
            self.consecutive = int(state.get('consecutive', 0))
