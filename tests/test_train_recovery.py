"""No lost work: --no_auto_resume does not silently overwrite a run, auto-resume falls back past a truncated newest
checkpoint, leftovers of killed writes are cleaned, and test.py --eval_all goes on past a corrupt checkpoint
(tools/train.py / tools/test.py with the stand-in detector and dataset)."""
import os

import pytest
import torch
import yaml

from conftest import load_tool
from test_train_standins import toy_cfg_dict  # noqa: F401  (also registers the stand-ins)

from pdmssd.train import checkpoint as C

train_tool = load_tool('train')
test_tool = load_tool('test')


@pytest.fixture
def cfg(tmp_path):
    d = toy_cfg_dict()
    d['OPTIMIZATION'].update(BATCH_SIZE_PER_GPU=3, NUM_EPOCHS=3)    # 10 frames: 4 steps per epoch
    path = tmp_path / 'toy_cpu.yaml'
    path.write_text(yaml.safe_dump(d))
    return str(path)


@pytest.fixture(autouse=True)
def _undo_deterministic():
    yield
    torch.use_deterministic_algorithms(False)


def _train(cfg, out, *extra):
    return train_tool.main(['--cfg_file', cfg, '--output_dir', str(out), '--workers', '0', '--no_progress',
                            '--seed', '7', '--skip_eval', *extra])


def test_no_auto_resume_refuses_to_overwrite_a_run(cfg, tmp_path):
    out = tmp_path / 'output'
    r = _train(cfg, out, '--max_iters', '2')
    before = sorted(os.listdir(os.path.join(r['run_dir'], 'ckpt')))
    mtime = os.path.getmtime(r['last_ckpt'])
    with pytest.raises(C.ResumeError, match=r'already holds 1 checkpoint.*--overwrite_run'):
        _train(cfg, out, '--no_auto_resume', '--max_iters', '2')
    assert sorted(os.listdir(os.path.join(r['run_dir'], 'ckpt'))) == before
    assert os.path.getmtime(r['last_ckpt']) == mtime
    r2 = _train(cfg, out, '--no_auto_resume', '--overwrite_run', '--max_iters', '1')   # told to: trains afresh
    assert r2['state'].it == 1


def test_auto_resume_falls_back_past_a_truncated_checkpoint_and_cleans_temp_files(cfg, tmp_path):
    out = tmp_path / 'output'
    r = _train(cfg, out, '--ckpt_save_interval', '1')                  # epochs 1..3
    ckpt_dir = os.path.join(r['run_dir'], 'ckpt')
    newest = os.path.join(ckpt_dir, 'checkpoint_epoch_3.pth')
    data = open(newest, 'rb').read()
    with open(newest, 'wb') as f:
        f.write(data[:len(data) // 3])                                 # a write cut short outside our control
    leftover = os.path.join(ckpt_dir, '.checkpoint_epoch_4.pth.abc123.tmp')
    with open(leftover, 'wb') as f:
        f.write(b'partial')                                            # a killed atomic write
    r2 = _train(cfg, out)
    assert r2['history'][0][0] == 8                                    # resumed after epoch 2 (step 8), not afresh
    assert r2['state'].epoch == 3 and not os.path.exists(leftover)
    logs = [os.path.join(r['run_dir'], p) for p in os.listdir(r['run_dir']) if p.startswith('log_train_')]
    log = open(max(logs, key=os.path.getmtime)).read()                # the second run's log
    assert 'skipping unreadable checkpoint' in log and 'checkpoint_epoch_3.pth' in log
    assert 'auto-resume from' in log and 'checkpoint_epoch_2.pth' in log and leftover in log


def test_eval_all_reports_a_corrupt_checkpoint_and_goes_on(cfg, tmp_path):
    out = tmp_path / 'output'
    r = _train(cfg, out)
    ckpt_dir = os.path.join(r['run_dir'], 'ckpt')
    with open(os.path.join(ckpt_dir, 'checkpoint_epoch_2.pth'), 'wb') as f:
        f.write(b'garbage')
    res = test_tool.main(['--cfg_file', cfg, '--eval_all', '--output_dir', str(out), '--workers', '0'])
    good = {os.path.join(ckpt_dir, f'checkpoint_epoch_{e}.pth') for e in (1, 3)}
    assert set(res) - {'failed'} == good                               # epoch 3 still evaluated after the bad one
    assert list(res['failed']) == [os.path.join(ckpt_dir, 'checkpoint_epoch_2.pth')]
    assert 'not a readable checkpoint' in res['failed'][os.path.join(ckpt_dir, 'checkpoint_epoch_2.pth')]
