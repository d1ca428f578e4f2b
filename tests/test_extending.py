"""Extension by addition (docs/extending.md): a neck in one file outside the package, selected by a YAML with
CUSTOM_IMPORTS, trains with the unmodified tools/train.py, reloads with tools/test.py, tools/demo.py and
Detector(None, ckpt); override points of the neck and the detector; in-package modules register themselves."""
import glob
import logging
import os
import re
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
import yaml

from pdmssd.config import ConfigError, load_config, load_yaml, resolve_module
from pdmssd.registry import NECKS, REGISTRIES, import_submodules

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PC_RANGE = [0, -40, -3, 70.4, 40, 1]


def example_files():
    """{file name: text} of the files of docs/extending.md's worked example, the repository path filled in."""
    with open(os.path.join(REPO, 'docs', 'extending.md')) as f:
        doc = f.read()
    blocks = re.findall(r'<!-- file: (\S+) -->\n```\w*\n(.*?)```', doc, re.S)
    assert [name for name, _ in blocks] == ['my_neck.py', 'my_neck.yaml']
    return {name: text.replace('/path/to/pdmssd', REPO) for name, text in blocks}


def write_example(folder):
    for name, text in example_files().items():
        (folder / name).write_text(text)
    return str(folder / 'my_neck.yaml')


EXT_MODULES = ('my_neck', 'broken_ext', 'ext_pkg_22', 'ext_pkg_22.new_neck', 'neck_a_22', 'neck_b_22', 'half_ext_22')


@pytest.fixture
def clean_imports(monkeypatch):
    """Forget the example modules and what they or this file register; no '' or working directory on sys.path."""
    monkeypatch.setattr(sys, 'path', [p for p in sys.path if p not in ('', os.getcwd())])
    yield
    for name in EXT_MODULES:
        sys.modules.pop(name, None)
    for reg in REGISTRIES.values():
        for key in [k for k, cls in reg._entries.items() if cls.__module__ in EXT_MODULES + (__name__,)]:
            del reg._entries[key]


def _f4(seed=0, n=64, c=16):
    """F4 points of 2 frames spread over the range (B, N, 3), features (B, C, N)."""
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(2, n, 3, generator=g) * torch.tensor([70.0, 80.0, 3.0]) + torch.tensor([0.0, -40.0, -3.0])
    return {'f4_xyz': xyz, 'f4_features': torch.randn(2, c, n, generator=g)}


def _max_pool_of_occupancy(bd, k):
    occ = bd['pdm_occupancy'][:, None].float()
    return F.max_pool2d(occ, k, stride=1, padding=k // 2)[:, 0] > 0


def test_custom_imports_from_the_working_directory(tmp_path, monkeypatch, clean_imports):
    cfg_file = write_example(tmp_path)
    monkeypatch.chdir(tmp_path)                # the module is found in the working directory, not on sys.path
    cfg = load_config(cfg_file)
    assert cfg.CUSTOM_IMPORTS == ['my_neck'] and cfg.MODEL.NECK.NAME == 'MaxPoolNeck'
    assert cfg.MODEL.NECK.POOL_SIZE == 3 and cfg.MODEL.NECK.STRUCTURE_SIZE == 5      # the new key, validated
    neck = NECKS.build(cfg.MODEL.NECK, input_channels=16, num_class=3, point_cloud_range=PC_RANGE).eval()
    assert neck.offsets.shape == (9, 2)
    with torch.no_grad():
        bd = neck(_f4())
    # the variant's mask is the 3x3 max-pool of the occupancy, and not the 5x5 one of the base config
    assert torch.equal(bd['pdm_bev_mask'], _max_pool_of_occupancy(bd, 3))
    assert not torch.equal(bd['pdm_bev_mask'], _max_pool_of_occupancy(bd, 5))
    with pytest.raises(ConfigError, match="did you mean 'POOL_SIZE'"):
        load_config(cfg_file, ['MODEL.NECK.POOL_SIZE', '3', 'MODEL.NECK.POOL_SIZ', '5'])


def test_missing_custom_import_is_a_clear_error(tmp_path, monkeypatch, clean_imports):
    monkeypatch.chdir(tmp_path)
    base = os.path.join(REPO, 'cfgs', 'kitti_models', 'pdm_ssd_cpu.yaml')
    missing = tmp_path / 'missing.yaml'
    missing.write_text(f'CUSTOM_IMPORTS: [no_such_module_22]\n_BASE_CONFIG_: {base}\n')
    with pytest.raises(ConfigError, match=rf"{re.escape(str(missing))}: CUSTOM_IMPORTS module 'no_such_module_22' "
                                          r"not found \(looked in the working directory"):
        load_config(str(missing))
    # a module that exists but imports something missing: named, with what it lacks
    (tmp_path / 'broken_ext.py').write_text('import no_such_dependency_22\n')
    broken = tmp_path / 'broken.yaml'
    broken.write_text(f'CUSTOM_IMPORTS: [broken_ext]\n_BASE_CONFIG_: {base}\n')
    with pytest.raises(ConfigError, match=r"CUSTOM_IMPORTS module 'broken_ext' failed to import: .*"
                                          r"no_such_dependency_22"):
        load_config(str(broken))
    bad = tmp_path / 'bad.yaml'
    bad.write_text(f'CUSTOM_IMPORTS: broken_ext\n_BASE_CONFIG_: {base}\n')
    with pytest.raises(ConfigError, match='CUSTOM_IMPORTS must be a list of module names'):
        load_config(str(bad))


def _neck_module(folder, module, cls, fail=False):
    """``<folder>/<module>.py`` registering ``cls`` (a PDMNeck) in NECKS, then raising when ``fail``."""
    (folder / f'{module}.py').write_text(
        'from pdmssd.models.necks import PDMNeck\nfrom pdmssd.registry import NECKS\n\n\n'
        f'@NECKS.register()\nclass {cls}(PDMNeck):\n    pass\n'
        + ('\n\nraise RuntimeError("half_ext_22 broke after registering")\n' if fail else ''))


def test_custom_imports_take_module_names_and_every_error_names_the_yaml_and_the_key(tmp_path, monkeypatch,
                                                                                      clean_imports):
    monkeypatch.chdir(tmp_path)
    base = os.path.join(REPO, 'cfgs', 'kitti_models', 'pdm_ssd_cpu.yaml')
    marker = tmp_path / 'ran'
    (tmp_path / 'my_neck.py').write_text(f'open({str(marker)!r}, "w").close()\n')
    for value, expect in [("['my_neck.py']", "'my_neck.py' is a file name.*'my_neck'"),
                          ("['./my_neck']", "'./my_neck' is a file name"),
                          ("['.x']", "'.x' is not a module name.*no leading dot"),
                          ("['a..b']", "'a..b' is not a module name"),
                          ("['my-neck']", "'my-neck' is not a module name"),
                          ("['import']", "'import' is not a module name"),
                          ("['']", "'' is not a module name"),
                          ('[3]', '3 is not a module name'),
                          ('my_neck', 'must be a list of module names')]:
        cfg = tmp_path / 'bad.yaml'
        cfg.write_text(f'CUSTOM_IMPORTS: {value}\n_BASE_CONFIG_: {base}\n')
        with pytest.raises(ConfigError, match=rf'^{re.escape(str(cfg))}: CUSTOM_IMPORTS.*{expect}'):
            load_config(str(cfg))
        assert not marker.exists(), value              # rejected before anything is imported
    # a module that raises at import: the YAML, the key, the module and the exception
    (tmp_path / 'broken_ext.py').write_text('raise RuntimeError("broken_ext cannot start")\n')
    cfg.write_text(f'CUSTOM_IMPORTS: [broken_ext]\n_BASE_CONFIG_: {base}\n')
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(cfg))}: CUSTOM_IMPORTS module 'broken_ext' failed to "
                                          r"import: RuntimeError: broken_ext cannot start"):
        load_config(str(cfg))
    (tmp_path / 'broken_ext.py').write_text('import sys\nsys.exit(3)\n')     # and one that exits
    with pytest.raises(ConfigError, match=r"'broken_ext' failed to import: SystemExit: 3"):
        load_config(str(cfg))
    # a bad name in a base file is reported with that file
    child = tmp_path / 'child.yaml'
    child.write_text(f'_BASE_CONFIG_: {cfg}\n')
    cfg.write_text(f'CUSTOM_IMPORTS: [my_neck.py]\n_BASE_CONFIG_: {base}\n')
    with pytest.raises(ConfigError, match=rf'^{re.escape(str(cfg))}: CUSTOM_IMPORTS'):
        load_config(str(child))


def test_base_config_chain_keeps_the_custom_imports_of_every_level(tmp_path, monkeypatch, clean_imports):
    monkeypatch.chdir(tmp_path)
    _neck_module(tmp_path, 'neck_a_22', 'NeckA22')
    _neck_module(tmp_path, 'neck_b_22', 'NeckB22')
    base = os.path.join(REPO, 'cfgs', 'kitti_models', 'pdm_ssd_cpu.yaml')
    (tmp_path / 'a.yaml').write_text(f'CUSTOM_IMPORTS: [neck_a_22]\n_BASE_CONFIG_: {base}\n'
                                     'MODEL:\n    NECK:\n        NAME: NeckA22\n')
    (tmp_path / 'b.yaml').write_text('CUSTOM_IMPORTS: [neck_b_22]\n_BASE_CONFIG_: a.yaml\n')
    (tmp_path / 'c.yaml').write_text('_BASE_CONFIG_: b.yaml\nCUSTOM_IMPORTS: [neck_a_22, my_extra_22]\n')
    cfg = load_config(str(tmp_path / 'b.yaml'))       # the base's NeckA22 is still known
    assert cfg.CUSTOM_IMPORTS == ['neck_a_22', 'neck_b_22'] and cfg.MODEL.NECK.NAME == 'NeckA22'
    assert load_config(str(tmp_path / 'b.yaml'), ['MODEL.NECK.NAME', 'NeckB22']).MODEL.NECK.NAME == 'NeckB22'
    # three levels: every list, in order, each module once
    assert load_yaml(str(tmp_path / 'c.yaml'))['CUSTOM_IMPORTS'] == ['neck_a_22', 'neck_b_22', 'my_extra_22']
    with pytest.raises(ConfigError, match="c.yaml: CUSTOM_IMPORTS module 'my_extra_22' not found"):
        load_config(str(tmp_path / 'c.yaml'))


def test_a_module_that_failed_half_way_can_be_fixed_and_imported_again(tmp_path, monkeypatch, clean_imports):
    monkeypatch.chdir(tmp_path)
    base = os.path.join(REPO, 'cfgs', 'kitti_models', 'pdm_ssd_cpu.yaml')
    cfg = tmp_path / 'half.yaml'
    cfg.write_text(f'CUSTOM_IMPORTS: [half_ext_22]\n_BASE_CONFIG_: {base}\nMODEL:\n    NECK:\n'
                   '        NAME: HalfNeck22\n')
    _neck_module(tmp_path, 'half_ext_22', 'HalfNeck22', fail=True)
    with pytest.raises(ConfigError, match="'half_ext_22' failed to import: RuntimeError"):
        load_config(str(cfg))
    assert 'HalfNeck22' not in NECKS           # what the failed import registered is gone
    _neck_module(tmp_path, 'half_ext_22', 'HalfNeck22')          # fixed
    assert load_config(str(cfg)).MODEL.NECK.NAME == 'HalfNeck22'
    # the same through a plain import: a re-run of the module replaces its own class
    sys.modules.pop('half_ext_22')
    _neck_module(tmp_path, 'half_ext_22', 'HalfNeck22', fail=True)
    sys.path.insert(0, str(tmp_path))
    with pytest.raises(RuntimeError):
        import half_ext_22  # noqa: F401
    _neck_module(tmp_path, 'half_ext_22', 'HalfNeck22')
    import half_ext_22  # noqa: F401,F811
    assert NECKS.get('HalfNeck22') is half_ext_22.HalfNeck22


def test_subclass_default_overridden_by_the_config_is_logged(clean_imports, caplog):
    from pdmssd.config import Key
    from pdmssd.models.necks import PDMNeck

    @NECKS.register()
    class SmallDilationNeck(PDMNeck):
        CONFIG_KEYS = {**PDMNeck.CONFIG_KEYS, 'STRUCTURE_SIZE': Key(3, 'side k of the dilation square')}

    with caplog.at_level(logging.WARNING, logger='pdmssd.registry'):
        assert resolve_module({'NAME': 'SmallDilationNeck'}, 'NECKS', 'MODEL.NECK').STRUCTURE_SIZE == 3
        assert resolve_module({'NAME': 'PDMNeck', 'STRUCTURE_SIZE': 3}, 'NECKS', 'MODEL.NECK').STRUCTURE_SIZE == 3
        assert not caplog.records
        out = resolve_module({'NAME': 'SmallDilationNeck', 'STRUCTURE_SIZE': 5}, 'NECKS', 'MODEL.NECK')
    assert out.STRUCTURE_SIZE == 5
    assert [r.getMessage().split(' does not apply')[0] for r in caplog.records] == [
        'MODEL.NECK.STRUCTURE_SIZE: the config sets 5, so the default 3 of SmallDilationNeck (changed from 5)']


def test_detector_loss_combination_is_an_override_point(clean_imports):
    from test_pdm_detector import SCENES, _batch, _build, _model_section
    from pdmssd.models.detectors import PDMSSD
    from pdmssd.registry import DETECTORS
    seen = {}

    @DETECTORS.register()
    class HeatmapWeightedPDMSSD(PDMSSD):
        def combine_losses(self, losses, tb_dict):
            seen.update(losses)
            tb_dict['heatmap_weight'] = 2.0
            return losses['head'] + 2.0 * losses['heatmap']

    cfg = dict(_model_section('joint'), NAME='HeatmapWeightedPDMSSD')
    model = _build(resolve_module(cfg, 'DETECTORS', 'MODEL')).train()
    ret, tb, _ = model(_batch(SCENES))
    assert list(seen) == ['head', 'heatmap'] and tb['heatmap_weight'] == 2.0
    assert seen['heatmap'].item() == pytest.approx(tb['loss_heatmap']) and seen['heatmap'].item() > 0
    assert torch.equal(ret['loss'], seen['head'] + 2.0 * seen['heatmap'])
    assert torch.equal(PDMSSD.combine_losses(model, seen, {}), seen['head'] + seen['heatmap'])   # the default


def test_in_package_modules_register_without_init_edits(tmp_path, clean_imports):
    import pdmssd.datasets
    import pdmssd.models
    for pkg in (pdmssd.models.backbones, pdmssd.models.necks, pdmssd.models.heads, pdmssd.models.detectors,
                pdmssd.datasets.augmentor, pdmssd.datasets.processor):
        folder = os.path.dirname(pkg.__file__)
        names = [f[:-3] for f in os.listdir(folder) if f.endswith('.py') and f != '__init__.py']
        assert names and all(f'{pkg.__name__}.{n}' in sys.modules for n in names), pkg.__name__
    # a package built the same way registers a new file that its __init__ does not name
    pkg = tmp_path / 'ext_pkg_22'
    pkg.mkdir()
    (pkg / '__init__.py').write_text('from pdmssd.registry import import_submodules\n\n'
                                     'import_submodules(__name__, __path__)\n')
    (pkg / 'new_neck.py').write_text('from pdmssd.models.necks import PDMNeck\nfrom pdmssd.registry import NECKS\n\n\n'
                                     '@NECKS.register()\nclass DroppedInNeck(PDMNeck):\n    pass\n')
    sys.path.insert(0, str(tmp_path))
    import ext_pkg_22  # noqa: F401
    assert 'DroppedInNeck' in NECKS
    assert import_submodules('ext_pkg_22', ext_pkg_22.__path__) == ['new_neck']


def _run(cmd, cwd, pythonpath=None, timeout=900):
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    env['OMP_NUM_THREADS'] = '1'
    if pythonpath:
        env['PYTHONPATH'] = pythonpath
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


DETECT = '''
import sys
import torch.nn.functional as F
from pdmssd.api import Detector
det = Detector(None, sys.argv[1], allow_imports=True)      # a checkpoint of ours: its imports may run
neck = det.model.neck
assert type(neck).__name__ == 'MaxPoolNeck' and neck.model_cfg.POOL_SIZE == 3, type(neck)
pred, batch = det.predict(det.load_points(sys.argv[2]), return_batch_dict=True)
occ = batch['pdm_occupancy'][:, None].float()
assert (batch['pdm_bev_mask'] == (F.max_pool2d(occ, 3, stride=1, padding=1)[:, 0] > 0)).all()
print('detections', len(pred['boxes']))
'''


@pytest.mark.slow
@pytest.mark.subprocess
def test_neck_in_one_file_trains_and_reloads_with_the_tools(kitti_frame_root, tmp_path):
    from test_train_cli_real import SMALL
    work = tmp_path / 'variants'
    work.mkdir()
    write_example(work)
    tools = os.path.join(REPO, 'tools')
    out = str(work / 'output')
    # tools/train.py as it is, run from the folder that holds my_neck.py (not on PYTHONPATH): 3 steps
    r = _run([sys.executable, os.path.join(tools, 'train.py'), '--cfg_file', 'my_neck.yaml', '--output_dir', out,
              '--data_path', kitti_frame_root, '--workers', '0', '--no_progress', '--seed', '3', '--batch_size', '1',
              '--device', 'cpu', '--max_iters', '3', '--skip_eval', '--set', *SMALL,
              'MODEL.POINT_HEAD.NUM_PSEUDO_CENTERS', '32'], cwd=work)
    assert r.returncode == 0, r.stderr[-3000:]
    run = os.path.join(out, 'my_neck', 'default')
    ckpt = os.path.join(run, 'ckpt', 'checkpoint_epoch_3.pth')     # 1 frame, batch 1: 1 step per epoch
    with open(os.path.join(run, 'cfg.yaml')) as f:
        saved = yaml.safe_load(f)
    assert saved['CUSTOM_IMPORTS'] == ['my_neck'] and saved['MODEL']['NECK']['NAME'] == 'MaxPoolNeck'
    blob = torch.load(ckpt, weights_only=True)
    assert blob['cfg']['CUSTOM_IMPORTS'] == ['my_neck'] and blob['it'] == 3

    # tools/test.py with the run's cfg.yaml
    r = _run([sys.executable, os.path.join(tools, 'test.py'), '--cfg_file', os.path.join(run, 'cfg.yaml'),
              '--ckpt', ckpt, '--output_dir', out, '--data_path', kitti_frame_root, '--workers', '0',
              '--device', 'cpu'], cwd=work)
    assert r.returncode == 0, r.stderr[-3000:]
    assert glob.glob(os.path.join(out, '**', 'result.pkl'), recursive=True)

    # Detector(None, ckpt) and tools/demo.py from another folder, the module on PYTHONPATH
    elsewhere = tmp_path / 'elsewhere'
    elsewhere.mkdir()
    frame = os.path.join(kitti_frame_root, 'training', 'velodyne', '000008.bin')
    r = _run([sys.executable, '-c', DETECT, ckpt, frame], cwd=elsewhere, pythonpath=str(work))
    assert r.returncode == 0 and 'detections' in r.stdout, r.stderr[-3000:]
    demo = [sys.executable, os.path.join(tools, 'demo.py'), '--ckpt', ckpt, '--data_path', frame, '--out_dir',
            str(elsewhere / 'demo'), '--save_json', '--quiet']
    r = _run(demo, cwd=elsewhere, pythonpath=str(work))       # the checkpoint's imports need the opt-in
    assert r.returncode == 1 and "CUSTOM_IMPORTS ['my_neck']" in r.stderr and '--allow_ckpt_imports' in r.stderr
    r = _run(demo + ['--allow_ckpt_imports'], cwd=elsewhere, pythonpath=str(work))
    assert r.returncode == 0 and os.path.isfile(elsewhere / 'demo' / 'json' / '000008.json'), r.stderr[-3000:]
    # without the module: the checkpoint's CUSTOM_IMPORTS give a clear error naming the module and the checkpoint
    r = _run([sys.executable, '-c', DETECT, ckpt, frame], cwd=elsewhere)
    assert r.returncode != 0
    assert f"{ckpt}: CUSTOM_IMPORTS module 'my_neck' not found" in r.stderr, r.stderr[-3000:]
