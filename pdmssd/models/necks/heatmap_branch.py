"""Heatmap branch of PDM-SSD: the conv stack on the BEV map (in the manner of CenterPoint's CenterHead), its
CenterNet-style targets and penalty-reduced focal loss, and the peak picking the hybrid head uses.

Targets: one Gaussian per GT box on its class channel, peak 1 at the cell holding the box centre, radius from
the box's BEV size in cells (CornerNet/CenterNet rule for a minimum IoU overlap), sigma = (2r + 1) / 6, values
below ``eps * peak`` cut to 0, overlapping Gaussians of one class combined by maximum.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmssd.models.model_utils.host import values_known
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


# ----------------------------------------------------------------------------------------- targets and loss
def gaussian_radius(height, width, min_overlap=0.1):
    """Gaussian radius (in cells) of a box of BEV size ``height`` x ``width`` cells, CenterNet's rule.

    The smallest of the three radii of CornerNet's corner-perturbation cases, written as CenterNet and
    CenterPoint write it (the quadratic root divided by 2 in every case, which is what the community's
    heatmaps use; we keep that so the radii match theirs).

    Args:
        height, width: tensors (G,) of box extents in cells.
        min_overlap: minimum IoU between the GT box and a box whose corners move by the radius.
    Returns:
        (G,) radii (float).
    """
    o = float(min_overlap)
    b1 = height + width
    c1 = width * height * (1 - o) / (1 + o)
    r1 = (b1 + torch.sqrt((b1 * b1 - 4 * c1).clamp_min(0))) / 2
    b2 = 2 * (height + width)
    c2 = (1 - o) * width * height
    r2 = (b2 + torch.sqrt((b2 * b2 - 16 * c2).clamp_min(0))) / 2
    a3 = 4 * o
    b3 = -2 * o * (height + width)
    c3 = (o - 1) * width * height
    r3 = (b3 + torch.sqrt((b3 * b3 - 4 * a3 * c3).clamp_min(0))) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def draw_heatmap_targets(gt_boxes, num_class, grid_shape, pc_range, cell_size, min_overlap=0.1,
                         min_radius=2, eps=None):
    """Dense class heatmaps (B, num_class, H, W) with one Gaussian per GT box.

    Args:
        gt_boxes: (B, M, 8) LiDAR boxes (x, y, z, dx, dy, dz, heading, class id 1..num_class); rows with
            class id <= 0 (padding) are skipped, as are boxes whose centre cell lies outside the grid.
        num_class: number of heatmap channels.
        grid_shape: (H, W) = (cells along y, cells along x).
        pc_range: (x_min, y_min, ...) of the grid.
        cell_size: (sx, sy) in metres.
        min_overlap, min_radius: Gaussian radius rule (radius = max(min_radius, int(gaussian_radius))).
        eps: values below ``eps`` times the peak are zeroed (default float32 machine epsilon, as CenterNet).
    Returns:
        heatmap (B, num_class, H, W) float32 in [0, 1], exactly 1 at every drawn box's centre cell.
    """
    H, W = grid_shape
    B = gt_boxes.shape[0]
    device = gt_boxes.device
    heat = torch.zeros(B * num_class * H * W, device=device)
    if gt_boxes.numel() == 0:
        return heat.view(B, num_class, H, W)
    boxes = gt_boxes.detach().float()
    cls = boxes[..., 7].round().long()
    b_idx = torch.arange(B, device=device)[:, None].expand_as(cls)
    cx = torch.floor((boxes[..., 0] - pc_range[0]) / cell_size[0]).long()
    cy = torch.floor((boxes[..., 1] - pc_range[1]) / cell_size[1]).long()
    keep = (cls >= 1) & (cls <= num_class) & (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
    if values_known(keep) and not bool(keep.any()):   # (fake tensors take the general path: same result shape)
        return heat.view(B, num_class, H, W)
    boxes, cls, b_idx, cx, cy = boxes[keep], cls[keep], b_idx[keep], cx[keep], cy[keep]
    w_cells = boxes[:, 3] / cell_size[0]
    h_cells = boxes[:, 4] / cell_size[1]
    radius = gaussian_radius(h_cells, w_cells, min_overlap).floor().long().clamp_min(int(min_radius))
    sigma = (2 * radius + 1).float() / 6.0
    rmax = radius.max().item()   # int; a symbolic size for fake tensors
    d = torch.arange(-rmax, rmax + 1, device=device)
    dy, dx = torch.meshgrid(d, d, indexing='ij')
    dx, dy = dx.reshape(-1), dy.reshape(-1)                                     # (S,)
    val = torch.exp(-(dx[None] ** 2 + dy[None] ** 2).float() / (2 * sigma[:, None] ** 2))   # (G, S)
    cut = torch.finfo(torch.float32).eps if eps is None else eps
    inside = (dx[None].abs() <= radius[:, None]) & (dy[None].abs() <= radius[:, None]) & (val >= cut)
    tx, ty = cx[:, None] + dx[None], cy[:, None] + dy[None]
    inside &= (tx >= 0) & (tx < W) & (ty >= 0) & (ty < H)
    flat = ((b_idx[:, None] * num_class + (cls[:, None] - 1)) * H + ty) * W + tx
    heat.scatter_reduce_(0, flat[inside], val[inside], reduce='amax', include_self=True)
    return heat.view(B, num_class, H, W)


def centernet_focal_loss(logits, target, region=None, alpha=2.0, beta=4.0):
    """CenterNet's penalty-reduced pixel focal loss, normalised by max(1, number of peaks).

    loss = -1/max(1,P) * sum_region [ t==1: (1-p)^alpha log p ;  else: (1-t)^beta p^alpha log(1-p) ]

    Args:
        logits: (B, C, H, W) raw heatmap predictions (p = sigmoid(logits); log-sigmoid keeps it finite).
        target: (B, C, H, W) Gaussian targets in [0, 1]; peaks are the cells equal to 1.
        region: optional (B, H, W) bool/float mask of cells that enter the loss (peaks outside it don't count).
        alpha, beta: focusing exponents (CenterNet: 2 and 4).
    Returns:
        (loss scalar, number of peaks P as a float tensor).
    """
    if logits.shape != target.shape:
        raise ValueError(f'centernet_focal_loss: logits {tuple(logits.shape)} and target '
                         f'{tuple(target.shape)} differ')
    logits = logits.float()
    p = torch.sigmoid(logits)
    log_p = F.logsigmoid(logits)
    log_1mp = F.logsigmoid(-logits)
    pos = (target >= 1.0).float()
    pos_term = (1 - p).pow(alpha) * log_p * pos
    neg_term = (1 - target).pow(beta) * p.pow(alpha) * log_1mp * (1 - pos)
    if region is not None:
        w = region.to(logits.dtype)[:, None]
        pos, pos_term, neg_term = pos * w, pos_term * w, neg_term * w
    num_pos = pos.sum()
    loss = -(pos_term.sum() + neg_term.sum()) / num_pos.clamp_min(1.0)
    return loss, num_pos.detach()


def heatmap_peaks(scores, k, covered=None, maxpool_nms=False, repeat_fill=False):
    """Top-k BEV cells of a heatmap, per frame.

    Args:
        scores: (B, C, H, W) probabilities (sigmoid of the heatmap).
        k: cells to return per frame (must be <= H*W).
        covered: optional (B, H, W) bool: only these cells compete.
        maxpool_nms: keep only 3x3 local maxima (among the competing cells) of the class-max score first.
        repeat_fill: what fills a frame with fewer than k eligible cells. False: the excluded cells by index
            (score -1, ties -> lowest cell index). True: the frame's eligible picks again, cyclically (best first),
            so that no pick lands on an arbitrary empty cell; a frame with no eligible cell keeps the False rule.
    Returns:
        cell index (B, k) long into H*W (iy*W + ix); score (B, k) class-max probability of the cell (-1 for an
        excluded cell); eligible (B, k) bool, False for the fill (repeated or excluded cells).
    """
    B, _, H, W = scores.shape
    if k > H * W:
        raise ValueError(f'heatmap_peaks: k={k} exceeds the {H}x{W}={H * W} BEV cells')
    s = scores.max(dim=1).values                                                  # (B, H, W)
    if covered is not None:
        s = torch.where(covered.bool(), s, torch.full_like(s, -1.0))
    if maxpool_nms:
        # local maxima among the competing cells only (an uncovered cell suppresses nothing)
        pooled = F.max_pool2d(s[:, None], kernel_size=3, stride=1, padding=1)[:, 0]
        s = torch.where(s < pooled, torch.full_like(s, -1.0), s)
    s = s.reshape(B, H * W)
    # stable descending sort: ties (notably the -1 fill) resolve to the lowest cell index, deterministically
    order = torch.sort(s, dim=1, descending=True, stable=True).indices[:, :k]
    top = torch.gather(s, 1, order)
    eligible = top >= 0
    if repeat_fill:
        n = eligible.sum(dim=1, keepdim=True)                                     # (B, 1) eligible picks
        j = torch.arange(k, device=s.device)[None].expand(B, k)
        src = torch.where((j < n) | (n == 0), j, j % n.clamp_min(1))
        order, top = torch.gather(order, 1, src), torch.gather(top, 1, src)
    return order, top, eligible


__all__ = ['gaussian_radius', 'draw_heatmap_targets', 'centernet_focal_loss', 'heatmap_peaks']
