"""PDM_HybridHead: IA-SSD's point head plus PDM-SSD's joint learning (paper Sec. 3.4, Fig. 7).

Joint mode (``MODEL.NECK.MODE: joint``):
  * :meth:`build_centers`: the top-K cells of the predicted heatmap (sigmoid, max over classes, covered cells only,
    optional 3x3 max-pool peak suppression) become pseudo centres at their cell centre (x, y) with z = the mean z of
    the dilation centres reaching the cell. Votes (B, Nv, 3) + pseudo centres (B, K, 3) -> (B, Nv + K, 3), which go
    through the backbone's centroid aggregation like the votes.
  * :meth:`get_center_features`: the BEV map is sampled bilinearly at each centre's (x, y), concatenated with the
    aggregated point feature (512 + C_bev), and gated by a squeeze-excitation channel attention before the cls / box
    branches (input 512 + C_bev).
  * Targets: pseudo centres are labelled exactly like votes (IASSD_Head assigns on all ``centers_xyz``); the vote loss
    only sees the vote layer's seeds/offsets.
Auxiliary mode: the head *is* IASSD_Head (same modules, same parameter names), so an auxiliary-trained checkpoint
loads into an IA-SSD model and the inference path never touches the neck.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmssd.config import ConfigError, Key
from pdmssd.models.heads.ia_ssd_head import IASSD_Head
from pdmssd.models.model_utils.host import may_be_true
from pdmssd.models.necks.heatmap_branch import heatmap_peaks
from pdmssd.models.necks.pdm_neck import PDM_MODES
from pdmssd.models.model_utils.pointwise import mlp_rows
from pdmssd.registry import HEADS


class ChannelAttention(nn.Module):
    """Squeeze-excitation gate per centre: x * sigmoid(FC(ReLU(FC(x)))). (N, C) -> (N, C)."""

    def __init__(self, channels, reduction=8):
        super().__init__()
        hidden = max(1, channels // reduction)
        self.fc = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, channels))

    def forward(self, x):
        return x * torch.sigmoid(mlp_rows(self.fc, x))


def sample_bev(bev, xy, grid):
    """Bilinear sample of a BEV map at metric points (zero outside the grid).

    Args:
        bev: (B, C, H, W) map whose cell (ix, iy) centre is at x_min + (ix + 0.5) sx, y_min + (iy + 0.5) sy.
        xy: (B, N, 2) metric coordinates.
        grid: the neck's BEVGrid.
    Returns:
        (B, N, C).
    """
    x_min, y_min = grid.pc_range[0], grid.pc_range[1]
    # align_corners=False: -1 / +1 are the outer edges of the first / last cell, cell centres sit in between
    gx = 2.0 * (xy[..., 0] - x_min) / (grid.W * grid.cell_size[0]) - 1.0
    gy = 2.0 * (xy[..., 1] - y_min) / (grid.H * grid.cell_size[1]) - 1.0
    g = torch.stack([gx, gy], dim=-1)[:, None].to(bev.dtype)                  # (B, 1, N, 2)
    out = F.grid_sample(bev, g, mode='bilinear', padding_mode='zeros', align_corners=False)
    return out[:, :, 0].transpose(1, 2)


@HEADS.register('PDM_HybridHead')
class PDM_HybridHead(IASSD_Head):
    """IA-SSD head with the joint-learning extension of PDM-SSD.

    Args (besides IASSD_Head's):
        pdm_mode: 'joint' or 'auxiliary' (from MODEL.NECK.MODE, passed by the PDMSSD detector).
        bev_channels: C_bev of the neck's BEV map (joint mode).
        bev_grid: the neck's BEVGrid (joint mode).
    Reads (joint): ``vote_xyz`` (B, Nv, 3), ``pdm_heatmap`` (B, num_class, H, W), ``pdm_bev_mask`` (B, H, W),
    ``pdm_bev_z`` (B, H, W), ``pdm_bev_features`` (B, C_bev, H, W). Writes ``pdm_pseudo_centers`` (B, K, 3),
    ``pdm_pseudo_scores`` (B, K), ``pdm_pseudo_unique`` (B, K) (False for repeated fill) and ``pdm_num_votes``.
    """
    CONFIG_KEYS = {
        **IASSD_Head.CONFIG_KEYS,
        'NUM_PSEUDO_CENTERS': Key(256, 'joint mode: top-K heatmap cells added to the votes as pseudo centres'),
        'PEAK_MAXPOOL': Key(False, 'joint mode: keep only 3x3 local maxima of the heatmap before the top-K'),
        'ATTENTION_REDUCTION': Key(8, 'joint mode: reduction ratio of the squeeze-excitation channel attention'),
    }

    def __init__(self, model_cfg, input_channels, num_class, predict_boxes_when_training=False,
                 pdm_mode='auxiliary', bev_channels=0, bev_grid=None, **kwargs):
        if pdm_mode not in PDM_MODES:
            raise ConfigError(f"PDM_HybridHead: pdm_mode must be 'joint' or 'auxiliary', got {pdm_mode!r}")
        joint = pdm_mode == 'joint'
        if joint and (bev_grid is None or bev_channels <= 0):
            raise ConfigError('MODEL.POINT_HEAD (PDM_HybridHead): joint mode needs the PDM neck (MODEL.NECK) for its '
                              'BEV map; build it through the PDMSSD detector')
        point_channels = input_channels
        super().__init__(model_cfg, point_channels + (bev_channels if joint else 0), num_class,
                         predict_boxes_when_training=predict_boxes_when_training, **kwargs)
        self.pdm_mode = pdm_mode
        self.point_channels = point_channels
        self.bev_grid = bev_grid
        if joint:
            k = self.model_cfg.NUM_PSEUDO_CENTERS
            if not isinstance(k, int) or not 0 <= k <= bev_grid.num_cells:
                raise ConfigError(f'MODEL.POINT_HEAD.NUM_PSEUDO_CENTERS must be an integer in [0, '
                                  f'{bev_grid.num_cells}] (the BEV cells), got {k!r}')
            if self.model_cfg.ATTENTION_REDUCTION < 1:
                raise ConfigError('MODEL.POINT_HEAD.ATTENTION_REDUCTION must be >= 1')
            self.attention = ChannelAttention(point_channels + bev_channels, self.model_cfg.ATTENTION_REDUCTION)

    @property
    def joint(self):
        return self.pdm_mode == 'joint'

    def build_centers(self, batch_dict):
        """Centres for the centroid aggregation: votes, plus the heatmap's pseudo centres in joint mode. (B, Nc, 3)."""
        votes = batch_dict['vote_xyz']
        batch_dict['pdm_num_votes'] = votes.shape[1]
        if not self.joint or self.model_cfg.NUM_PSEUDO_CENTERS == 0:
            return votes
        grid = self.bev_grid
        with torch.no_grad():  # cell choice is discrete; the BEV features reach the head via sample_bev instead
            scores = torch.sigmoid(batch_dict['pdm_heatmap'].detach())
            # With instance-aware sampling the 256 F4 points gather on few objects, so a frame can have fewer
            # covered cells than K: the best covered cells are then repeated (duplicates die in NMS) instead of
            # placing centres on empty cells far from any point.
            idx, top, eligible = heatmap_peaks(scores, self.model_cfg.NUM_PSEUDO_CENTERS,
                                               covered=batch_dict['pdm_bev_mask'],
                                               maxpool_nms=self.model_cfg.PEAK_MAXPOOL, repeat_fill=True)
            xy = grid.cell_centers(idx)                                            # (B, K, 2)
            z = torch.gather(batch_dict['pdm_bev_z'].reshape(idx.shape[0], -1), 1, idx)
            pseudo = torch.cat([xy, z[..., None]], dim=-1).to(votes.dtype)
            # a frame without any covered cell (no F4 point in range) repeats its votes
            empty = ~eligible.any(dim=1)
            # (a select, not a masked write, and always taken without values to test: export, fake tensors)
            if may_be_true(empty):
                j = torch.arange(pseudo.shape[1], device=votes.device) % votes.shape[1]
                pseudo = torch.where(empty[:, None, None], votes.detach()[:, j], pseudo)
        batch_dict['pdm_pseudo_centers'] = pseudo
        batch_dict['pdm_pseudo_scores'] = top
        batch_dict['pdm_pseudo_unique'] = eligible
        return torch.cat([votes, pseudo], dim=1)

    def get_center_features(self, batch_dict):
        point = batch_dict['centers_features']                                      # (B*Nc, 512)
        if not self.joint:
            return point
        xyz = batch_dict['centers_xyz']                                             # (B, Nc, 3)
        bev = sample_bev(batch_dict['pdm_bev_features'], xyz[..., :2], self.bev_grid)   # (B, Nc, C_bev)
        fused = torch.cat([point, bev.reshape(point.shape[0], -1)], dim=1)
        return self.attention(fused)
