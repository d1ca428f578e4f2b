"""OPTIMIZATION schema, adam_onecycle exactly as OpenPCDet's, step decay / warm-up, LR scaling, op order."""
import logging
import math

import pytest
import torch
from torch import nn

from test_train_standins import TOY_CLASSES, ToyDetector, ToyTrainDataset, toy_cfg, toy_to_device

from pdmssd.config import ConfigError, resolve_keys
from pdmssd.datasets.dataloader import build_loader
from pdmssd.train.nan_guard import NanGuard
from pdmssd.train.optimization import (OPTIMIZATION_KEYS, AdamDecoupledWD, OneCycle, StepDecayWarmup,
                                       build_optimizer, build_scheduler, scaled_lr, split_bn_params)
from pdmssd.train.train_loop import Trainer, TrainState

LOG = logging.getLogger('test_train_optimization')

IASSD_OPTIMIZATION = {   # the block of IA-SSD.yaml, verbatim
    'BATCH_SIZE_PER_GPU': 8, 'NUM_EPOCHS': 80, 'OPTIMIZER': 'adam_onecycle', 'LR': 0.01, 'WEIGHT_DECAY': 0.01,
    'MOMENTUM': 0.9, 'MOMS': [0.95, 0.85], 'PCT_START': 0.4, 'DIV_FACTOR': 10, 'DECAY_STEP_LIST': [35, 45],
    'LR_DECAY': 0.1, 'LR_CLIP': 0.0000001, 'LR_WARMUP': False, 'WARMUP_EPOCH': 1, 'GRAD_NORM_CLIP': 10}


def opt_cfg(**over):
    d = dict(IASSD_OPTIMIZATION)
    d.update(over)
    return resolve_keys(d, OPTIMIZATION_KEYS, 'cfg.OPTIMIZATION')


def test_iassd_block_is_accepted_and_typos_are_named():
    cfg = opt_cfg()
    assert cfg.GRAD_ACCUMULATION == 1 and cfg.NAN_POLICY == 'skip'
    with pytest.raises(ConfigError, match=r"unknown key 'WEIGHT_DECAT'.*did you mean 'WEIGHT_DECAY'"):
        resolve_keys({'WEIGHT_DECAT': 0.1}, OPTIMIZATION_KEYS, 'cfg.OPTIMIZATION')
    with pytest.raises(ConfigError, match="'adamw' is not one of"):
        opt_cfg(OPTIMIZER='adamw')


def _cos(s, e, p):
    return e + (s - e) / 2 * (math.cos(math.pi * p) + 1)


def test_onecycle_matches_the_fact_sheet_example():
    """1 GPU, 464 it/epoch x 80 epochs: T = 37120, a1 = 14848."""
    opt = build_optimizer(nn.Sequential(nn.Linear(1, 1)), opt_cfg())
    sch = build_scheduler(opt, opt_cfg(), 464)
    assert isinstance(sch, OneCycle) and sch.total_steps == 37120 and sch.a1 == 14848
    cases = {0: (0.001, 0.95), 14848: (0.01, 0.85), 37120: (1e-7, 0.95)}
    for t, (lr, b1) in cases.items():
        sch.step(t)
        g = opt.param_groups[0]
        assert g['lr'] == pytest.approx(lr, rel=1e-12) and g['betas'] == (pytest.approx(b1), 0.99)
    for t in (1, 5000, 14847, 20000, 37119):
        lr, b1 = sch.values(t)
        if t < 14848:
            exp = (_cos(0.001, 0.01, t / 14848), _cos(0.95, 0.85, t / 14848))
        else:
            q = (t - 14848) / (37120 - 14848)
            exp = (_cos(0.01, 1e-7, q), _cos(0.85, 0.95, q))
        assert (lr, b1) == (pytest.approx(exp[0], rel=1e-12), pytest.approx(exp[1], rel=1e-12))
    assert sch.values(50000) == sch.values(37120)   # past the end: final values, no cosine wrap-around


def test_two_param_groups_bn_separate_with_identical_hyper_parameters():
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 2))
    normal, bn = split_bn_params(model)
    assert len(normal) == 4 and len(bn) == 2
    opt = build_optimizer(model, opt_cfg())
    assert isinstance(opt, AdamDecoupledWD) and len(opt.param_groups) == 2
    a, b = opt.param_groups
    assert a['betas'] == b['betas'] == (0.95, 0.99) and a['eps'] == 1e-8 and a['weight_decay'] == 0.0
    assert a['decoupled_wd'] == b['decoupled_wd'] == 0.01


def test_decoupled_decay_then_adam_step_by_hand():
    """One step: every param (BN, bias, and a param without grad) x (1 - lr*wd), then Adam on the gradient."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
    unused = nn.Linear(2, 2)                         # gets no gradient
    full = nn.ModuleList([model, unused])
    opt = build_optimizer(full, opt_cfg())
    sch = build_scheduler(opt, opt_cfg(), 10)
    lr = sch.step(3)
    b1 = opt.param_groups[0]['betas'][0]
    before = [p.detach().clone() for p in full.parameters()]
    model(torch.randn(5, 3)).pow(2).sum().backward()
    grads = [None if p.grad is None else p.grad.clone() for p in full.parameters()]
    opt.step()
    for p0, g, p1 in zip(before, grads, full.parameters()):
        decayed = p0 * (1 - lr * 0.01)
        if g is None:
            expect = decayed
        else:   # Adam step 1: m = (1-b1) g, v = (1-b2) g^2, bias-corrected -> g / (|g| + eps')
            m_hat = (1 - b1) * g / (1 - b1)
            v_hat = (1 - 0.99) * g * g / (1 - 0.99)
            expect = decayed - lr * m_hat / (v_hat.sqrt() + 1e-8)
        torch.testing.assert_close(p1.detach(), expect, rtol=1e-6, atol=1e-9)


class _LoopAdamDecoupledWD(torch.optim.Adam):
    """Reference: the decoupled decay and Adam's update one parameter at a time (torch's single-tensor path)."""

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            for p in group['params']:
                p.mul_(1.0 - group['lr'] * group['decoupled_wd'])
        return super().step(closure)


@pytest.mark.parametrize('name', ['adam_onecycle', 'adam', 'sgd'])
def test_foreach_optimizers_are_bitwise_the_per_parameter_loop(name):
    """build_optimizer's multi-tensor updates give exactly the parameters of the per-parameter loop (30 steps
    of the schedule, BN and bias parameters, one parameter without a gradient)."""
    def run(reference):
        torch.manual_seed(0)
        net = nn.Sequential(nn.Linear(5, 16), nn.BatchNorm1d(16), nn.ReLU(), nn.Linear(16, 3))
        full = nn.ModuleList([net, nn.Linear(2, 2)])
        cfg = opt_cfg(OPTIMIZER=name, LR_WARMUP=True)
        opt = build_optimizer(full, cfg)
        assert all(g['foreach'] for g in opt.param_groups)
        if reference:
            kw = {k: v for k, v in opt.defaults.items() if k != 'foreach'}
            cls = _LoopAdamDecoupledWD if name == 'adam_onecycle' else type(opt)
            opt = cls([{k: v for k, v in g.items() if k != 'foreach'} for g in opt.param_groups],
                      **kw, foreach=False)
        sch = build_scheduler(opt, cfg, 30)
        data = torch.Generator().manual_seed(1)
        for t in range(30):
            sch.step(t)
            opt.zero_grad(set_to_none=True)
            net(torch.randn(8, 5, generator=data)).pow(2).sum().backward()
            opt.step()
        return [p.detach().clone() for p in full.parameters()]
    for a, b in zip(run(False), run(True)):
        assert torch.equal(a, b)


def test_step_decay_and_warmup_values():
    cfg = opt_cfg(OPTIMIZER='adam', LR=0.002, DECAY_STEP_LIST=[2, 3], LR_DECAY=0.1, LR_CLIP=5e-5,
                  LR_WARMUP=True, WARMUP_EPOCH=1, DIV_FACTOR=10)
    model = nn.Linear(2, 2)
    opt = build_optimizer(model, cfg)
    assert type(opt) is torch.optim.Adam and opt.param_groups[0]['weight_decay'] == 0.01
    sch = build_scheduler(opt, cfg, 10)
    assert isinstance(sch, StepDecayWarmup)
    assert sch.values(0)[0] == pytest.approx(0.0002)            # warm-up starts at LR / DIV_FACTOR
    assert sch.values(5)[0] == pytest.approx(0.002 * (0.1 + 0.9 * 0.5))
    assert sch.values(10)[0] == pytest.approx(0.002)
    assert sch.values(20)[0] == pytest.approx(0.0002)
    assert sch.values(30)[0] == pytest.approx(5e-5)              # 2e-5 floored at LR_CLIP
    sgd = build_optimizer(model, opt_cfg(OPTIMIZER='sgd', MOMENTUM=0.8))
    assert type(sgd) is torch.optim.SGD and sgd.param_groups[0]['momentum'] == 0.8


def test_lr_scaling_rules():
    assert scaled_lr(opt_cfg(), world_size=4) == 0.01                       # 'none' (OpenPCDet)
    lin = opt_cfg(LR_SCALE_RULE='linear', LR_REFERENCE_BATCH=16, BATCH_SIZE_PER_GPU=8)
    assert scaled_lr(lin, world_size=4) == pytest.approx(0.02)              # 32 / 16
    sq = opt_cfg(LR_SCALE_RULE='sqrt', LR_REFERENCE_BATCH=16, BATCH_SIZE_PER_GPU=8, GRAD_ACCUMULATION=2)
    assert scaled_lr(sq, world_size=1) == pytest.approx(0.01)               # sqrt(16 / 16)
    with pytest.raises(ValueError, match='needs OPTIMIZATION.LR_REFERENCE_BATCH'):
        scaled_lr(opt_cfg(LR_SCALE_RULE='linear'))


def test_trainer_follows_the_iassd_order_of_operations(tmp_path):
    """Trainer == a hand-written loop: sched.step(t) -> zero_grad -> fwd -> backward -> clip 10 -> step."""
    cfg = toy_cfg()
    cfg.MODEL.DROPOUT = 0.0

    def fresh():
        torch.manual_seed(0)
        ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
        loader, sampler = build_loader(ds, 4, shuffle=True, seed=3)
        model = ToyDetector(cfg.MODEL, 2)
        # scale the box head so gradients are large and clipping at 10 really acts
        with torch.no_grad():
            model.box.weight.mul_(50)
        opt = build_optimizer(model, cfg.OPTIMIZATION)
        return ds, loader, sampler, model, opt, build_scheduler(opt, cfg.OPTIMIZATION, 3)

    _, loader, sampler, model, opt, sch = fresh()
    torch.manual_seed(9)
    norms = []
    t = 0
    for epoch in range(2):
        sampler.set_epoch(epoch)
        model.train()
        for batch in loader:
            sch.step(t)
            opt.zero_grad(set_to_none=True)
            toy_to_device(batch, 'cpu')
            loss = model(batch)[0]['loss']
            model.update_global_step()
            loss.backward()
            norms.append(float(torch.nn.utils.clip_grad_norm_(model.parameters(), 10)))
            opt.step()
            t += 1
    assert max(norms) > 10   # clipping was active

    _, loader2, sampler2, model2, opt2, sch2 = fresh()
    tr = Trainer(model2, opt2, sch2, loader2, sampler2, cfg.OPTIMIZATION, toy_to_device, NanGuard(logger=LOG),
                 cfg, str(tmp_path), LOG, progress=False)
    torch.manual_seed(9)
    tr.train(TrainState(), 2)
    for a, b in zip(model.state_dict().values(), model2.state_dict().values()):
        assert torch.equal(a, b)
    assert (tmp_path / 'checkpoint_epoch_2.pth').is_file()


def _toy_trainer(tmp_path, cfg, scaler=None, guard=None):
    """Toy dataset / loader / detector / optimizer, a Trainer over them and its scheduler (seeded with 0)."""
    torch.manual_seed(0)
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    loader, sampler = build_loader(ds, 4, shuffle=True, seed=3)
    model = ToyDetector(cfg.MODEL, 2)
    opt = build_optimizer(model, cfg.OPTIMIZATION)
    tr = Trainer(model, opt, None, loader, sampler, cfg.OPTIMIZATION, toy_to_device,
                 guard if guard is not None else NanGuard(logger=LOG), cfg, str(tmp_path), LOG, progress=False,
                 scaler=scaler)
    tr.scheduler = build_scheduler(opt, cfg.OPTIMIZATION, tr.steps_per_epoch)
    return tr, model


def test_gradient_accumulation_counts_optimizer_steps(tmp_path):
    cfg = toy_cfg()
    cfg.OPTIMIZATION.GRAD_ACCUMULATION = 2
    tr, model = _toy_trainer(tmp_path, cfg)
    assert tr.batches_per_epoch == 3 and tr.steps_per_epoch == 2     # (2 batches) + (1 batch)
    assert tr.scheduler.total_steps == 6
    state, _ = tr.train(TrainState(), 3)
    assert state.it == 6 and int(model.global_step) == 9 and [h[0] for h in tr.history] == list(range(6))


def test_amp_grad_scaler_path_runs_and_is_checkpointed(tmp_path):
    """The AMP code path (scale -> unscale -> clip -> scaler.step -> update), exercised with torch's CPU
    GradScaler / float16 autocast; tools/train.py only offers --use_amp on CUDA."""
    from pdmssd.train.checkpoint import load_checkpoint_file
    tr, model = _toy_trainer(tmp_path, toy_cfg(), scaler=torch.amp.GradScaler('cpu', init_scale=2.0 ** 10))
    before = model.box.weight.detach().clone()
    state, _ = tr.train(TrainState(), 3, max_iters=3)
    assert all(math.isfinite(h[1]) for h in tr.history) and not torch.equal(before, model.box.weight)
    ck = load_checkpoint_file(str(tmp_path / 'checkpoint_epoch_1.pth'))   # 3 steps = end of epoch 1
    assert ck['scaler_state']['scale'] > 0


def test_amp_overflow_is_left_to_the_scaler_not_the_nan_guard(tmp_path):
    scaler = torch.amp.GradScaler('cpu', init_scale=2.0 ** 40)     # float16 gradients overflow at first
    guard = NanGuard('stop', logger=LOG)                             # would raise if it saw the overflow
    tr, _ = _toy_trainer(tmp_path, toy_cfg(), scaler=scaler, guard=guard)
    tr.train(TrainState(), 3, max_iters=6)
    stepped = [h[3] for h in tr.history]
    assert not stepped[0] and scaler.get_scale() < 2.0 ** 40 and guard.skipped_total == 0
