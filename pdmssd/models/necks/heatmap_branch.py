"""Heatmap branch: a small dense 2-D conv stack on the BEV map, in the manner of CenterPoint's CenterHead."""
import torch.nn as nn

from pdmssd.models.model_utils.pointwise import conv2d_stack


class HeatmapBranch(nn.Module):
    """3x3 Conv (no bias) + BN + ReLU per hidden width, then a 3x3 Conv to ``num_class`` logits.

    Weights are drawn from N(0, init_std^2) (the paper: "initialised ... from a normal distribution"); the final
    bias is ``bias_init`` (-2.19, i.e. an initial probability of 0.1, as CenterNet).

    Args:
        in_channels: C_bev.
        num_filters: hidden widths, e.g. [64, 64].
        num_class: output channels.
    Input (B, C_bev, H, W) -> output (B, num_class, H, W) raw logits.
    """

    def __init__(self, in_channels, num_filters, num_class, init_std=0.01, bias_init=-2.19):
        super().__init__()
        layers, c = [], in_channels
        for w in num_filters:
            layers += [nn.Conv2d(c, w, 3, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
            c = w
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Conv2d(c, num_class, 3, padding=1, bias=True)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, std=init_std)
        nn.init.constant_(self.out.bias, bias_init)

    def forward(self, bev):
        return self.out(conv2d_stack(self.hidden, bev))
