"""IA-SSD building blocks: box coder, target assignment, loss functions, SA layer padding, post-processing."""
import math

import pytest
import torch
from easydict import EasyDict

from pdmssd.models.backbones.sa_layer import SAModuleMSG, ctr_aware_scores
from pdmssd.models.model_utils import losses as L
from pdmssd.models.model_utils.box_coder import PointResidualBinOriCoder
from pdmssd.models.model_utils.post_processing import post_process
from pdmssd.models.model_utils.target_assigner import assign_points_to_boxes, centerness


# ----------------------------------------------------------------------------------------------- box coder
def test_box_coder_round_trip_all_bins():
    coder = PointResidualBinOriCoder(12, True)
    assert coder.code_size == 30
    beta = math.pi / 6
    # 3 headings inside each of the 12 bins (centre, and near both edges) and all three classes
    heads = torch.tensor([-math.pi + beta * (b + f) for b in range(12) for f in (0.02, 0.5, 0.97)])
    n = heads.numel()
    gen = torch.Generator().manual_seed(0)
    boxes = torch.cat([torch.rand(n, 3, generator=gen) * 20, 0.5 + torch.rand(n, 3, generator=gen) * 4,
                       heads[:, None]], 1)
    pts = boxes[:, :3] + torch.randn(n, 3, generator=gen) * 0.5
    cls = torch.arange(n) % 3 + 1
    lab = coder.encode_torch(boxes, pts, cls)
    assert torch.equal(lab[:, 6].long(), torch.arange(n) // 3)  # the expected bin
    assert float(lab[:, 7].abs().max()) <= 1.0
    code = torch.zeros(n, 30)
    code[:, :6] = lab[:, :6]
    code[torch.arange(n), 6 + lab[:, 6].long()] = 5.0
    code[torch.arange(n), 18 + lab[:, 6].long()] = lab[:, 7]
    dec = coder.decode_torch(code, pts, cls)
    assert torch.allclose(dec, boxes, atol=1e-4)


def test_box_coder_reference_numbers_and_angle_limits():
    coder = PointResidualBinOriCoder(12, True)
    box = torch.tensor([[10.0, 1.0, -1.0, 3.9, 1.6, 1.56, 0.0]])
    lab = coder.encode_torch(box, torch.tensor([[9.0, 1.0, -0.5]]), torch.tensor([1]))
    assert lab[0, 0].item() == pytest.approx(1.0 / 4.215448, rel=1e-5)
    assert lab[0, 2].item() == pytest.approx(-0.5 / 1.56, rel=1e-5)
    assert torch.allclose(lab[0, 3:6], torch.zeros(3), atol=1e-6)
    assert int(lab[0, 6]) == 6 and lab[0, 7].item() == pytest.approx(-1.0, abs=1e-5)  # 0 rad = start of bin 6
    bins, res = coder.encode_angle(torch.tensor([-math.pi, math.pi, -math.pi - 0.1]))
    assert bins.tolist() == [0, 11, 0] and float(res.abs().max()) <= 1.0
    with pytest.raises(ValueError, match='class ids'):
        coder.encode_torch(box, box[:, :3], torch.tensor([4]))


# ----------------------------------------------------------------------------------------------- targets
def _gt():
    g = torch.zeros(1, 4, 8)
    g[0, 0] = torch.tensor([0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0, 1])        # car at the origin
    g[0, 1] = torch.tensor([1.8, 0.0, 0.0, 1.0, 1.0, 2.0, 0.0, 2])        # pedestrian overlapping the car's front
    g[0, 2] = torch.tensor([10.0, 10.0, 0.0, 2.0, 1.0, 1.0, math.pi / 2, 3])  # rotated cyclist
    return g  # row 3 is zero padding


def test_assignment_inside_ignore_shell_lowest_index_and_padding():
    pts = torch.tensor([[[0.0, 0.0, 0.0],      # centre of box 0
                         [1.5, 0.0, 0.0],      # inside boxes 0 and 1 -> lowest index (0)
                         [2.1, 0.0, 0.0],      # 0.1 m outside box 0 front (inside box 1) -> box 1
                         [0.0, 1.05, 0.0],     # 0.05 m outside box 0 side: ignore band of 0.2 (0.1 per side)
                         [0.0, 1.2, 0.0],      # 0.2 m outside: background, but in the 0.5 shell (0.25 per side)
                         [10.0, 10.9, 0.0],    # rotated box: local x along +y, inside (half length 1.0)
                         [10.7, 10.0, 0.0],    # outside rotated box (half width 0.5 along x) by 0.2 -> bg/shell -
                         [0.0, 0.0, 1.0],      # on the top face: z inclusive -> inside
                         [0.0, 0.0, 5.0]]])    # far above
    gt = _gt()
    cls = assign_points_to_boxes(pts, gt, ignore_width=[0.2, 0.2, 0.2])['point_cls_labels'][0]
    assert cls.tolist() == [1, 1, 2, -1, 0, 3, 0, 1, 0]
    sa = assign_points_to_boxes(pts, gt, extend_width=[0.5, 0.5, 0.5], with_centerness=True)
    assert sa['point_cls_labels'][0].tolist() == [1, 1, 2, 1, 1, 3, 3, 1, 0]
    # the shell point is assigned to the original box 0 and its centerness is 0.01 (one axis outside)
    assert sa['gt_of_points'][0, 4, :7].tolist() == gt[0, 0, :7].tolist()
    ctr = sa['centerness'][0]
    assert ctr[0].item() == pytest.approx(1.0)
    assert ctr[4].item() == pytest.approx(0.01, rel=1e-4)
    assert ctr[8].item() == 0.0
    # point 1 in box 0 (4 x 2 x 2 at origin), offset 1.5 in x: rho_x = 0.5/3.5, others 1 -> cube root
    assert ctr[1].item() == pytest.approx((0.5 / 3.5) ** (1 / 3), rel=1e-5)
    # the padded row never matches, not even a point at the origin of a frame without real boxes
    empty = torch.zeros(1, 2, 8)
    t = assign_points_to_boxes(torch.zeros(1, 1, 3), empty, extend_width=[1.0, 1.0, 1.0], ignore_width=[0.2] * 3)
    assert t['point_cls_labels'].tolist() == [[0]]
    # an invalid frame (no input points) is ignored
    t = assign_points_to_boxes(pts, gt, frame_valid=torch.tensor([False]))
    assert bool((t['point_cls_labels'] == -1).all()) and not bool(t['fg_mask'].any())


def test_centerness_two_axes_outside_is_small_positive():
    box = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    c = centerness(torch.tensor([[1.1, 1.1, 0.0]]), box)
    rho = -0.1 / 2.1
    assert c.item() == pytest.approx((rho * rho) ** (1 / 3), rel=1e-5)


def test_box_labels_only_for_positives():
    coder = PointResidualBinOriCoder(12, True)
    pts = torch.tensor([[[0.5, 0.2, 0.1], [30.0, 0.0, 0.0]]])
    t = assign_points_to_boxes(pts, _gt(), box_coder=coder)
    assert torch.equal(t['point_box_labels'][0, 1], torch.zeros(8))
    ref = coder.encode_torch(_gt()[0, :1, :7], pts[0, :1], torch.tensor([1]))
    assert torch.allclose(t['point_box_labels'][0, 0], ref[0])


# ----------------------------------------------------------------------------------------------- losses
def test_weighted_bce_matches_definition():
    logits = torch.tensor([[2.0, -1.0, 0.5], [-3.0, 0.0, 4.0]])
    targets = torch.tensor([[0.8, 0.0, 0.0], [0.0, 0.0, 0.0]])
    w = torch.tensor([0.5, 0.25])
    ref = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction='none').mean(1)
    assert L.weighted_sigmoid_bce(logits, targets, w).item() == pytest.approx(float((ref * w).sum()), rel=1e-6)


def test_vote_loss_is_mean_over_classes_and_zero_without_positives():
    seeds = torch.zeros(4, 3)
    offsets = torch.zeros(4, 3, requires_grad=True)
    targets = torch.tensor([[0.5, 0, 0], [3.0, 0, 0], [0, 0, 0], [9, 9, 9]])
    labels = torch.tensor([1, 1, 2, 0])
    # class 1: mean((0.125 + 2.5) / 3, ...) -> per seed mean over xyz; class 2: 0
    c1 = ((0.5 * 0.25) / 3 + (3.0 - 0.5) / 3) / 2
    assert L.vote_loss(seeds, offsets, targets, labels).item() == pytest.approx(c1 / 2, rel=1e-6)
    z = L.vote_loss(seeds, offsets, targets, torch.zeros(4, dtype=torch.long))
    assert z.item() == 0.0
    z.backward()
    assert offsets.grad is not None and bool(torch.isfinite(offsets.grad).all())


def test_corner_loss_flip_invariant_and_positive():
    gt = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    same = gt.clone()
    flipped = gt.clone()
    flipped[0, 6] += math.pi
    assert L.corner_loss(same, gt).item() == pytest.approx(0.0, abs=1e-6)
    assert L.corner_loss(flipped, gt).item() == pytest.approx(0.0, abs=1e-5)
    shifted = gt.clone()
    shifted[0, 0] += 0.5
    assert L.corner_loss(shifted, gt).item() == pytest.approx(0.5 * 0.25, rel=1e-5)


# ----------------------------------------------------------------------------------------------- SA layer
def test_sa_layer_pads_cyclically_when_short_and_topk_is_descending():
    torch.manual_seed(0)
    layer = SAModuleMSG(1, 8, 'D-FPS', [1.0], [4], [[8]], [8], [], 3).eval()
    xyz = torch.rand(1, 5, 3)
    new_xyz, feat, cls = layer(xyz, torch.rand(1, 1, 5))
    assert new_xyz.shape == (1, 8, 3) and feat.shape == (1, 8, 8) and cls is None
    assert torch.equal(new_xyz[0, 5:], new_xyz[0, :3])  # entry j >= N repeats entry j % N
    gather = SAModuleMSG(2, 3, 'ctr_aware', [], [], [], [], [], 3)
    logits = torch.tensor([[[0.0, 1.0, -2.0], [5.0, 0.0, 0.0], [-1.0, -1.0, -1.0], [20.0, 0.0, 0.0],
                            [17.0, 0.0, 0.0]]])
    # sigmoid(17) and sigmoid(20) both saturate to 1.0 in float32: the tie goes to the lower index (3)
    assert float(ctr_aware_scores(logits)[0, 3]) == float(ctr_aware_scores(logits)[0, 4]) == 1.0
    feats = torch.arange(10.0).view(1, 2, 5)
    new_xyz, out, _ = gather(torch.rand(1, 5, 3), feats, cls_logits=logits)
    assert out[0, 0].tolist() == [3.0, 4.0, 1.0]


# ----------------------------------------------------------------------------------------------- post-processing
def _post_cfg(multi=False):
    return EasyDict({'SCORE_THRESH': 0.1, 'OUTPUT_RAW_SCORE': False, 'RECALL_THRESH_LIST': [0.3, 0.5, 0.7],
                     'NMS_CONFIG': {'MULTI_CLASSES_NMS': multi, 'NMS_THRESH': 0.01, 'NMS_PRE_MAXSIZE': 4096,
                                    'NMS_POST_MAXSIZE': 500}})


def test_post_processing_threshold_nms_and_invalid_frames():
    boxes = torch.tensor([[[0.0, 0, 0, 4, 2, 1.5, 0], [0.3, 0, 0, 4, 2, 1.5, 0], [10.0, 0, 0, 4, 2, 1.5, 0],
                           [20.0, 0, 0, 4, 2, 1.5, 0]]]).repeat(2, 1, 1)
    logits = torch.tensor([[[2.0, 0, 0], [3.0, 0, 0], [-1.0, 1.0, 0], [-5.0, -5, -5]]]).repeat(2, 1, 1)
    gt = torch.zeros(2, 2, 8)
    gt[:, 0] = torch.tensor([0.3, 0, 0, 4, 2, 1.5, 0, 1])
    preds, recall = post_process(boxes, logits, _post_cfg(), frame_valid=torch.tensor([True, False]), gt_boxes=gt)
    p = preds[0]
    assert p['pred_boxes'][:, 0].tolist() == pytest.approx([0.3, 10.0])  # overlap suppressed, low score dropped
    assert p['pred_labels'].tolist() == [1, 2]
    assert p['pred_scores'][0].item() == pytest.approx(torch.sigmoid(torch.tensor(3.0)).item())
    assert preds[1]['pred_boxes'].shape == (0, 7) and preds[1]['pred_labels'].dtype == torch.long
    assert recall['gt'] == 2 and recall['rcnn_0.7'] == 1
    multi, _ = post_process(boxes[:1], logits[:1], _post_cfg(multi=True))
    # per class: greedy NMS among that class's scores (ties -> lower index first), then one descending sort
    assert multi[0]['pred_labels'].tolist() == [1, 2, 2, 3, 3, 1]
    assert multi[0]['pred_boxes'][:, 0].tolist() == pytest.approx([0.3, 10.0, 0.0, 0.0, 10.0, 10.0])


def test_load_data_to_device_converts_numeric_arrays_only():
    import numpy as np
    from pdmssd.models import load_data_to_device
    batch = {'points': np.zeros((4, 5), dtype=np.float64), 'gt_boxes': np.zeros((1, 1, 8), dtype=np.float32),
             'frame_id': np.array(['000008']), 'batch_size': 1, 'image_shape': np.array([[375, 1242]]),
             'labels': np.array([1, 2], dtype=np.int32), 'mask': np.array([True, False]), 'calib': [object()]}
    out = load_data_to_device(batch, 'cpu')
    assert out['points'].dtype == torch.float32 and out['gt_boxes'].dtype == torch.float32
    assert out['labels'].dtype == torch.int64 and out['mask'].dtype == torch.bool
    assert isinstance(out['frame_id'], np.ndarray) and isinstance(out['image_shape'], np.ndarray)
    assert out['batch_size'] == 1 and isinstance(out['calib'], list)


def _head(**loss_cfg):
    from pdmssd.models.heads.ia_ssd_head import IASSD_Head
    return IASSD_Head({'NAME': 'IASSD_Head', 'LOSS_CONFIG': loss_cfg}, input_channels=8, num_class=3)


def test_head_cls_and_box_loss_normalisation():
    """Centre classification and box losses (normalised by the positives) computed by hand on 4 centres:
    2 positives, 1 ignored, 1 background."""
    gen = torch.Generator().manual_seed(0)
    cls_preds = torch.randn(4, 3, generator=gen)
    box_preds = torch.randn(4, 30, generator=gen)
    labels = torch.tensor([[1, 3, -1, 0]])
    ctr = torch.tensor([[0.8, 0.5, 0.0, 0.0]])
    box_labels = torch.zeros(1, 4, 8)
    box_labels[0, 0] = torch.tensor([0.1, -0.2, 0.05, 0.0, 0.1, -0.1, 4, 0.3])
    box_labels[0, 1] = torch.tensor([-0.3, 0.2, 0.0, 0.2, 0.0, 0.0, 11, -0.6])
    ret = {'center_cls_preds': cls_preds, 'center_box_preds': box_preds, 'center_cls_labels': labels,
           'center_centerness': ctr, 'center_box_labels': box_labels, 'gt_class_counts': [1, 0, 1]}
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    t = torch.zeros(4, 3)
    t[0, 0], t[1, 2] = 0.8, 0.5
    w = torch.tensor([0.5, 0.5, 0.0, 0.5])
    expect_cls = float((bce(cls_preds, t, reduction='none').mean(1) * w).sum())
    pos = torch.tensor([0, 1])
    sl1 = L.smooth_l1
    xyzwhl = float(sl1(box_preds[pos, :6] - box_labels[0, pos, :6], 1 / 9).sum() / 2)
    bins = box_labels[0, pos, 6].long()
    ce = float(torch.nn.functional.cross_entropy(box_preds[pos, 6:18], bins, reduction='sum') / 2)
    res_pos = box_preds[pos, 18 + bins]
    res_fixed = float(sl1(res_pos - box_labels[0, pos, 7], 1.0).sum() / 2)
    all_bins = box_labels[0, :, 6].long()
    res_ref = float(sl1(box_preds[torch.arange(4), 18 + all_bins] - box_labels[0, :, 7], 1.0).mean())
    for ref, res in ((False, res_fixed), (True, res_ref)):
        head = _head(REFERENCE_RES_LOSS=ref)
        head.forward_ret_dict = ret
        tb = {}
        loss_cls, tb = head.get_center_cls_loss(tb)
        loss_box, tb = head.get_center_box_loss(tb)
        assert float(loss_cls) == pytest.approx(expect_cls, rel=1e-5)
        assert tb['loss_box_xyzwhl'] == pytest.approx(xyzwhl, rel=1e-5)
        assert tb['loss_box_bin'] == pytest.approx(ce, rel=1e-5)
        assert tb['loss_box_res'] == pytest.approx(res, rel=1e-5)
        assert float(loss_box) == pytest.approx(xyzwhl + res + 0.2 * ce, rel=1e-5)


def test_head_sa_loss_is_mean_over_layers_with_logits():
    gen = torch.Generator().manual_seed(1)
    p1, p2 = torch.randn(1, 3, 3, generator=gen), torch.randn(1, 2, 3, generator=gen)
    l1, l2 = torch.tensor([[2, 0, 0]]), torch.tensor([[0, 0]])
    c1, c2 = torch.tensor([[0.5, 0.0, 0.0]]), torch.zeros(1, 2)
    head = _head()
    head.forward_ret_dict = {'sa_ins_preds': [None, p1, p2, None], 'sa_cls_labels': [None, l1, l2, None],
                             'sa_centerness': [None, c1, c2, None], 'center_cls_preds': torch.zeros(1, 3)}
    loss, tb = head.get_sa_ins_loss({})
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    t1 = torch.zeros(3, 3)
    t1[0, 1] = 0.5
    e1 = float(bce(p1[0], t1, reduction='none').mean(1).sum() / 1)   # P_1 = 1
    e2 = float(bce(p2[0], torch.zeros(2, 3), reduction='none').mean(1).sum() / 1)  # P_2 = 0 -> / max(0, 1)
    assert tb['loss_sa_layer1'] == pytest.approx(e1, rel=1e-5) and tb['loss_sa_layer2'] == pytest.approx(e2, rel=1e-5)
    assert float(loss) == pytest.approx((e1 + e2) / 2, rel=1e-5)
