"""tools/train.py / tools/test.py with the real detectors and KittiDataset on the bundled KITTI frame 000008.

The CPU configs (cfgs/kitti_models/*_cpu.yaml) are further shrunk with --set (1024 points, batch 1) so that a few
iterations take seconds. Checks: train -> mid-epoch checkpoint -> resume gives bitwise the same weights as an
uninterrupted run (GT sampling, flip, rotation, scaling and point sampling all active), then the KITTI metric and
KITTI-format txt files from tools/test.py.
"""
import os
import pickle

import pytest
import torch

from conftest import load_tool

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.slow     # real detectors trained for a few steps, twice per config


_load_tool = load_tool


@pytest.fixture(scope='module')
def kitti_root(kitti_frame_root):
    return kitti_frame_root


SMALL = ['DATA_CONFIG.DATA_PROCESSOR.1.NUM_POINTS', "{'train': 1024, 'test': 1024}",
         'DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST.0.USE_ROAD_PLANE', 'False',   # the frame has no planes file
         'MODEL.BACKBONE_3D.SA_CONFIG.NPOINT_LIST', '[256, 128, 64, 32, -1, -1]',
         'OPTIMIZATION.NUM_EPOCHS', '4']


@pytest.fixture(autouse=True)
def _undo_deterministic():
    yield
    torch.use_deterministic_algorithms(False)


@pytest.mark.parametrize('cfg_name,extra', [('ia_ssd_cpu', []),
                                             ('pdm_ssd_cpu', ['MODEL.POINT_HEAD.NUM_PSEUDO_CENTERS', '32'])])
def test_real_model_train_resume_test(kitti_root, tmp_path, cfg_name, extra):
    train_tool = _load_tool('train')
    test_tool = _load_tool('test')
    cfg = os.path.join(REPO, 'cfgs', 'kitti_models', f'{cfg_name}.yaml')
    out = str(tmp_path / 'output')
    common = ['--cfg_file', cfg, '--output_dir', out, '--data_path', kitti_root, '--workers', '0',
              '--no_progress', '--seed', '3', '--deterministic', '--batch_size', '1', '--device', 'cpu']
    sets = ['--set', *SMALL, *extra]
    # 1 training frame, batch 1 -> 1 step per epoch; NUM_EPOCHS 4 -> 4 steps. Stop after 2, resume, finish.
    r1 = train_tool.main(common + ['--max_iters', '2', '--skip_eval'] + sets)
    assert r1['reason'] == 'max_iters' and r1['state'].it == 2
    terms = r1['history'][0][2]
    assert 'loss_cls' in terms and 'loss_box' in terms and any(k.startswith('num_pos') for k in terms)
    r2 = train_tool.main(common + ['--skip_eval'] + sets)                  # auto-resume from checkpoint_iter_2
    assert r2['reason'] == 'done' and [h[0] for h in r2['history']] == [2, 3]
    ref = train_tool.main(common + ['--extra_tag', 'ref', '--skip_eval'] + sets)
    assert [h[1] for h in ref['history'][2:]] == [h[1] for h in r2['history']]
    a = torch.load(r2['last_ckpt'], weights_only=True)['model_state']
    b = torch.load(ref['last_ckpt'], weights_only=True)['model_state']
    assert all(torch.equal(a[k], b[k]) for k in a)

    res = test_tool.main(['--cfg_file', cfg, '--ckpt', r2['last_ckpt'], '--output_dir', out, '--data_path',
                          kitti_root, '--workers', '0', '--save_to_file', '--device', 'cpu', '--set', *SMALL, *extra])
    result = res[r2['last_ckpt']]
    assert any('Car' in k for k in result), sorted(result)[:10]           # KITTI metric keys
    ev = os.path.join(r2['run_dir'], 'eval', 'epoch_4', 'val', 'default')
    with open(os.path.join(ev, 'result.pkl'), 'rb') as f:
        annos = pickle.load(f)
    assert len(annos) == 1 and os.path.isfile(os.path.join(ev, 'final_result', 'data', '000008.txt'))
