"""group_mlp_max (one grouped scale, first layer to max-pool in one pass): every backend and both kernel variants
against an independent float64 numpy reference; the gradient path; the errors."""
import numpy as np
import pytest
import torch

import pdmssd.ops as ops
from pdmssd.ops import _backend

BACKENDS = ops.available_backends()


def mlp_max_numpy(point_part, xyz, ctr, idx, count, w_xyz, fill, weights, biases):
    """float64, one ball at a time: its first min(count, K) neighbours through the layers, the max per channel."""
    pp, p, q, w = (np.asarray(t, dtype=np.float64) for t in (point_part, xyz, ctr, w_xyz))
    out = []
    for m in range(len(q)):
        n = min(int(count[m]), idx.shape[1])
        if n == 0:
            h = np.asarray(fill, dtype=np.float64)[None]
        else:
            j = np.asarray(idx[m, :n])
            h = np.maximum(pp[j] + (p[j] - q[m]) @ w.T, 0.0)
        for wl, bl in zip(weights, biases):
            h = np.maximum(h @ np.asarray(wl, dtype=np.float64).T + np.asarray(bl, dtype=np.float64), 0.0)
        out.append(h.max(0))
    return np.stack(out)


def problem(seed, widths, N=400, M=70, K=16, C1=None):
    """Random points and balls: full, partial (the ball query repeats the first neighbour), capped (count > K)
    and empty balls; slots beyond a ball's count hold indices out of range, which must not be read."""
    g = torch.Generator().manual_seed(seed)
    C1 = C1 or widths[0]
    xyz = torch.rand(N, 3, generator=g) * 40 - 20
    ctr = xyz[torch.randint(0, N, (M,), generator=g)] + 0.05
    pp = torch.randn(N, C1, generator=g)
    w_xyz = torch.randn(C1, 3, generator=g) * 0.3
    fill = torch.rand(C1, generator=g)
    count = torch.randint(0, K + 1, (M,), generator=g)
    count[:4] = torch.tensor([0, K, K + 5, 1])
    idx = torch.randint(0, N, (M, K), generator=g)
    idx[torch.arange(K) >= count[:, None]] = N + 7                 # never read
    ws, bs, c = [], [], C1
    for o in widths[1:]:
        ws.append(torch.randn(o, c, generator=g) / c ** 0.5)
        bs.append(torch.randn(o, generator=g) * 0.3)
        c = o
    return pp, xyz, ctr, idx, count, w_xyz, fill, ws, bs


WIDTHS = [(16, 16, 32), (32, 32, 64), (24, 40, 8), (12, 20), (64, 96, 128, 17)]


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('widths', WIDTHS, ids=lambda w: 'x'.join(map(str, w)))
def test_group_mlp_max_matches_numpy(backend, widths):
    args = problem(1, widths)
    ref = mlp_max_numpy(*args)
    with ops.use_backend(backend), torch.no_grad():
        out = ops.group_mlp_max(*args)
    assert out.shape == (70, widths[-1]) and out.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), ref, rtol=1e-5, atol=2e-5)
    assert (out == 0).any() and (out > 0).any()
    np.testing.assert_allclose(out[0].numpy(), mlp_max_numpy(args[0], args[1], args[2][:1], args[3][:1],
                                                             torch.zeros(1, dtype=torch.long), *args[5:])[0],
                               rtol=1e-6, atol=1e-6)      # the empty ball: fill through the layers


@pytest.mark.skipif('ext' not in BACKENDS, reason='the compiled extension is not built')
@pytest.mark.parametrize('widths', WIDTHS, ids=lambda w: 'x'.join(map(str, w)))
def test_both_kernel_variants_agree(widths):
    """The AVX2 + FMA tile (where this CPU has it) and the portable loops: float rounding apart."""
    a = [t.contiguous() if isinstance(t, torch.Tensor) else t for t in problem(2, widths, M=200, K=32)]
    out = {simd: _backend.state.ext.group_mlp_max(*a, simd) for simd in (False, True)}
    ref = mlp_max_numpy(*a)
    for simd in (False, True):
        np.testing.assert_allclose(out[simd].numpy(), ref, rtol=1e-5, atol=2e-5)


def test_float64_and_gradients_take_the_torch_ops():
    args = problem(3, (8, 16, 12), N=60, M=12, K=6)
    dbl = [t.double() if t.is_floating_point() else t for t in args[:7]] + [
        [w.double() for w in args[7]], [b.double() for b in args[8]]]
    out = ops.group_mlp_max(*dbl)
    assert out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), mlp_max_numpy(*args), rtol=1e-12, atol=1e-12)
    pp = dbl[0].clone().requires_grad_(True)
    w0 = dbl[7][0].clone().requires_grad_(True)
    torch.autograd.gradcheck(lambda p, w: ops.group_mlp_max(p, *dbl[1:7], [w] + dbl[7][1:], dbl[8]), (pp, w0))


def test_group_mlp_max_errors():
    pp, xyz, ctr, idx, count, w, fill, ws, bs = problem(4, (8, 16), N=30, M=5, K=4)
    for be in BACKENDS:
        with ops.use_backend(be), torch.no_grad():
            bad = idx.clone()
            bad[1, 0] = 30
            cnt = count.clone()
            cnt[1] = 2
            with pytest.raises(IndexError, match=r"among a ball's first 'count' slots\) is outside \[0, 30\)"):
                ops.group_mlp_max(pp, xyz, ctr, bad, cnt, w, fill, ws, bs)
            with pytest.raises(ValueError, match="'count' has negative entries"):
                ops.group_mlp_max(pp, xyz, ctr, idx, count - 10, w, fill, ws, bs)
    with pytest.raises(ValueError, match='disagree'):
        ops.group_mlp_max(pp, xyz[:29], ctr, idx, count, w, fill, ws, bs)
    with pytest.raises(ValueError, match=r'layer 0 has weight \(16, 9\)'):
        ops.group_mlp_max(pp, xyz, ctr, idx, count, w, fill, [torch.zeros(16, 9)], bs)
    with pytest.raises(ValueError, match='one bias per weight'):
        ops.group_mlp_max(pp, xyz, ctr, idx, count, w, fill, ws, [])
    with pytest.raises(ValueError, match=r'\(M, K >= 1\)'):
        ops.group_mlp_max(pp, xyz, ctr, idx[:, :0], count, w, fill, ws, bs)
