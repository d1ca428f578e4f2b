"""furthest_point_sample and topk_indices: every backend vs an independent numpy reference."""
import numpy as np
import pytest
import torch

import pdmssd.ops as ops

BACKENDS = ops.available_backends()


@pytest.fixture(params=BACKENDS)
def backend(request):
    with ops.use_backend(request.param):
        yield request.param


def fps_numpy(xyz, npoint):
    """Plain FPS in the input dtype: start 0, min-dist init 1e10, np.argmax = first maximum."""
    xyz = np.asarray(xyz)
    n = xyz.shape[0]
    d = np.full(n, 1e10, dtype=xyz.dtype)
    out = [0]
    for _ in range(1, min(n, npoint)):
        p = xyz[out[-1]]
        dx, dy, dz = xyz[:, 0] - p[0], xyz[:, 1] - p[1], xyz[:, 2] - p[2]
        d = np.minimum(d, dx * dx + dy * dy + dz * dz)
        out.append(int(np.argmax(d)))
    return np.array([out[j % len(out)] for j in range(npoint)], dtype=np.int64)


def clouds(dtype):
    """Seeded test clouds (B=2 with different contents): uniform, clustered, lattice (exact ties), dups."""
    rng = np.random.default_rng(0)
    uni = rng.uniform([0, -20, -2], [40, 20, 1], size=(2, 2500, 3))
    centres = rng.uniform([0, -20, -2], [40, 20, 1], size=(2, 12, 1, 3))
    clu = (centres + rng.normal(scale=0.4, size=(2, 12, 200, 3))).reshape(2, 2400, 3)
    g = np.stack(np.meshgrid(np.arange(12), np.arange(12), np.arange(10), indexing='ij'), -1).reshape(-1, 3)
    lat = np.stack([g[rng.permutation(len(g))] for _ in range(2)]).astype(float)  # integer lattice: ties
    dup = uni[:, :1200].copy()
    dup[:, 600:] = dup[:, :600]  # every point twice
    small = lat[:, :300] * 0.5   # below the kd-tree threshold: the brute-force kernel, ties, N < npoint
    return {k: torch.as_tensor(v, dtype=dtype) for k, v in
            dict(uniform=uni, clustered=clu, lattice=lat, duplicates=dup, small_lattice=small).items()}


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_fps_matches_numpy(backend, dtype):
    for name, xyz in clouds(dtype).items():
        for npoint in (1, 7, 600):
            got = ops.furthest_point_sample(xyz, npoint)
            assert got.dtype == torch.long and got.shape == (2, npoint)
            for b in range(2):
                ref = fps_numpy(xyz[b].numpy(), npoint)
                assert np.array_equal(got[b].numpy(), ref), (name, npoint, b)


def test_fps_lattice_really_has_ties():
    """The lattice cloud must exercise the tie rule, or the test above proves nothing about it."""
    xyz = clouds(torch.float32)['lattice'][0].numpy()
    d = np.full(len(xyz), 1e10, dtype=np.float32)
    ties, cur = 0, 0
    for _ in range(200):
        p = xyz[cur]
        dx, dy, dz = xyz[:, 0] - p[0], xyz[:, 1] - p[1], xyz[:, 2] - p[2]
        d = np.minimum(d, dx * dx + dy * dy + dz * dz)
        ties += int((d == d.max()).sum() > 1)
        cur = int(np.argmax(d))
    assert ties > 50


def test_fps_backends_identical_large():
    if 'ext' not in BACKENDS:
        pytest.skip('compiled extension not built')
    rng = np.random.default_rng(1)
    xyz = torch.as_tensor(rng.uniform([0, -40, -3], [70, 40, 1], size=(2, 8192, 3)), dtype=torch.float32)
    xyz[1] = xyz[1][torch.randperm(8192, generator=torch.Generator().manual_seed(0))]
    res = {}
    for be in BACKENDS:
        with ops.use_backend(be):
            res[be] = ops.furthest_point_sample(xyz, 2048)
    assert torch.equal(res['ext'], res['torch'])


def test_fps_fewer_points_than_npoint(backend):
    xyz = torch.tensor([[[0., 0, 0], [1, 0, 0], [0, 3, 0]], [[5., 5, 5], [5, 5, 5], [0, 0, 0]]])
    got = ops.furthest_point_sample(xyz, 8)
    # frame 0: FPS order 0, 2, 1 then cyclic; frame 1 (a duplicate): 0, 2, then 0 (all distances 0).
    assert got.tolist() == [[0, 2, 1, 0, 2, 1, 0, 2], [0, 2, 0, 0, 2, 0, 0, 2]]
    one = ops.furthest_point_sample(torch.ones(1, 1, 3), 4)
    assert one.tolist() == [[0, 0, 0, 0]]


def test_fps_empty_and_errors(backend):
    assert ops.furthest_point_sample(torch.zeros(2, 0, 3), 0).shape == (2, 0)
    assert ops.furthest_point_sample(torch.zeros(0, 10, 3), 5).shape == (0, 5)
    assert ops.furthest_point_sample(torch.rand(2, 10, 3), 0).shape == (2, 0)
    with pytest.raises(ValueError, match='empty cloud'):
        ops.furthest_point_sample(torch.zeros(2, 0, 3), 4)
    with pytest.raises(ValueError, match="'xyz'.*3 dims"):
        ops.furthest_point_sample(torch.zeros(10, 3), 4)
    with pytest.raises(ValueError, match="'xyz'.*float32, float64"):
        ops.furthest_point_sample(torch.zeros(1, 10, 3, dtype=torch.int32), 4)
    with pytest.raises(ValueError, match="'npoint'"):
        ops.furthest_point_sample(torch.zeros(1, 10, 3), -1)
    bad = torch.rand(1, 10, 3)
    bad[0, 3, 1] = float('nan')
    with pytest.raises(ValueError, match='NaN'):
        ops.furthest_point_sample(bad, 4)


def test_fps_non_contiguous(backend):
    base = clouds(torch.float32)['uniform']
    xyz = base.transpose(1, 2).contiguous().transpose(1, 2)[:, ::2]  # strided view
    assert not xyz.is_contiguous()
    got = ops.furthest_point_sample(xyz, 100)
    assert np.array_equal(got[1].numpy(), fps_numpy(xyz[1].numpy(), 100))


def topk_numpy(scores, k):
    s = np.asarray(scores)
    order = np.lexsort((np.arange(len(s)), -s))  # primary: descending score; then ascending index
    return np.array([order[j % len(order)] for j in range(k)])


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_topk_matches_numpy(backend, dtype):
    rng = np.random.default_rng(2)
    scores = torch.as_tensor(np.round(rng.uniform(size=(3, 700)), 2), dtype=dtype)  # many exact ties
    scores[2] = 1.0  # all equal: index order
    for k in (1, 256, 700, 900):
        got = ops.topk_indices(scores, k)
        assert got.shape == (3, k) and got.dtype == torch.long
        for b in range(3):
            assert np.array_equal(got[b].numpy(), topk_numpy(scores[b].numpy(), k)), (k, b)
    # saturated sigmoids tie at exactly 1.0 (IA-SSD takes top-k of sigmoid scores): lowest index first
    s = torch.sigmoid(torch.tensor([[3.0, 20.0, 30.0, -1.0, 25.0]], dtype=dtype))
    expected = [[1, 2, 4]] if dtype == torch.float32 else [[2, 4, 1]]  # float64 does not saturate
    assert ops.topk_indices(s, 3).tolist() == expected


def test_topk_edge_cases(backend):
    assert ops.topk_indices(torch.zeros(2, 0), 0).shape == (2, 0)
    assert ops.topk_indices(torch.rand(0, 5), 3).shape == (0, 3)
    with pytest.raises(ValueError, match='0 scores'):
        ops.topk_indices(torch.zeros(2, 0), 3)
    with pytest.raises(ValueError, match='NaN'):
        ops.topk_indices(torch.tensor([[0.5, float('nan')]]), 1)
    with pytest.raises(ValueError, match="'scores'.*2 dims"):
        ops.topk_indices(torch.rand(5), 1)
    s = torch.rand(4, 3)[:, [2, 0, 1]].t()  # non-contiguous
    assert np.array_equal(ops.topk_indices(s, 2)[1].numpy(), topk_numpy(s[1].numpy(), 2))


def test_fps_degenerate_clouds(backend):
    """All points equal, far-apart points (distances above the 1e10 start value) and a line."""
    rng = np.random.default_rng(3)
    cases = [np.ones((1100, 3)), rng.uniform(0, 1e6, size=(1100, 3)),
             np.stack([np.arange(1100.0), np.zeros(1100), np.zeros(1100)], 1)]
    for pts in cases:
        xyz = torch.as_tensor(pts[None], dtype=torch.float32)
        got = ops.furthest_point_sample(xyz, 300)
        assert np.array_equal(got[0].numpy(), fps_numpy(xyz[0].numpy(), 300))
