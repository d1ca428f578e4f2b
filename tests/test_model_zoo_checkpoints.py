"""The committed model zoo (model_zoo/, built by benchmarks/model_zoo.py; docs/model_zoo.md).

Every checkpoint that model_zoo/expected.json lists loads with the safe loader, builds from its own yaml (from any
working directory, also in tools/test.py) and predicts on the bundled real frame 000008 what was stored when the zoo
was built, so a change that breaks old checkpoints (a renamed state-dict key, another box decoding) fails here. A
missing zoo or checkpoint fails; it is never skipped. ``PDMSSD_MODEL_ZOO=DIR`` points these tests at another zoo
(e.g. one built from ``benchmarks/accuracy.py --quick``).
"""
import json
import os
import sys

import pytest
import torch

from conftest import REPO_ROOT, load_tool

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import model_zoo  # noqa: E402

ZOO = os.path.abspath(os.environ.get('PDMSSD_MODEL_ZOO', os.path.join(REPO_ROOT, 'model_zoo')))
NAMES = sorted(model_zoo.NAMES.values())


@pytest.fixture(scope='module')
def expected():
    path = os.path.join(ZOO, 'expected.json')
    if not os.path.isfile(path):
        pytest.fail(f'{path} is missing: build the zoo with python benchmarks/model_zoo.py (docs/model_zoo.md)')
    with open(path) as f:
        return json.load(f)


def entry_of(expected, name):
    if name not in expected['models']:
        pytest.fail(f'{ZOO}/expected.json does not list {name}')
    entry = expected['models'][name]
    for key in ('checkpoint', 'config'):
        path = os.path.join(ZOO, entry[key])
        if not os.path.isfile(path):
            pytest.fail(f'{path} is missing (listed in {ZOO}/expected.json)')
    return entry, os.path.join(ZOO, entry['checkpoint']), os.path.join(ZOO, entry['config'])


@pytest.fixture(scope='module')
def points():
    return model_zoo.frame_points()


# ------------------------------------------------------------------------------------------------ the zoo itself
def test_expected_lists_the_three_zoo_models_with_detections_to_compare(expected):
    assert sorted(expected['models']) == NAMES
    for name, entry in expected['models'].items():
        pred = entry['prediction']
        assert len(pred['scores']) >= 1, f'{name}: no stored detection, so a changed model could not be noticed'
        assert len(pred['scores']) == len(pred['boxes']) == len(pred['names'])
        assert all(s >= pred['cut'] for s in pred['scores']) and pred['scores'] == sorted(pred['scores'])[::-1]
        assert entry['provenance']['seed'] == 0 and entry['provenance']['steps'] > 0


@pytest.mark.parametrize('name', NAMES)
def test_zoo_checkpoint_is_an_inference_checkpoint_of_the_measured_file(expected, name):
    from pdmssd.train.checkpoint import load_checkpoint_file
    entry, pth, _ = entry_of(expected, name)
    assert os.path.getsize(pth) == entry['bytes'] and model_zoo.sha256_of(pth) == entry['sha256']
    assert 1.0e6 < entry['bytes'] < 4.0e6              # CPU-sized models: weights only, ~2-2.5 MB
    ckpt = load_checkpoint_file(pth)                    # the safe loader (weights_only): no code is unpickled
    assert {'model_state', 'epoch', 'it', 'version', 'cfg', 'cfg_hash'} <= set(ckpt)
    assert ckpt['it'] == entry['provenance']['steps']
    assert all(ckpt[k] is None for k in model_zoo.TRAINING_ONLY)


@pytest.mark.parametrize('name', NAMES)
def test_zoo_checkpoint_predicts_its_stored_expectation_at_one_and_two_threads(expected, name, points):
    from pdmssd.api import Detector
    entry, pth, yml = entry_of(expected, name)
    det = Detector(yml, ckpt=pth, device='cpu')
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):                                # another thread count rounds differently: within tolerance
            torch.set_num_threads(n)
            diffs = model_zoo.compare_prediction(entry['prediction'], model_zoo.predict(det, points))
            assert diffs == [], f'{name} at {n} thread(s):\n' + '\n'.join(diffs)
    finally:
        torch.set_num_threads(threads)
    assert model_zoo.check_entry(ZOO, entry, points) == []      # what --check runs


def test_a_renamed_state_dict_key_or_changed_weights_fail(expected, points, tmp_path):
    from pdmssd.api import Detector
    from pdmssd.train.checkpoint import load_checkpoint_file
    entry, pth, yml = entry_of(expected, 'pdm_ssd_cpu')
    ckpt = load_checkpoint_file(pth)
    state = ckpt['model_state']
    key = next(k for k in state if k.endswith('.weight'))
    renamed = {**ckpt, 'model_state': {(k + '_old' if k == key else k): v for k, v in state.items()}}
    torch.save(renamed, tmp_path / 'renamed.pth')
    with pytest.raises(ValueError, match='does not match the model'):
        Detector(yml, ckpt=str(tmp_path / 'renamed.pth'))
    # a change of the last box-regression layer moves every box: the comparison reports it
    name = [k for k in state if k.startswith('point_head.box_center_layers') and k.endswith('.bias')][-1]
    changed = {**ckpt, 'model_state': {**state, name: state[name] + 0.1}}
    torch.save(changed, tmp_path / 'changed.pth')
    diffs = model_zoo.compare_prediction(entry['prediction'],
                                         model_zoo.predict(Detector(yml, ckpt=str(tmp_path / 'changed.pth')), points))
    assert diffs and any('not found' in d for d in diffs)


@pytest.mark.parametrize('name', NAMES)
def test_zoo_yaml_loads_as_cfg_file_from_another_working_directory(expected, name, points, tmp_path, monkeypatch):
    from pdmssd.api import Detector
    entry, pth, yml = entry_of(expected, name)
    with open(yml) as f:
        assert '_BASE_CONFIG_' not in f.read()          # standalone: nothing to resolve against a folder
    monkeypatch.chdir(tmp_path)
    assert model_zoo.compare_prediction(entry['prediction'], model_zoo.predict(Detector(yml, ckpt=pth), points)) == []


def test_tools_test_and_demo_run_a_zoo_checkpoint_with_its_yaml(expected, kitti_frame_root, tmp_path, monkeypatch):
    entry, pth, yml = entry_of(expected, 'pdm_ssd_cpu')
    monkeypatch.chdir(tmp_path)
    res = load_tool('test').main(['--cfg_file', yml, '--ckpt', pth, '--data_path', kitti_frame_root, '--workers',
                                  '0', '--device', 'cpu', '--output_dir', str(tmp_path / 'out')])
    assert 'Car_3d/moderate_R40' in res[pth]
    frame = os.path.join(kitti_frame_root, 'training', 'velodyne', f'{model_zoo.FRAME}.bin')
    demo = load_tool('demo').main(['--cfg_file', yml, '--ckpt', pth, '--data_path', frame, '--quiet',
                                   '--out_dir', str(tmp_path / 'demo')])
    assert model_zoo.compare_prediction(entry['prediction'], demo[0][0]) == []   # the demo reads the frame alike
