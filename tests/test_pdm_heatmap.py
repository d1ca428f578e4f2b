"""Sparse GT heatmap targets, CenterNet focal loss and top-K peak selection of the PDM heatmap branch."""
import math

import numpy as np
import pytest
import torch

from pdmssd.models.necks.heatmap_branch import (centernet_focal_loss, draw_heatmap_targets,
                                               gaussian_radius, heatmap_peaks)
from pdmssd.models.necks import PDMNeck

KITTI_RANGE = [0, -40, -3, 70.4, 40, 1]
GRID = (200, 176)
CELL = (0.4, 0.4)


def _boxes(rows):
    return torch.tensor(rows, dtype=torch.float32)


def test_peaks_at_box_centres_on_class_channel():
    gt = _boxes([[[10.1, 0.1, -1, 3.9, 1.6, 1.56, 0.3, 1], [30.3, -20.5, -1, 0.8, 0.6, 1.7, 0, 2],
                  [0, 0, 0, 0, 0, 0, 0, 0]],                                   # padding row: ignored
                 [[50.0, 10.0, -1, 1.76, 0.6, 1.73, 1.0, 3], [80.0, 0, -1, 3.9, 1.6, 1.5, 0, 1],   # outside grid
                  [0, 0, 0, 0, 0, 0, 0, 0]]])
    hm = draw_heatmap_targets(gt, 3, GRID, KITTI_RANGE, CELL)
    assert hm.shape == (2, 3, 200, 176)
    peaks = (hm == 1).nonzero().tolist()
    # cell = floor((x - x_min) / 0.4), floor((y - y_min) / 0.4)
    assert peaks == [[0, 0, 100, 25], [0, 1, 48, 75], [1, 2, 125, 125]]
    assert hm.max() <= 1 and hm.min() >= 0
    # Gaussian shape: symmetric around the peak, decreasing, zero beyond the radius
    row = hm[0, 0, 100, 20:31]
    assert torch.allclose(row, row.flip(0)) and torch.all(row[3:6].diff() > 0)
    r = max(2, int(gaussian_radius(torch.tensor([1.6 / 0.4]), torch.tensor([3.9 / 0.4]), 0.1).item()))
    assert hm[0, 0, 100, 25 + r] > 0 and hm[0, 0, 100, 25 + r + 1] == 0
    sigma = (2 * r + 1) / 6
    assert hm[0, 0, 100, 26].item() == pytest.approx(math.exp(-1 / (2 * sigma ** 2)), rel=1e-5)


def test_radius_rule():
    h = torch.tensor([1.0, 4.0, 10.0, 40.0])
    r = gaussian_radius(h, h, 0.1)
    assert torch.all(r.diff() > 0) and torch.all(r > 0)
    # a tiny pedestrian still gets the minimum radius of 2 cells
    hm = draw_heatmap_targets(_boxes([[[5.0, 0.0, -1, 0.4, 0.4, 1.7, 0, 2]]]), 3, GRID, KITTI_RANGE, CELL,
                              min_radius=2)
    assert (hm[0, 1] > 0).sum() == 25


def test_overlapping_boxes_take_the_maximum():
    gt = _boxes([[[10.0, 0.0, -1, 3.9, 1.6, 1.5, 0, 1], [10.8, 0.0, -1, 3.9, 1.6, 1.5, 0, 1]]])
    hm = draw_heatmap_targets(gt, 3, GRID, KITTI_RANGE, CELL)
    one = draw_heatmap_targets(gt[:, :1], 3, GRID, KITTI_RANGE, CELL)
    two = draw_heatmap_targets(gt[:, 1:], 3, GRID, KITTI_RANGE, CELL)
    assert torch.equal(hm, torch.maximum(one, two))


def _focal_reference(logits, target, region, alpha=2.0, beta=4.0):
    x, t = logits.double().numpy(), target.double().numpy()
    p = 1 / (1 + np.exp(-x))
    m = np.ones_like(t) if region is None else np.broadcast_to(region.numpy()[:, None], t.shape)
    pos = (t == 1) & (m > 0)
    neg = (t < 1) & (m > 0)
    loss = -(np.sum(((1 - p) ** alpha * np.log(p))[pos]) + np.sum(((1 - t) ** beta * p ** alpha * np.log(1 - p))[neg]))
    return loss / max(1, pos.sum()), pos.sum()


@pytest.mark.parametrize('with_region', [False, True])
def test_focal_loss_matches_formula(with_region):
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 12, 10, generator=g) * 3
    target = torch.rand(2, 3, 12, 10, generator=g) * 0.9
    target[0, 1, 3, 4] = 1
    target[1, 0, 7, 2] = 1
    target[1, 2, 0, 0] = 1
    region = torch.rand(2, 12, 10, generator=g) > 0.4 if with_region else None
    if with_region:
        region[0, 3, 4] = True
        region[1, 0, 0] = False                                        # a peak outside the region: not counted
    loss, npos = centernet_focal_loss(logits, target, region)
    ref, ref_pos = _focal_reference(logits, target, region)
    assert loss.item() == pytest.approx(ref, rel=1e-5)
    assert npos.item() == ref_pos == (2 if with_region else 3)


def test_focal_loss_no_peaks_is_normalised_by_one_and_finite():
    logits = torch.full((1, 3, 4, 4), 30.0, requires_grad=True)      # saturated: log-sigmoid keeps it finite
    loss, npos = centernet_focal_loss(logits, torch.zeros(1, 3, 4, 4))
    loss.backward()
    assert npos.item() == 0 and torch.isfinite(loss) and loss.item() == pytest.approx(48 * 30.0 ** 1, rel=1e-3)
    assert torch.isfinite(logits.grad).all()


def test_neck_targets_are_masked_to_covered_cells():
    torch.manual_seed(0)
    gt = _boxes([[[10.0, 0.0, -1, 3.9, 1.6, 1.5, 0, 1], [40.0, 20.0, -1, 3.9, 1.6, 1.5, 0, 1]]])
    xyz = torch.tensor([[[10.1, 0.2, -1.0], [9.5, -0.3, -1.2]]])         # points near the first car only
    feats = torch.randn(1, 16, 2)
    for region in ('occupied', 'all'):
        neck = PDMNeck({'HEATMAP': {'LOSS_REGION': region}}, 16, 3, KITTI_RANGE)
        bd = neck({'f4_xyz': xyz, 'f4_features': feats, 'gt_boxes': gt})
        tgt = neck.heatmap_targets(bd)
        full = draw_heatmap_targets(gt, 3, GRID, KITTI_RANGE, CELL)
        if region == 'occupied':
            assert torch.all(tgt[0, :, ~bd['pdm_bev_mask'][0]] == 0)
            assert torch.equal(tgt[0][:, bd['pdm_bev_mask'][0]], full[0][:, bd['pdm_bev_mask'][0]])
            assert (tgt == 1).sum() == 1                               # the second car is not covered
        else:
            assert torch.equal(tgt, full) and (tgt == 1).sum() == 2
        loss, tb = neck.get_loss(bd)
        assert tb['heatmap_num_peaks'] == (1 if region == 'occupied' else 2) and torch.isfinite(loss)


def test_peaks_covered_only_ties_and_maxpool():
    s = torch.zeros(1, 2, 4, 5)
    s[0, 0, 1, 1] = 0.9
    s[0, 1, 1, 2] = 0.8                       # neighbour of the 0.9 cell: removed by the 3x3 max-pool option
    s[0, 0, 3, 4] = 0.7
    s[0, 1, 0, 4] = 0.95                      # not covered
    covered = torch.ones(1, 4, 5, dtype=torch.bool)
    covered[0, 0, 4] = False
    idx, score, eligible = heatmap_peaks(s, 4, covered)
    assert idx.tolist() == [[6, 7, 19, 0]] and score[0, :3].tolist() == pytest.approx([0.9, 0.8, 0.7])
    assert eligible.all()
    idx, _, _ = heatmap_peaks(s, 3, covered, maxpool_nms=True)
    # 7 (0.8) is suppressed by its 0.9 neighbour; the uncovered 0.95 at cell 4 suppresses nothing, so cell 9
    # (all-zero covered neighbourhood) is the first remaining local maximum
    assert idx.tolist() == [[6, 19, 9]]
    # fewer covered cells than k: excluded cells follow by index with score -1, or the covered picks repeat
    covered[:] = False
    covered[0, 1, 1] = True
    covered[0, 3, 4] = True
    idx, score, eligible = heatmap_peaks(s, 5, covered)
    assert idx.tolist() == [[6, 19, 0, 1, 2]] and score[0, 2:].tolist() == [-1, -1, -1]
    assert eligible.tolist() == [[True, True, False, False, False]]
    idx, score, eligible = heatmap_peaks(s, 5, covered, repeat_fill=True)
    assert idx.tolist() == [[6, 19, 6, 19, 6]] and score[0].tolist() == pytest.approx([0.9, 0.7, 0.9, 0.7, 0.9])
    assert eligible.tolist() == [[True, True, False, False, False]]
    covered[:] = False                                     # nothing eligible: the index rule, all flagged
    idx, _, eligible = heatmap_peaks(s, 2, covered, repeat_fill=True)
    assert idx.tolist() == [[0, 1]] and not eligible.any()
    with pytest.raises(ValueError, match='exceeds'):
        heatmap_peaks(s, 21)
