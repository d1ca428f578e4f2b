"""Safe checkpoint loading: a crafted file is refused (its code never runs) unless explicitly allowed, OpenPCDet-style
files with numpy scalars / EasyDicts load without a full unpickle, and junk files give one error naming the file."""
import os
import pickle
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch
from easydict import EasyDict

from conftest import load_tool
from pdmssd.train import checkpoint as C

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _Payload:
    """Unpickling this touches ``marker``: the stand-in for the code a hostile checkpoint would run."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f'touch {self.marker}',))


@pytest.fixture
def crafted(tmp_path):
    marker = tmp_path / 'code_ran'
    path = tmp_path / 'crafted.pth'
    torch.save({'model_state': {'w': torch.ones(2)}, 'epoch': 1, 'x': _Payload(marker)}, path)
    return str(path), marker


def test_crafted_checkpoint_is_refused_and_its_code_never_runs(crafted, monkeypatch):
    path, marker = crafted
    monkeypatch.delenv(C.UNSAFE_CKPT_ENV, raising=False)
    with pytest.raises(C.CheckpointError) as err:
        C.load_checkpoint_file(path)
    msg = str(err.value)
    assert path in msg and 'system' in msg and '--allow_unsafe_checkpoint' in msg and C.UNSAFE_CKPT_ENV in msg
    with pytest.raises(C.CheckpointError, match='refused'):
        C.load_pretrained(torch.nn.Linear(2, 2), path)              # train.py --pretrained_model
    with pytest.raises(C.CheckpointError, match='refused'):
        C.load_checkpoint_file(path, allow_unsafe=False)
    assert not marker.exists()


def test_demo_refuses_a_crafted_checkpoint(crafted, monkeypatch, tmp_path):
    path, marker = crafted
    monkeypatch.delenv(C.UNSAFE_CKPT_ENV, raising=False)
    frame = os.path.join(REPO, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
    with pytest.raises(C.CheckpointError, match='refused'):
        load_tool('demo').main(['--cfg_file', os.path.join(REPO, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml'),
                                '--ckpt', path, '--data_path', frame, '--out_dir', str(tmp_path / 'out'), '--quiet'])
    assert not marker.exists()


def test_explicit_opt_in_by_argument_or_environment(crafted, monkeypatch):
    path, marker = crafted
    monkeypatch.delenv(C.UNSAFE_CKPT_ENV, raising=False)
    with pytest.warns(UserWarning, match='unpickling the whole file'):
        ck = C.load_checkpoint_file(path, allow_unsafe=True)
    assert marker.exists() and ck['epoch'] == 1
    marker.unlink()
    monkeypatch.setenv(C.UNSAFE_CKPT_ENV, '1')
    with pytest.warns(UserWarning):
        C.load_checkpoint_file(path)
    assert marker.exists()
    for tool in ('train', 'test', 'demo'):
        parse = load_tool(tool).parse_args
        base = ['--cfg_file', 'x.yaml'] + (['--data_path', 'f.bin'] if tool == 'demo' else [])
        assert parse(base + ['--allow_unsafe_checkpoint']).allow_unsafe_checkpoint is True
        assert parse(base).allow_unsafe_checkpoint is None        # None: the environment variable decides


@pytest.mark.parametrize('legacy_format', [False, True])
def test_openpcdet_style_checkpoint_loads_without_full_unpickle(tmp_path, legacy_format, monkeypatch):
    """OpenPCDet's one-cycle optimizer state holds numpy floats; some forks store EasyDict configs / arrays."""
    monkeypatch.delenv(C.UNSAFE_CKPT_ENV, raising=False)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    opt_state = opt.state_dict()
    opt_state['param_groups'][0].update(lr=np.float64(0.003), betas=(np.float64(0.95), 0.99))
    ckpt = {'epoch': np.int64(80), 'it': 37120, 'model_state': model.state_dict(), 'optimizer_state': opt_state,
            'version': 'pcdet+0.5.2', 'cfg': EasyDict({'MODEL': {'NAME': 'IASSD'}}),
            'anchors': np.arange(6, dtype=np.float32).reshape(2, 3), 'dtype': np.dtype('float32'),
            'flag': np.bool_(True)}
    path = str(tmp_path / 'pcdet.pth')
    torch.save(ckpt, path, _use_new_zipfile_serialization=not legacy_format)
    loaded = C.load_checkpoint_file(path)
    assert loaded['epoch'] == 80 and loaded['optimizer_state']['param_groups'][0]['lr'] == 0.003
    assert loaded['cfg']['MODEL']['NAME'] == 'IASSD'                # an EasyDict comes back as a dict
    assert np.array_equal(loaded['anchors'], ckpt['anchors']) and loaded['dtype'] == np.float32
    target = torch.nn.Linear(3, 2)
    C.load_pretrained(target, path)
    assert torch.equal(target.weight, model.weight)


def _junk_files(folder):
    files = {
        'random.pth': np.random.default_rng(0).bytes(4096),
        'text.pth': b'hello world\nthis is not a checkpoint\n',
        'empty.pth': b'',
    }
    for name, data in files.items():
        (folder / name).write_bytes(data)
    good = folder / 'good.pth'
    torch.save({'w': torch.arange(1000.0)}, good)
    (folder / 'half.pth').write_bytes(good.read_bytes()[:2000])
    with zipfile.ZipFile(folder / 'zip.pth', 'w') as z:
        z.writestr('notes.txt', 'not a checkpoint')
    with open(folder / 'plain_pickle.pth', 'wb') as f:
        pickle.dump({'a': 1}, f, protocol=4)
    return sorted(p.name for p in folder.iterdir() if p.name != 'good.pth')


def test_junk_files_give_one_clear_error_naming_the_file(tmp_path):
    names = _junk_files(tmp_path)
    assert len(names) == 6
    for name in names:
        path = str(tmp_path / name)
        with pytest.raises(C.CheckpointError) as err:
            C.load_checkpoint_file(path)
        assert str(err.value).startswith(path + ': '), name
        assert 'not a readable checkpoint' in str(err.value), name


# ------------------------------------------------------------------------------- CUSTOM_IMPORTS of a stored config
MARKER_MODULE = 'ckpt_marker_22'


@pytest.fixture
def importing_ckpt(tmp_path, monkeypatch):
    """A zoo checkpoint whose stored config was edited to import ``ckpt_marker_22``, a module in the working
    directory that writes a marker file when it is imported (the stand-in for code a checkpoint would run)."""
    blob = torch.load(os.path.join(REPO, 'model_zoo', 'ia_ssd_cpu.pth'), weights_only=True)
    blob['cfg']['CUSTOM_IMPORTS'] = [MARKER_MODULE]
    path = tmp_path / 'edited.pth'
    torch.save(blob, path)
    marker = tmp_path / 'module_ran'
    (tmp_path / f'{MARKER_MODULE}.py').write_text(f'open({str(marker)!r}, "w").close()\n')
    monkeypatch.chdir(tmp_path)
    # import_custom_modules appends the working directory to sys.path: each test gets its own copy of sys.path,
    # so an earlier test's folder (with a module of the same name) cannot serve this one's import
    monkeypatch.setattr(sys, 'path', list(sys.path))
    yield str(path), marker
    sys.modules.pop(MARKER_MODULE, None)


def test_stored_config_imports_nothing_unless_asked(importing_ckpt):
    """Detector(None, ckpt): a module the checkpoint's config names is refused, by name, and never runs; the
    explicit opt-in imports it; the user's own config file needs no opt-in."""
    from pdmssd.api import Detector
    from pdmssd.config import ConfigError
    path, marker = importing_ckpt
    with pytest.raises(ConfigError) as err:
        Detector(None, path)
    msg = str(err.value)
    assert path in msg and f"CUSTOM_IMPORTS ['{MARKER_MODULE}']" in msg and 'allow_imports=True' in msg
    assert '--allow_ckpt_imports' in msg and not marker.exists()
    with pytest.raises(ConfigError, match=MARKER_MODULE):                    # also with --set overrides
        Detector(None, path, set_list=['MODEL.POST_PROCESSING.SCORE_THRESH', '0.2'])
    assert not marker.exists()
    det = Detector(None, path, allow_imports=True)
    assert marker.exists() and det.cfg.CUSTOM_IMPORTS == [MARKER_MODULE]
    marker.unlink()
    Detector(None, path)        # already imported by the process: nothing more runs, no opt-in needed
    assert not marker.exists()


def _python(*args, cwd):
    """``python args`` in ``cwd`` with this repository's package first on the path."""
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    env.update(OMP_NUM_THREADS='1', PYTHONPATH=REPO)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def _tool(name, *args, cwd):
    return _python(os.path.join(REPO, 'tools', f'{name}.py'), *args, cwd=cwd)


@pytest.mark.subprocess
def test_demo_and_export_import_nothing_from_a_checkpoint_unless_asked(importing_ckpt, tmp_path):
    path, marker = importing_ckpt
    frame = os.path.join(REPO, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')
    demo = ['--ckpt', path, '--data_path', frame, '--out_dir', str(tmp_path / 'demo'), '--quiet']
    for r in (_tool('demo', *demo, cwd=tmp_path),
              _tool('export', '--ckpt', path, '--out', str(tmp_path / 'x.pt2'), '--format', 'ep', cwd=tmp_path)):
        assert r.returncode == 1 and f"CUSTOM_IMPORTS ['{MARKER_MODULE}']" in r.stderr, r.stderr[-2000:]
        assert '--allow_ckpt_imports' in r.stderr and not marker.exists()
    assert len(load_tool('demo').main(demo + ['--allow_ckpt_imports'])) == 1 and marker.exists()   # one frame


@pytest.mark.subprocess
def test_an_installed_module_with_import_time_effects_is_not_run(tmp_path):
    """``unittest.__main__`` runs a test program and exits the process when imported: a stored config naming it
    must not reach it."""
    blob = torch.load(os.path.join(REPO, 'model_zoo', 'ia_ssd_cpu.pth'), weights_only=True)
    blob['cfg']['CUSTOM_IMPORTS'] = ['unittest.__main__']
    path = tmp_path / 'edited.pth'
    torch.save(blob, path)
    code = ('import sys\nfrom pdmssd.api import Detector\nfrom pdmssd.config import ConfigError\n'
            'try:\n    Detector(None, sys.argv[1])\nexcept ConfigError as err:\n    print("refused:", err)\n'
            'print("caller still running", "unittest.__main__" in sys.modules)\n')
    r = _python('-c', code, str(path), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "refused:" in r.stdout and "['unittest.__main__']" in r.stdout
    assert 'caller still running False' in r.stdout
