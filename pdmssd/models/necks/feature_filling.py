"""Feature Filling (FF): angle (SH) and scale (Gaussian) coefficients, coefficient fusion, height compression.

For a dilation centre c with feature f_c and an offset delta of the structuring element:
  alpha(delta) = sum_i k_i(f_c) Y_i(d(delta))              (angle coefficient, real SH, paper Eq. 12)
  beta(delta)  = exp(-|delta|^2 / (2 s^2)) / (2 pi s^2)     (scale coefficient, isotropic Gaussian, Eq. 13-14;
                 option: anisotropic N(delta; 0, R diag(sx^2, sy^2) R^T), the paper's "future work")
  split fusion:    alpha * f_c[:C/2] + beta * f_c[C/2:]     (C_bev = C/2, paper Fig. 6a, default)
  straight fusion: (alpha + beta) * f_c                     (C_bev = C, paper Table 6 ablation)
Every contribution landing in one cell is added (height compression, Fig. 6b) with a deterministic segment sum
(:mod:`pdmssd.models.model_utils.segment_sum`): a cell's contributions are added in (centre, offset) order, so
the map has the same bits whatever the thread count and whatever other frames share the batch.
"""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmssd.models.model_utils.segment_sum import SegmentPlan
from pdmssd.models.model_utils.spherical_harmonics import num_sh_coefficients, offset_directions, real_sh_basis


FUSIONS = ('split', 'straight')
_SCALE_OUTPUTS = {'isotropic': 1, 'anisotropic': 3}      # scale branch outputs: sigma^2 / (sx^2, sy^2, theta)
SCALE_TYPES = tuple(_SCALE_OUTPUTS)


def gaussian_coefficients(offsets, sigma2, theta=None):
    """2-D Gaussian density N(delta; 0, Sigma) at each offset.

    Args:
        offsets: (K2, 2) offsets in cells.
        sigma2: (M,) isotropic variances (Sigma = sigma2 I), or (M, 2) principal variances (sx^2, sy^2) of an
            anisotropic Gaussian rotated by ``theta``; cells^2, > 0.
        theta: (M,) rotation in rad of the principal axes (anisotropic only).
    Returns:
        (M, K2) densities.
    """
    off = offsets.to(sigma2.dtype)
    if sigma2.dim() == 1:
        d2 = (off ** 2).sum(-1)                                                    # (K2,)
        s2 = sigma2[:, None]
        return torch.exp(-d2[None] / (2 * s2)) / (2 * math.pi * s2)
    c, s = torch.cos(theta)[:, None], torch.sin(theta)[:, None]
    u = c * off[None, :, 0] + s * off[None, :, 1]                                  # along the first axis
    v = -s * off[None, :, 0] + c * off[None, :, 1]
    sx2, sy2 = sigma2[:, :1], sigma2[:, 1:]
    q = u * u / sx2 + v * v / sy2
    return torch.exp(-0.5 * q) / (2 * math.pi * torch.sqrt(sx2 * sy2))


def _mlp(in_channels, hidden, out_channels):
    """Linear+ReLU hidden layers and a plain Linear output. No BatchNorm: the number of occupied cells varies
    per batch and may be 1, and a BN here would make one frame's coefficients depend on the other frames'."""
    layers, c = [], in_channels
    for h in hidden:
        layers += [nn.Linear(c, h), nn.ReLU(inplace=True)]
        c = h
    layers.append(nn.Linear(c, out_channels))
    return nn.Sequential(*layers)


class FeatureFilling(nn.Module):
    """Angle and scale branches plus fusion and height compression.

    Args:
        in_channels: C of the dilation-centre features (must be even for split fusion).
        offsets: (K2, 2) long structuring-element offsets in cells.
        cell_size: (sx, sy) metres, to turn offsets into metric directions.
        sh_degree: L; the SH branch predicts (L+1)^2 coefficients.
        sh_fc, scale_fc: hidden widths of the two branches.
        fusion: one of ``FUSIONS``, 'split' or 'straight'.
        scale_eps: epsilon added to softplus for the variance (cells^2).
        scale_type: one of ``SCALE_TYPES``, 'isotropic' (one variance per centre, the paper) or 'anisotropic'
            (two variances + a rotation).
    ``fusion`` and ``scale_type`` are validated by PDMNeck's CONFIG_KEYS (choices from the tuples above); the module
    only checks what the config cannot see, the channel count.
    """

    def __init__(self, in_channels, offsets, cell_size, sh_degree=3, sh_fc=(128,), scale_fc=(128,),
                 fusion='split', scale_eps=1e-2, scale_type='isotropic'):
        super().__init__()
        self.scale_type = scale_type
        if fusion == 'split' and in_channels % 2:
            raise ValueError(f'MODEL.NECK.FUSION split needs an even number of input channels, got {in_channels}')
        self.fusion = fusion
        self.in_channels = in_channels
        self.out_channels = {'split': in_channels // 2, 'straight': in_channels}[fusion]
        self.scale_eps = float(scale_eps)
        self.num_sh = num_sh_coefficients(sh_degree)
        self.sh_branch = _mlp(in_channels, list(sh_fc), self.num_sh)
        self.scale_branch = _mlp(in_channels, list(scale_fc), _SCALE_OUTPUTS[scale_type])
        metric = offsets.float() * torch.tensor(cell_size, dtype=torch.float32)
        self.register_buffer('offsets', offsets.clone(), persistent=False)
        self.register_buffer('sh_basis', real_sh_basis(offset_directions(metric), sh_degree), persistent=False)

    def coefficients(self, cell_features):
        """Per-centre coefficients.

        Args:
            cell_features: (M, C).
        Returns:
            alpha (M, K2), beta (M, K2), scale dict: ``sigma2`` (M,) or (M, 2) in cells^2 [, ``theta`` (M,)].
        """
        sh = self.sh_branch(cell_features)                                          # (M, n_sh)
        alpha = sh @ self.sh_basis.t().to(sh.dtype)                                 # (M, K2)
        raw = self.scale_branch(cell_features)
        if self.scale_type == 'isotropic':
            scale = {'sigma2': F.softplus(raw[:, 0]) + self.scale_eps}
        else:
            scale = {'sigma2': F.softplus(raw[:, :2]) + self.scale_eps, 'theta': raw[:, 2]}
        beta = gaussian_coefficients(self.offsets, scale['sigma2'], scale.get('theta'))
        return alpha, beta, scale

    def forward(self, cell_features, target, valid, num_total_cells, cell_z=None):
        """Fill and compress.

        Args:
            cell_features: (M, C) dilation-centre features (summed point features).
            target: (M, K2) long flat target cell of each (centre, offset) pair; valid (M, K2) bool.
            num_total_cells: B*H*W.
            cell_z: optional (M,) z of each centre, averaged per reached cell.
        Returns:
            dict: ``bev`` (B*H*W, C_bev) summed contributions, ``count`` (B*H*W,) contributions per cell,
            ``z`` (B*H*W,) mean z of the contributing centres (0 where none; only with ``cell_z``),
            ``alpha``/``beta`` (M, K2), ``sigma2`` (M,) or (M, 2) [, ``theta`` (M,)].
        """
        alpha, beta, scale = self.coefficients(cell_features)
        f = cell_features
        if self.fusion == 'split':
            half = self.out_channels
            contrib = alpha[..., None] * f[:, None, :half] + beta[..., None] * f[:, None, half:]
        else:
            contrib = (alpha + beta)[..., None] * f[:, None, :]
        # pairs whose target lies outside the grid are left out (index -1); one sort serves every sum below
        plan = SegmentPlan(torch.where(valid, target, torch.full_like(target, -1)).reshape(-1), num_total_cells)
        bev = plan.sum(contrib.reshape(-1, self.out_channels))
        count = plan.count(f.dtype)
        out = {'bev': bev, 'count': count, 'alpha': alpha, 'beta': beta, **scale}
        if cell_z is not None:
            zs = cell_z.detach().to(f.dtype)[:, None].expand_as(target).reshape(-1)
            out['z'] = plan.sum(zs) / count.clamp_min(1)
        return out
