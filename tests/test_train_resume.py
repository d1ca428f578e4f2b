"""Resume exactness: N steps in one go == k steps, checkpoint, fresh objects, resume, N - k steps (bitwise).

The stand-in data pipeline shuffles and augments with numpy / python / torch / Generator RNGs and the model
uses dropout and random subsampling, so this only passes if the checkpoint restores the model, optimizer,
schedule, every RNG and the data position in the middle of an epoch.
"""
import logging
import os
import random

import numpy as np
import pytest
import torch

from test_train_standins import TOY_CLASSES, ToyDetector, ToyTrainDataset, toy_cfg, toy_to_device

from pdmssd.train.checkpoint import load_checkpoint_file, restore_training_state
from pdmssd.datasets.dataloader import build_loader
from pdmssd.train.nan_guard import NanGuard
from pdmssd.train.optimization import build_optimizer, build_scheduler
from pdmssd.train.train_loop import Trainer, TrainState
from pdmssd.utils.common_utils import set_deterministic

LOG = logging.getLogger('test_train_resume')


@pytest.fixture(autouse=True)
def _deterministic():
    set_deterministic(True)
    yield
    set_deterministic(False)


def make(cfg, ckpt_dir, init_seed=0, workers=0, seed=5):
    torch.manual_seed(init_seed)
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    bs = cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU
    loader, sampler = build_loader(ds, bs, shuffle=True, seed=seed, workers=workers)
    model = ToyDetector(cfg.MODEL, len(TOY_CLASSES))
    opt = build_optimizer(model, cfg.OPTIMIZATION)
    trainer = Trainer(model, opt, None, loader, sampler, cfg.OPTIMIZATION, toy_to_device,
                      NanGuard('skip', 5, LOG), cfg, str(ckpt_dir), LOG, progress=False, max_ckpt_save_num=0)
    trainer.scheduler = build_scheduler(opt, cfg.OPTIMIZATION, trainer.steps_per_epoch)
    return trainer


def scramble_rngs():
    """What a fresh process would have: unrelated global RNG states."""
    random.seed(4242)
    np.random.seed(4242)
    torch.manual_seed(4242)


def resume(cfg, ckpt_path, ckpt_dir, workers=0, drop=(), **kw):
    scramble_rngs()
    tr = make(cfg, ckpt_dir, init_seed=77, workers=workers, seed=999)   # other init and CLI seed on purpose
    ckpt = load_checkpoint_file(ckpt_path)
    for k in drop:
        ckpt[k] = None
    state = TrainState(*restore_training_state(ckpt, tr.model, tr.optimizer, tr.scheduler, sampler=tr.sampler,
                                               batch_size=cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU,
                                               nan_guard=tr.guard, cfg=cfg, logger=LOG, source=ckpt_path, **kw))
    return tr, state


def assert_same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def run_reference(cfg, tmp_path, n):
    torch.manual_seed(123)
    ref = make(cfg, tmp_path / 'ref')
    state, reason = ref.train(TrainState(), cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=n)
    return ref, state


# 10 frames, batch 4 -> 3 batches (4, 4, 2) per epoch; 3 epochs = 9 steps. Stop at k = 4 (middle of epoch 2).
def test_resume_mid_epoch_is_bitwise_identical(tmp_path):
    cfg = toy_cfg()
    n, k = 8, 4
    ref, ref_state = run_reference(cfg, tmp_path, n)
    assert (ref_state.epoch, ref_state.batch_in_epoch) == (2, 2)

    torch.manual_seed(123)
    first = make(cfg, tmp_path / 'run')
    state, reason = first.train(TrainState(), cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=k)
    assert reason == 'max_iters' and (state.epoch, state.batch_in_epoch, state.it) == (1, 1, k)
    ckpt_path = tmp_path / 'run' / f'checkpoint_iter_{k}.pth'
    assert ckpt_path.is_file()
    ckpt = load_checkpoint_file(str(ckpt_path))
    for key in ('model_state', 'optimizer_state', 'scheduler_state', 'rng_state', 'data_state', 'cfg',
                'cfg_hash', 'version', 'epoch', 'it', 'batch_in_epoch'):
        assert ckpt.get(key) is not None, key

    tr, state = resume(cfg, str(ckpt_path), tmp_path / 'run')
    assert (state.epoch, state.it, state.batch_in_epoch) == (1, k, 1)
    state, reason = tr.train(state, cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=n)
    assert state.it == n
    ref_losses = [h[1] for h in ref.history[k:]]
    assert [h[1] for h in tr.history] == ref_losses          # exact float equality
    assert [h[1] for h in first.history] == [h[1] for h in ref.history[:k]]
    assert_same_weights(ref.model, tr.model)
    assert int(tr.model.global_step) == n
    for pa, pb in zip(ref.optimizer.param_groups, tr.optimizer.param_groups):
        assert pa['lr'] == pb['lr'] and pa['betas'] == pb['betas']


def test_resume_with_dataloader_workers_matches_single_process(tmp_path):
    """Per-frame seeding makes the data independent of the number of worker processes."""
    cfg = toy_cfg()
    n, k = 5, 2
    ref, _ = run_reference(cfg, tmp_path, n)
    torch.manual_seed(123)
    first = make(cfg, tmp_path / 'run', workers=2)
    first.train(TrainState(), cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=k)
    tr, state = resume(cfg, str(tmp_path / 'run' / f'checkpoint_iter_{k}.pth'), tmp_path / 'run', workers=2)
    tr.train(state, cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=n)
    assert [h[1] for h in tr.history] == [h[1] for h in ref.history[k:]]
    assert_same_weights(ref.model, tr.model)


def test_without_rng_state_resume_diverges(tmp_path):
    """Negative control: the comparison above is sensitive (dropout / subsampling use the restored RNG)."""
    cfg = toy_cfg()
    n, k = 6, 4
    ref, _ = run_reference(cfg, tmp_path, n)
    torch.manual_seed(123)
    make(cfg, tmp_path / 'run').train(TrainState(), cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=k)
    tr, state = resume(cfg, str(tmp_path / 'run' / f'checkpoint_iter_{k}.pth'), tmp_path / 'run',
                       drop=('rng_state',))
    tr.train(state, cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=n)
    assert [h[1] for h in tr.history] != [h[1] for h in ref.history[k:]]


def test_changed_schedule_is_refused_unless_allowed(tmp_path, caplog):
    cfg = toy_cfg()
    torch.manual_seed(1)
    make(cfg, tmp_path).train(TrainState(), cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=2)
    path = str(tmp_path / 'checkpoint_iter_2.pth')
    longer = toy_cfg()
    longer.OPTIMIZATION.NUM_EPOCHS = 6
    with pytest.raises(ValueError, match=r'schedule changed.*total_steps: checkpoint 9 -> now 18'):
        resume(longer, path, tmp_path)
    with caplog.at_level(logging.WARNING, logger='test_train_resume'):
        tr, state = resume(longer, path, tmp_path, allow_schedule_change=True)
    assert state.it == 2 and 'Continuing with the new schedule' in caplog.text
    assert 'OPTIMIZATION.NUM_EPOCHS: 3 -> 6' in caplog.text     # config diff is reported too


def test_mid_epoch_resume_with_other_batch_size_is_refused(tmp_path):
    cfg = toy_cfg()
    torch.manual_seed(1)
    make(cfg, tmp_path).train(TrainState(), cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=1)
    other = toy_cfg()
    other.OPTIMIZATION.BATCH_SIZE_PER_GPU = 5   # 2 batches/epoch -> 6 steps: schedule differs as well
    with pytest.raises(ValueError, match='middle of epoch 1 with batch/gpu=4'):
        resume(other, str(tmp_path / 'checkpoint_iter_1.pth'), tmp_path, allow_schedule_change=True)


def test_weights_only_checkpoint_is_not_a_training_checkpoint(tmp_path):
    cfg = toy_cfg()
    tr = make(cfg, tmp_path)
    torch.save({'model_state': tr.model.state_dict()}, os.path.join(tmp_path, 'w.pth'))
    with pytest.raises(ValueError, match='not a training checkpoint.*--pretrained_model'):
        resume(cfg, os.path.join(tmp_path, 'w.pth'), tmp_path)


def test_stop_at_epoch_end_reuses_the_epoch_checkpoint_and_resumes_exactly(tmp_path):
    cfg = toy_cfg()
    n, k = 9, 3                     # 3 steps per epoch: k is the end of epoch 1
    ref, _ = run_reference(cfg, tmp_path, n)
    torch.manual_seed(123)
    state, reason = make(cfg, tmp_path / 'run').train(TrainState(), cfg.OPTIMIZATION.NUM_EPOCHS, max_iters=k)
    assert reason == 'max_iters' and (state.epoch, state.batch_in_epoch) == (1, 0)
    assert sorted(os.listdir(tmp_path / 'run')) == ['checkpoint_epoch_1.pth']   # no duplicate iter checkpoint
    tr, state = resume(cfg, str(tmp_path / 'run' / 'checkpoint_epoch_1.pth'), tmp_path / 'run')
    state, reason = tr.train(state, cfg.OPTIMIZATION.NUM_EPOCHS)
    assert reason == 'done' and state.it == n
    assert [h[1] for h in tr.history] == [h[1] for h in ref.history[k:]]
    assert_same_weights(ref.model, tr.model)
