"""PDMNeck: the Point Dilation Mechanism neck of PDM-SSD (point dilation + feature filling + heatmap branch).

Usable on its own with a batch_dict holding the F4 points::

    batch_dict['f4_xyz']       (B, N, 3)   F4 coordinates (IA-SSD: SA3 output, N = 256)
    batch_dict['f4_features']  (B, C, N)   F4 features, channels first (C = 256)

It writes (H = cells along y = 200, W = cells along x = 176 for KITTI at 0.4 m):

    pdm_bev_features  (B, C_bev, H, W)  filled and height-compressed BEV map (0 outside the dilated mask)
    pdm_bev_mask      (B, H, W) bool    dilated occupancy (cells reached by at least one centre)
    pdm_occupancy     (B, H, W) bool    occupancy of the dilation centres (before dilation)
    pdm_bev_z         (B, H, W)         mean z of the centres reaching a cell (frame's mean F4 z elsewhere)
    pdm_heatmap       (B, num_class, H, W) raw heatmap logits
    pdm_cells         dict of the sparse centres: batch, index (M,), alpha/beta (M, k*k), sigma2 (M,) or (M, 2)
                      and theta (M,) (anisotropic scale) or None

``get_loss(batch_dict)`` adds the CenterNet focal loss against the sparse GT heatmap (needs ``gt_boxes``).
"""
import torch
import torch.nn as nn

from pdmssd.config import Key, resolve_keys
from pdmssd.models.model_utils.host import host_item, may_be_true
from pdmssd.models.necks.feature_filling import FUSIONS, SCALE_TYPES, FeatureFilling
from pdmssd.models.necks.heatmap_branch import HeatmapBranch, centernet_focal_loss, draw_heatmap_targets
from pdmssd.models.necks.point_dilation import (BEVGrid, dilate_cells, occupancy_map, project_points,
                                                structuring_offsets)
from pdmssd.registry import NECKS

PDM_MODES = ('joint', 'auxiliary')


@NECKS.register('PDMNeck')
class PDMNeck(nn.Module):
    """Point Dilation Mechanism neck: F4 points -> filled BEV map (B, C_bev, H, W), dilated mask, class heatmap.

    Args:
        model_cfg: MODEL.NECK config (``CONFIG_KEYS``).
        input_channels: C of the F4 features (256 for IA-SSD).
        num_class: heatmap channels.
        point_cloud_range: the dataset's range; with CELL_SIZE it defines the grid.
    Attributes:
        pdm_mode ('joint' / 'auxiliary', from MODE), grid (:class:`BEVGrid`), num_bev_features (C_bev),
        offsets (K2, 2) the structuring element (held by the feature filling).

    Override points for variants (docs/extending.md): :meth:`build_offsets` (the structuring element),
    :meth:`build_filling` (the feature filling module) and :meth:`dilate` (centres -> (centre, offset) targets).
    """
    INPUT_XYZ_KEY = 'f4_xyz'
    INPUT_FEATURES_KEY = 'f4_features'

    CONFIG_KEYS = {
        'MODE': Key('joint', "how PDM-SSD uses the neck: 'joint' = neck and hybrid head at inference (paper's "
                    "PDM-SSD(J)); 'auxiliary' = neck and heatmap loss in training only, inference is IA-SSD's "
                    "(PDM-SSD(A)). The one switch between the two variants.", choices=list(PDM_MODES)),
        'CELL_SIZE': Key([0.4, 0.4], 'BEV cell size [sx, sy] in metres; with the dataset POINT_CLOUD_RANGE '
                         'it gives the grid (KITTI: 176 x 200)'),
        'STRUCTURE_SIZE': Key(5, 'side k of the all-ones k x k structuring element of the dilation (odd)'),
        'SH_DEGREE': Key(3, 'degree L of the real SH angle basis; (L+1)^2 coefficients (paper Table 5: 2/3/4).',
                         choices=[0, 1, 2, 3, 4]),
        'SH_FC': Key([128], 'hidden widths of the SH coefficient branch (Linear+ReLU) on the centre features'),
        'SCALE_FC': Key([128], 'hidden widths of the Gaussian variance branch (Linear+ReLU)'),
        'SCALE_EPS': Key(0.01, 'variance = softplus(s) + SCALE_EPS, in cells^2'),
        'SCALE_TYPE': Key('isotropic', "Gaussian of the scale coefficient: 'isotropic' sigma^2 I (paper Eq. 13-14) or "
                          "'anisotropic' R diag(sx^2, sy^2) R^T with a learned rotation (the paper's future work).",
                          choices=list(SCALE_TYPES)),
        'FUSION': Key('split', "coefficient fusion: 'split' = alpha*f[:C/2] + beta*f[C/2:] (C_bev = C/2); "
                      "'straight' = (alpha+beta)*f (C_bev = C, paper Table 6).", choices=list(FUSIONS)),
        'HEATMAP': Key(schema={
            'NUM_FILTERS': Key([64, 64], 'widths of the 3x3 Conv+BN+ReLU layers before the class conv'),
            'INIT_STD': Key(0.01, 'std of the normal init of the heatmap conv weights'),
            'BIAS_INIT': Key(-2.19, 'initial bias of the class conv (sigmoid 0.1)'),
            'LOSS_REGION': Key('occupied', "cells entering the heatmap loss and carrying targets: 'occupied' = "
                               "the dilated mask (paper's sparse heatmap), 'all' = every cell.",
                               choices=['occupied', 'all']),
            'MIN_OVERLAP': Key(0.1, 'CenterNet Gaussian radius: minimum IoU overlap', bounds='(0, 1)'),
            'MIN_RADIUS': Key(2, 'minimum Gaussian radius in cells'),
            'FOCAL_ALPHA': Key(2.0, 'focal loss exponent on (1-p) / p'),
            'FOCAL_BETA': Key(4.0, 'focal loss exponent on (1 - target) for non-peak cells'),
            'LOSS_WEIGHT': Key(1.0, 'weight of loss_heatmap in the total loss'),
        }, doc='heatmap branch, its targets and loss'),
    }

    def __init__(self, model_cfg, input_channels, num_class, point_cloud_range, **kwargs):
        super().__init__()
        self.model_cfg = resolve_keys(model_cfg, self.CONFIG_KEYS, where='MODEL.NECK')
        cfg = self.model_cfg
        self.pdm_mode = cfg.MODE
        self.num_class = num_class
        self.input_channels = input_channels
        self.grid = BEVGrid(point_cloud_range, cfg.CELL_SIZE)
        self.feature_filling = self.build_filling(cfg, input_channels, self.build_offsets(cfg))
        self.num_bev_features = self.feature_filling.out_channels
        hm = cfg.HEATMAP
        self.heatmap_branch = HeatmapBranch(self.num_bev_features, hm.NUM_FILTERS, num_class,
                                            init_std=hm.INIT_STD, bias_init=hm.BIAS_INIT)

    # ------------------------------------------------------------------------------------------- override points
    def build_offsets(self, cfg):
        """The structuring element of the dilation: (K2, 2) long offsets (dx, dy) in cells. Default: the all-ones
        STRUCTURE_SIZE x STRUCTURE_SIZE square (its dilation equals a k x k max-pool of the occupancy)."""
        return structuring_offsets(cfg.STRUCTURE_SIZE)

    def build_filling(self, cfg, input_channels, offsets):
        """The feature filling module: any module with ``offsets`` (K2, 2), ``out_channels`` (C_bev) and
        :class:`FeatureFilling`'s forward contract. Default: the paper's SH angle + Gaussian scale filling."""
        return FeatureFilling(input_channels, offsets, self.grid.cell_size, sh_degree=cfg.SH_DEGREE,
                              sh_fc=cfg.SH_FC, scale_fc=cfg.SCALE_FC, fusion=cfg.FUSION, scale_eps=cfg.SCALE_EPS,
                              scale_type=cfg.SCALE_TYPE)

    @property
    def offsets(self):
        """(K2, 2) structuring element; one buffer, owned by the feature filling (it weighs each offset)."""
        return self.feature_filling.offsets

    def dilate(self, cells):
        """Sparse dilation of the projected centres (:func:`project_points` output): target (M, K2) flat cell
        indices into B*H*W and valid (M, K2) bool."""
        return dilate_cells(self.grid, cells['cell_batch'], cells['cell_index'], self.offsets)

    # ------------------------------------------------------------------------------------------- forward
    def _inputs(self, batch_dict):
        for k in (self.INPUT_XYZ_KEY, self.INPUT_FEATURES_KEY):
            if k not in batch_dict:
                raise KeyError(f'PDMNeck: batch_dict has no {k!r} (F4 points of the backbone); keys: '
                               f'{sorted(batch_dict)}')
        xyz, feats = batch_dict[self.INPUT_XYZ_KEY], batch_dict[self.INPUT_FEATURES_KEY]
        if xyz.dim() != 3 or xyz.shape[-1] != 3 or feats.dim() != 3 or feats.shape[0] != xyz.shape[0] \
                or feats.shape[1] != self.input_channels or feats.shape[2] != xyz.shape[1]:
            raise ValueError(f'PDMNeck: expected {self.INPUT_XYZ_KEY} (B, N, 3) and {self.INPUT_FEATURES_KEY} '
                             f'(B, {self.input_channels}, N), got {tuple(xyz.shape)} and {tuple(feats.shape)}')
        return xyz, feats

    def forward(self, batch_dict):
        xyz, feats = self._inputs(batch_dict)
        B = xyz.shape[0]
        grid = self.grid
        cells = project_points(grid, xyz, feats.transpose(1, 2))
        target, valid = self.dilate(cells)
        filled = self.feature_filling(cells['cell_features'], target, valid, B * grid.num_cells,
                                      cell_z=cells['cell_z'])
        # (B*H*W, C) -> (B, C, H, W) as a view: that is the channels_last layout, which the convolutions take
        # without a copy
        bev = filled['bev'].view(B, grid.H, grid.W, -1).permute(0, 3, 1, 2)
        mask = (filled['count'] > 0).view(B, grid.H, grid.W)
        # pseudo-centre height: mean z of the contributing centres; the frame's mean F4 z where none reaches
        frame_z = xyz[..., 2].detach().mean(dim=1)
        bev_z = torch.where(mask, filled['z'].view(B, grid.H, grid.W), frame_z[:, None, None].expand(B, grid.H, grid.W))
        batch_dict.update({
            'pdm_bev_features': bev,
            'pdm_bev_mask': mask,
            'pdm_occupancy': occupancy_map(grid, B, cells['cell_batch'], cells['cell_index']),
            'pdm_bev_z': bev_z,
            'pdm_heatmap': self.heatmap_branch(bev),
            'pdm_cells': {'batch': cells['cell_batch'], 'index': cells['cell_index'], 'alpha': filled['alpha'],
                          'beta': filled['beta'], 'sigma2': filled['sigma2'], 'theta': filled.get('theta')},
        })
        if self.training:   # for get_loss() without arguments (OpenPCDet's calling convention)
            self.forward_ret_dict = {k: batch_dict[k] for k in ('gt_boxes', 'pdm_bev_mask', 'pdm_heatmap',
                                                                'frame_valid') if k in batch_dict}
        return batch_dict

    # ------------------------------------------------------------------------------------------- loss
    def heatmap_targets(self, batch_dict):
        """GT heatmap (B, num_class, H, W); in 'occupied' mode multiplied by the dilated mask."""
        hm = self.model_cfg.HEATMAP
        target = draw_heatmap_targets(batch_dict['gt_boxes'], self.num_class, (self.grid.H, self.grid.W),
                                      self.grid.pc_range, self.grid.cell_size, min_overlap=hm.MIN_OVERLAP,
                                      min_radius=hm.MIN_RADIUS)
        if hm.LOSS_REGION == 'occupied':
            target = target * batch_dict['pdm_bev_mask'][:, None].to(target.dtype)
        return target

    def get_loss(self, batch_dict=None, tb_dict=None):
        """Heatmap focal loss. Returns (weighted loss, tb_dict with loss_heatmap and heatmap_num_peaks).
        Without ``batch_dict`` it uses what the last training forward stored."""
        tb_dict = {} if tb_dict is None else tb_dict
        if batch_dict is None:
            batch_dict = getattr(self, 'forward_ret_dict', {})
        if 'gt_boxes' not in batch_dict:
            raise KeyError('PDMNeck.get_loss needs gt_boxes in the batch_dict (training only)')
        hm = self.model_cfg.HEATMAP
        target = self.heatmap_targets(batch_dict)
        region = batch_dict['pdm_bev_mask'] if hm.LOSS_REGION == 'occupied' else None
        valid = batch_dict.get('frame_valid', None)
        if valid is not None and may_be_true(~valid):
            # frames without points (padded by the backbone) neither carry targets nor enter the loss
            frames = valid[:, None, None].expand_as(batch_dict['pdm_bev_mask'])
            region = frames if region is None else region & frames
        loss, num_pos = centernet_focal_loss(batch_dict['pdm_heatmap'], target, region=region,
                                             alpha=hm.FOCAL_ALPHA, beta=hm.FOCAL_BETA)
        loss = loss * hm.LOSS_WEIGHT
        tb_dict.update({'loss_heatmap': host_item(loss), 'heatmap_num_peaks': host_item(num_pos)})
        return loss, tb_dict
