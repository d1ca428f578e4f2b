"""Vote layer: shifts seed points towards object centres with a clamped predicted offset (IA-SSD's contextual
centroid prediction, layer 4 of its backbone)."""
import torch
import torch.nn as nn

from pdmssd.models.backbones.sa_layer import shared_mlp
from pdmssd.models.model_utils import pointwise


class VoteLayer(nn.Module):
    """Offsets Delta = Conv1d(MLP(f)) (B, N, 3); votes v = seeds + clamp(Delta, -m, m) per axis.

    Every width of ``mlps`` becomes a Conv1d + BN + ReLU layer (IA-SSD's code resets its layer list inside the
    builder loop, so only the last width survives there; with one width, as in IA-SSD's config, both are the same).

    Args:
        in_channels: seed feature channels.
        mlps: hidden widths (e.g. [128]).
        max_translate_range: per-axis clamp m (3 floats).
    """

    def __init__(self, in_channels, mlps, max_translate_range):
        super().__init__()
        self.mlp_modules, c = shared_mlp(in_channels, mlps, dims=1)
        self.ctr_reg = nn.Conv1d(c, 3, kernel_size=1, bias=True)
        if len(max_translate_range) != 3 or min(max_translate_range) <= 0:
            raise ValueError(f'VoteLayer: MAX_TRANSLATE_RANGE must be 3 positive floats, got {max_translate_range}')
        self.register_buffer('max_translate', torch.tensor(max_translate_range, dtype=torch.float32),
                             persistent=False)

    def forward(self, xyz, features):
        """
        Args:
            xyz: (B, N, 3) seeds; features: (B, C, N).
        Returns:
            votes (B, N, 3) and raw (unclamped) offsets (B, N, 3).
        """
        if pointwise.current_layout(self.training) == 'rows':   # the same maths as matmuls on (B*N, C) rows
            rows = pointwise.mlp_rows(self.mlp_modules, pointwise.channels_first_to_rows(features))
            offsets = pointwise.linear_rows(self.ctr_reg, rows).view(xyz.shape)
        else:
            offsets = self.ctr_reg(self.mlp_modules(features)).transpose(1, 2)
        m = self.max_translate.to(offsets.dtype)
        # min/max rather than clamp with tensors: zero gradient where the limit is active, as the reference.
        clamped = torch.maximum(torch.minimum(offsets, m), -m)
        return xyz + clamped, offsets
