"""OpenPCDet interoperability: IA-SSD state-dict names (checkpoints move both ways), OpenPCDet's checkpoint layout
through the API / tools/test.py / --pretrained_model, tools/convert_checkpoint.py, and OpenPCDet / IA-SSD config
files (fixtures in tests/openpcdet_fixtures.py) loading unmodified."""
import collections
import json
import logging
import os
import pickle
import re
import warnings

import numpy as np
import pytest
import torch
import yaml

import pdmssd.models as M
from conftest import load_tool
from openpcdet_fixtures import IASSD_MODEL, KITTI_DATASET, iassd_model, write_openpcdet_tree
from pdmssd import config_compat
from pdmssd.config import ConfigError, load_config, resolve_module
from pdmssd.train import checkpoint as C
from pdmssd.train import checkpoint_compat as X

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CFGS = os.path.join(REPO, 'cfgs', 'kitti_models')


# ----------------------------------------------------------------------------------------------- reference layout
def _bn(prefix, c):
    return [(f'{prefix}.weight', (c,)), (f'{prefix}.bias', (c,)), (f'{prefix}.running_mean', (c,)),
            (f'{prefix}.running_var', (c,)), (f'{prefix}.num_batches_tracked', ())]


def _conv_bn_relu(prefix, c_in, widths, kernel):
    """Names of an nn.Sequential of (conv, BN, ReLU) triples: conv at 3i, BN at 3i + 1."""
    rows = []
    for i, w in enumerate(widths):
        rows += [(f'{prefix}.{3 * i}.weight', (w, c_in) + kernel)] + _bn(f'{prefix}.{3 * i + 1}', w)
        c_in = w
    return rows, c_in


def reference_layout(sa, cls_fc, reg_fc, num_class, code_size, input_channels=4):
    """(name, shape) list of the reference IA-SSD state dict (OpenPCDet's IASSD_Backbone with
    PointnetSAModuleMSG_WithSampling / Vote_layer, and IASSD_Head), from the SA_CONFIG in OpenPCDet's form."""
    rows = [('global_step', (1,))]
    channels = [input_channels - 3]
    for k, kind in enumerate(sa['LAYER_TYPE']):
        c_in = channels[sa['LAYER_INPUT'][k]]
        p = f'backbone_3d.SA_modules.{k}'
        if kind == 'Vote_Layer':
            assert len(sa['MLPS'][k]) == 1
            mlp, c = _conv_bn_relu(f'{p}.mlp_modules', c_in, sa['MLPS'][k], (1,))
            rows += mlp + [(f'{p}.ctr_reg.weight', (3, c, 1)), (f'{p}.ctr_reg.bias', (3,))]
            channels.append(0)
            continue
        out = 0
        for j, widths in enumerate(sa['MLPS'][k]):
            mlp, c = _conv_bn_relu(f'{p}.mlps.{j}', c_in + 3, widths, (1, 1))
            rows += mlp
            out += c
        if not sa['MLPS'][k]:
            out = c_in                                   # gather-only stage
        elif sa['AGGREGATION_MLPS'][k]:
            agg, out = _conv_bn_relu(f'{p}.aggregation_layer', out, sa['AGGREGATION_MLPS'][k], (1,))
            rows += agg
        if sa['CONFIDENCE_MLPS'][k]:
            conf, c = _conv_bn_relu(f'{p}.confidence_layers', out, sa['CONFIDENCE_MLPS'][k], (1,))
            n = 3 * len(sa['CONFIDENCE_MLPS'][k])
            rows += conf + [(f'{p}.confidence_layers.{n}.weight', (num_class, c, 1)),
                            (f'{p}.confidence_layers.{n}.bias', (num_class,))]
        channels.append(out)
    for branch, fc, n_out in (('cls_center_layers', cls_fc, num_class), ('box_center_layers', reg_fc, code_size)):
        c = channels[-1]
        for i, w in enumerate(fc):
            rows += [(f'point_head.{branch}.{3 * i}.weight', (w, c))] + _bn(f'point_head.{branch}.{3 * i + 1}', w)
            c = w
        rows += [(f'point_head.{branch}.{3 * len(fc)}.weight', (n_out, c)),
                 (f'point_head.{branch}.{3 * len(fc)}.bias', (n_out,))]
    return rows


IASSD_LAYOUT = reference_layout(IASSD_MODEL['MODEL']['BACKBONE_3D']['SA_CONFIG'], [256, 256], [256, 256], 3, 30)


def _layout(model_or_state):
    sd = model_or_state.state_dict() if hasattr(model_or_state, 'state_dict') else model_or_state
    return [(k, tuple(v.shape)) for k, v in sd.items()]


def _build(cfg):
    return M.build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), num_point_features=4, class_names=cfg.CLASS_NAMES,
                            point_cloud_range=cfg.DATA_CONFIG.POINT_CLOUD_RANGE)


def test_iassd_state_dict_is_the_reference_layout():
    net = _build(load_config(os.path.join(CFGS, 'ia_ssd.yaml')))
    assert len(IASSD_LAYOUT) == 221
    assert _layout(net) == IASSD_LAYOUT                      # names, shapes and order
    assert sum(p.numel() for p in net.parameters()) == 2_697_642


def test_pdm_ssd_auxiliary_ia_ssd_part_is_the_reference_layout():
    pdm = _build(load_config(os.path.join(CFGS, 'pdm_ssd_aux.yaml')))
    assert _layout(pdm.ia_ssd_state_dict()) == IASSD_LAYOUT
    assert [k for k, _ in _layout(pdm) if not k.startswith('neck.')] == [k for k, _ in IASSD_LAYOUT]


# ----------------------------------------------------------------------------------------------- checkpoints
SMALL = ['DATA_CONFIG.DATA_PROCESSOR.1.NUM_POINTS', "{'train': 1024, 'test': 1024}",
         'DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST.0.USE_ROAD_PLANE', 'False',
         'MODEL.BACKBONE_3D.SA_CONFIG.NPOINT_LIST', '[256, 128, 64, 32, -1, -1]',
         'MODEL.POST_PROCESSING.SCORE_THRESH', '0.0']
CPU_CFG = os.path.join(CFGS, 'ia_ssd_cpu.yaml')


def _cpu_layout():
    raw = yaml.safe_load(open(CPU_CFG))['MODEL']
    base = dict(IASSD_MODEL['MODEL']['BACKBONE_3D']['SA_CONFIG'], **raw['BACKBONE_3D']['SA_CONFIG'])
    head = dict(IASSD_MODEL['MODEL']['POINT_HEAD'], **raw.get('POINT_HEAD', {}))
    return reference_layout(base, head['CLS_FC'], head['REG_FC'], 3, 30)


def _reference_weights(layout, seed=0):
    """Tensors for every documented name: random weights and BN statistics (running_var > 0)."""
    g = torch.Generator().manual_seed(seed)
    state = collections.OrderedDict()
    for name, shape in layout:
        if name.endswith('num_batches_tracked') or name == 'global_step':
            state[name] = torch.tensor(1000, dtype=torch.long).reshape(shape)
        elif name.endswith('running_var'):
            state[name] = torch.rand(shape, generator=g) + 0.5
        else:
            state[name] = torch.randn(shape, generator=g) * 0.1
    return state


def _openpcdet_checkpoint(state):
    """The file layout of OpenPCDet's train_utils.checkpoint_state (Adam state of its one-cycle optimiser)."""
    n = sum(1 for k in state if not k.endswith(('running_mean', 'running_var', 'num_batches_tracked'))
            and k != 'global_step')
    optim = {'state': {}, 'param_groups': [{'lr': 0.001, 'betas': (0.95, 0.99), 'eps': 1e-08, 'weight_decay': 0,
                                            'amsgrad': False, 'params': list(range(n))}]}
    return {'epoch': 80, 'it': 37120, 'model_state': state, 'optimizer_state': optim,
            'version': 'pcdet+0.6.0+8caccce'}


@pytest.fixture(scope='module')
def ckpt_files(tmp_path_factory):
    """The same weights as an OpenPCDet-layout file (documented names) and as a pdmssd training checkpoint."""
    d = tmp_path_factory.mktemp('ckpt')
    state = _reference_weights(_cpu_layout())
    opd = C.atomic_torch_save(_openpcdet_checkpoint(state), str(d / 'openpcdet_ia_ssd.pth'))
    model = _build(load_config(CPU_CFG, SMALL))
    model.load_state_dict(state, strict=True)
    ours = C.atomic_torch_save(C.build_checkpoint(model, epoch=80, it=37120), str(d / 'checkpoint_epoch_80.pth'))
    return opd, ours


def _frame(seed=3, n=3000):
    g = np.random.default_rng(seed)
    pts = np.c_[g.uniform(0, 40, n), g.uniform(-15, 15, n), g.uniform(-2, 0.5, n), g.uniform(0, 1, n)]
    return pts.astype(np.float32)


def test_openpcdet_checkpoint_through_the_api(ckpt_files):
    from pdmssd.api import Detector
    opd, ours = ckpt_files
    assert X.checkpoint_origin(C.load_checkpoint_file(opd)) == 'openpcdet'
    assert 'epoch 80' in X.describe_checkpoint(C.load_checkpoint_file(opd))
    a = Detector(CPU_CFG, ckpt=opd, set_list=SMALL).predict(_frame())
    b = Detector(CPU_CFG, ckpt=ours, set_list=SMALL).predict(_frame())
    assert len(a['boxes']) > 0
    for k in ('boxes', 'scores', 'labels'):
        assert np.array_equal(a[k], b[k]), k
    with pytest.raises(ConfigError, match='OpenPCDet checkpoint does not'):
        Detector(None, ckpt=opd)


def test_openpcdet_checkpoint_as_pretrained_model(ckpt_files):
    opd, _ = ckpt_files
    model = _build(load_config(CPU_CFG, SMALL))
    loaded, skipped = C.load_pretrained(model, opd, logger=logging.getLogger('test'))
    assert len(loaded) == len(model.state_dict()) == 221 and skipped == []
    ref = C.load_checkpoint_file(opd)['model_state']
    assert all(torch.equal(model.state_dict()[k], ref[k]) for k in ref)


def test_openpcdet_checkpoint_through_tools_test(ckpt_files, kitti_frame_root, tmp_path):
    """tools/test.py --ckpt: the OpenPCDet file and our own checkpoint of the same weights give the same boxes."""
    test_tool = load_tool('test')
    annos = []
    for i, path in enumerate(ckpt_files):
        out = str(tmp_path / f'out{i}')
        res = test_tool.main(['--cfg_file', CPU_CFG, '--ckpt', path, '--output_dir', out, '--data_path',
                              kitti_frame_root, '--workers', '0', '--device', 'cpu', '--set', *SMALL])
        assert path in res
        found = [os.path.join(r, f) for r, _, fs in os.walk(out) for f in fs if f == 'result.pkl']
        with open(found[0], 'rb') as f:
            annos.append(pickle.load(f))
    assert len(annos[0][0]['name']) > 0
    for k in ('name', 'location', 'dimensions', 'rotation_y', 'score'):
        assert np.array_equal(annos[0][0][k], annos[1][0][k]), k


def _legacy(state):
    """The names of pdmssd before the backbone took OpenPCDet's."""
    subs = [(r'^backbone_3d\.SA_modules\.', 'backbone_3d.layers.'), (r'\.mlps\.', '.groupers.'),
            (r'\.aggregation_layer\.', '.aggregation.'), (r'\.confidence_layers\.', '.confidence.'),
            (r'\.mlp_modules\.', '.mlp.'), (r'\.ctr_reg\.', '.offset.')]
    out = collections.OrderedDict()
    for k, v in state.items():
        for a, b in subs:
            k = re.sub(a, b, k)
        out[k] = v
    return out


def test_convert_checkpoint_maps_older_names(ckpt_files, tmp_path, capsys):
    _, ours = ckpt_files
    ckpt = C.load_checkpoint_file(ours)
    legacy = _legacy(ckpt['model_state'])
    model = _build(load_config(CPU_CFG, SMALL))
    with pytest.raises(ValueError, match='convert_checkpoint'):
        C.load_model_state(model, legacy, strict_shapes=True)
    dropped = 'point_head.cls_center_layers.6.bias'
    partial = collections.OrderedDict((k, v) for k, v in legacy.items() if k != dropped)
    partial['extra.weight'] = torch.zeros(2)
    src = C.atomic_torch_save(dict(ckpt, model_state=partial), str(tmp_path / 'old.pth'))
    tool = load_tool('convert_checkpoint')
    rc = tool.main([src, str(tmp_path / 'new.pth'), '--cfg_file', CPU_CFG, '--report', str(tmp_path / 'r.json')])
    report = json.load(open(tmp_path / 'r.json'))
    n_backbone = sum(1 for k in legacy if k.startswith('backbone_3d.'))
    assert rc == 1 and len(report['mapped']) == n_backbone == 192
    assert ['backbone_3d.layers.4.offset.weight', 'backbone_3d.SA_modules.4.ctr_reg.weight'] in report['mapped']
    assert report['missing'] == [dropped] and report['unexpected'] == ['extra.weight'] and report['mismatched'] == []
    assert 'mapped: 192' in capsys.readouterr().out
    # a complete old checkpoint converts cleanly and loads strictly, with the other entries kept
    src = C.atomic_torch_save(dict(ckpt, model_state=legacy), str(tmp_path / 'old_full.pth'))
    assert tool.main([src, str(tmp_path / 'new_full.pth')]) == 0
    new = C.load_checkpoint_file(str(tmp_path / 'new_full.pth'))
    assert new['epoch'] == 80 and list(new['model_state']) == list(ckpt['model_state'])
    C.load_model_state(model, new['model_state'], strict_shapes=True)


# ----------------------------------------------------------------------------------------------- configs
def _load_warned(path, set_list=None):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        cfg = load_config(path, set_list)
    msgs = [str(w.message) for w in caught if issubclass(w.category, config_compat.OpenPCDetKeyWarning)]
    return cfg, msgs


def _expected_warnings():
    """One warning per table key that the IA-SSD.yaml fixture contains."""
    return {'MODEL.BACKBONE_3D.SA_CONFIG.' + k for k in ('NPOINT_LIST', 'SAMPLE_METHOD_LIST', 'AGGREGATION_MLPS',
                                                          'SAMPLE_RANGE_LIST', 'DILATED_GROUP')} | \
        {'MODEL.POINT_HEAD.' + k for k in ('CLASS_AGNOSTIC', 'USE_POINT_FEATURES_BEFORE_FUSION',
                                           'TARGET_CONFIG.INS_AWARE_ASSIGN', 'TARGET_CONFIG.ASSIGN_METHOD',
                                           'TARGET_CONFIG.BOX_CODER_CONFIG.angle_bin_num',
                                           'TARGET_CONFIG.BOX_CODER_CONFIG.use_mean_size',
                                           'TARGET_CONFIG.BOX_CODER_CONFIG.mean_size',
                                           'LOSS_CONFIG.LOSS_CLS', 'LOSS_CONFIG.LOSS_REG', 'LOSS_CONFIG.LOSS_INS',
                                           'LOSS_CONFIG.SAMPLE_METHOD_LIST', 'LOSS_CONFIG.LOSS_VOTE_TYPE')}


def test_iassd_yaml_loads_unmodified_and_builds_the_same_model(tmp_path, monkeypatch, caplog):
    paths = write_openpcdet_tree(tmp_path / 'IA-SSD')
    monkeypatch.chdir(tmp_path / 'IA-SSD' / 'tools')               # OpenPCDet's habit: run from tools/
    with caplog.at_level(logging.INFO, logger='pdmssd.config'):
        cfg, msgs = _load_warned('cfgs/kitti_models/IA-SSD.yaml')
    assert f"-> {paths['kitti_dataset.yaml']}" in caplog.text          # the resolved base is logged
    keys = [m.split(': OpenPCDet key')[0][len('cfg.'):] for m in msgs]
    assert sorted(keys) == sorted(_expected_warnings())               # one warning each, nothing else
    assert all(('ignored' in m) != ('mapped' in m.split('(')[0]) for m in msgs)
    sa = cfg.MODEL.BACKBONE_3D.SA_CONFIG
    ours = load_config(os.path.join(CFGS, 'ia_ssd.yaml'))
    assert sa == ours.MODEL.BACKBONE_3D.SA_CONFIG
    assert cfg.MODEL.POINT_HEAD.TARGET_CONFIG == ours.MODEL.POINT_HEAD.TARGET_CONFIG
    net = _build(cfg)
    assert sum(p.numel() for p in net.parameters()) == 2_697_642
    assert _layout(net) == IASSD_LAYOUT
    assert [p.NAME for p in cfg.DATA_CONFIG.DATA_PROCESSOR] == ['mask_points_and_boxes_outside_range',
                                                                 'sample_points', 'shuffle_points']
    assert cfg.DATA_CONFIG.DATA_PATH == '../data/kitti' and cfg.DATA_CONFIG.GET_ITEM_LIST == ['points']


def test_iassd_yaml_loads_from_another_working_directory(tmp_path, monkeypatch):
    paths = write_openpcdet_tree(tmp_path / 'IA-SSD')
    elsewhere = tmp_path / 'elsewhere'
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg, _ = _load_warned(paths['IA-SSD.yaml'])                       # found in the file's ancestor folders
    assert cfg.DATA_CONFIG.DATASET == 'KittiDataset'


def test_base_config_relative_to_the_working_directory(tmp_path, monkeypatch):
    """OpenPCDet's rule: a base not found next to the including file is looked up in the working directory."""
    write_openpcdet_tree(tmp_path / 'OpenPCDet')
    model_dir = tmp_path / 'my_models'
    model_dir.mkdir()
    path = model_dir / 'IA-SSD.yaml'
    path.write_text(yaml.safe_dump(IASSD_MODEL))
    monkeypatch.chdir(tmp_path / 'OpenPCDet' / 'tools')
    cfg, _ = _load_warned(str(path))
    assert cfg.DATA_CONFIG.POINT_CLOUD_RANGE == [0, -40, -3, 70.4, 40, 1]


def test_openpcdet_kitti_dataset_yaml_as_dataset_config():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        dc = resolve_module(KITTI_DATASET, 'DATASETS', 'cfg.DATA_CONFIG')
    msgs = [str(w.message) for w in caught if issubclass(w.category, config_compat.OpenPCDetKeyWarning)]
    assert len(msgs) == 1 and 'DATA_CONFIG.DATA_PROCESSOR' in msgs[0] and 'transform_points_to_voxels' in msgs[0]
    assert [p.NAME for p in dc.DATA_PROCESSOR] == ['mask_points_and_boxes_outside_range', 'shuffle_points']


def test_pdm_ssd_repository_layout(tmp_path, monkeypatch):
    """OpenPCDet 0.6 layout as in the PDM-SSD repository: tools/cfgs/kitti_models/<model>.yaml with the 0.6 KITTI
    dataset config as base, the backbone's NUM_CLASS given in the config, a one-class model."""
    ours = yaml.safe_load(open(os.path.join(CFGS, 'pdm_ssd.yaml')))
    ia = yaml.safe_load(open(os.path.join(CFGS, 'ia_ssd.yaml')))
    model = dict(ours['MODEL'])
    model['BACKBONE_3D'] = dict(IASSD_MODEL['MODEL']['BACKBONE_3D'], NUM_CLASS=1)   # OpenPCDet forms
    model['POINT_HEAD'] = dict(ia['MODEL']['POINT_HEAD'], **ours['MODEL'].get('POINT_HEAD', {}))
    model['POINT_HEAD']['TARGET_CONFIG'] = dict(model['POINT_HEAD']['TARGET_CONFIG'])
    model['POINT_HEAD']['TARGET_CONFIG']['BOX_CODER_CONFIG'] = {'angle_bin_num': 12, 'use_mean_size': True,
                                                                'mean_size': [[3.9, 1.6, 1.56]]}
    model['POST_PROCESSING'] = IASSD_MODEL['MODEL']['POST_PROCESSING']
    cfg_dict = iassd_model(CLASS_NAMES=['Car'], MODEL=model)
    write_openpcdet_tree(tmp_path / 'PDM-SSD', {'pdm_ssd.yaml': cfg_dict})
    monkeypatch.chdir(tmp_path / 'PDM-SSD' / 'tools')
    cfg, msgs = _load_warned('cfgs/kitti_models/pdm_ssd.yaml')
    assert any('NPOINT_LIST' in m for m in msgs)
    net = _build(cfg)
    assert net.backbone_3d.num_class == 1 and net.point_head.cls_center_layers[-1].out_features == 1
    cfg_dict['MODEL']['BACKBONE_3D']['NUM_CLASS'] = 3
    write_openpcdet_tree(tmp_path / 'PDM-SSD', {'pdm_ssd.yaml': cfg_dict})
    with pytest.raises(ConfigError, match='NUM_CLASS=3 but the detector has 1'):
        _build(_load_warned('cfgs/kitti_models/pdm_ssd.yaml')[0])


def test_openpcdet_keys_unsupported_values_and_misspellings(tmp_path, monkeypatch):
    def load_with(edit):
        cfg = iassd_model()
        edit(cfg)
        paths = write_openpcdet_tree(tmp_path / 'x', {'IA-SSD.yaml': cfg})
        return _load_warned(paths['IA-SSD.yaml'])

    def sa(cfg):
        return cfg['MODEL']['BACKBONE_3D']['SA_CONFIG']
    with pytest.raises(ConfigError, match=r'DILATED_GROUP = .*not supported'):
        load_with(lambda c: sa(c).update(DILATED_GROUP=[True] * 6))
    with pytest.raises(ConfigError, match='SAMPLE_RANGE_LIST'):
        load_with(lambda c: sa(c).update(SAMPLE_RANGE_LIST=[[0, 1024]] + [[-1]] * 5))
    with pytest.raises(ConfigError, match='one per layer'):
        load_with(lambda c: sa(c).update(NPOINT_LIST=[[2048, 2048]] + sa(c)['NPOINT_LIST'][1:]))
    with pytest.raises(ConfigError, match="LOSS_CLS = 'FocalLoss'"):
        load_with(lambda c: c['MODEL']['POINT_HEAD']['LOSS_CONFIG'].update(LOSS_CLS='FocalLoss'))
    with pytest.raises(ConfigError, match="unknown key 'SAMPLE_RANGE_LST'.*did you mean 'SAMPLE_RANGE_LIST'"):
        load_with(lambda c: sa(c).update(SAMPLE_RANGE_LST=sa(c).pop('SAMPLE_RANGE_LIST')))
    with pytest.raises(ConfigError, match="unknown key 'RADIUS_LST'.*did you mean 'RADIUS_LIST'"):
        load_with(lambda c: sa(c).update(RADIUS_LST=sa(c).pop('RADIUS_LIST')))


def test_every_table_entry_is_documented():
    text = open(os.path.join(REPO, 'docs', 'config_reference.md')).read()
    for e in config_compat.OPENPCDET_KEYS:
        assert f'| `{e.path}` | `{e.key}` | {e.action} |' in text


# ----------------------------------------------------------------------------------------------- KITTI conversion
def test_one_lidar_to_kitti_conversion_matches_the_labels_of_000008(tmp_path):
    """tools/test.py (lidar_predictions_to_annos), the API / tools/demo.py (prediction_to_kitti_annos) and the
    custom dataset's LiDAR-only annos share one conversion; its alpha is KITTI's (labels of frame 000008)."""
    from pdmssd.api import prediction_to_kitti_annos
    from pdmssd.datasets.custom.custom_dataset import lidar_boxes_to_eval_annos
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.eval.submission import (kitti_observation_angle, lidar_predictions_to_annos,
                                                       write_predictions)
    from pdmssd.datasets.kitti.kitti_label import read_label
    from pdmssd.utils import box_utils
    kitti = os.path.join(REPO, 'tests', 'data', 'kitti', 'training')
    calib = Calibration.from_file(os.path.join(kitti, 'calib', '000008.txt'))
    gt = read_label(os.path.join(kitti, 'label_2', '000008.txt'))
    m = gt['name'] == 'Car'
    cam = np.concatenate([gt['location'][m], gt['dimensions'][m], gt['rotation_y'][m, None]], 1)
    lidar = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    scores = np.linspace(0.9, 0.4, len(lidar))
    a = lidar_predictions_to_annos(lidar, scores, np.ones(len(lidar), int), ['Car'], calib, (375, 1242))
    b = prediction_to_kitti_annos({'boxes': lidar, 'scores': scores, 'names': np.array(['Car'] * len(lidar))},
                                  calib, (375, 1242))
    for k in ('name', 'truncated', 'occluded', 'alpha', 'bbox', 'dimensions', 'location', 'rotation_y', 'score'):
        assert np.array_equal(a[k], b[k]), k
    # KITTI: alpha = rotation_y - viewing angle of the object (labels print 2 decimals)
    assert np.abs(box_utils.limit_period(a['alpha'] - gt['alpha'][m])).max() < 0.01
    np.testing.assert_allclose(a['rotation_y'], gt['rotation_y'][m], atol=1e-9)
    assert (a['alpha'] >= -np.pi).all() and (a['alpha'] < np.pi).all()
    fa = write_predictions(str(tmp_path / 'test'), [a], ['000008'])[0]
    fb = write_predictions(str(tmp_path / 'demo'), [b], ['000008'])[0]
    assert open(fa).read() == open(fb).read()
    assert open(fa).read().split('\n')[0].split()[1:3] == ['-1', '-1']        # truncated / occluded unknown
    lo = lidar_boxes_to_eval_annos(lidar, ['Car'] * len(lidar))
    np.testing.assert_allclose(lo['alpha'], kitti_observation_angle(lidar, lo['rotation_y']))
