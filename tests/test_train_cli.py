"""tools/train.py and tools/test.py end to end with the stand-in detector/dataset (registered by name, so the
real config loading, dataset/model builders and batch conversion are used): train -> checkpoint -> resume -> test.
"""
import glob
import importlib.util
import json
import os
import pickle

import pytest
import torch
import yaml

from test_train_standins import toy_cfg_dict  # noqa: F401  (also registers the stand-ins)

from pdmssd.config import load_config
from pdmssd.train.nan_guard import NonFiniteLossError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load_tool(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(REPO, 'tools', f'{name}.py'))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


train_tool = _load_tool('train')
test_tool = _load_tool('test')


@pytest.fixture
def toy_yaml(tmp_path):
    def write(**data_over):
        d = toy_cfg_dict(**data_over)
        d['OPTIMIZATION'].update(BATCH_SIZE_PER_GPU=3, NUM_EPOCHS=3)
        path = tmp_path / 'toy_cpu.yaml'
        path.write_text(yaml.safe_dump(d))
        return str(path)
    return write


def _train(cfg, out, *extra):
    return train_tool.main(['--cfg_file', cfg, '--output_dir', str(out), '--workers', '0', '--no_progress',
                            '--seed', '7', '--deterministic', *extra])


@pytest.fixture(autouse=True)
def _undo_deterministic():
    yield
    torch.use_deterministic_algorithms(False)


def test_train_layout_resume_and_test(toy_yaml, tmp_path):
    cfg = toy_yaml()
    out = tmp_path / 'output'
    # 10 frames / batch 3 -> 4 steps per epoch; stop at step 6 = middle of epoch 2
    r1 = _train(cfg, out, '--max_iters', '6')
    run = r1['run_dir']
    assert run == str(out / 'toy_cpu' / 'default') and r1['reason'] == 'max_iters'
    assert os.path.isfile(os.path.join(run, 'ckpt', 'checkpoint_epoch_1.pth'))
    assert os.path.isfile(os.path.join(run, 'ckpt', 'checkpoint_iter_6.pth'))
    assert glob.glob(os.path.join(run, 'tensorboard', 'events.out.tfevents.*'))
    assert glob.glob(os.path.join(run, 'log_train_*.txt'))
    saved = load_config(os.path.join(run, 'cfg.yaml'))          # the resolved config reloads
    assert saved.OPTIMIZATION.NAN_POLICY == 'skip' and saved.MODEL.WIDTH == 16
    assert os.path.isfile(os.path.join(run, 'eval', 'epoch_1_it6', 'result.pkl'))    # eval at the end
    assert r1['eval']['toy/frames'] == 10

    # resume (auto: newest checkpoint of the run folder) to the end vs. an uninterrupted run
    r2 = _train(cfg, out, '--skip_eval')
    assert r2['reason'] == 'done' and r2['state'].it == 12 and [h[0] for h in r2['history']] == list(range(6, 12))
    ref = _train(cfg, out, '--extra_tag', 'ref', '--skip_eval')
    assert [h[1] for h in ref['history'][6:]] == [h[1] for h in r2['history']]
    a = torch.load(os.path.join(run, 'ckpt', 'checkpoint_epoch_3.pth'), weights_only=True)['model_state']
    b = torch.load(os.path.join(ref['run_dir'], 'ckpt', 'checkpoint_epoch_3.pth'), weights_only=True)['model_state']
    assert all(torch.equal(a[k], b[k]) for k in a)

    # the schedule must not change silently on resume
    with pytest.raises(ValueError, match='schedule changed'):
        _train(cfg, out, '--epochs', '5', '--skip_eval')

    # tools/test.py: one checkpoint, KITTI-style txt files, timing
    ck = os.path.join(run, 'ckpt', 'checkpoint_epoch_3.pth')
    res = test_tool.main(['--cfg_file', cfg, '--ckpt', ck, '--output_dir', str(out), '--workers', '0',
                          '--save_to_file', '--infer_time', '--infer_frames', '4', '--infer_warmup', '1',
                          '--batch_size', '2'])
    ev = os.path.join(run, 'eval', 'epoch_3', 'test', 'default')  # no DATA_SPLIT: 'test'
    with open(os.path.join(ev, 'result.pkl'), 'rb') as f:
        annos = pickle.load(f)
    assert [a['frame_id'] for a in annos] == [f'{i:06d}' for i in range(10)]    # dataset order
    assert len(os.listdir(os.path.join(ev, 'final_result', 'data'))) == 10
    info = json.load(open(os.path.join(ev, 'final_result', 'submission_info.json')))
    assert info['epoch'] == '3' and info['class_names'] == ['Car', 'Pedestrian'] and info['frames'] == 10
    t = res['infer_time']
    assert t['latency_bs1_ms_median'] > 0 and t['throughput_bs'] == 2 and t['throughput_fps_model'] > 0
    assert 'torch' in t['hardware'] and os.path.isfile(os.path.join(ev, 'infer_time.json'))
    assert res[ck]['toy/frames'] == 10


def test_eval_all_and_retention(toy_yaml, tmp_path):
    cfg = toy_yaml()
    out = tmp_path / 'output'
    r = _train(cfg, out, '--max_ckpt_save_num', '2', '--eval_after_epoch')
    ckpts = sorted(os.listdir(os.path.join(r['run_dir'], 'ckpt')))
    assert ckpts == ['checkpoint_epoch_2.pth', 'checkpoint_epoch_3.pth']
    evals = sorted(os.listdir(os.path.join(r['run_dir'], 'eval')))
    assert evals == ['epoch_1', 'epoch_2', 'epoch_3']             # after every epoch, no extra final pass
    assert all(os.path.isfile(os.path.join(r['run_dir'], 'eval', e, 'result.pkl')) for e in evals)
    res = test_tool.main(['--cfg_file', cfg, '--eval_all', '--output_dir', str(out), '--workers', '0'])
    assert sorted(k for k in res) == sorted(os.path.join(r['run_dir'], 'ckpt', c) for c in ckpts)
    record = os.path.join(r['run_dir'], 'eval', 'eval_all_default', 'eval_list_test.txt')
    assert open(record).read().split() == ckpts
    # a second --eval_all finds nothing new (and --wait gives up after --max_waiting_mins)
    assert test_tool.main(['--cfg_file', cfg, '--eval_all', '--output_dir', str(out), '--workers', '0', '--wait',
                           '--max_waiting_mins', '0.005', '--poll_seconds', '0.1']) == {}


def test_stop_on_nan_and_pretrained_other_classes(toy_yaml, tmp_path, caplog):
    out = tmp_path / 'output'
    cfg = toy_yaml(NAN_FRAMES=[2])
    with pytest.raises(NonFiniteLossError, match="'000002'"):
        _train(cfg, out, '--stop_on_nan', '--skip_eval')
    clean = toy_yaml()
    r = _train(clean, out, '--extra_tag', 'src', '--max_iters', '2', '--skip_eval')
    r2 = _train(clean, out, '--extra_tag', 'three', '--max_iters', '1', '--skip_eval',
                '--pretrained_model', r['last_ckpt'], '--set', 'CLASS_NAMES', "['Car','Pedestrian','Cyclist']")
    log = open(glob.glob(os.path.join(r2['run_dir'], 'log_train_*.txt'))[0]).read()
    assert 'skipped (shape) cls.weight: checkpoint (2, 16) vs model (3, 16)' in log


def test_bad_invocations_are_explained(toy_yaml, tmp_path, monkeypatch):
    cfg = toy_yaml()
    for k in ('RANK', 'WORLD_SIZE', 'MASTER_ADDR', 'MASTER_PORT'):
        monkeypatch.delenv(k, raising=False)
    with pytest.raises(RuntimeError, match='torchrun'):
        _train(cfg, tmp_path, '--launcher', 'pytorch')
    with pytest.raises(SystemExit, match='needs a CUDA device'):
        _train(cfg, tmp_path, '--use_amp', '--device', 'cpu')
    with pytest.raises(SystemExit):
        test_tool.main(['--cfg_file', cfg])


def test_max_minutes_bound_writes_resumable_checkpoint(toy_yaml, tmp_path):
    cfg = toy_yaml()
    r = _train(cfg, tmp_path, '--max_minutes', '0', '--skip_eval')
    assert r['reason'] == 'max_minutes' and r['state'].it == 0
    assert os.path.basename(r['last_ckpt']) == 'checkpoint_iter_0.pth'
    r2 = _train(cfg, tmp_path, '--max_iters', '5', '--skip_eval')      # continues from it
    assert r2['reason'] == 'max_iters' and [h[0] for h in r2['history']] == list(range(5))


def test_the_code_version_is_taken_before_training_and_is_that_of_every_checkpoint(toy_yaml, tmp_path,
                                                                                   monkeypatch):
    """The commit a run trained on comes from its training process: asked once before the first step (a checkout
    that moves on meanwhile does not change it), logged, stored in every checkpoint and returned (accuracy.py
    records it per segment)."""
    from pdmssd.train import checkpoint as ckpt_utils
    heads = iter([('abc1234567', False), ('def7654321', True)])
    monkeypatch.setattr(ckpt_utils, 'git_head', lambda digits=10: next(heads))
    ckpt_utils.code_version.cache_clear()
    try:
        r = _train(toy_yaml(), tmp_path, '--max_iters', '6', '--ckpt_save_interval', '1', '--skip_eval')
    finally:
        ckpt_utils.code_version.cache_clear()
    ckpts = ckpt_utils.list_checkpoints(os.path.join(r['run_dir'], 'ckpt'))
    assert r['code_version'].endswith('+abc1234567') and len(ckpts) == 2
    assert {ckpt_utils.load_checkpoint_file(p)['version'] for p in ckpts} == {r['code_version']}
    log = open(sorted(glob.glob(os.path.join(r['run_dir'], 'log_train_*.txt')))[-1]).read()
    assert f'code version {r["code_version"]}' in log


@pytest.mark.subprocess
def test_command_line_errors_are_one_line(tmp_path):
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'train.py'), '--cfg_file',
                           str(tmp_path / 'missing.yaml'), '--output_dir', str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip().startswith('error: config file not found')
    assert 'Traceback' not in proc.stderr


def test_mlp_layout_switch_holds_for_the_run_only(toy_yaml, tmp_path):
    """--mlp_layout channels_first: logged for the run, and an in-process caller keeps its own policy after it."""
    from pdmssd.models.model_utils import pointwise
    r = _train(toy_yaml(), tmp_path / 'out', '--max_iters', '1', '--skip_eval', '--mlp_layout', 'channels_first')
    (log,) = glob.glob(os.path.join(r['run_dir'], 'log_train_*.txt'))
    seen = [ln for ln in open(log) if 'shared MLP layout' in ln]
    assert len(seen) == 1 and seen[0].rstrip().endswith('shared MLP layout: channels_first')
    assert pointwise.current_layout(training=True) == 'rows'
    r = _train(toy_yaml(), tmp_path / 'out', '--max_iters', '1', '--skip_eval', '--extra_tag', 'rows')
    (log,) = glob.glob(os.path.join(r['run_dir'], 'log_train_*.txt'))
    assert any(ln.rstrip().endswith('shared MLP layout: rows') for ln in open(log))
