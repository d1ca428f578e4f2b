"""The command lines of tools/: arguments that would give a silent wrong answer or a crash later are refused at
parse time (nan / out-of-range score thresholds, zero counts, run tags that leave --output_dir), a conversion onto
its own input is refused, and every tool reports an error as one ``error:`` line (the traceback only with
--debug)."""
import os
import runpy
import subprocess
import sys

import pytest
import torch
import yaml

from conftest import REPO_ROOT, load_tool
from test_train_standins import TOY_CLASSES, ToyDetector, toy_cfg, toy_cfg_dict

from pdmssd.train import checkpoint as C
from pdmssd.utils import cli

FRAME = os.path.join(REPO_ROOT, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
IA_CPU = os.path.join(REPO_ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')


# ------------------------------------------------------------------------------------------------ parse time
@pytest.mark.parametrize('tool, argv, message', [
    ('demo', ['--data_path', 'f.bin', '--score_thresh', 'nan'], "--score-thresh: 'nan': must be a finite number"),
    ('demo', ['--data_path', 'f.bin', '--score-thresh', '1.5'], 'must lie in [0, 1]'),
    ('demo', ['--data_path', 'f.bin', '--vis_thresh', 'inf'], '--vis_thresh'),
    ('demo', ['--data_path', 'f.bin', '--batch_size', '0'], "--batch_size: '0': must be a positive integer"),
    ('kitti_eval', ['--label-dir', 'l', '--pred-dir', 'p', '--score-thresh', 'nan'], 'must be a finite number'),
    ('test', ['--cfg_file', 'x.yaml', '--infer_time', '--infer_frames', '0'], '--infer_frames'),
    ('test', ['--cfg_file', 'x.yaml', '--extra_tag', '..'], 'stays inside'),
    ('train', ['--cfg_file', 'x.yaml', '--max_ckpt_save_num', '0'], 'or -1 to keep all'),
    ('train', ['--cfg_file', 'x.yaml', '--extra_tag', '../../x'], '--extra_tag'),
    ('train', ['--cfg_file', 'x.yaml', '--extra_tag', '/tmp/elsewhere'], 'no absolute path'),
    ('train', ['--cfg_file', 'x.yaml', '--extra_tag', 'a/../../b'], 'stays inside'),
    ('train', ['--cfg_file', 'x.yaml', '--epochs', '0'], 'must be a positive integer'),
    ('train', ['--cfg_file', 'x.yaml', '--max_minutes', 'nan'], 'finite'),
])
def test_bad_arguments_are_refused_at_parse_time(tool, argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        load_tool(tool).parse_args(argv)
    assert err.value.code == 2
    assert message in capsys.readouterr().err


def test_good_arguments_still_parse():
    train = load_tool('train').parse_args(['--cfg_file', 'x.yaml', '--max_ckpt_save_num', '-1',
                                           '--extra_tag', 'exp/a'])
    assert train.max_ckpt_save_num == -1 and train.extra_tag == 'exp/a'
    demo = load_tool('demo').parse_args(['--data_path', 'f.bin', '--score-thresh', '0.3', '--vis_thresh', '1'])
    assert demo.score_thresh == 0.3 and demo.vis_thresh == 1.0
    assert load_tool('test').parse_args(['--cfg_file', 'x.yaml', '--infer_frames', '3']).infer_frames == 3


def test_run_folder_of_a_scripted_tag_stays_inside_the_output_dir(tmp_path):
    from types import SimpleNamespace
    from pdmssd.train.runs import run_dir
    args = SimpleNamespace(cfg_file='cfgs/toy.yaml', output_dir=str(tmp_path), extra_tag='../../x')
    with pytest.raises(ValueError, match='--extra_tag'):
        run_dir(args)
    assert run_dir(SimpleNamespace(cfg_file='toy.yaml', output_dir=str(tmp_path), extra_tag='a/./b')) == \
        os.path.join(str(tmp_path), 'toy', 'a', 'b')


def test_predict_api_refuses_a_nan_score_threshold():
    from pdmssd.api import Detector
    with pytest.raises(ValueError, match=r'score_thresh nan must be a number in \[0, 1\]'):
        Detector(IA_CPU, score_thresh=float('nan'))


@pytest.mark.parametrize('value', ['nan', '1.5'])
def test_the_score_threshold_config_key_is_refused_like_the_flag(value, tmp_path):
    """``--set MODEL.POST_PROCESSING.SCORE_THRESH nan`` (or 1.5) gave 0 detections without a word."""
    from pdmssd.api import Detector
    from pdmssd.config import ConfigError
    pair = ['MODEL.POST_PROCESSING.SCORE_THRESH', value]
    with pytest.raises(ConfigError, match=r'cfg\.MODEL\.POST_PROCESSING\.SCORE_THRESH: .*(nan|outside \[0, 1\])'):
        Detector(IA_CPU, set_list=pair)
    frame = os.path.join(REPO_ROOT, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
    with pytest.raises(ConfigError, match='SCORE_THRESH'):
        load_tool('demo').main(['--cfg_file', IA_CPU, '--data_path', frame, '--out_dir', str(tmp_path), '--set', *pair])
    assert not os.listdir(tmp_path)


# ------------------------------------------------------------------------------------------------ convert_checkpoint
def test_convert_checkpoint_refuses_to_write_over_its_input(tmp_path):
    src = C.atomic_torch_save({'model_state': {'w': torch.ones(2)}}, str(tmp_path / 'a.pth'))
    data = open(src, 'rb').read()
    link = str(tmp_path / 'b.pth')
    os.link(src, link)                                                  # another name of the same file
    tool = load_tool('convert_checkpoint')
    for dst in (src, os.path.join(str(tmp_path), '.', 'a.pth'), link):
        with pytest.raises(ValueError, match='is the input file'):
            tool.main([src, dst])
    assert open(src, 'rb').read() == data


# ------------------------------------------------------------------------------------------------ error style
def _run_as_script(tool, argv, monkeypatch):
    """``python tools/<tool>.py argv`` in this process (``__main__`` block included); returns the exit status."""
    monkeypatch.setattr(sys, 'argv', [f'{tool}.py'] + list(argv))
    with pytest.raises(SystemExit) as err:
        runpy.run_path(os.path.join(REPO_ROOT, 'tools', f'{tool}.py'), run_name='__main__')
    return err.value.code


def _one_error_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert 'Traceback' not in err and lines[-1].startswith('error: '), err
    return lines[-1]


@pytest.fixture
def garbage(tmp_path):
    path = tmp_path / 'garbage.pth'
    path.write_bytes(b'not a checkpoint')
    return str(path)


def test_demo_and_convert_report_one_error_line(garbage, tmp_path, monkeypatch, capsys):
    code = _run_as_script('demo', ['--cfg_file', IA_CPU, '--ckpt', garbage, '--data_path', FRAME,
                                   '--out_dir', str(tmp_path / 'o')], monkeypatch)
    line = _one_error_line(capsys.readouterr().err)
    assert code == 1 and garbage in line and 'not a readable checkpoint' in line
    code = _run_as_script('convert_checkpoint', [garbage, garbage], monkeypatch)
    assert code == 1 and 'is the input file' in _one_error_line(capsys.readouterr().err)
    code = _run_as_script('convert_checkpoint', [garbage, str(tmp_path / 'new.pth')], monkeypatch)
    assert code == 1 and 'not a readable checkpoint' in _one_error_line(capsys.readouterr().err)


def test_strict_load_in_test_tool_reports_one_error_line(tmp_path, monkeypatch, capsys):
    d = toy_cfg_dict()
    d['MODEL']['WIDTH'] = 8
    cfg = tmp_path / 'toy.yaml'
    cfg.write_text(yaml.safe_dump(d))
    ckpt = C.atomic_torch_save({'model_state': ToyDetector(toy_cfg().MODEL, len(TOY_CLASSES)).state_dict()},
                               str(tmp_path / 'w16.pth'))
    code = _run_as_script('test', ['--cfg_file', str(cfg), '--ckpt', ckpt, '--output_dir', str(tmp_path / 'out'),
                                   '--workers', '0'], monkeypatch)
    err = capsys.readouterr().err
    assert code == 1 and 'Traceback' not in err
    assert 'error: ' + ckpt + ' does not match the model' in err and 'shape enc.0.weight' in err


def test_debug_shows_the_traceback(garbage, tmp_path, monkeypatch):
    monkeypatch.setattr(sys, 'argv', ['demo.py', '--cfg_file', IA_CPU, '--ckpt', garbage, '--data_path', FRAME,
                                      '--out_dir', str(tmp_path / 'o'), '--debug'])
    with pytest.raises(C.CheckpointError, match='not a readable checkpoint'):
        runpy.run_path(os.path.join(REPO_ROOT, 'tools', 'demo.py'), run_name='__main__')


def test_unexpected_errors_keep_their_type_and_point_to_debug(capsys):
    def broken(argv):
        return {}['missing']
    with pytest.raises(SystemExit) as err:
        cli.run_main(broken, [])
    assert err.value.code == 1
    assert capsys.readouterr().err == "error: KeyError: 'missing' (run again with --debug for the traceback)\n"
    with pytest.raises(KeyError):
        cli.run_main(broken, ['--debug'])


@pytest.mark.subprocess
def test_demo_command_line_prints_one_error_line(garbage, tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(REPO_ROOT, 'tools', 'demo.py'), '--cfg_file', IA_CPU,
                           '--ckpt', garbage, '--data_path', FRAME, '--out_dir', str(tmp_path / 'o')],
                          capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS='1'))
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [f'error: {garbage}: not a readable checkpoint (no pickle data '
                                                f'torch.save writes)'], proc.stderr


def test_every_tool_reports_errors_through_the_shared_runner():
    """One error style for every command line: each script's ``__main__`` block calls ``cli.run_main`` and its
    parser has ``--debug`` (gpu_check.py, a GPU-machine report whose failures are table rows, is the exception)."""
    import ast
    tools = os.path.join(REPO_ROOT, 'tools')
    missing = []
    for name in sorted(os.listdir(tools)):
        if not name.endswith('.py') or name == 'gpu_check.py':
            continue
        with open(os.path.join(tools, name)) as f:
            text = f.read()
        tree = ast.parse(text)
        mains = [n for n in tree.body if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)]
        debug = any(flag in text for flag in ('--debug', 'add_debug_flag', 'infos_arg_parser'))
        if not mains or 'run_main(' not in ast.unparse(mains[0]) or not debug:
            missing.append(name)
    assert not missing, f'tools without the shared error style: {missing}'


@pytest.mark.subprocess
def test_a_tool_outside_training_prints_one_error_line(tmp_path):
    out = tmp_path / 'no_such_folder' / 'ref.md'
    cmd = [sys.executable, os.path.join(REPO_ROOT, 'tools', 'config_reference.py'), '--out', str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS='1'))
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [f"error: [Errno 2] No such file or directory: '{out}'"], proc.stderr
    proc = subprocess.run(cmd + ['--debug'], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, OMP_NUM_THREADS='1'))
    assert proc.returncode == 1 and 'Traceback' in proc.stderr
