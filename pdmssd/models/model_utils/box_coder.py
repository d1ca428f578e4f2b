"""PointResidual_BinOri box coder: centre/size residuals w.r.t. a point and a class mean size, heading as
bin + residual.

Code layout (length ``6 + 2 * num_bins``; 30 for 12 bins):
``[x_t, y_t, z_t, dx_t, dy_t, dz_t, bin logits (num_bins), bin residuals (num_bins)]``.
Regression labels (length 8): ``[x_t, y_t, z_t, dx_t, dy_t, dz_t, bin, residual]``.

With mean sizes (dx_a, dy_a, dz_a) of class c and d_a = sqrt(dx_a^2 + dy_a^2):
``x_t = (x_g - x_p) / d_a``, ``y_t = (y_g - y_p) / d_a``, ``z_t = (z_g - z_p) / dz_a``, ``dx_t = ln(dx_g / dx_a)`` ...
Heading: bin width beta = 2 pi / num_bins, bins start at -pi; residual in [-1, 1] is the offset from the bin centre
in half-bin units.
"""
import math

import torch
import torch.nn as nn

from pdmssd.models.model_utils.host import values_known

MEAN_SIZE_KITTI = [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]


class PointResidualBinOriCoder(nn.Module):
    """Encode/decode LiDAR boxes (x, y, z, dx, dy, dz, heading) relative to points.

    A module only to hold the mean sizes as a (non-persistent) buffer: they move with the model (``.to(device)``,
    ``functional_call``) instead of being copied from the host at every call.

    Args:
        num_bins: number of heading bins (12 in IA-SSD).
        use_mean_size: normalise by the class mean size (else the anchor is a unit cube).
        mean_size: (num_class, 3) list of mean (dx, dy, dz), indexed by class id - 1.
    """

    def __init__(self, num_bins=12, use_mean_size=True, mean_size=None):
        super().__init__()
        if num_bins < 1:
            raise ValueError(f'PointResidualBinOriCoder: num_bins must be >= 1, got {num_bins}')
        self.num_bins = int(num_bins)
        self.bin_size = 2 * math.pi / self.num_bins
        self.use_mean_size = use_mean_size
        self.code_size = 6 + 2 * self.num_bins
        if use_mean_size:
            mean_size = MEAN_SIZE_KITTI if mean_size is None else mean_size
            ms = torch.tensor(mean_size, dtype=torch.float32)
            if ms.dim() != 2 or ms.shape[1] != 3 or not bool((ms > 0).all()):
                raise ValueError(f'PointResidualBinOriCoder: mean_size must be a (num_class, 3) list of positive '
                                 f'sizes, got {mean_size}')
        else:
            ms = None
        self.register_buffer('mean_size', ms, persistent=False)

    def _anchors(self, classes, like):
        """(N,) 1-based class ids -> (N, 3) mean sizes and (N,) BEV diagonals, on ``like``'s device/dtype."""
        if self.mean_size is None:
            ones = like.new_ones((classes.shape[0], 3))
            return ones, ones[:, 0]
        ms = self.mean_size.to(device=like.device, dtype=like.dtype)
        # (only where there are values to read: not in an exported graph, not on fake tensors; at inference the ids
        # come from an arg-max + 1)
        if values_known(classes) and classes.numel() \
                and (int(classes.min()) < 1 or int(classes.max()) > ms.shape[0]):
            raise ValueError(f'PointResidualBinOriCoder: class ids must lie in [1, {ms.shape[0]}] (one mean size per '
                             f'class), got [{int(classes.min())}, {int(classes.max())}]')
        a = ms[classes.long() - 1]
        return a, torch.sqrt(a[:, 0] ** 2 + a[:, 1] ** 2)

    def encode_angle(self, heading):
        """(N,) heading -> (N,) long bin in [0, num_bins) and (N,) residual in [-1, 1]."""
        h = torch.clamp(heading, -math.pi + 1e-5, math.pi - 1e-5) + math.pi
        bin_id = torch.clamp(torch.floor(h / self.bin_size).long(), 0, self.num_bins - 1)
        res = (h - (bin_id.to(h.dtype) * self.bin_size + self.bin_size / 2)) / (self.bin_size / 2)
        return bin_id, res

    def decode_angle(self, bin_id, res):
        """Inverse of :meth:`encode_angle`: heading = bin * beta - pi + beta/2 + res * beta/2."""
        return bin_id.to(res.dtype) * self.bin_size - math.pi + self.bin_size / 2 + res * (self.bin_size / 2)

    def encode_torch(self, gt_boxes, points, gt_classes):
        """Regression labels.

        Args:
            gt_boxes: (N, 7) assigned GT boxes; points: (N, 3) point positions; gt_classes: (N,) 1-based GT classes.
        Returns:
            (N, 8) ``[x_t, y_t, z_t, dx_t, dy_t, dz_t, bin (as float), residual]``.
        """
        a, diag = self._anchors(gt_classes, gt_boxes)
        dims = torch.clamp(gt_boxes[:, 3:6], min=1e-5)
        xt = (gt_boxes[:, 0] - points[:, 0]) / diag
        yt = (gt_boxes[:, 1] - points[:, 1]) / diag
        zt = (gt_boxes[:, 2] - points[:, 2]) / a[:, 2]
        dims_t = torch.log(dims / a)
        bin_id, res = self.encode_angle(gt_boxes[:, 6])
        return torch.cat([xt[:, None], yt[:, None], zt[:, None], dims_t,
                          bin_id[:, None].to(gt_boxes.dtype), res[:, None]], dim=1)

    def split_code(self, box_encodings):
        """(N, code_size) -> residuals (N, 6), bin logits (N, nb), bin residuals (N, nb)."""
        nb = self.num_bins
        if box_encodings.shape[-1] != self.code_size:
            raise ValueError(f'PointResidualBinOriCoder: expected box codes of size {self.code_size}, '
                             f'got {box_encodings.shape[-1]}')
        return box_encodings[:, :6], box_encodings[:, 6:6 + nb], box_encodings[:, 6 + nb:6 + 2 * nb]

    def decode_torch(self, box_encodings, points, classes):
        """Boxes from codes.

        Args:
            box_encodings: (N, code_size); points: (N, 3); classes: (N,) 1-based class whose mean size is the anchor
                (the predicted class at inference).
        Returns:
            (N, 7) boxes; heading from the arg-max bin and that bin's (unclamped) residual.
        """
        reg, bin_logits, bin_res = self.split_code(box_encodings)
        a, diag = self._anchors(classes, box_encodings)
        x = reg[:, 0] * diag + points[:, 0]
        y = reg[:, 1] * diag + points[:, 1]
        z = reg[:, 2] * a[:, 2] + points[:, 2]
        dims = torch.exp(reg[:, 3:6]) * a
        bin_id = torch.argmax(bin_logits, dim=1)
        res = torch.gather(bin_res, 1, bin_id[:, None])[:, 0]
        heading = self.decode_angle(bin_id, res)
        return torch.cat([x[:, None], y[:, None], z[:, None], dims, heading[:, None]], dim=1)


BOX_CODERS = {'PointResidual_BinOri_Coder': PointResidualBinOriCoder}
