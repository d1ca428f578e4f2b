"""Checkpoint files: atomic writes under failure, retention, safe loading, pretrained loading with skipped heads."""
import logging
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from test_train_standins import TOY_CLASSES, ToyDetector, toy_cfg

from pdmssd.train import checkpoint as C

LOG = logging.getLogger('test_train_checkpoint')


def test_failure_during_write_keeps_previous_checkpoint(tmp_path, monkeypatch):
    path = str(tmp_path / 'checkpoint_epoch_1.pth')
    C.atomic_torch_save({'it': 1, 'w': torch.ones(3)}, path)
    real_save = torch.save

    def half_then_fail(obj, f, *a, **kw):
        f.write(b'PK\x03\x04 partial bytes')
        raise OSError('disk full (simulated)')

    monkeypatch.setattr(C.torch, 'save', half_then_fail)
    with pytest.raises(OSError, match='simulated'):
        C.atomic_torch_save({'it': 2, 'w': torch.zeros(3)}, path)
    monkeypatch.setattr(C.torch, 'save', real_save)
    ck = C.load_checkpoint_file(path)
    assert ck['it'] == 1 and torch.equal(ck['w'], torch.ones(3))
    assert os.listdir(tmp_path) == ['checkpoint_epoch_1.pth']   # temp file cleaned up


@pytest.mark.subprocess
def test_process_killed_mid_write_leaves_previous_loadable(tmp_path):
    """A hard crash (os._exit mid-write, no cleanup) still leaves the old file intact; leftovers are ignored."""
    path = str(tmp_path / 'checkpoint_iter_5.pth')
    C.atomic_torch_save({'it': 5}, path)
    script = textwrap.dedent(f'''
        import os, torch
        from pdmssd.train import checkpoint as C
        def crash(obj, f, *a, **k):
            f.write(b'x' * 1000)
            f.flush()
            os._exit(9)
        C.torch.save = crash
        C.atomic_torch_save({{'it': 6}}, {path!r})
    ''')
    proc = subprocess.run([sys.executable, '-c', script], capture_output=True, timeout=120)
    assert proc.returncode == 9
    leftovers = [f for f in os.listdir(tmp_path) if f.endswith('.tmp')]
    assert len(leftovers) == 1                                # the crash left its temp file ...
    assert C.load_checkpoint_file(path)['it'] == 5           # ... but the checkpoint is the old one
    assert C.list_checkpoints(str(tmp_path)) == [path]       # and auto-resume ignores the temp file


def test_truncated_file_gives_clear_error(tmp_path):
    path = tmp_path / 'checkpoint_epoch_3.pth'
    C.atomic_torch_save({'it': 3, 'w': torch.arange(1000.0)}, str(path))
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    with pytest.raises(RuntimeError, match='truncated or corrupt'):
        C.load_checkpoint_file(str(path))
    with pytest.raises(FileNotFoundError, match='checkpoint not found'):
        C.load_checkpoint_file(str(tmp_path / 'nope.pth'))


def test_retention_keeps_newest(tmp_path):
    paths = []
    for e in range(1, 6):
        p = C.atomic_torch_save({'epoch': e}, str(tmp_path / f'checkpoint_epoch_{e}.pth'))
        os.utime(p, (1000 + e, 1000 + e))
        paths.append(p)
    removed = C.enforce_retention(str(tmp_path), 3, keep=[paths[-1]])
    assert sorted(removed) == sorted(paths[:2])
    assert C.list_checkpoints(str(tmp_path)) == paths[2:]


def test_full_checkpoint_loads_with_weights_only(tmp_path):
    from pdmssd.utils.common_utils import get_rng_state
    cfg = toy_cfg()
    model = ToyDetector(cfg.MODEL, 2)
    opt = torch.optim.Adam(model.parameters())
    ck = C.build_checkpoint(model, opt, epoch=1, it=3, rng_state=get_rng_state(), cfg=cfg)
    path = C.atomic_torch_save(ck, str(tmp_path / 'checkpoint_iter_3.pth'))
    loaded = torch.load(path, weights_only=True)     # raises if anything needs full unpickling
    assert loaded['cfg_hash'] == C.config_hash(cfg) and loaded['version'].startswith('0.')
    assert loaded['cfg']['MODEL']['NAME'] == 'ToyDetector'
    other = toy_cfg()
    other.MODEL.WIDTH = 8
    assert C.config_hash(other) != C.config_hash(cfg)
    assert C.config_differences(loaded['cfg'], other) == ['MODEL.WIDTH: 16 -> 8']


def test_pretrained_with_other_class_count_skips_head(tmp_path, caplog):
    cfg = toy_cfg()
    torch.manual_seed(0)
    src = ToyDetector(cfg.MODEL, 2)
    path = C.atomic_torch_save({'model_state': src.state_dict(), 'epoch': 80}, str(tmp_path / 'pre.pth'))
    torch.manual_seed(1)
    dst = ToyDetector(cfg.MODEL, 3)
    cls_before = dst.cls.weight.detach().clone()
    with caplog.at_level(logging.INFO, logger='test_train_checkpoint'):
        loaded, skipped = C.load_pretrained(dst, path, logger=LOG)
    assert skipped == ['cls.bias', 'cls.weight']
    assert torch.equal(dst.enc[0].weight, src.enc[0].weight) and torch.equal(dst.box.bias, src.box.bias)
    assert torch.equal(dst.cls.weight, cls_before)
    assert 'skipped (shape) cls.weight: checkpoint (2, 16) vs model (3, 16)' in caplog.text
    # the resume path is strict and explains the alternative
    with pytest.raises(ValueError, match=r'(?s)--pretrained_model.*shape cls.weight'):
        C.load_model_state(dst, src.state_dict(), strict_shapes=True)


def test_ddp_prefix_is_stripped_for_pretrained(tmp_path):
    cfg = toy_cfg()
    src = ToyDetector(cfg.MODEL, len(TOY_CLASSES))
    state = {'module.' + k: v for k, v in src.state_dict().items()}
    dst = ToyDetector(cfg.MODEL, len(TOY_CLASSES))
    loaded, skipped = C.load_model_state(dst, state, strict_shapes=False)
    assert not skipped and torch.equal(dst.box.weight, src.box.weight)
