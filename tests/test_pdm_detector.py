"""PDM-SSD detector: joint mode (512 centres, training on CPU, pseudo centres), auxiliary mode (no neck code at
inference, same boxes as IA-SSD with the same weights), batch invariance, configs and their ablation keys."""
import copy
import math
import os

import pytest
import torch
import yaml

import pdmssd.models as M
from pdmssd.config import ConfigError, load_config, resolve_module
from pdmssd.models.heads.hybrid_head import sample_bev
from pdmssd.models.necks.point_dilation import BEVGrid

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CFG_DIR = os.path.join(ROOT, 'cfgs', 'kitti_models')
PC_RANGE = [0, -40, -3, 70.4, 40, 1]
CLASSES = ['Car', 'Pedestrian', 'Cyclist']
# Fewer sampled points than the paper's 4096/1024 keep the CPU tests fast; SA2/SA3 keep 512/256, so F4 has the
# paper's 256 points and joint mode has 256 + 256 = 512 centres.
FAST_NPOINTS = [1024, 512, 512, 256, -1, -1]
N_POINTS = 2048
SCENES = [
    [[12.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.4, 1], [8.0, -4.0, -0.8, 0.8, 0.6, 1.73, -2.0, 2],
     [18.0, 6.0, -0.8, 1.76, 0.6, 1.73, 2.9, 3]],
    [[15.0, -3.0, -0.9, 4.2, 1.7, 1.5, -1.2, 1], [25.0, 8.0, -0.9, 3.8, 1.6, 1.5, 0.3, 1]],
]


def _narrow(widths):
    """A quarter of every MLP width (nested per-scale lists or flat): the CPU forward/backward gets ~10x cheaper
    while every tensor keeps its rank and every point count stays the paper's."""
    if widths and isinstance(widths[0], list):
        return [_narrow(w) for w in widths]
    return [max(8, w // 4) for w in widths]


def _model_section(mode, **neck):
    """MODEL of ia_ssd.yaml turned into PDM-SSD, as pdm_ssd.yaml does (file-independent, for the fast tests).
    F4 has 256 points x 64 channels here (256 x 256 in the full model, built by the config tests below)."""
    with open(os.path.join(CFG_DIR, 'ia_ssd.yaml')) as f:
        cfg = yaml.safe_load(f)['MODEL']
    sa = cfg['BACKBONE_3D']['SA_CONFIG']
    sa['NPOINT_LIST'] = list(FAST_NPOINTS)
    for key in ('MLPS', 'AGGREGATION_MLPS', 'CONFIDENCE_MLPS'):
        sa[key] = [_narrow(w) for w in sa[key]]
    cfg['POINT_HEAD']['CLS_FC'] = cfg['POINT_HEAD']['REG_FC'] = [64, 64]
    cfg['NAME'] = 'PDMSSD'
    cfg['NECK'] = {'NAME': 'PDMNeck', 'MODE': mode, **neck}
    cfg['POINT_HEAD']['NAME'] = 'PDM_HybridHead'
    return resolve_module(cfg, 'DETECTORS', 'MODEL')


def _build(model_cfg, seed=0):
    torch.manual_seed(seed)
    return M.build_detector(model_cfg, 3, point_cloud_range=PC_RANGE, num_point_features=4, class_names=CLASSES)


def _frame(boxes, seed, n_points=N_POINTS):
    """n_points points: box surfaces plus ground, intensity column; returns (N, 4) and the (M, 8) boxes."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for x, y, z, dx, dy, dz, h, _ in boxes:
        u = torch.rand(n_points // 8, 3, generator=g) - 0.5
        u[:, 0] = torch.where(torch.rand(n_points // 8, generator=g) < 0.5, u[:, 0], torch.sign(u[:, 0]) * 0.5)
        loc = u * torch.tensor([dx, dy, dz])
        c, s = math.cos(h), math.sin(h)
        parts.append(torch.stack([loc[:, 0] * c - loc[:, 1] * s + x, loc[:, 0] * s + loc[:, 1] * c + y,
                                  loc[:, 2] + z], 1))
    n = n_points - sum(p.shape[0] for p in parts)
    parts.append(torch.rand(n, 3, generator=g) * torch.tensor([40.0, 30.0, 0.1]) + torch.tensor([1.0, -15.0, -1.75]))
    xyz = torch.cat(parts)[torch.randperm(n_points, generator=g)]
    return torch.cat([xyz, torch.rand(n_points, 1, generator=g)], 1), torch.tensor(boxes).float()


def _batch(frames, n_points=N_POINTS):
    pts, gts = [], []
    m = max(len(f) for f in frames)
    for b, boxes in enumerate(frames):
        p, gt = _frame(boxes, seed=b + 10 * len(boxes), n_points=n_points)
        pts.append(torch.cat([torch.full((p.shape[0], 1), float(b)), p], 1))
        gts.append(torch.cat([gt, torch.zeros(m - gt.shape[0], 8)]))
    return {'points': torch.cat(pts), 'batch_size': len(frames), 'gt_boxes': torch.stack(gts),
            'frame_id': [f'{b:06d}' for b in range(len(frames))]}


@pytest.fixture
def joint_model():
    """A fresh, untrained joint model per test: no test sees weights or BN statistics another test trained."""
    return _build(_model_section('joint'))


def test_joint_trains_with_512_centres(joint_model):
    model = joint_model.train()
    bd = _batch(SCENES)
    ret, tb, _ = model(bd)
    assert bd['centers_xyz'].shape == (2, 512, 3) and bd['pdm_pseudo_centers'].shape == (2, 256, 3)
    assert bd['f4_xyz'].shape == (2, 256, 3) and bd['f4_features'].shape == (2, 64, 256)
    assert bd['pdm_bev_features'].shape == (2, 32, 200, 176)
    assert model.point_head.forward_ret_dict['center_cls_preds'].shape == (2 * 512, 3)
    for key in ('loss_vote', 'loss_sa', 'loss_cls', 'loss_box', 'loss_corner', 'loss_heatmap'):
        assert math.isfinite(tb[key]), key
    assert tb['heatmap_num_peaks'] >= 1
    model.zero_grad()
    ret['loss'].backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    ff = model.neck.feature_filling
    for name, p in [('SH branch', ff.sh_branch[0].weight), ('scale branch', ff.scale_branch[0].weight),
                    ('heatmap conv', model.neck.heatmap_branch.out.weight),
                    ('channel attention', model.point_head.attention.fc[0].weight),
                    ('cls branch', model.point_head.cls_center_layers[0].weight)]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    sa2 = [p for p in model.backbone_3d.SA_modules[2].parameters() if p.grad is not None]
    assert sa2 and any(p.grad.abs().sum() > 0 for p in sa2)


def test_heatmap_gradient_reaches_the_backbone(joint_model):
    """loss_heatmap alone back-propagates through the filled BEV map into the SA layers that produce F4."""
    model = joint_model.train()
    bd = _batch(SCENES)
    bb = model.backbone_3d
    bb.encode(bd)
    bd['f4_xyz'], bd['f4_features'] = bd['encoder_xyz'][model.f4_entry], bd['encoder_features'][model.f4_entry]
    model.neck(bd)
    loss, _ = model.neck.get_loss(bd)
    model.zero_grad()
    loss.backward()
    sa2 = [p for n, p in bb.named_parameters() if n.startswith('SA_modules.2.') and p.grad is not None]
    assert sa2 and any(p.grad.abs().sum() > 0 for p in sa2)


def test_joint_eval_pseudo_centres(joint_model):
    model = joint_model.eval()
    bd = _batch(SCENES)
    with torch.no_grad():
        preds, _ = model(bd)
    assert len(preds) == 2 and bd['centers_xyz'].shape == (2, 512, 3)
    pseudo = bd['pdm_pseudo_centers']
    grid = model.neck.grid
    ix, iy, inside = grid.cell_of(pseudo[..., :2])
    assert inside.all()
    # at cell centres of covered cells, with z = the cell's mean centre z, and the first 256 centres are the votes
    centre = grid.cell_centers(iy * grid.W + ix)
    torch.testing.assert_close(centre, pseudo[..., :2])
    b = torch.arange(2)[:, None].expand_as(ix)
    assert bd['pdm_bev_mask'][b, iy, ix].all()
    torch.testing.assert_close(bd['pdm_bev_z'][b, iy, ix], pseudo[..., 2])
    torch.testing.assert_close(bd['centers_xyz'][:, :256], bd['vote_xyz'])
    # the chosen cells are the 256 best covered cells of the class-max heatmap
    s = torch.sigmoid(bd['pdm_heatmap']).amax(1)
    chosen = s[b, iy, ix]
    rest = s.masked_fill(~bd['pdm_bev_mask'], -1).reshape(2, -1).sort(1, descending=True).values[:, 255]
    assert torch.all(chosen.min(1).values >= rest)
    for p in preds:
        assert p['pred_boxes'].shape[1] == 7 and p['pred_scores'].shape == p['pred_labels'].shape
        assert torch.all((p['pred_labels'] >= 1) & (p['pred_labels'] <= 3))


def test_pseudo_centres_with_few_covered_cells(joint_model):
    """Fewer covered cells than K: the best covered cells repeat; a frame with none repeats its votes."""
    head, grid = joint_model.point_head, joint_model.neck.grid
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(2, grid.H, grid.W, dtype=torch.bool)
    cells = torch.randperm(grid.num_cells, generator=g)[:10]
    mask.view(2, -1)[0, cells] = True
    bd = {'vote_xyz': torch.rand(2, 256, 3, generator=g) * 10, 'pdm_bev_mask': mask,
          'pdm_heatmap': torch.randn(2, 3, grid.H, grid.W, generator=g),
          'pdm_bev_z': torch.rand(2, grid.H, grid.W, generator=g)}
    centers = head.build_centers(bd)
    assert centers.shape == (2, 512, 3) and bd['pdm_pseudo_unique'].sum(1).tolist() == [10, 0]
    ix, iy, inside = grid.cell_of(bd['pdm_pseudo_centers'][0, :, :2])
    picked = iy * grid.W + ix
    assert inside.all() and set(picked.tolist()) == set(cells.tolist())
    order = torch.sigmoid(bd['pdm_heatmap'][0]).amax(0).reshape(-1)[cells].argsort(descending=True)
    assert picked[:10].tolist() == cells[order].tolist() and picked[10:20].tolist() == picked[:10].tolist()
    torch.testing.assert_close(bd['pdm_pseudo_centers'][1], bd['vote_xyz'][1])


@pytest.mark.slow
def test_joint_short_overfit_lowers_heatmap_loss():
    """A few Adam steps on one batch: the heatmap branch learns (its focal loss falls several-fold). At this
    learning rate the first steps spike (by 2-10x, step 3 or 4) and where a spike lands depends on float rounding
    (layout, thread count), so the check is on the best of the last four of 12 steps, not on one step."""
    model = _build(_model_section('joint'), seed=3).train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    hist = []
    for _ in range(12):
        ret, tb, _ = model(_batch(SCENES))
        opt.zero_grad()
        ret['loss'].backward()
        opt.step()
        hist.append(tb['loss_heatmap'])
    assert all(math.isfinite(h) for h in hist)
    assert min(hist[-4:]) < 0.3 * hist[0], hist


def _kitti_000008():
    """Real KITTI frame 000008 (tests/data): points in the range (N, 4) and the LiDAR GT boxes of Car/Ped/Cyc."""
    import numpy as np
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_label import read_label
    from pdmssd.utils.box_utils import boxes3d_kitti_camera_to_lidar
    root = os.path.join(ROOT, 'tests', 'data', 'kitti', 'training')
    pts = np.fromfile(os.path.join(root, 'velodyne', '000008.bin'), dtype=np.float32).reshape(-1, 4)
    keep = (pts[:, 0] >= 0) & (pts[:, 0] <= 70.4) & (np.abs(pts[:, 1]) <= 40)
    annos = read_label(os.path.join(root, 'label_2', '000008.txt'))
    calib = Calibration.from_file(os.path.join(root, 'calib', '000008.txt'))
    cls = np.array([CLASSES.index(n) + 1 if n in CLASSES else 0 for n in annos['name']])
    cam = np.concatenate([annos['location'], annos['dimensions'], annos['rotation_y'][:, None]], 1)[cls > 0]
    boxes = boxes3d_kitti_camera_to_lidar(cam, calib)
    return torch.from_numpy(pts[keep]), torch.from_numpy(np.concatenate([boxes, cls[cls > 0, None]], 1)).float()


def test_real_kitti_frame_joint_training_step(joint_model):
    """Frame 000008: one GT peak per car on the Car channel, and a finite joint-mode training step."""
    pts, gt = _kitti_000008()
    assert gt.shape == (6, 8) and torch.all(gt[:, 7] == 1)
    from pdmssd.models.necks.heatmap_branch import draw_heatmap_targets
    hm = draw_heatmap_targets(gt[None], 3, (200, 176), PC_RANGE, (0.4, 0.4))
    assert (hm[0, 0] == 1).sum() == 6 and (hm[0, 1:] > 0).sum() == 0
    g = torch.Generator().manual_seed(0)
    pts = pts[torch.randperm(pts.shape[0], generator=g)[:N_POINTS]]
    bd = {'points': torch.cat([torch.zeros(N_POINTS, 1), pts], 1), 'batch_size': 1, 'gt_boxes': gt[None],
          'frame_id': ['000008']}
    model = joint_model.train()
    ret, tb, _ = model(bd)
    model.zero_grad()
    ret['loss'].backward()
    assert math.isfinite(tb['loss_heatmap']) and torch.isfinite(ret['loss'])
    assert bd['centers_xyz'].shape == (1, 512, 3) and bd['pdm_bev_mask'].sum() >= bd['pdm_occupancy'].sum()


def test_bilinear_bev_sampling_at_cell_centres():
    grid = BEVGrid(PC_RANGE, [0.4, 0.4])
    bev = torch.randn(1, 2, 200, 176)
    cells = torch.tensor([[0, 175, 200 * 176 - 1, 37 * 176 + 90]])
    xy = grid.cell_centers(cells)
    torch.testing.assert_close(sample_bev(bev, xy, grid)[0], bev.reshape(2, -1)[:, cells[0]].t(), rtol=1e-4, atol=1e-4)
    mid = (grid.cell_centers(torch.tensor([[10]])) + grid.cell_centers(torch.tensor([[11]]))) / 2
    torch.testing.assert_close(sample_bev(bev, mid, grid)[0, 0], bev[0, :, 0, 10:12].mean(1))
    assert sample_bev(bev, torch.tensor([[[-5.0, 0.0]]]), grid).abs().sum() == 0


def test_joint_batch_invariance_eval(joint_model):
    """Frame 0 alone and in a batch of 2, with two threads (the parallel code paths of torch)."""
    model = joint_model.eval()
    both, one = _batch(SCENES), _batch(SCENES[:1])
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.no_grad():
            p2, _ = model(both)
            p1, _ = model(one)
    finally:
        torch.set_num_threads(threads)
    # the BEV map and heatmap are exact segment sums: the near-flat initial heatmap picks the same pseudo centres
    torch.testing.assert_close(both['pdm_heatmap'][:1], one['pdm_heatmap'], rtol=1e-6, atol=1e-6)
    assert torch.equal(both['pdm_pseudo_unique'][:1], one['pdm_pseudo_unique'])
    torch.testing.assert_close(both['centers_xyz'][:1], one['centers_xyz'], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(both['batch_cls_preds'][:512], one['batch_cls_preds'], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(p2[0]['pred_boxes'], p1[0]['pred_boxes'], rtol=1e-4, atol=1e-4)


def _neck_call_counter(model):
    calls = []
    handles = [m.register_forward_hook(lambda mod, i, o, n=name: calls.append(n))
               for name, m in model.neck.named_modules()]
    return calls, handles


def test_auxiliary_inference_runs_no_neck_code():
    model = _build(_model_section('auxiliary'))
    calls, handles = _neck_call_counter(model)
    assert len(handles) == len(list(model.neck.modules())) > 5
    model.train()
    model(_batch(SCENES))
    assert set(calls) == {name for name, _ in model.neck.named_modules()}    # training: every neck module runs
    calls.clear()
    model.eval()
    bd = _batch(SCENES)
    with torch.no_grad():
        model(bd)
    assert calls == []
    assert not any(k.startswith('pdm_bev') or k == 'pdm_heatmap' for k in bd)
    assert bd['centers_xyz'].shape == (2, 256, 3)
    for h in handles:
        h.remove()


def test_auxiliary_equals_ia_ssd_with_the_same_weights():
    pdm_cfg = _model_section('auxiliary')
    ia_cfg = copy.deepcopy(pdm_cfg)
    ia_cfg['NAME'] = 'IASSD'
    del ia_cfg['NECK']
    ia_cfg['POINT_HEAD']['NAME'] = 'IASSD_Head'
    for k in ('NUM_PSEUDO_CENTERS', 'PEAK_MAXPOOL', 'ATTENTION_REDUCTION'):
        del ia_cfg['POINT_HEAD'][k]
    pdm = _build(pdm_cfg, seed=1)
    # one training step so the weights and BN statistics are not the initial ones
    opt = torch.optim.SGD(pdm.parameters(), lr=1e-3)
    ret, _, _ = pdm.train()(_batch(SCENES))
    ret['loss'].backward()
    opt.step()
    ia = _build(resolve_module(ia_cfg, 'DETECTORS', 'MODEL'), seed=2)
    ia.load_state_dict(pdm.ia_ssd_state_dict(), strict=True)
    pdm.eval()
    ia.eval()
    with torch.no_grad():
        p_pdm, _ = pdm(_batch(SCENES))
        p_ia, _ = ia(_batch(SCENES))
    assert sum(len(p['pred_boxes']) for p in p_ia) > 0
    for a, b in zip(p_pdm, p_ia):
        for k in ('pred_boxes', 'pred_scores', 'pred_labels'):
            assert torch.equal(a[k], b[k]), k


def test_joint_needs_the_hybrid_head():
    cfg = _model_section('joint')
    cfg['POINT_HEAD']['NAME'] = 'IASSD_Head'
    for k in ('NUM_PSEUDO_CENTERS', 'PEAK_MAXPOOL', 'ATTENTION_REDUCTION'):
        del cfg['POINT_HEAD'][k]
    with pytest.raises(ConfigError, match='PDM_HybridHead'):
        _build(cfg)
    with pytest.raises(ConfigError, match='NUM_PSEUDO_CENTERS'):
        bad = _model_section('joint')
        bad['POINT_HEAD']['NUM_PSEUDO_CENTERS'] = 200 * 176 + 1
        _build(bad)


# ----------------------------------------------------------------------------------------------- config files
def _count(m):
    return sum(p.numel() for p in m.parameters())


@pytest.mark.slow
@pytest.mark.parametrize('name,mode', [('pdm_ssd.yaml', 'joint'), ('pdm_ssd_aux.yaml', 'auxiliary')])
def test_config_files_build(name, mode):
    cfg = load_config(os.path.join(CFG_DIR, name))
    ia = load_config(os.path.join(CFG_DIR, 'ia_ssd.yaml'))
    assert cfg.MODEL.NECK.MODE == mode and cfg.MODEL.NAME == 'PDMSSD'
    assert cfg.MODEL.BACKBONE_3D == ia.MODEL.BACKBONE_3D and cfg.DATA_CONFIG.POINT_CLOUD_RANGE == PC_RANGE
    groups = cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST[0]
    assert groups.NAME == 'gt_sampling' and groups.SAMPLE_GROUPS == ['Car:15', 'Pedestrian:15', 'Cyclist:15']
    model = M.build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), point_cloud_range=cfg.DATA_CONFIG.POINT_CLOUD_RANGE,
                             num_point_features=4, class_names=cfg.CLASS_NAMES)
    assert (model.neck.grid.W, model.neck.grid.H) == (176, 200) and model.pdm_mode == mode
    ia_model = M.build_detector(ia.MODEL, 3, point_cloud_range=PC_RANGE, num_point_features=4, class_names=CLASSES)
    if mode == 'auxiliary':
        assert _count(model) - _count(model.neck) == _count(ia_model)
        ia_model.load_state_dict(model.ia_ssd_state_dict(), strict=True)   # same names and shapes as IA-SSD
    else:
        assert _count(model) > _count(ia_model) + _count(model.neck)


@pytest.mark.slow
def test_full_size_auxiliary_checkpoint_gives_ia_ssd_boxes():
    """pdm_ssd_aux.yaml weights -> IA-SSD built from ia_ssd.yaml: identical boxes on a 16384-point frame."""
    cfg = load_config(os.path.join(CFG_DIR, 'pdm_ssd_aux.yaml'))
    ia_cfg = load_config(os.path.join(CFG_DIR, 'ia_ssd.yaml'))
    pdm = M.build_detector(cfg.MODEL, 3, point_cloud_range=PC_RANGE, num_point_features=4, class_names=CLASSES)
    g = torch.Generator().manual_seed(4)
    with torch.no_grad():          # non-default BN statistics, so that a wrong mapping could not go unnoticed
        for mod in pdm.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.running_mean.copy_(torch.randn(mod.running_mean.shape, generator=g) * 0.1)
                mod.running_var.copy_(torch.rand(mod.running_var.shape, generator=g) + 0.5)
    ia = M.build_detector(ia_cfg.MODEL, 3, point_cloud_range=PC_RANGE, num_point_features=4, class_names=CLASSES)
    ia.load_state_dict(pdm.ia_ssd_state_dict(), strict=True)
    bd_a, bd_b = _batch(SCENES[:1], n_points=16384), _batch(SCENES[:1], n_points=16384)
    with torch.no_grad():
        pa, _ = pdm.eval()(bd_a)
        pb, _ = ia.eval()(bd_b)
    assert len(pb[0]['pred_boxes']) > 0
    for k in ('pred_boxes', 'pred_scores', 'pred_labels'):
        assert torch.equal(pa[0][k], pb[0][k]), k


@pytest.mark.parametrize('sets,check', [
    (['MODEL.NECK.SH_DEGREE', '2'], lambda m: m.neck.feature_filling.num_sh == 9),
    (['MODEL.NECK.SH_DEGREE', '4'], lambda m: m.neck.feature_filling.num_sh == 25),
    (['MODEL.NECK.FUSION', 'straight'], lambda m: m.neck.num_bev_features == 256
     and m.point_head.cls_center_layers[0].in_features == 512 + 256),
    (['MODEL.NECK.STRUCTURE_SIZE', '3'], lambda m: m.neck.offsets.shape == (9, 2)),
    (['MODEL.NECK.SCALE_TYPE', 'anisotropic'], lambda m: m.neck.feature_filling.scale_branch[-1].out_features == 3),
])
def test_ablation_keys_by_set(sets, check):
    cfg = load_config(os.path.join(CFG_DIR, 'pdm_ssd.yaml'), sets)
    model = M.build_detector(cfg.MODEL, 3, point_cloud_range=PC_RANGE, num_point_features=4, class_names=CLASSES)
    assert check(model)


def test_num_pseudo_centers_sets_the_centre_count():
    """NUM_PSEUDO_CENTERS 128: 256 votes + 128 pseudo centres reach the aggregation and the head."""
    cfg = _model_section('joint')
    cfg['POINT_HEAD']['NUM_PSEUDO_CENTERS'] = 128
    model = _build(cfg).eval()
    bd = _batch(SCENES)
    with torch.no_grad():
        model(bd)
    assert bd['pdm_pseudo_centers'].shape == (2, 128, 3) and bd['centers_xyz'].shape == (2, 384, 3)
    assert model.point_head.forward_ret_dict['center_cls_preds'].shape == (2 * 384, 3)


def test_loss_region_all_keeps_targets_outside_the_mask():
    """LOSS_REGION 'occupied' zeroes targets off the dilated mask; 'all' keeps them, and the loss sees every cell."""
    losses, targets = {}, {}
    for region in ('occupied', 'all'):
        model = _build(_model_section('joint', HEATMAP={'LOSS_REGION': region})).train()
        bd = _batch(SCENES)
        model(bd)
        targets[region] = model.neck.heatmap_targets(bd)
        losses[region] = model.neck.get_loss(bd)[0].item()
        mask = bd['pdm_bev_mask'][:, None]
    assert targets['occupied'][~mask.expand_as(targets['occupied'])].abs().sum() == 0
    assert targets['all'][~mask.expand_as(targets['all'])].sum() > 0
    assert torch.equal(targets['all'] * mask, targets['occupied'])
    assert losses['all'] != losses['occupied']


def test_peak_maxpool_keeps_only_local_maxima():
    """PEAK_MAXPOOL: the pseudo centres are 3x3 local maxima of the class-max heatmap; without it, the neighbours
    of one strong blob take the top places."""
    picks = {}
    for maxpool in (False, True):
        cfg = _model_section('joint')
        cfg['POINT_HEAD'].update(NUM_PSEUDO_CENTERS=4, PEAK_MAXPOOL=maxpool)
        model = _build(cfg)
        grid = model.neck.grid
        heat = torch.full((1, 3, grid.H, grid.W), -5.0)
        heat[0, 0, 50:53, 60:63] = torch.tensor([[1.0, 2.0, 1.0], [2.0, 3.0, 2.0], [1.0, 2.0, 1.0]])   # one blob
        heat[0, 1, 120, 30] = 0.5                                                                     # lone peaks
        heat[0, 2, 10, 100] = 0.0
        heat[0, 0, 180, 150] = -0.5
        bd = {'vote_xyz': torch.zeros(1, 256, 3), 'pdm_heatmap': heat, 'pdm_bev_z': torch.zeros(1, grid.H, grid.W),
              'pdm_bev_mask': torch.ones(1, grid.H, grid.W, dtype=torch.bool)}
        model.point_head.build_centers(bd)
        ix, iy, _ = grid.cell_of(bd['pdm_pseudo_centers'][0, :, :2])
        picks[maxpool] = sorted(zip(iy.tolist(), ix.tolist()))
    assert picks[True] == sorted([(51, 61), (120, 30), (10, 100), (180, 150)])
    assert (51, 61) in picks[False] and sum(50 <= y <= 52 and 60 <= x <= 62 for y, x in picks[False]) == 4


def test_bad_set_is_a_clear_error():
    with pytest.raises(ConfigError, match='SH_DEGREE'):
        load_config(os.path.join(CFG_DIR, 'pdm_ssd.yaml'), ['MODEL.NECK.SH_DEGREE', '7'])
    with pytest.raises(ConfigError, match='MODE'):
        load_config(os.path.join(CFG_DIR, 'pdm_ssd.yaml'), ['MODEL.NECK.MODE', 'jiont'])
