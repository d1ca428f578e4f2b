"""IA-SSD detector: config, parameter count, forward/backward on every ops backend, robustness (empty GT, empty or
short frames, ragged batches), batch invariance, the encode/vote/aggregate split and a short overfit run."""
import copy
import math
import os

import numpy as np
import pytest
import torch
import yaml

from pdmssd import ops
from pdmssd.config import ConfigError, resolve_module
import pdmssd.models as M

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CFG_PATH = os.path.join(ROOT, 'cfgs', 'kitti_models', 'ia_ssd.yaml')
CLASSES = ['Car', 'Pedestrian', 'Cyclist']


def model_cfg(npoints=(256, 128, 64, 32), width=1.0, head_fc=None, **loss_over):
    """MODEL section of ia_ssd.yaml, optionally with fewer sampled points / narrower layers (tests only)."""
    with open(CFG_PATH) as f:
        cfg = yaml.safe_load(f)['MODEL']
    sa = cfg['BACKBONE_3D']['SA_CONFIG']
    if npoints is not None:
        sa['NPOINT_LIST'] = list(npoints) + [-1, -1]
    if width != 1.0:
        def w(x):
            return max(4, int(x * width))
        sa['MLPS'] = [[[w(c) for c in s] for s in m] if m and isinstance(m[0], list) else [w(c) for c in m]
                      for m in sa['MLPS']]
        sa['AGGREGATION_MLPS'] = [[w(c) for c in m] for m in sa['AGGREGATION_MLPS']]
        sa['CONFIDENCE_MLPS'] = [[w(c) for c in m] for m in sa['CONFIDENCE_MLPS']]
    if head_fc is not None:
        cfg['POINT_HEAD']['CLS_FC'] = list(head_fc)
        cfg['POINT_HEAD']['REG_FC'] = list(head_fc)
    cfg['POINT_HEAD']['LOSS_CONFIG'].update(loss_over)
    return resolve_module(cfg, 'DETECTORS', 'MODEL')


def build(cfg=None, num_point_features=4, seed=0):
    torch.manual_seed(seed)
    return M.build_detector(cfg if cfg is not None else model_cfg(), 3, num_point_features=num_point_features,
                            class_names=CLASSES)


def surface_points(box, n, gen):
    """n points on the side/top faces of a LiDAR box (x, y, z, dx, dy, dz, heading)."""
    x, y, z, dx, dy, dz, h = box
    u = torch.rand(n, 3, generator=gen) - 0.5
    face = torch.randint(0, 5, (n,), generator=gen)
    u[face == 0, 0] = 0.5
    u[face == 1, 0] = -0.5
    u[face == 2, 1] = 0.5
    u[face == 3, 1] = -0.5
    u[face == 4, 2] = 0.5
    loc = u * torch.tensor([dx, dy, dz]) * 0.98
    c, s = math.cos(h), math.sin(h)
    return torch.stack([loc[:, 0] * c - loc[:, 1] * s + x, loc[:, 0] * s + loc[:, 1] * c + y, loc[:, 2] + z], 1)


SCENES = [
    [[12.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.4, 1], [8.0, -4.0, -0.8, 0.8, 0.6, 1.73, -2.0, 2],
     [18.0, 6.0, -0.8, 1.76, 0.6, 1.73, 2.9, 3]],
    [[15.0, -3.0, -0.9, 4.2, 1.7, 1.5, -1.2, 1]],
    [[10.0, 5.0, -0.9, 3.6, 1.5, 1.6, 3.1, 1], [6.0, 0.0, -0.8, 0.7, 0.6, 1.8, 0.0, 2]],
]


def make_frame(boxes, n, seed, n_feat=1):
    """(n, 3 + n_feat) points: object surfaces plus a ground plane, and the (M, 8) GT boxes."""
    gen = torch.Generator().manual_seed(seed)
    parts = [surface_points(b[:7], n // 8, gen) for b in boxes]
    n_ground = n - sum(p.shape[0] for p in parts)
    ground = torch.rand(n_ground, 3, generator=gen) * torch.tensor([30.0, 24.0, 0.1])
    ground = ground + torch.tensor([2.0, -12.0, -1.75])
    xyz = torch.cat(parts + [ground])[torch.randperm(n, generator=gen)]
    feats = torch.rand(n, n_feat, generator=gen)
    return torch.cat([xyz, feats], 1), torch.tensor(boxes, dtype=torch.float32).reshape(-1, 8)


def make_batch(frames, n=1024, n_feat=1, counts=None):
    """Collate frames (indices into SCENES, or None for a frame without GT) like DATA's collate_batch."""
    pts, gts = [], []
    for i, f in enumerate(frames):
        boxes = SCENES[f] if f is not None else []
        seed = 100 + (f if f is not None else 9)
        p, g = make_frame(boxes, n if counts is None else counts[i], seed=seed, n_feat=n_feat)
        pts.append(torch.cat([torch.full((p.shape[0], 1), float(i)), p], 1))
        gts.append(g)
    m = max([g.shape[0] for g in gts] + [0])
    gt = torch.zeros(len(frames), m, 8)
    for i, g in enumerate(gts):
        gt[i, :g.shape[0]] = g
    return {'points': torch.cat(pts), 'gt_boxes': gt, 'batch_size': len(frames),
            'frame_id': np.array([f'{i:06d}' for i in range(len(frames))])}


def train_step(net, batch):
    net.train()
    net.zero_grad()
    ret, tb, disp = net(copy.copy(batch))
    ret['loss'].backward()
    return ret['loss'], tb


def grads_finite(net):
    return all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in net.parameters())


# ----------------------------------------------------------------------------------------------- config / size
def test_reference_config_parameter_count_and_state_dict():
    net = build(model_cfg(npoints=None))
    assert sum(p.numel() for p in net.parameters() if p.requires_grad) == 2_697_642
    assert len(net.state_dict()) == 221
    assert sum(p.numel() for p in net.backbone_3d.parameters()) == 2_293_897
    assert sum(p.numel() for p in net.point_head.parameters()) == 403_745
    assert net.backbone_3d.num_point_features == 512
    assert 'global_step' in net.state_dict()


def test_full_config_loads_through_load_config():
    from pdmssd.config import load_config
    cfg = load_config(CFG_PATH)
    assert cfg.MODEL.BACKBONE_3D.SA_CONFIG.NPOINT_LIST[:4] == [4096, 1024, 512, 256]
    assert cfg.MODEL.POINT_HEAD.LOSS_CONFIG.REFERENCE_RES_LOSS is True
    assert cfg.MODEL.POINT_HEAD.LOSS_CONFIG.CORNER_LOSS_ANCHOR == 'predicted'
    net = M.build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), num_point_features=4, class_names=cfg.CLASS_NAMES)
    assert sum(p.numel() for p in net.parameters()) == 2_697_642


def test_misspelled_and_inconsistent_keys_are_clear_errors():
    with open(CFG_PATH) as f:
        raw = yaml.safe_load(f)['MODEL']
    bad = copy.deepcopy(raw)
    bad['POINT_HEAD']['LOSS_CONFIG']['REFERENCE_RES_LOS'] = True
    with pytest.raises(ConfigError, match='REFERENCE_RES_LOSS'):
        resolve_module(bad, 'DETECTORS', 'MODEL')
    bad = copy.deepcopy(raw)
    bad['BACKBONE_3D']['SA_CONFIG']['RADIUS_LIST'] = bad['BACKBONE_3D']['SA_CONFIG']['RADIUS_LIST'][:5]
    with pytest.raises(ConfigError, match='RADIUS_LIST has 5 entries'):
        M.build_detector(resolve_module(bad, 'DETECTORS', 'MODEL'), 3, class_names=CLASSES)
    bad = copy.deepcopy(raw)
    bad['BACKBONE_3D']['SA_CONFIG']['AGGREGATION_MLPS'][3] = [256]
    with pytest.raises(ConfigError, match='gather-only'):
        M.build_detector(resolve_module(bad, 'DETECTORS', 'MODEL'), 3, class_names=CLASSES)
    bad = copy.deepcopy(raw)
    bad['BACKBONE_3D']['SA_CONFIG']['CONFIDENCE_MLPS'][1] = []
    with pytest.raises(ConfigError, match="'ctr_aware' sampling"):
        M.build_detector(resolve_module(bad, 'DETECTORS', 'MODEL'), 3, class_names=CLASSES)
    with pytest.raises(ValueError, match='MEAN_SIZE has 3 entries but there are 2'):
        M.build_detector(resolve_module(raw, 'DETECTORS', 'MODEL'), 2, class_names=['Car', 'Pedestrian'])


# ----------------------------------------------------------------------------------------------- forward/backward
@pytest.mark.parametrize('backend', ops.available_backends())
def test_forward_backward_every_backend(backend):
    with ops.use_backend(backend):
        net = build()
        batch = make_batch([0, 1])
        loss, tb = train_step(net, batch)
    assert torch.isfinite(loss) and float(loss.detach()) > 0
    for key in ('loss_vote', 'loss_sa', 'loss_cls', 'loss_box', 'loss_corner', 'loss_sa_layer1', 'loss_sa_layer2'):
        assert math.isfinite(tb[key]) and tb[key] > 0, (key, tb[key])
    assert tb['num_pos_center'] > 0 and tb['num_pos_vote'] > 0
    assert grads_finite(net)
    # every trainable tensor gets a gradient (vote layer through SA5's relative xyz and the vote loss)
    missing = [n for n, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing, missing


def test_backends_give_same_predictions():
    if len(ops.available_backends()) < 2:
        pytest.skip('compiled extension not built: only the torch backend exists')
    net = build().eval()
    batch = make_batch([0, 2], counts=[1024, 100])  # the short, padded frame must match too
    out = {}
    for backend in ops.available_backends():
        with ops.use_backend(backend), torch.no_grad():
            out[backend] = net(copy.copy(batch))[0]
    for a, b in zip(out['ext'], out['torch']):
        assert a['pred_boxes'].shape == b['pred_boxes'].shape
        assert torch.allclose(a['pred_boxes'], b['pred_boxes'], atol=1e-4)
        assert torch.allclose(a['pred_scores'], b['pred_scores'], atol=1e-5)


def test_eval_outputs_and_types():
    net = build().eval()
    with torch.no_grad():
        preds, recall = net(make_batch([0, 1]))
    assert len(preds) == 2
    for p in preds:
        assert p['pred_boxes'].shape[1] == 7 and p['pred_labels'].dtype == torch.long
        assert p['pred_scores'].shape[0] == p['pred_boxes'].shape[0] == p['pred_labels'].shape[0]
        if p['pred_labels'].numel():
            assert int(p['pred_labels'].min()) >= 1 and int(p['pred_labels'].max()) <= 3
            assert float(p['pred_scores'].min()) >= 0.1
    assert recall['gt'] == 4


# ----------------------------------------------------------------------------------------------- robustness
def test_empty_gt_batch_and_mixed_batch_are_valid_steps():
    net = build()
    for frames in ([None, None], [0, None]):
        loss, tb = train_step(net, make_batch(frames))
        assert torch.isfinite(loss), (frames, tb)
        assert all(math.isfinite(v) for v in tb.values())
        assert grads_finite(net)
    loss, tb = train_step(net, make_batch([None, None]))
    assert tb['loss_vote'] == 0 and tb['loss_box'] == 0 and tb['loss_corner'] == 0 and tb['num_pos_center'] == 0
    assert tb['loss_cls'] > 0 and tb['loss_sa'] > 0  # background is still learned
    batch = make_batch([None, None])
    batch['gt_boxes'] = torch.zeros(2, 0, 8)  # M = 0: no padded row at all
    loss, tb = train_step(net, batch)
    assert torch.isfinite(loss)


@pytest.mark.parametrize('backend', ops.available_backends())
def test_frame_without_points_and_short_frames(backend):
    """Frames with 0, 100 (fewer than SA0 samples) and 1 point next to a normal frame, in one batch."""
    with ops.use_backend(backend):
        _frame_without_points_and_short_frames()


def _frame_without_points_and_short_frames():
    net = build()
    batch = make_batch([0, 1, 2, 0], counts=[1024, 0, 100, 1])
    loss, tb = train_step(net, batch)
    assert torch.isfinite(loss) and grads_finite(net)
    net.eval()
    with torch.no_grad():
        preds, _ = net(copy.copy(batch))
    assert preds[1]['pred_boxes'].shape == (0, 7)
    # the whole batch empty
    batch = make_batch([0, 1], counts=[0, 0])
    loss, tb = train_step(net, batch)
    assert torch.isfinite(loss)
    net.eval()
    with torch.no_grad():
        preds, _ = net(copy.copy(batch))
    assert all(p['pred_boxes'].shape[0] == 0 for p in preds)


def test_nan_point_names_the_frame():
    net = build().eval()
    batch = make_batch([0, 1])
    batch['points'][1024 + 5, 2] = float('nan')
    with pytest.raises(ValueError, match="frame '000001'"):
        net(batch)


def test_xyz_only_input():
    cfg = model_cfg()
    net = build(cfg, num_point_features=3)
    assert net.backbone_3d.in_feature_channels == 0
    assert net.backbone_3d.SA_modules[0].mlps[0][0].in_channels == 3
    loss, tb = train_step(net, make_batch([0, 1], n_feat=0))
    assert torch.isfinite(loss)
    cfg.BACKBONE_3D.USED_FEATURE_CHANNELS = 0  # dataset gives intensity, model ignores it
    net = build(cfg, num_point_features=4)
    loss, _ = train_step(net, make_batch([0, 1], n_feat=1))
    assert torch.isfinite(loss)


def test_batch_invariance_eval():
    net = build()
    for _ in range(2):  # non-trivial BN running statistics
        train_step(net, make_batch([0, 1, 2]))
    net.eval()
    with torch.no_grad():
        single, _ = net(make_batch([1]))
        triple, _ = net(make_batch([0, 1, 2]))
    a, b = single[0], triple[1]
    assert a['pred_boxes'].shape == b['pred_boxes'].shape
    assert torch.allclose(a['pred_boxes'], b['pred_boxes'], atol=1e-5)
    assert torch.allclose(a['pred_scores'], b['pred_scores'], atol=1e-6)
    assert torch.equal(a['pred_labels'], b['pred_labels'])


def test_eval_is_deterministic():
    net = build().eval()
    batch = make_batch([0, 2])
    with torch.no_grad():
        p1, _ = net(copy.copy(batch))
        p2, _ = net(copy.copy(batch))
    for a, b in zip(p1, p2):
        assert torch.equal(a['pred_boxes'], b['pred_boxes'])


# ----------------------------------------------------------------------------------------------- split for PDM
def test_encode_vote_aggregate_split_and_extra_centres():
    net = build().eval()
    bb = net.backbone_3d
    with torch.no_grad():
        full = bb(make_batch([0, 1]))
        part = make_batch([0, 1])
        bb.encode(part)
        assert part['encoder_xyz'][-1].shape == (2, 32, 3)  # F4 = SA3 output
        assert part['encoder_features'][-1].shape == (2, 256, 32)
        bb.vote(part)
        bb.aggregate(part, part['vote_xyz'])
        assert torch.equal(full['centers_features'], part['centers_features'])
        # pseudo centres appended to the votes (as PDM-SSD does): the same SA5 groups around all of them
        extra = part['vote_xyz'] + torch.tensor([0.5, 0.0, 0.0])
        bb.aggregate(part, torch.cat([part['vote_xyz'], extra], 1))
        assert part['centers_features'].shape == (2 * 64, 512)
        assert part['centers'].shape == (128, 4)
        # equal up to float summation order: with 2 threads the conv GEMMs block differently for 64 vs 32 centres
        assert torch.allclose(part['centers_features'].view(2, 64, 512)[:, :32],
                              full['centers_features'].view(2, 32, 512), rtol=1e-4, atol=1e-5)
    assert torch.allclose(full['centers_origin'][:, 1:], full['vote_seeds'].reshape(-1, 3))
    off, lim = full['vote_offsets'], torch.tensor([3., 3., 2.])
    assert torch.allclose(full['vote_xyz'] - full['vote_seeds'], torch.maximum(torch.minimum(off, lim), -lim),
                          atol=1e-5)


def test_vote_clamp_blocks_gradient_and_loss_uses_raw_offsets():
    net = build()
    vote = net.backbone_3d.SA_modules[net.backbone_3d.vote_index]
    seeds = torch.zeros(1, 4, 3)
    feats = torch.randn(1, 256, 4)
    with torch.no_grad():
        vote.ctr_reg.bias.copy_(torch.tensor([10.0, 0.0, -10.0]))
    votes, raw = vote.train()(seeds, feats)
    assert float(votes[..., 0].detach().max()) == 3.0 and float(votes[..., 2].detach().min()) == -2.0
    votes.sum().backward()
    assert float(vote.ctr_reg.bias.grad[0]) == 0.0 and float(vote.ctr_reg.bias.grad[1]) != 0.0


def test_reference_residual_switch():
    batch = make_batch([0, 1])
    tbs = {}
    for ref in (False, True):
        net = build(model_cfg(REFERENCE_RES_LOSS=ref), seed=3)
        _, tbs[ref] = train_step(net, batch)
    # same weights (seed), same assignment: only the residual term changes
    assert tbs[False]['loss_box_xyzwhl'] == pytest.approx(tbs[True]['loss_box_xyzwhl'], rel=1e-5)
    assert tbs[False]['loss_box_res'] != pytest.approx(tbs[True]['loss_box_res'], rel=1e-3)


# ----------------------------------------------------------------------------------------------- overfit
@pytest.mark.slow
def test_overfit_single_scene():
    torch.manual_seed(0)
    cfg = model_cfg(width=0.25, head_fc=[64, 64])
    net = build(cfg, seed=0)
    batch = make_batch([0])
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    net.train()
    losses = []
    # 250 steps: at 150 the lr-3e-3 trajectory was still settling, and whether a box was already tight then
    # depended on float rounding (thread count, MLP layout); at 250 every GT box is, on both layouts
    for it in range(250):
        opt.zero_grad()
        ret, tb, _ = net(copy.copy(batch))
        ret['loss'].backward()
        opt.step()
        losses.append(float(ret["loss"].detach()))
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < first / 10, (first, last)
    # the memorised scene is detected in eval mode: every GT box has a prediction of its class with BEV IoU > 0.5
    net.eval()
    with torch.no_grad():
        preds, recall = net(copy.copy(batch))
    gt = batch['gt_boxes'][0]
    iou = ops.boxes_iou_bev(preds[0]['pred_boxes'], gt[:, :7])
    for j in range(gt.shape[0]):
        same = preds[0]['pred_labels'] == int(gt[j, 7])
        assert bool(same.any()) and float(iou[same, j].max()) > 0.5, (j, iou, preds[0]['pred_labels'])


def test_stage_table_and_no_positive_warning():
    import logging
    net = build(model_cfg(npoints=None))
    table = net.backbone_3d.describe()
    assert '| 3 | gather | entry 3 | sampled | ctr_aware | 256 |' in table
    assert '| 5 | SA | entry 3 | entry 5 |' in table
    cfg = model_cfg()
    cfg.POINT_HEAD.WARN_NO_POSITIVE_ITERS = 2
    net = build(cfg)
    batch = make_batch([None])
    batch['gt_boxes'] = torch.tensor([[[60.0, 30.0, -0.9, 3.9, 1.6, 1.56, 0.0, 1]]])  # a car with no point on it
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    log = logging.getLogger('pdmssd')
    log.addHandler(handler)
    try:
        for _ in range(2):
            _, tb = train_step(net, batch)
    finally:
        log.removeHandler(handler)
    assert tb['num_pos_center_cls1'] == 0
    assert any('class id 1 had GT boxes but 0 positive centres' in r.getMessage() for r in records)


def test_ctr_aware_sampling_follows_previous_layer_scores():
    """SA2 centres = SA1 points in descending sigmoid(max logit) order; SA3 = gather of SA2 by SA2's scores (IA-SSD's
    ctr-aware top-k sampling)."""
    net = build().eval()
    with torch.no_grad():
        bd = net.backbone_3d.encode(make_batch([0, 1]))
    xyz, feats, preds = bd['encoder_xyz'], bd['encoder_features'], bd['sa_ins_preds']
    assert preds[0] is None and preds[1].shape == (2, 128, 3) and preds[2].shape == (2, 64, 3)
    for k_src, k_out, n in ((1, 2, 64), (2, 3, 32)):
        score = torch.sigmoid(preds[k_src].max(dim=-1)[0])
        order = torch.sort(score, dim=1, descending=True, stable=True)[1][:, :n]
        expect = torch.gather(xyz[k_src + 1], 1, order[..., None].expand(-1, -1, 3))
        assert torch.equal(xyz[k_out + 1], expect)
    order = torch.sort(torch.sigmoid(preds[2].max(-1)[0]), dim=1, descending=True, stable=True)[1][:, :32]
    assert torch.equal(feats[4], torch.gather(feats[3], 2, order[:, None].expand(-1, 256, -1)))


def test_ragged_batch_is_batch_invariant():
    """A frame with fewer points (even fewer than SA0 samples) gives the same predictions alone and in a batch with
    larger frames (its cloud is padded there by cyclic repetition)."""
    net = build()
    train_step(net, make_batch([0, 1, 2]))
    net.eval()
    for n_short in (600, 100):
        with torch.no_grad():
            alone, _ = net(make_batch([2], counts=[n_short]))
            mixed, _ = net(make_batch([0, 2, 1], counts=[1024, n_short, 0]))
        a, b = alone[0], mixed[1]
        assert a['pred_boxes'].shape == b['pred_boxes'].shape, n_short
        assert torch.allclose(a['pred_boxes'], b['pred_boxes'], atol=1e-5)
        assert torch.allclose(a['pred_scores'], b['pred_scores'], atol=1e-6)
        assert mixed[2]['pred_boxes'].shape[0] == 0
        # stricter: every stage output of the frame is the same, not only the final boxes
        with torch.no_grad():
            one = net.backbone_3d(make_batch([2], counts=[n_short]))
            many = net.backbone_3d(make_batch([0, 2, 1], counts=[1024, n_short, 0]))
        for j in range(1, len(one['encoder_xyz'])):
            assert torch.allclose(one['encoder_xyz'][j][0], many['encoder_xyz'][j][1], atol=1e-6), (n_short, j)
