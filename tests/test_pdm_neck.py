"""PDMNeck: projection, sparse dilation vs scipy, feature filling vs a dense loop, gradients, errors."""
import math

import numpy as np
import pytest
import scipy.ndimage
import scipy.stats
import scipy.special as sp
import torch

from pdmssd.config import ConfigError
from pdmssd.models.necks import PDMNeck
from pdmssd.models.necks.feature_filling import gaussian_coefficients
from pdmssd.models.necks.point_dilation import BEVGrid, project_points

KITTI_RANGE = [0, -40, -3, 70.4, 40, 1]
SMALL_RANGE = [0, -1.6, -3, 4.0, 1.6, 1]          # 10 x 8 cells of 0.4 m


def _points(B, N, pc_range, seed, C=16, outside=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(pc_range[:3]), torch.tensor(pc_range[3:])
    xyz = lo + torch.rand(B, N, 3, generator=g) * (hi - lo)
    if outside:
        xyz[:, :outside, 0] = hi[0] + 1.0 + torch.rand(B, outside, generator=g)   # beyond x_max: not projected
    feats = torch.randn(B, C, N, generator=g)
    return xyz, feats


def _neck(pc_range=SMALL_RANGE, C=16, **cfg):
    torch.manual_seed(0)
    return PDMNeck(cfg, C, 3, pc_range).eval()


def test_kitti_grid_shape():
    grid = BEVGrid(KITTI_RANGE, [0.4, 0.4])
    assert (grid.W, grid.H) == (176, 200)
    ix, iy, inside = grid.cell_of(torch.tensor([[0.0, -40.0], [70.4, 40.0], [70.41, 0.0], [0.39, -39.61]]))
    assert inside.tolist() == [True, True, False, True]
    assert ix[:2].tolist() == [0, 175] and iy[:2].tolist() == [0, 199] and (ix[3], iy[3]) == (0, 0)


def test_projection_sums_features_and_means_z():
    grid = BEVGrid(SMALL_RANGE, [0.4, 0.4])
    xyz = torch.tensor([[[0.1, -1.5, 0.0], [0.3, -1.3, 2.0], [1.0, 0.0, -1.0], [9.0, 0.0, 0.0]]])
    feats = torch.tensor([[[1.0, 2.0], [10.0, 20.0], [5.0, 5.0], [7.0, 7.0]]])
    cells = project_points(grid, xyz, feats)
    assert cells['cell_index'].tolist() == [0, 4 * 10 + 2]
    assert torch.equal(cells['cell_features'], torch.tensor([[11.0, 22.0], [5.0, 5.0]]))
    assert cells['cell_z'].tolist() == [1.0, -1.0]
    assert cells['point_cell'].tolist() == [[0, 0, 1, -1]]


@pytest.mark.parametrize('size', [1, 3, 5, 7])
def test_dilated_mask_equals_binary_dilation(size):
    neck = _neck(STRUCTURE_SIZE=size)
    xyz, feats = _points(2, 12, SMALL_RANGE, seed=size, outside=2)
    xyz[0, 2, :2] = torch.tensor([4.0, 1.6])        # on the max boundary: last cell
    out = neck({'f4_xyz': xyz, 'f4_features': feats})
    occ = out['pdm_occupancy'].numpy()
    assert occ[0, -1, -1]
    for b in range(2):
        expect = scipy.ndimage.binary_dilation(occ[b], structure=np.ones((size, size), bool))
        np.testing.assert_array_equal(out['pdm_bev_mask'][b].numpy(), expect)
    # the BEV map is zero outside the mask
    assert torch.all(out['pdm_bev_features'].abs().sum(1)[~out['pdm_bev_mask']] == 0)


def test_dilated_mask_kitti_grid():
    neck = _neck(KITTI_RANGE, C=8)
    xyz, feats = _points(1, 256, KITTI_RANGE, seed=3, C=8, outside=5)
    out = neck({'f4_xyz': xyz, 'f4_features': feats})
    expect = scipy.ndimage.binary_dilation(out['pdm_occupancy'][0].numpy(), structure=np.ones((5, 5), bool))
    np.testing.assert_array_equal(out['pdm_bev_mask'][0].numpy(), expect)
    assert out['pdm_bev_features'].shape == (1, 4, 200, 176) and out['pdm_heatmap'].shape == (1, 3, 200, 176)


def _real_sh_scipy(degree, d):
    """Independent real SH (3DGS convention) from scipy's complex harmonics."""
    theta, phi = math.acos(max(-1.0, min(1.0, d[2]))), math.atan2(d[1], d[0])
    vals = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            y = complex(sp.sph_harm_y(l, abs(m), theta, phi))
            vals.append(math.sqrt(2) * y.imag if m < 0 else (y.real if m == 0 else math.sqrt(2) * y.real))
    return np.array(vals)


def _dense_reference(neck, xyz, feats):
    """Slow loop: per point -> cell sums; per centre, per offset -> alpha, beta, fused feature added to the cell."""
    grid, ff = neck.grid, neck.feature_filling
    B, C, N = feats.shape
    k = neck.model_cfg.STRUCTURE_SIZE
    degree = neck.model_cfg.SH_DEGREE
    sums = {}
    for b in range(B):
        for n in range(N):
            x, y = xyz[b, n, 0].item(), xyz[b, n, 1].item()
            if not (grid.pc_range[0] <= x <= grid.pc_range[3] and grid.pc_range[1] <= y <= grid.pc_range[4]):
                continue
            ix = min(int(math.floor((x - grid.pc_range[0]) / grid.cell_size[0])), grid.W - 1)
            iy = min(int(math.floor((y - grid.pc_range[1]) / grid.cell_size[1])), grid.H - 1)
            sums[(b, iy, ix)] = sums.get((b, iy, ix), 0) + feats[b, :, n].double().numpy()
    c_out = C // 2 if neck.model_cfg.FUSION == 'split' else C
    bev = np.zeros((B, c_out, grid.H, grid.W))
    with torch.no_grad():
        for (b, iy, ix), f in sums.items():
            ft = torch.tensor(f, dtype=torch.float32)[None]
            coef = ff.sh_branch(ft)[0].double().numpy()
            raw = ff.scale_branch(ft)[0].double()
            var = (torch.nn.functional.softplus(raw[:2]) + ff.scale_eps).numpy()
            if ff.scale_type == 'isotropic':
                cov = np.eye(2) * var[0]
            else:
                c, s = math.cos(raw[2].item()), math.sin(raw[2].item())
                rot = np.array([[c, -s], [s, c]])
                cov = rot @ np.diag(var) @ rot.T
            for dy in range(-(k // 2), k // 2 + 1):
                for dx in range(-(k // 2), k // 2 + 1):
                    tx, ty = ix + dx, iy + dy
                    if not (0 <= tx < grid.W and 0 <= ty < grid.H):
                        continue
                    mx, my = dx * grid.cell_size[0], dy * grid.cell_size[1]
                    norm = math.hypot(mx, my)
                    d = (0.0, 0.0, 1.0) if norm == 0 else (mx / norm, my / norm, 0.0)
                    alpha = float(coef @ _real_sh_scipy(degree, d))
                    beta = scipy.stats.multivariate_normal(mean=[0, 0], cov=cov).pdf([dx, dy])
                    if neck.model_cfg.FUSION == 'split':
                        val = alpha * f[:C // 2] + beta * f[C // 2:]
                    else:
                        val = (alpha + beta) * f
                    bev[b, :, ty, tx] += val
    return bev


@pytest.mark.parametrize('fusion,degree,size,scale', [('split', 3, 5, 'isotropic'), ('straight', 3, 5, 'isotropic'),
                                                      ('split', 2, 3, 'isotropic'), ('straight', 4, 7, 'isotropic'),
                                                      ('split', 3, 5, 'anisotropic')])
def test_fill_and_scatter_equal_dense_loop(fusion, degree, size, scale):
    neck = _neck(FUSION=fusion, SH_DEGREE=degree, STRUCTURE_SIZE=size, SH_FC=[8], SCALE_FC=[8], SCALE_TYPE=scale)
    xyz, feats = _points(2, 10, SMALL_RANGE, seed=7, outside=1)
    xyz[1, 3, :2] = xyz[1, 4, :2]                     # two points in one cell: their features are summed
    out = neck({'f4_xyz': xyz, 'f4_features': feats})
    ref = _dense_reference(neck, xyz, feats)
    assert out['pdm_bev_features'].shape == ref.shape
    np.testing.assert_allclose(out['pdm_bev_features'].detach().double().numpy(), ref, rtol=1e-4, atol=1e-5)


def test_gaussian_coefficients():
    offs = torch.tensor([[0, 0], [1, 0], [2, -1]])
    s2 = torch.tensor([1.0, 0.25])
    g = gaussian_coefficients(offs, s2)
    for i, v in enumerate(s2.tolist()):
        for j, (dx, dy) in enumerate(offs.tolist()):
            assert g[i, j].item() == pytest.approx(math.exp(-(dx * dx + dy * dy) / (2 * v)) / (2 * math.pi * v))
    # anisotropic: equal variances reduce to the isotropic case whatever the rotation; otherwise scipy's pdf
    iso = gaussian_coefficients(offs, s2)
    aniso = gaussian_coefficients(offs, torch.stack([s2, s2], 1), torch.tensor([0.3, -2.0]))
    torch.testing.assert_close(aniso, iso)
    var, th = torch.tensor([[2.0, 0.5]]), torch.tensor([0.7])
    rot = np.array([[math.cos(0.7), -math.sin(0.7)], [math.sin(0.7), math.cos(0.7)]])
    ref = scipy.stats.multivariate_normal(mean=[0, 0], cov=rot @ np.diag([2.0, 0.5]) @ rot.T).pdf(offs.numpy())
    np.testing.assert_allclose(gaussian_coefficients(offs, var, th)[0].numpy(), ref, rtol=1e-5)
    # a density: integrates to ~1 over a wide grid when sigma is a few cells
    d = torch.arange(-20, 21)
    grid = torch.stack(torch.meshgrid(d, d, indexing='ij'), -1).reshape(-1, 2)
    assert gaussian_coefficients(grid, torch.tensor([4.0])).sum().item() == pytest.approx(1.0, abs=1e-4)


def test_variance_is_positive_softplus_plus_eps():
    neck = _neck(SCALE_EPS=0.01)
    with torch.no_grad():
        neck.feature_filling.scale_branch[-1].bias.fill_(-50.0)   # softplus -> 0: the eps keeps sigma^2 > 0
        neck.feature_filling.scale_branch[-1].weight.zero_()
    xyz, feats = _points(1, 6, SMALL_RANGE, seed=1)
    out = neck({'f4_xyz': xyz, 'f4_features': feats})
    assert torch.allclose(out['pdm_cells']['sigma2'], torch.tensor(0.01), atol=1e-6)
    assert torch.isfinite(out['pdm_bev_features']).all()


@pytest.mark.parametrize('fusion,scale', [('split', 'isotropic'), ('straight', 'isotropic'), ('split', 'anisotropic')])
def test_gradients_reach_features_and_both_branches(fusion, scale):
    neck = _neck(FUSION=fusion, SCALE_TYPE=scale).train()
    xyz, feats = _points(2, 20, SMALL_RANGE, seed=11)
    feats.requires_grad_(True)
    out = neck({'f4_xyz': xyz, 'f4_features': feats,
                'gt_boxes': torch.tensor([[[1.0, 0.0, -1.0, 1.6, 0.8, 1.5, 0.0, 1.0]],
                                          [[2.5, 0.5, -1.0, 0.8, 0.6, 1.7, 0.0, 2.0]]])})
    loss, tb = neck.get_loss(out)
    (loss + out['pdm_bev_features'].square().mean()).backward()
    assert torch.isfinite(loss) and tb['heatmap_num_peaks'] >= 1
    assert feats.grad.abs().sum() > 0
    ff = neck.feature_filling
    for branch in (ff.sh_branch, ff.scale_branch):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in branch.parameters())
    assert neck.heatmap_branch.out.weight.grad.abs().sum() > 0


def test_filling_gradcheck():
    """Analytic gradients of the fill + scatter-add w.r.t. the centre features equal finite differences."""
    from pdmssd.models.necks.feature_filling import FeatureFilling
    from pdmssd.models.necks.point_dilation import structuring_offsets
    torch.manual_seed(0)
    for fusion, scale in (('split', 'isotropic'), ('straight', 'anisotropic')):
        ff = FeatureFilling(6, structuring_offsets(3), (0.4, 0.4), sh_degree=2, sh_fc=[5], scale_fc=[5],
                            fusion=fusion, scale_type=scale).double()
        feats = torch.randn(3, 6, dtype=torch.float64, requires_grad=True)
        target = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 7, 8], [4, 5, 6, 7, 8, 9, 10, 11, 12], [0, 0, 3, 3, 3, 2, 2, 1, 1]])
        valid = torch.ones_like(target, dtype=torch.bool)
        valid[2, :3] = False
        assert torch.autograd.gradcheck(lambda f: ff(f, target, valid, 13)['bev'], (feats,))


def test_pseudo_centre_z_is_mean_of_contributing_centres():
    neck = _neck(STRUCTURE_SIZE=3)
    xyz = torch.tensor([[[0.2, -1.4, 1.0], [0.6, -1.4, 3.0], [3.8, 1.4, -2.0]]])   # cells (0,0), (1,0), (9,7)
    feats = torch.randn(1, 16, 3)
    out = neck({'f4_xyz': xyz, 'f4_features': feats})
    z = out['pdm_bev_z'][0]
    assert z[0, 0].item() == pytest.approx(2.0)       # reached by both left centres
    assert z[0, 2].item() == pytest.approx(3.0)       # reached only by the (1, 0) centre
    assert z[7, 9].item() == pytest.approx(-2.0)
    assert z[4, 5].item() == pytest.approx(2.0 / 3)   # uncovered: the frame's mean F4 z


def test_batch_invariance_eval():
    neck = _neck(KITTI_RANGE, C=8)
    xyz, feats = _points(3, 64, KITTI_RANGE, seed=5, C=8)
    both = neck({'f4_xyz': xyz, 'f4_features': feats})
    one = neck({'f4_xyz': xyz[1:2], 'f4_features': feats[1:2]})
    for k in ('pdm_bev_features', 'pdm_heatmap', 'pdm_bev_mask', 'pdm_bev_z'):
        torch.testing.assert_close(both[k][1:2], one[k], rtol=1e-5, atol=1e-5)


def test_frame_without_points_in_range():
    """A frame whose F4 points all lie outside the grid: empty mask, zero map, finite heatmap and loss."""
    neck = _neck().train()
    xyz, feats = _points(2, 8, SMALL_RANGE, seed=2)
    xyz[1, :, 0] = -5.0
    feats.requires_grad_(True)
    bd = neck({'f4_xyz': xyz, 'f4_features': feats,
               'gt_boxes': torch.tensor([[[1.0, 0.0, -1.0, 1.6, 0.8, 1.5, 0.0, 1.0]]] * 2)})
    assert bd['pdm_bev_mask'][0].any() and not bd['pdm_bev_mask'][1].any()
    assert torch.all(bd['pdm_bev_features'][1] == 0) and torch.isfinite(bd['pdm_heatmap']).all()
    loss, tb = neck.get_loss(bd)
    loss.backward()
    assert torch.isfinite(loss) and torch.all(feats.grad[1] == 0)
    # frames flagged invalid by the backbone (no points at all) leave the loss
    bd['frame_valid'] = torch.tensor([False, True])
    loss_invalid, tb = neck.get_loss(bd)
    assert tb['heatmap_num_peaks'] == 0 and torch.isfinite(loss_invalid)


def test_config_errors():
    with pytest.raises(ConfigError, match="did you mean 'SH_DEGREE'"):
        PDMNeck({'SH_DEGRE': 3}, 16, 3, SMALL_RANGE)
    with pytest.raises(ConfigError, match='FUSION'):
        PDMNeck({'FUSION': 'concat'}, 16, 3, SMALL_RANGE)
    with pytest.raises(ConfigError, match='odd'):
        PDMNeck({'STRUCTURE_SIZE': 4}, 16, 3, SMALL_RANGE)
    with pytest.raises(ConfigError, match='whole cells'):
        PDMNeck({'CELL_SIZE': [0.3, 0.4]}, 16, 3, SMALL_RANGE)
    with pytest.raises(ValueError, match='even number'):
        PDMNeck({}, 15, 3, SMALL_RANGE)


def test_input_errors():
    neck = _neck()
    with pytest.raises(KeyError, match='f4_xyz'):
        neck({'f4_features': torch.zeros(1, 16, 4)})
    with pytest.raises(ValueError, match=r'\(B, 16, N\)'):
        neck({'f4_xyz': torch.zeros(1, 4, 3), 'f4_features': torch.zeros(1, 4, 16)})
