"""The ``OPTIMIZATION`` config section, optimizers and learning-rate schedules.

``adam_onecycle`` reproduces OpenPCDet's (the schedule IA-SSD trains with) exactly:
* torch Adam with betas (β1, 0.99), eps 1e-8 and Adam's own weight decay 0;
* **decoupled** weight decay: before each Adam step every parameter of the two groups (non-BN, BN; biases and
  BN γ/β included) is scaled by ``1 - lr * WEIGHT_DECAY`` with the lr of that step;
* OneCycle: cosine lr from ``LR / DIV_FACTOR`` up to ``LR`` over the first ``int(PCT_START * T)`` steps, then
  cosine down to ``LR / DIV_FACTOR * 1e-4``; β1 follows ``MOMS`` (down, then back up);
* ``scheduler.step(t)`` receives the global optimizer-step counter (from 0) before each forward.

``adam`` and ``sgd`` use coupled weight decay, a step decay at ``DECAY_STEP_LIST`` epochs (floored at
``LR_CLIP``) and an optional half-cosine warm-up from ``LR / DIV_FACTOR`` over ``WARMUP_EPOCH`` epochs.

Every schedule is a pure function of the global step, so resuming only needs that counter; its
:meth:`signature` is stored in checkpoints so that a changed schedule is caught on resume.
"""
import math

import torch
from torch import nn

from pdmssd.config import Key, register_section

OPTIMIZATION_KEYS = {
    'BATCH_SIZE_PER_GPU': Key(8, 'frames per GPU (per process) per forward; total batch = this x world size x '
                                 'GRAD_ACCUMULATION', bounds='[1, inf)'),
    'NUM_EPOCHS': Key(80, 'training epochs (sets the OneCycle length)', bounds='[1, inf)'),
    'OPTIMIZER': Key('adam_onecycle', 'optimizer + schedule', choices=['adam_onecycle', 'adam', 'sgd']),
    'LR': Key(0.01, 'peak (onecycle) or base (adam/sgd) learning rate (rescaled only if LR_SCALE_RULE is set)',
              bounds='[0, inf)'),
    'WEIGHT_DECAY': Key(0.01, 'decoupled (adam_onecycle, all params incl. BN/bias) or L2 (adam/sgd) weight decay',
                        bounds='[0, inf)'),
    'MOMENTUM': Key(0.9, 'SGD momentum (sgd only)', bounds='[0, 1]'),
    'MOMS': Key([0.95, 0.85], 'adam_onecycle: Adam beta1 at the start/peak of the cycle (goes back at the end)',
                bounds='[0, 1)', length=2),
    'PCT_START': Key(0.4, 'adam_onecycle: fraction of the steps spent increasing the lr', bounds='[0, 1]'),
    'DIV_FACTOR': Key(10, 'start lr = LR / DIV_FACTOR (onecycle start, and the warm-up start for adam/sgd)',
                      types=(int, float), bounds='(0, inf)'),
    'DECAY_STEP_LIST': Key([35, 45], 'adam/sgd: epochs at which the lr is multiplied by LR_DECAY', bounds='[0, inf)'),
    'LR_DECAY': Key(0.1, 'adam/sgd: step-decay factor', bounds='(0, 1]'),
    'LR_CLIP': Key(1e-7, 'adam/sgd: lower bound of the decayed lr', bounds='[0, inf)'),
    'LR_WARMUP': Key(False, 'adam/sgd: half-cosine warm-up from LR / DIV_FACTOR over WARMUP_EPOCH epochs'),
    'WARMUP_EPOCH': Key(1, 'adam/sgd: warm-up length in epochs', types=(int, float), bounds='[0, inf)'),
    'GRAD_NORM_CLIP': Key(10, 'clip the total L2 gradient norm to this before each step (null/0 = off)',
                          types=(int, float), bounds='[0, inf)'),
    'GRAD_ACCUMULATION': Key(1, 'batches accumulated per optimizer step (reproduce a large total batch on one GPU)',
                             bounds='[1, inf)'),
    'LR_SCALE_RULE': Key('none', "scale LR with the total batch: 'linear' (LR * total / LR_REFERENCE_BATCH), "
                                 "'sqrt', or 'none' (use LR as written, OpenPCDet behaviour)",
                         choices=['none', 'linear', 'sqrt']),
    'LR_REFERENCE_BATCH': Key(None, 'total batch the LR was tuned for (required by linear/sqrt scaling)',
                              types=(int,), bounds='[1, inf)'),
    'NAN_POLICY': Key('skip', "non-finite loss term: 'skip' the step (log frame ids and terms) or 'stop'",
                      choices=['skip', 'stop']),
    'NAN_MAX_CONSECUTIVE': Key(20, "with NAN_POLICY 'skip': stop after this many consecutive skipped steps",
                               bounds='[1, inf)'),
}
register_section('OPTIMIZATION', OPTIMIZATION_KEYS, doc='optimizer, schedule, batch size and epochs')


def total_batch_size(optim_cfg, world_size=1):
    return int(optim_cfg.BATCH_SIZE_PER_GPU) * int(world_size) * int(optim_cfg.GRAD_ACCUMULATION)


def scaled_lr(optim_cfg, world_size=1):
    """``LR`` after the configured batch-size scaling rule (docs/training.md, "Batch size and LR")."""
    rule = optim_cfg.LR_SCALE_RULE
    if rule == 'none':
        return float(optim_cfg.LR)
    ref = optim_cfg.LR_REFERENCE_BATCH
    if not ref or ref <= 0:
        raise ValueError(f"OPTIMIZATION.LR_SCALE_RULE={rule!r} needs OPTIMIZATION.LR_REFERENCE_BATCH "
                         f"(the total batch LR={optim_cfg.LR} was tuned for); got {ref!r}")
    ratio = total_batch_size(optim_cfg, world_size) / float(ref)
    return float(optim_cfg.LR) * (ratio if rule == 'linear' else math.sqrt(ratio))


# ----------------------------------------------------------------------------------------- optimizers
class AdamDecoupledWD(torch.optim.Adam):
    """Adam whose ``step`` first shrinks every parameter by ``1 - lr * decoupled_wd`` (group key).

    The shrink is applied to all parameters of a group, including those without a gradient this step,
    as OpenPCDet's fastai ``OptimWrapper(true_wd=True, bn_wd=True)`` does.
    """

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            wd = group.get('decoupled_wd', 0.0)
            if wd:
                torch._foreach_mul_(group['params'], 1.0 - group['lr'] * wd)
        return super().step(closure)


def split_bn_params(model):
    """(non-BN params, BN params) of ``model``, trainable only, each parameter once, in module order."""
    bn_types = (nn.modules.batchnorm._BatchNorm,)
    seen, normal, bn = set(), [], []
    for module in model.modules():
        for p in module.parameters(recurse=False):
            if id(p) in seen or not p.requires_grad:
                continue
            seen.add(id(p))
            (bn if isinstance(module, bn_types) else normal).append(p)
    return normal, bn


def build_optimizer(model, optim_cfg, world_size=1):
    """Optimizer for ``OPTIMIZATION.OPTIMIZER``; lr already scaled by :func:`scaled_lr`.

    All three use torch's multi-tensor ("foreach") update, also on CPU, where torch would otherwise loop over
    the parameters in Python: on CPU the foreach ops run the same per-tensor kernels, so the parameters are
    bitwise those of the loop (tests/test_train_optimization.py), and a CPU-sized model's step is ~1.5x faster.
    """
    lr = scaled_lr(optim_cfg, world_size)
    name = optim_cfg.OPTIMIZER
    if name == 'adam_onecycle':
        normal, bn = split_bn_params(model)
        wd = float(optim_cfg.WEIGHT_DECAY)
        groups = [{'params': g, 'decoupled_wd': wd} for g in (normal, bn) if g]
        moms = list(optim_cfg.MOMS)
        # lr / beta1 here are overwritten by the OneCycle schedule at step 0.
        return AdamDecoupledWD(groups, lr=lr, betas=(moms[0], 0.99), eps=1e-8, weight_decay=0.0, foreach=True)
    params = [p for p in model.parameters() if p.requires_grad]
    if name == 'adam':
        return torch.optim.Adam(params, lr=lr, weight_decay=float(optim_cfg.WEIGHT_DECAY), foreach=True)
    if name == 'sgd':
        return torch.optim.SGD(params, lr=lr, weight_decay=float(optim_cfg.WEIGHT_DECAY),
                               momentum=float(optim_cfg.MOMENTUM), foreach=True)
    raise ValueError(f'OPTIMIZATION.OPTIMIZER: unknown optimizer {name!r}')


# ----------------------------------------------------------------------------------------- schedules
def cos_anneal(start, end, pct):
    """``end + (start - end) / 2 * (cos(pi * pct) + 1)``: start at pct 0, end at pct 1."""
    return end + (start - end) / 2.0 * (math.cos(math.pi * pct) + 1.0)


class _Schedule:
    """Stateless schedule: :meth:`step` (global optimizer step) sets lr (and beta1) on every group."""

    def __init__(self, optimizer):
        self.optimizer = optimizer
        self.last_step = -1

    def values(self, t):  # -> (lr, beta1 or None)
        raise NotImplementedError

    def step(self, t):
        lr, beta1 = self.values(int(t))
        for group in self.optimizer.param_groups:
            group['lr'] = lr
            if beta1 is not None:
                group['betas'] = (beta1, group['betas'][1])
        self.last_step = int(t)
        return lr

    def get_lr(self):
        return self.optimizer.param_groups[0]['lr']

    def signature(self):
        raise NotImplementedError

    def state_dict(self):
        return {'signature': self.signature(), 'last_step': self.last_step}

    def load_state_dict(self, state):
        self.last_step = int(state.get('last_step', -1))
        if self.last_step >= 0:
            self.step(self.last_step)


class OneCycle(_Schedule):
    """OneCycle lr and Adam beta1 (OpenPCDet's adam_onecycle). Steps past ``total_steps`` keep the final values."""

    def __init__(self, optimizer, total_steps, lr_max, moms, div_factor, pct_start):
        super().__init__(optimizer)
        if total_steps < 1:
            raise ValueError(f'OneCycle needs at least 1 step, got total_steps={total_steps}')
        self.total_steps = int(total_steps)
        self.lr_max = float(lr_max)
        self.moms = (float(moms[0]), float(moms[1]))
        self.div_factor = float(div_factor)
        self.pct_start = float(pct_start)
        self.a1 = int(self.pct_start * self.total_steps)
        self.low_lr = self.lr_max / self.div_factor

    def values(self, t):
        T, a1 = self.total_steps, self.a1
        t = min(max(t, 0), T)
        if t < a1:
            p = t / a1
            return cos_anneal(self.low_lr, self.lr_max, p), cos_anneal(self.moms[0], self.moms[1], p)
        p = (t - a1) / (T - a1) if T > a1 else 1.0
        return cos_anneal(self.lr_max, self.low_lr * 1e-4, p), cos_anneal(self.moms[1], self.moms[0], p)

    def signature(self):
        return {'kind': 'onecycle', 'total_steps': self.total_steps, 'lr_max': self.lr_max,
                'moms': list(self.moms), 'div_factor': self.div_factor, 'pct_start': self.pct_start}


class StepDecayWarmup(_Schedule):
    """lr = LR x LR_DECAY^(#decay epochs reached), floored at LR_CLIP, times an optional warm-up factor."""

    def __init__(self, optimizer, iters_per_epoch, base_lr, decay_epochs, decay, lr_clip,
                 warmup_epochs=0.0, div_factor=10.0):
        super().__init__(optimizer)
        self.iters_per_epoch = int(iters_per_epoch)
        self.base_lr = float(base_lr)
        self.decay_steps = [int(round(e * self.iters_per_epoch)) for e in decay_epochs]
        self.decay = float(decay)
        self.lr_clip = float(lr_clip)
        self.warmup_steps = int(round(float(warmup_epochs) * self.iters_per_epoch))
        self.div_factor = float(div_factor)

    def values(self, t):
        factor = 1.0
        for s in self.decay_steps:
            if t >= s:
                factor *= self.decay
        lr = max(self.base_lr * factor, self.lr_clip)
        if t < self.warmup_steps:
            start = 1.0 / self.div_factor
            lr *= start + (1.0 - start) * (1.0 - math.cos(math.pi * t / self.warmup_steps)) / 2.0
        return lr, None

    def signature(self):
        return {'kind': 'step_decay', 'iters_per_epoch': self.iters_per_epoch, 'base_lr': self.base_lr,
                'decay_steps': list(self.decay_steps), 'decay': self.decay, 'lr_clip': self.lr_clip,
                'warmup_steps': self.warmup_steps, 'div_factor': self.div_factor}


def build_scheduler(optimizer, optim_cfg, iters_per_epoch, world_size=1):
    """Schedule for ``OPTIMIZATION``; ``iters_per_epoch`` counts optimizer steps (after accumulation)."""
    lr = scaled_lr(optim_cfg, world_size)
    if optim_cfg.OPTIMIZER == 'adam_onecycle':
        return OneCycle(optimizer, iters_per_epoch * int(optim_cfg.NUM_EPOCHS), lr, optim_cfg.MOMS,
                        optim_cfg.DIV_FACTOR, optim_cfg.PCT_START)
    warm = float(optim_cfg.WARMUP_EPOCH) if optim_cfg.LR_WARMUP else 0.0
    return StepDecayWarmup(optimizer, iters_per_epoch, lr, optim_cfg.DECAY_STEP_LIST, optim_cfg.LR_DECAY,
                           optim_cfg.LR_CLIP, warmup_epochs=warm, div_factor=optim_cfg.DIV_FACTOR)


def schedule_differences(saved, current):
    """Human-readable list of fields where two schedule signatures differ (empty when equal)."""
    diffs = []
    for k in sorted(set(saved) | set(current)):
        a, b = saved.get(k), current.get(k)
        if isinstance(a, float) or isinstance(b, float):
            same = a is not None and b is not None and math.isclose(float(a), float(b), rel_tol=1e-9)
        else:
            same = a == b
        if not same:
            diffs.append(f'{k}: checkpoint {a!r} -> now {b!r}')
    return diffs
