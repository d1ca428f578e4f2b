"""ball_query, grouping_operation, gather_operation: every backend vs independent numpy references."""
import numpy as np
import pytest
import torch

import pdmssd.ops as ops

BACKENDS = ops.available_backends()


@pytest.fixture(params=BACKENDS)
def backend(request):
    with ops.use_backend(request.param):
        yield request.param


def ball_query_numpy(radius, nsample, xyz, centres):
    """Scan in index order, d^2 < r^2 (r^2 in the input dtype), pad with the first hit, empty -> 0."""
    xyz, centres = np.asarray(xyz), np.asarray(centres)
    r = np.asarray(radius, dtype=xyz.dtype)
    r2 = r * r
    idx = np.zeros((len(centres), nsample), dtype=np.int64)
    cnt = np.zeros(len(centres), dtype=np.int64)
    for m, c in enumerate(centres):
        dx, dy, dz = xyz[:, 0] - c[0], xyz[:, 1] - c[1], xyz[:, 2] - c[2]
        hits = np.nonzero(dx * dx + dy * dy + dz * dz < r2)[0][:nsample]
        cnt[m] = len(hits)
        if len(hits):
            idx[m] = hits[0]
            idx[m, :len(hits)] = hits
    return idx, cnt


def scene(dtype, seed=0):
    """B=2 frames with different contents: clustered + uniform points, duplicates, isolated centres."""
    rng = np.random.default_rng(seed)
    pts = []
    for b in range(2):
        centres = rng.uniform([0, -10, -2], [20, 10, 1], size=(8, 1, 3))
        clu = (centres + rng.normal(scale=0.3 + 0.3 * b, size=(8, 250, 3))).reshape(-1, 3)
        uni = rng.uniform([0, -10, -2], [20, 10, 1], size=(1000, 3))
        p = np.concatenate([clu, uni])
        p[-200:] = p[:200]  # exact duplicates
        pts.append(p[rng.permutation(len(p))])
    xyz = np.stack(pts)
    far = rng.uniform(100, 200, size=(2, 20, 3))  # isolated centres: empty balls
    centres = np.concatenate([xyz[:, :300], far, xyz[:, 300:320] + 0.05], 1)
    return torch.as_tensor(xyz, dtype=dtype), torch.as_tensor(centres, dtype=dtype)


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
@pytest.mark.parametrize('radius,nsample', [(0.2, 16), (0.8, 32), (1.6, 8), (0.0, 4), (60.0, 5)])
def test_ball_query_matches_numpy(backend, dtype, radius, nsample):
    xyz, centres = scene(dtype)
    idx, cnt = ops.ball_query(radius, nsample, xyz, centres, return_count=True)
    assert idx.shape == (2, 340, nsample) and idx.dtype == torch.long and cnt.shape == (2, 340)
    for b in range(2):
        ri, rc = ball_query_numpy(radius, nsample, xyz[b].numpy(), centres[b].numpy())
        assert np.array_equal(idx[b].numpy(), ri), (radius, nsample, b)
        assert np.array_equal(cnt[b].numpy(), rc)
    assert torch.equal(ops.ball_query(radius, nsample, xyz, centres), idx)  # without count: same idx
    if radius in (0.2, 0.8):
        assert (cnt[:, 300:320] == 0).all() and (idx[:, 300:320] == 0).all()  # isolated: empty balls
        assert (cnt[:, :300] >= 1).all()  # a centre from the cloud finds itself


def test_ball_query_strict_boundary(backend):
    xyz = torch.tensor([[[0., 0, 0], [1, 0, 0], [0, 0.5, 0], [0, 0, 0.999]]])
    idx, cnt = ops.ball_query(1.0, 4, xyz, torch.zeros(1, 1, 3), return_count=True)
    assert idx.tolist() == [[[0, 2, 3, 0]]] and cnt.tolist() == [[3]]  # d^2 == r^2 is outside


def test_ball_query_backends_identical_large():
    if 'ext' not in BACKENDS:
        pytest.skip('compiled extension not built')
    rng = np.random.default_rng(3)
    xyz = torch.as_tensor(rng.uniform([0, -40, -3], [70, 40, 1], size=(2, 8000, 3)), dtype=torch.float32)
    centres = xyz[:, ::4]
    for radius, k in ((0.8, 16), (1.6, 32), (4.8, 32)):
        out = {}
        for be in BACKENDS:
            with ops.use_backend(be):
                out[be] = ops.ball_query(radius, k, xyz, centres, return_count=True)
        assert torch.equal(out['ext'][0], out['torch'][0]) and torch.equal(out['ext'][1], out['torch'][1])


def test_ball_query_same_answer_on_any_thread_count():
    """The CPU kernel splits >= 2048 centres over the threads: every split gives the one-thread answer."""
    rng = np.random.default_rng(4)
    xyz = torch.as_tensor(rng.uniform([0, -20, -3], [40, 20, 1], size=(1, 12000, 3)), dtype=torch.float32)
    centres = xyz[:, :4096].contiguous()
    old = torch.get_num_threads()
    try:
        out = []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            out.append(ops.ball_query(0.8, 32, xyz, centres, return_count=True))
    finally:
        torch.set_num_threads(old)
    for idx, cnt in out[1:]:
        assert torch.equal(idx, out[0][0]) and torch.equal(cnt, out[0][1])
    ref_idx, ref_cnt = ball_query_numpy(0.8, 32, xyz[0, :, :].numpy(), centres[0, ::97].numpy())
    assert np.array_equal(out[0][0][0, ::97].numpy(), ref_idx) and np.array_equal(out[0][1][0, ::97].numpy(), ref_cnt)


def test_ball_query_edge_cases(backend):
    xyz, centres = scene(torch.float32)
    idx, cnt = ops.ball_query(0.5, 8, xyz[:, :0], centres, return_count=True)  # N = 0
    assert idx.shape == (2, 340, 8) and (idx == 0).all() and (cnt == 0).all()
    assert ops.ball_query(0.5, 8, xyz, centres[:, :0]).shape == (2, 0, 8)    # M = 0
    nc = centres.transpose(1, 2).contiguous().transpose(1, 2)                 # non-contiguous
    assert not nc.is_contiguous()
    ri, _ = ball_query_numpy(0.5, 8, xyz[0].numpy(), nc[0].numpy())
    assert np.array_equal(ops.ball_query(0.5, 8, xyz, nc)[0].numpy(), ri)
    with pytest.raises(ValueError, match="'new_xyz'.*dtype"):
        ops.ball_query(0.5, 8, xyz, centres.double())
    with pytest.raises(ValueError, match="batch size of 'new_xyz'"):
        ops.ball_query(0.5, 8, xyz, centres[:1])
    with pytest.raises(ValueError, match="'nsample'"):
        ops.ball_query(0.5, 0, xyz, centres)
    with pytest.raises(ValueError, match="'radius'"):
        ops.ball_query(-1.0, 4, xyz, centres)
    with pytest.raises(ValueError, match="'xyz'.*last dim 3"):
        ops.ball_query(0.5, 4, xyz[..., :2], centres)


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_grouping_and_gather_values(backend, dtype):
    rng = np.random.default_rng(4)
    f = torch.as_tensor(rng.normal(size=(2, 5, 300)), dtype=dtype)
    idx = torch.as_tensor(rng.integers(0, 300, size=(2, 40, 6)))
    ref = np.stack([f[b].numpy()[:, idx[b].numpy()] for b in range(2)])
    assert np.array_equal(ops.grouping_operation(f, idx).numpy(), ref)
    ref2 = np.stack([f[b].numpy()[:, idx[b, :, 0].numpy()] for b in range(2)])
    assert np.array_equal(ops.gather_operation(f, idx[:, :, 0]).numpy(), ref2)
    ft = f.transpose(1, 2).contiguous().transpose(1, 2)  # non-contiguous features
    assert np.array_equal(ops.grouping_operation(ft, idx).numpy(), ref)
    assert np.array_equal(ops.grouping_operation(f, idx.int()).numpy(), ref)


def test_grouping_gradients(backend):
    g = torch.Generator().manual_seed(5)
    f = torch.rand(2, 3, 30, dtype=torch.float64, generator=g, requires_grad=True)
    idx = torch.randint(0, 30, (2, 7, 4), generator=g)
    idx[0, :, :] = 3  # the same point many times: scatter-add must accumulate
    assert torch.autograd.gradcheck(lambda x: ops.grouping_operation(x, idx), (f,))
    assert torch.autograd.gradcheck(lambda x: ops.gather_operation(x, idx[:, :, 1]), (f,))
    w = torch.rand(2, 3, 7, 4, dtype=torch.float64, generator=g)
    (grad,) = torch.autograd.grad((ops.grouping_operation(f, idx) * w).sum(), f)
    ref = np.zeros((2, 3, 30))
    for b in range(2):
        np.add.at(ref[b], (slice(None), idx[b].reshape(-1).numpy()), w[b].reshape(3, -1).numpy())
    assert np.allclose(grad.numpy(), ref, rtol=0, atol=1e-12)


def test_grouping_backends_identical_float32():
    if 'ext' not in BACKENDS:
        pytest.skip('compiled extension not built')
    g = torch.Generator().manual_seed(6)
    f = torch.rand(2, 16, 2000, generator=g, requires_grad=True)
    idx = torch.randint(0, 2000, (2, 512, 16), generator=g)
    out, grads = {}, {}
    for be in BACKENDS:
        with ops.use_backend(be):
            out[be] = ops.grouping_operation(f, idx)
            (grads[be],) = torch.autograd.grad(out[be].square().sum(), f)
    assert torch.equal(out['ext'], out['torch'])
    assert torch.allclose(grads['ext'], grads['torch'], rtol=1e-6, atol=1e-6)


def test_grouping_errors_and_empty(backend):
    f = torch.rand(2, 4, 10)
    with pytest.raises(ValueError, match=r"'idx' holds indices in \[10, 10\] but must lie in \[0, 10\)"):
        ops.grouping_operation(f, torch.full((2, 3, 2), 10))
    with pytest.raises(ValueError, match="'idx'"):
        ops.gather_operation(f, torch.full((2, 3), -1))
    with pytest.raises(ValueError, match="'idx'.*int64, int32"):
        ops.gather_operation(f, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="batch size of 'idx'"):
        ops.gather_operation(f, torch.zeros(3, 3, dtype=torch.long))
    assert ops.grouping_operation(f, torch.zeros(2, 0, 5, dtype=torch.long)).shape == (2, 4, 0, 5)
    assert ops.gather_operation(f[:, :, :0], torch.zeros(2, 0, dtype=torch.long)).shape == (2, 4, 0)


def _first_layer_reference(point_part, xyz, ctr, idx, w_xyz, centre, relu):
    """float64 numpy: point_part[j] + w_xyz @ (xyz[j] - ctr[c]) per row, then ReLU."""
    pp, p, q, w = (np.asarray(t, dtype=np.float64) for t in (point_part, xyz, ctr, w_xyz))
    out = pp[idx] + (p[idx] - q[centre]) @ w.T
    return np.maximum(out, 0.0) if relu else out


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
@pytest.mark.parametrize('relu', [False, True])
def test_group_first_layer_matches_numpy_dense_and_compact(backend, dtype, relu):
    g = torch.Generator().manual_seed(11)
    N, M, K, C = 300, 40, 8, 24
    xyz = (torch.rand(N, 3, generator=g) * 60 - 20).to(dtype)          # large coordinates, small offsets
    ctr = xyz[torch.randint(0, N, (M,), generator=g)] + 0.1
    pp = torch.randn(N, C, generator=g).to(dtype)
    w = torch.randn(C, 3, generator=g).to(dtype)
    idx = torch.randint(0, N, (M * K,), generator=g)
    dense = ops.group_first_layer(pp, xyz, ctr, idx, w, k=K, relu=relu)
    centre = torch.arange(M).repeat_interleave(K)
    ref = _first_layer_reference(pp, xyz, ctr, idx.numpy(), w, centre.numpy(), relu)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert dense.dtype == dtype and dense.shape == (M * K, C)
    np.testing.assert_allclose(dense.numpy(), ref, rtol=tol, atol=tol)
    keep = torch.randperm(M * K, generator=g)[:100].sort().values            # compact rows: any centre per row
    compact = ops.group_first_layer(pp, xyz, ctr, idx[keep], w, centre=centre[keep], relu=relu)
    assert torch.equal(compact, dense[keep])                                 # row by row the same arithmetic
    if relu:
        assert (dense == 0).any() and (dense > 0).any()


def test_group_first_layer_backends_agree_and_carry_gradients():
    g = torch.Generator().manual_seed(12)
    N, M, K, C = 500, 64, 16, 32
    xyz, pp, w = torch.randn(N, 3, generator=g) * 10, torch.randn(N, C, generator=g), torch.randn(C, 3, generator=g)
    ctr, idx = xyz[:M] + 0.05, torch.randint(0, N, (M * K,), generator=g)
    out = {}
    for be in BACKENDS:
        with ops.use_backend(be), torch.no_grad():
            out[be] = ops.group_first_layer(pp, xyz, ctr, idx, w, k=K, relu=True)
    for be in BACKENDS:
        torch.testing.assert_close(out[be], out[BACKENDS[0]], rtol=1e-6, atol=1e-5)
    ppg, wg = pp.clone().requires_grad_(True), w.clone().requires_grad_(True)   # autograd: the torch ops
    ops.group_first_layer(ppg, xyz, ctr, idx, wg, k=K, relu=True).sum().backward()
    mask = (out[BACKENDS[0]] > 0).double()
    expect_pp = torch.zeros(N, C, dtype=torch.float64).index_add_(0, idx, mask)
    torch.testing.assert_close(ppg.grad.double(), expect_pp)
    rel = (xyz[idx] - ctr.repeat_interleave(K, 0)).double()
    torch.testing.assert_close(wg.grad.double(), mask.t() @ rel, rtol=1e-5, atol=1e-3)


def test_group_first_layer_errors():
    pp, xyz, ctr, w = torch.zeros(10, 4), torch.zeros(10, 3), torch.zeros(2, 3), torch.zeros(4, 3)
    with pytest.raises(ValueError, match='6 rows for 2 centres of k = 4'):
        ops.group_first_layer(pp, xyz, ctr, torch.zeros(6, dtype=torch.long), w, k=4)
    with pytest.raises(ValueError, match='disagree'):
        ops.group_first_layer(pp, xyz[:9], ctr, torch.zeros(8, dtype=torch.long), w, k=4)
    with pytest.raises(ValueError, match="'centre'"):
        ops.group_first_layer(pp, xyz, ctr, torch.zeros(8, dtype=torch.long), w)
    if 'ext' in BACKENDS:
        with ops.use_backend('ext'), pytest.raises(IndexError, match=r'outside \[0, 10\)'):
            ops.group_first_layer(pp, xyz, ctr, torch.full((8,), 10, dtype=torch.long), w, k=4)


def test_group_first_layer_under_autocast_takes_the_torch_ops():
    """Autocast gives a lower-precision feature part beside float32 xyz: the torch ops, cast as autocast casts."""
    g = torch.Generator().manual_seed(13)
    pp, xyz, w = torch.randn(50, 8, generator=g), torch.randn(50, 3, generator=g), torch.randn(8, 3, generator=g)
    ctr, idx = xyz[:5] + 0.1, torch.randint(0, 50, (20,), generator=g)
    ref = ops.group_first_layer(pp, xyz, ctr, idx, w, k=4, relu=True)
    with torch.no_grad(), torch.autocast('cpu', dtype=torch.bfloat16):
        out = ops.group_first_layer(pp.bfloat16(), xyz, ctr, idx, w, k=4, relu=True)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, rtol=2e-2, atol=5e-2)
