"""Every shipped model config, end to end on the bundled real frame 000008.

For each ``cfgs/kitti_models/*.yaml``: the config resolves, the real KittiDataset pipeline (infos, GT database,
GT sampling, flip / rotation / scaling, point sampling) produces a batch of 2, the detector trains one step
(finite losses, gradients on every parameter) and, in eval mode, returns well-formed predictions.
The config reference in docs/ is checked to be current and to list only what the package ships; no file cites a
document the repository does not hold.
"""
import glob
import os
import re

import numpy as np
import pytest
import torch

from pdmssd.config import load_config
from pdmssd.datasets import build_dataloader
from pdmssd.models import build_detector, load_data_to_device
from conftest import load_tool

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = sorted(glob.glob(os.path.join(REPO, 'cfgs', 'kitti_models', '*.yaml')))


@pytest.fixture(scope='module')
def kitti_root(kitti_frame_root):
    return kitti_frame_root


def _load(path, kitti_root):
    cfg = load_config(path, ['DATA_CONFIG.DATA_PATH', kitti_root])
    for aug in cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST:
        if aug.NAME == 'gt_sampling':
            aug.USE_ROAD_PLANE = False      # frame 000008 ships no road plane
    return cfg


def test_configs_are_shipped():
    names = {os.path.basename(p) for p in CONFIGS}
    assert {'ia_ssd.yaml', 'pdm_ssd.yaml', 'pdm_ssd_aux.yaml'} <= names


@pytest.mark.slow
@pytest.mark.parametrize('path', CONFIGS, ids=[os.path.basename(p) for p in CONFIGS])
def test_config_trains_and_predicts(path, kitti_root):
    cfg = _load(path, kitti_root)
    torch.manual_seed(0)
    train_set, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, workers=0, training=True,
                                       seed=0)
    model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset=train_set)
    batch = load_data_to_device(train_set.collate_batch([train_set[0], train_set[0]]), 'cpu')
    assert batch['points'][:, 0].long().bincount().tolist() == [cfg.DATA_CONFIG.DATA_PROCESSOR[1].NUM_POINTS['train']] * 2

    model.train()
    ret, tb, _ = model(batch)
    assert torch.isfinite(ret['loss']) and ret['loss'] > 0
    ret['loss'].backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not no_grad, f'parameters without gradient: {no_grad[:5]}'
    assert all(np.isfinite(v) for v in tb.values() if isinstance(v, float))

    test_set, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, workers=0, training=False)
    model.eval()
    with torch.no_grad():
        preds, _ = model(load_data_to_device(test_set.collate_batch([test_set[0]]), 'cpu'))
    assert len(preds) == 1
    p = preds[0]
    k = p['pred_boxes'].shape[0]
    assert p['pred_boxes'].shape == (k, 7) and p['pred_scores'].shape == (k,) and p['pred_labels'].shape == (k,)
    if k:
        assert p['pred_labels'].min() >= 1 and p['pred_labels'].max() <= len(cfg.CLASS_NAMES)
        assert p['pred_scores'].min() >= cfg.MODEL.POST_PROCESSING.SCORE_THRESH


def test_config_reference_is_current():
    assert load_tool('config_reference').main(['--check']) == 0, 'run: python tools/config_reference.py'


def test_config_reference_lists_only_what_the_package_ships():
    """A class or root section registered outside pdmssd (a CUSTOM_IMPORTS module, a test) leaves the reference
    unchanged, so such code never makes test_config_reference_is_current fail."""
    from pdmssd import config as C
    from pdmssd.config import Key
    from pdmssd.models.necks import PDMNeck
    from pdmssd.registry import NECKS
    tool = load_tool('config_reference')
    before = tool.render()

    class OutsideNeck(PDMNeck):
        CONFIG_KEYS = {**PDMNeck.CONFIG_KEYS, 'EXTRA': Key(1, 'a key of user code')}
    NECKS.register()(OutsideNeck)
    C.register_section('OUTSIDE_SECTION', {'A': Key(1, 'a section of user code')})
    try:
        assert 'OutsideNeck' in NECKS and 'OUTSIDE_SECTION' in C.root_sections()
        assert 'OUTSIDE_SECTION' not in C.root_sections(shipped_only=True)
        assert tool.render() == before
    finally:
        del NECKS._entries['OutsideNeck']
        del C._SECTIONS['OUTSIDE_SECTION']


def test_no_comments_cite_documents_outside_the_repository():
    """Comments state the fact or cite the paper or docs/, not sections of documents the repository lacks."""
    needle = re.compile('\u00a7|' + '|'.join(n + '_' + m for n, m in (('iassd', 'facts'), ('kitti', 'facts'),
                                                                        ('pdm', 'design'), ('cpu_ops', 'notes'),
                                                                        ('user', 'needs'))))
    exts = ('.py', '.md', '.cpp', '.cu', '.h', '.yaml', '.sh')
    files = [p for top in ('pdmssd', 'tools', 'tests', 'cfgs', 'csrc', 'benchmarks', 'docs')
             for p in glob.glob(os.path.join(REPO, top, '**', '*'), recursive=True) if p.endswith(exts)]
    hits = [f'{p}:{i}' for p in files for i, line in enumerate(open(p, errors='replace'), 1) if needle.search(line)]
    assert files and hits == []
