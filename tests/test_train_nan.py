"""NaN guard with injected non-finite inputs / gradients: report frame ids and terms, skip or stop."""
import logging
import math

import pytest
import torch

from test_train_standins import TOY_CLASSES, ToyDetector, ToyTrainDataset, toy_cfg, toy_to_device

from pdmssd.datasets.dataloader import build_loader
from pdmssd.train.nan_guard import NanGuard, NonFiniteLossError
from pdmssd.train.optimization import build_optimizer, build_scheduler
from pdmssd.train.train_loop import Trainer, TrainState

LOG = logging.getLogger('test_train_nan')


def make(tmp_path, nan_frames, policy='skip', max_consecutive=20, batch=2):
    cfg = toy_cfg(NAN_FRAMES=nan_frames)
    cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU = batch
    torch.manual_seed(0)
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    loader, sampler = build_loader(ds, batch, shuffle=True, seed=1)
    model = ToyDetector(cfg.MODEL, 2)
    opt = build_optimizer(model, cfg.OPTIMIZATION)
    tr = Trainer(model, opt, None, loader, sampler, cfg.OPTIMIZATION, toy_to_device,
                 NanGuard(policy, max_consecutive, LOG), cfg, str(tmp_path), LOG, progress=False)
    tr.scheduler = build_scheduler(opt, cfg.OPTIMIZATION, tr.steps_per_epoch)
    return tr


def test_nan_frame_is_reported_and_step_skipped(tmp_path, caplog):
    tr = make(tmp_path, nan_frames=[3])
    with caplog.at_level(logging.WARNING, logger='test_train_nan'):
        state, reason = tr.train(TrainState(), 2)
    assert reason == 'done' and state.it == 10
    skipped = [h for h in tr.history if not h[3]]
    assert len(skipped) == 2 and tr.guard.skipped_total == 2       # frame 3 once per epoch
    assert "frame_id=['000003'" in caplog.text or "'000003']" in caplog.text
    assert 'non-finite loss term(s) [loss, loss_box, loss_cls]' in caplog.text
    assert "'loss_cls': nan" in caplog.text and '48 non-finite' in caplog.text   # per-term values, input stats
    for p in list(tr.model.parameters()) + list(tr.model.buffers()):
        assert torch.isfinite(p.float()).all()                     # neither weights nor BN stats got NaN


def test_skipped_steps_change_nothing(tmp_path):
    tr = make(tmp_path, nan_frames=list(range(10)), max_consecutive=100)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    tr.train(TrainState(), 1)
    after = tr.model.state_dict()
    for k, v in before.items():
        if k != 'global_step':
            assert torch.equal(v, after[k]), k     # no decay, no Adam step, BN statistics restored


def test_stop_policy_raises_with_frame_ids(tmp_path):
    tr = make(tmp_path, nan_frames=[7], policy='stop')
    with pytest.raises(NonFiniteLossError, match=r"(?s)frame_id=\[.*'000007'.*stopping: NAN_POLICY stop"):
        tr.train(TrainState(), 1)


def test_too_many_consecutive_skips_stop(tmp_path):
    tr = make(tmp_path, nan_frames=list(range(10)), max_consecutive=2)
    with pytest.raises(NonFiniteLossError, match='3 consecutive skipped steps > NAN_MAX_CONSECUTIVE=2'):
        tr.train(TrainState(), 1)


def test_non_finite_gradient_norm_is_skipped(tmp_path, caplog):
    tr = make(tmp_path, nan_frames=[])
    calls = {'n': 0}

    def poison(grad):
        calls['n'] += 1
        return grad * math.inf if calls['n'] == 2 else grad

    tr.model.box.weight.register_hook(poison)
    with caplog.at_level(logging.WARNING, logger='test_train_nan'):
        tr.train(TrainState(), 1)
    assert [h[3] for h in tr.history].count(False) == 1 and 'non-finite gradient norm' in caplog.text
    assert all(torch.isfinite(p).all() for p in tr.model.parameters())


def test_guard_unit_checks_every_term():
    g = NanGuard('skip', 3)
    assert g.nonfinite_terms(torch.tensor(1.0), {'loss_vote': 0.5, 'loss_sa': float('inf'), 'num_pos': 3}) == \
        ['loss_sa']
    assert g.nonfinite_terms(torch.tensor(float('nan')), {}) == ['loss']
    with pytest.raises(ValueError, match="'skip' or 'stop'"):
        NanGuard('ignore')
