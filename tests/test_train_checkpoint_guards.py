"""Weights that would silently give a useless model are refused where they are loaded: a --pretrained_model matching
fewer than half of the model's tensors (unless --allow_partial_pretrained; any partial load is a WARNING listing the
skipped tensors), and nan / inf parameters or buffers on every path (resume, --pretrained_model, tools/test.py,
tools/demo.py and the predict API), each error naming the tensors."""
import logging
import os
import warnings

import pytest
import torch
import yaml

from conftest import load_tool
from test_train_standins import TOY_CLASSES, ToyDetector, toy_cfg, toy_cfg_dict

from pdmssd.train import checkpoint as C

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOG = logging.getLogger('test_train_checkpoint_guards')
train_tool = load_tool('train')
test_tool = load_tool('test')


@pytest.fixture(autouse=True)
def _undo_deterministic():
    yield
    torch.use_deterministic_algorithms(False)


@pytest.fixture
def cfg(tmp_path):
    d = toy_cfg_dict()
    d['OPTIMIZATION'].update(BATCH_SIZE_PER_GPU=3, NUM_EPOCHS=3)
    path = tmp_path / 'toy.yaml'
    path.write_text(yaml.safe_dump(d))
    return str(path)


def _train(cfg, out, *extra):
    return train_tool.main(['--cfg_file', cfg, '--output_dir', str(out), '--workers', '0', '--no_progress',
                            '--seed', '7', '--skip_eval', *extra])


def _toy_weights(path, width):
    c = toy_cfg()
    c.MODEL.WIDTH = width
    torch.manual_seed(3)
    return C.atomic_torch_save({'model_state': ToyDetector(c.MODEL, len(TOY_CLASSES)).state_dict()}, str(path))


# ------------------------------------------------------------------------------------------------ --pretrained_model
def test_pretrained_model_of_another_model_is_an_error_unless_allowed(cfg, tmp_path):
    other = _toy_weights(tmp_path / 'other.pth', width=8)              # the run's model has WIDTH 16
    with pytest.raises(C.PartialPretrainedError) as err:
        _train(cfg, tmp_path / 'a', '--pretrained_model', other, '--max_iters', '1')
    msg = str(err.value)
    assert other in msg and "loaded 4 of the model's 14 tensors" in msg and 'enc.0.weight' in msg
    assert '--allow_partial_pretrained' in msg
    assert not C.list_checkpoints(os.path.join(str(tmp_path / 'a'), 'toy', 'default', 'ckpt'))   # nothing trained
    r = _train(cfg, tmp_path / 'b', '--pretrained_model', other, '--allow_partial_pretrained', '--max_iters', '1')
    assert r['state'].it == 1
    log = open([os.path.join(r['run_dir'], f) for f in os.listdir(r['run_dir']) if f.startswith('log_train')][0]).read()
    assert "WARNING  " + other + ": loaded 4 of the model's 14 tensors; 10 keep their initialisation" in log


def test_partial_pretrained_load_is_a_warning_listing_the_skipped_tensors(tmp_path, caplog):
    c = toy_cfg()
    torch.manual_seed(0)
    path = C.atomic_torch_save({'model_state': ToyDetector(c.MODEL, 2).state_dict()}, str(tmp_path / 'pre.pth'))
    with caplog.at_level(logging.INFO, logger=LOG.name):
        loaded, skipped = C.load_pretrained(ToyDetector(c.MODEL, 3), path, logger=LOG)   # another class count
    assert skipped == ['cls.bias', 'cls.weight'] and len(loaded) == 12
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warned == [f"{path}: loaded 12 of the model's 14 tensors; 2 keep their initialisation (missing in the "
                      f"file or of another shape): cls.bias, cls.weight"]


# ------------------------------------------------------------------------------------------------ nan / inf weights
def _poison(state):
    state = dict(state)
    state['enc.0.weight'] = state['enc.0.weight'].clone()
    state['enc.0.weight'][0, 0] = float('nan')
    state['enc.1.running_var'] = state['enc.1.running_var'].clone()
    state['enc.1.running_var'][:2] = float('inf')                      # a buffer: BN statistics count too
    return state


def test_non_finite_weights_are_refused_on_every_training_and_test_path(cfg, tmp_path):
    r = _train(cfg, tmp_path / 'good', '--max_iters', '1')
    ckpt = C.load_checkpoint_file(r['last_ckpt'])
    ckpt['model_state'] = _poison(ckpt['model_state'])
    bad = C.atomic_torch_save(ckpt, str(tmp_path / 'nan.pth'))
    expect = (r'(?s)nan\.pth: 2 tensor\(s\) hold nan / inf.*enc\.0\.weight \(1 of 64 values\)'
              r'.*enc\.1\.running_var \(2 of')
    with pytest.raises(C.NonFiniteWeightsError, match=expect):
        _train(cfg, tmp_path / 'resume', '--ckpt', bad)
    with pytest.raises(C.NonFiniteWeightsError, match=expect):
        _train(cfg, tmp_path / 'pre', '--pretrained_model', bad, '--max_iters', '1')
    with pytest.raises(C.NonFiniteWeightsError, match=expect):
        test_tool.main(['--cfg_file', cfg, '--ckpt', bad, '--output_dir', str(tmp_path / 'eval'), '--workers', '0'])
    folder = tmp_path / 'ckpts'                                         # --eval_all reports it and goes on
    folder.mkdir()
    os.link(bad, folder / 'checkpoint_epoch_1.pth')
    os.link(r['last_ckpt'], folder / 'checkpoint_epoch_2.pth')
    res = test_tool.main(['--cfg_file', cfg, '--eval_all', '--ckpt_dir', str(folder), '--output_dir',
                          str(tmp_path / 'eval'), '--workers', '0'])
    assert list(res['failed']) == [str(folder / 'checkpoint_epoch_1.pth')]
    assert str(folder / 'checkpoint_epoch_2.pth') in res
    assert 'enc.0.weight' in res['failed'][str(folder / 'checkpoint_epoch_1.pth')]


def test_refused_weights_leave_the_model_untouched():
    c = toy_cfg()
    model, src = ToyDetector(c.MODEL, 3), ToyDetector(c.MODEL, 3)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(C.NonFiniteWeightsError):
        C.load_model_state(model, _poison(src.state_dict()), strict_shapes=True)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_non_finite_weights_are_refused_by_the_predict_api_and_demo(tmp_path):
    from pdmssd.api import Detector
    cfg_file = os.path.join(REPO, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')                                 # "random initial weights"
        state = Detector(cfg_file).model.state_dict()
    name = next(k for k in state if k.endswith('running_mean'))
    state[name] = torch.full_like(state[name], float('nan'))
    bad = C.atomic_torch_save({'model_state': state}, str(tmp_path / 'nan.pth'))
    with pytest.raises(C.NonFiniteWeightsError, match=f'nan.pth: 1 tensor.*{name}'):
        Detector(cfg_file, ckpt=bad)
    frame = os.path.join(REPO, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
    with pytest.raises(C.NonFiniteWeightsError, match=name):
        load_tool('demo').main(['--cfg_file', cfg_file, '--ckpt', bad, '--data_path', frame,
                                '--out_dir', str(tmp_path / 'demo'), '--quiet'])
