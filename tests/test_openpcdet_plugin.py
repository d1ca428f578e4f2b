"""Our IA-SSD backbone, PDMNeck and PDM_HybridHead inside an OpenPCDet-style detector (docs/openpcdet_plugin.md).

``OpenPCDetStyleDetector`` follows OpenPCDet's documented Detector3DTemplate convention: a ``module_topology``,
``build_<name>(model_info_dict)`` returning ``(module, model_info_dict)``, modules constructed with keyword
arguments (``model_cfg=``, ``input_channels=``, ``num_class=``, ...), each module ``batch_dict -> batch_dict``,
and ``get_loss()`` returning ``(loss, tb_dict)``. The model config is OpenPCDet's (IA-SSD repository forms).
"""
import copy
import math
import os

import pytest
import torch
import torch.nn as nn
import yaml
from easydict import EasyDict

import pdmssd.models as M
from openpcdet_fixtures import IASSD_MODEL
from pdmssd.config import resolve_module
from pdmssd.registry import BACKBONES, HEADS, NECKS
from test_iassd_model import make_batch

pytestmark = pytest.mark.filterwarnings('ignore::pdmssd.config_compat.OpenPCDetKeyWarning')
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PC_RANGE = [0, -40, -3, 70.4, 40, 1]


class OpenPCDetStyleDetector(nn.Module):
    """A minimal detector written to OpenPCDet's calling convention (registry lookups by NAME)."""
    module_topology = ['backbone_3d', 'neck', 'point_head']

    def __init__(self, model_cfg, num_class, num_point_features=4):
        super().__init__()
        self.model_cfg, self.num_class = model_cfg, num_class
        self.register_buffer('global_step', torch.LongTensor(1).zero_())
        info = {'module_list': [], 'num_rawpoint_features': num_point_features,
                'num_point_features': num_point_features, 'grid_size': None, 'point_cloud_range': PC_RANGE,
                'voxel_size': None, 'depth_downsample_factor': None}
        for name in self.module_topology:
            module, info = getattr(self, f'build_{name}')(model_info_dict=info)
            self.add_module(name, module)
        self.module_list = info['module_list']

    def build_backbone_3d(self, model_info_dict):
        cfg = self.model_cfg.BACKBONE_3D
        # stock OpenPCDet passes no num_class: the config's NUM_CLASS is used
        m = BACKBONES.get(cfg.NAME)(model_cfg=cfg, input_channels=model_info_dict['num_point_features'],
                                    grid_size=model_info_dict['grid_size'], voxel_size=model_info_dict['voxel_size'],
                                    point_cloud_range=model_info_dict['point_cloud_range'])
        model_info_dict['module_list'].append(m)
        model_info_dict['num_point_features'] = m.num_point_features
        model_info_dict['vote_input_channels'] = m.vote_input_channels
        return m, model_info_dict

    def build_neck(self, model_info_dict):
        cfg = self.model_cfg.NECK
        m = NECKS.get(cfg.NAME)(model_cfg=cfg, input_channels=model_info_dict['vote_input_channels'],
                                num_class=self.num_class, point_cloud_range=model_info_dict['point_cloud_range'])
        model_info_dict['module_list'].append(m)
        model_info_dict.update(num_bev_features=m.num_bev_features, bev_grid=m.grid, pdm_mode=m.pdm_mode)
        return m, model_info_dict

    def build_point_head(self, model_info_dict):
        cfg = self.model_cfg.POINT_HEAD
        m = HEADS.get(cfg.NAME)(model_cfg=cfg, input_channels=model_info_dict['num_point_features'],
                                num_class=self.num_class, predict_boxes_when_training=False,
                                pdm_mode=model_info_dict['pdm_mode'], bev_channels=model_info_dict['num_bev_features'],
                                bev_grid=model_info_dict['bev_grid'])
        model_info_dict['module_list'].append(m)
        return m, model_info_dict

    def forward(self, batch_dict):
        if self.neck.pdm_mode == 'auxiliary':
            for cur_module in self.module_list:          # OpenPCDet's plain loop
                batch_dict = cur_module(batch_dict)
        else:                                            # joint: the neck sits between the vote and the aggregation
            bb = self.backbone_3d
            bb.vote(bb.encode(batch_dict))
            self.neck(batch_dict)
            bb.aggregate(batch_dict, self.point_head.build_centers(batch_dict))
            self.point_head(batch_dict)
        if self.training:
            loss_point, tb_dict = self.point_head.get_loss()
            loss_neck, tb_dict = self.neck.get_loss(tb_dict=tb_dict)
            return {'loss': loss_point + loss_neck}, tb_dict, {}
        return batch_dict


def _model_cfg(mode):
    """OpenPCDet's IA-SSD model config (its own forms) with our neck, the hybrid head and fewer points."""
    pdm = yaml.safe_load(open(os.path.join(REPO, 'cfgs', 'kitti_models', 'pdm_ssd.yaml')))['MODEL']
    cfg = copy.deepcopy(IASSD_MODEL['MODEL'])
    sa = cfg['BACKBONE_3D']['SA_CONFIG']
    sa['NPOINT_LIST'] = [[256], [128], [64], [32], [-1], [32]]
    cfg['BACKBONE_3D']['NUM_CLASS'] = 3
    cfg['NECK'] = dict(pdm['NECK'], MODE=mode)
    cfg['POINT_HEAD'].update(NAME='PDM_HybridHead', NUM_PSEUDO_CENTERS=32)
    return EasyDict(cfg)


@pytest.mark.parametrize('mode', ['auxiliary', 'joint'])
def test_modules_through_openpcdet_calling_convention(mode):
    torch.manual_seed(0)
    model = OpenPCDetStyleDetector(_model_cfg(mode), num_class=3)
    model.train()
    ret, tb_dict, _ = model(make_batch([0, 1], n=1024))
    assert math.isfinite(float(ret['loss'].detach())) and 'loss_heatmap' in tb_dict and 'loss_cls' in tb_dict
    ret['loss'].backward()
    assert model.neck.heatmap_branch.out.weight.grad is not None
    model.eval()
    with torch.no_grad():
        out = model(make_batch([0, 1], n=1024))
    n_centres = 2 * (32 + (32 if mode == 'joint' else 0))
    assert out['batch_box_preds'].shape == (n_centres, 7) and out['batch_cls_preds'].shape == (n_centres, 3)
    assert out['pdm_heatmap'].shape == (2, 3, 200, 176)

    # the same weights in our PDMSSD detector give the same raw predictions
    ours = M.build_detector(_pdmssd_cfg(mode), 3, num_point_features=4, point_cloud_range=PC_RANGE,
                            class_names=['Car', 'Pedestrian', 'Cyclist'])
    ours.load_state_dict(model.state_dict(), strict=True)
    ours.eval()
    with torch.no_grad():
        bd = make_batch([0, 1], n=1024)
        ours.backbone_3d.vote(ours.backbone_3d.encode(bd))
        if mode == 'joint':
            ours.neck(bd)
        ours.backbone_3d.aggregate(bd, ours.point_head.build_centers(bd))
        ours.point_head(bd)
    assert torch.equal(bd['batch_box_preds'], out['batch_box_preds'])


def _pdmssd_cfg(mode):
    cfg = dict(_model_cfg(mode), NAME='PDMSSD')
    return resolve_module(cfg, 'DETECTORS', 'MODEL')
