"""The inference path: BatchNorm folding (fuse_for_inference), the rows layout of the shared MLPs and the oneDNN
fused kernels give the predictions of the unfused channels-first model, and leave training untouched."""
import copy
import os
import sys

import pytest
import torch
import torch.nn as nn

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import model_bench as mb  # noqa: E402

from pdmssd import ops  # noqa: E402
from pdmssd.models.backbones.sa_layer import SAModuleMSG  # noqa: E402
from pdmssd.models.model_utils import pointwise  # noqa: E402
from pdmssd.models.model_utils.fuse import fold_batchnorm, fuse_for_inference, is_fused  # noqa: E402


def _random_bn(bn, g):
    bn.running_mean.copy_(torch.randn(bn.num_features, generator=g) * 0.3)
    bn.running_var.copy_(torch.rand(bn.num_features, generator=g) + 0.3)
    bn.weight.data.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
    bn.bias.data.copy_(torch.randn(bn.num_features, generator=g) * 0.2)
    return bn.eval()


@pytest.mark.parametrize('make,shape', [
    (lambda: (nn.Conv1d(6, 5, 1, bias=False), nn.BatchNorm1d(5)), (2, 6, 7)),
    (lambda: (nn.Conv2d(6, 5, 1, bias=False), nn.BatchNorm2d(5)), (2, 6, 7, 3)),
    (lambda: (nn.Conv2d(6, 5, 3, padding=1, bias=True), nn.BatchNorm2d(5)), (2, 6, 9, 8)),
    (lambda: (nn.Linear(6, 5, bias=False), nn.BatchNorm1d(5)), (11, 6)),
])
def test_fold_batchnorm_equals_layer_then_eval_bn(make, shape):
    g = torch.Generator().manual_seed(0)
    layer, bn = make()
    _random_bn(bn, g)
    x = torch.randn(*shape, generator=g)
    with torch.no_grad():
        ref = bn(layer(x))
        folded = fold_batchnorm(copy.deepcopy(layer), bn)
        torch.testing.assert_close(folded(x), ref, rtol=1e-5, atol=1e-5)


def _model_and_batch(name, points=2048, batch_size=2):
    model, cfg, n_feat = mb.build(name)
    return model, mb.make_batch(points, batch_size, n_feat)


def _predict(model, batch, layout):
    with torch.no_grad(), pointwise.use_layout(layout):
        return model(copy.copy(batch))[0]


def _assert_same_predictions(ref, new):
    assert len(ref) == len(new)
    for a, b in zip(ref, new):
        (ba, sa, la), (bb, sb, lb) = mb.canonical(a), mb.canonical(b)
        assert torch.equal(la, lb)
        torch.testing.assert_close(bb, ba, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(sb, sa, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize('name', ['ia_ssd_cpu', 'pdm_ssd_cpu'])
def test_fused_rows_predictions_match_unfused_channels_first(name):
    model, batch = _model_and_batch(name)
    ref = _predict(model, batch, 'channels_first')
    assert sum(len(p['pred_boxes']) for p in ref) > 0
    _assert_same_predictions(ref, _predict(model, batch, 'rows'))
    fused = fuse_for_inference(model)
    assert is_fused(fused) and fused.num_folded > 10
    assert not any(isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)) for m in fused.modules())
    _assert_same_predictions(ref, _predict(fused, batch, 'rows'))
    _assert_same_predictions(ref, _predict(fused, batch, 'channels_first'))


def test_without_onednn_fused_kernels_predictions_are_the_same(monkeypatch):
    model, batch = _model_and_batch('pdm_ssd_cpu')
    fused = fuse_for_inference(model)
    ref = _predict(fused, batch, 'rows')
    monkeypatch.setattr(pointwise, '_fused_conv_relu', [False])
    _assert_same_predictions(ref, _predict(fused, batch, 'rows'))


def _fused_mlp(g, widths):
    layers = []
    for cin, cout in zip(widths[:-1], widths[1:]):
        conv = nn.Conv2d(cin, cout, 1)
        conv.weight.data.copy_(torch.randn(conv.weight.shape, generator=g) * 0.3)
        conv.bias.data.copy_(torch.randn(cout, generator=g) * 0.3)
        layers += [conv, nn.Identity(), nn.ReLU()]
    return nn.Sequential(*layers)


@pytest.mark.parametrize('pool', ['dense', 'segments'])
def test_mlp_max_rows_pools_before_the_last_bias(monkeypatch, pool):
    """Without autograd the last Linear + ReLU runs after the max-pool: the same maxima to a few ulp, one
    linear_relu_rows call fewer; with autograd exactly pool(mlp_rows)."""
    g = torch.Generator().manual_seed(5)
    mlp = _fused_mlp(g, (6, 16, 24, 32))
    x = torch.randn(40 * 8, 16, generator=g)
    lengths = torch.randint(1, 9, (40,), generator=g)
    rows = x[:int(lengths.sum())] if pool == 'segments' else x
    pool_fn = ((lambda r: torch.segment_reduce(r, 'max', lengths=lengths, axis=0)) if pool == 'segments'
               else (lambda r: pointwise.neighbour_max(r, 8)))
    calls = []
    real = pointwise.linear_relu_rows
    monkeypatch.setattr(pointwise, 'linear_relu_rows', lambda layer, t: calls.append(1) or real(layer, t))
    with torch.no_grad():
        ref = pool_fn(pointwise.mlp_rows(mlp, rows, start=3))
        n_ref = len(calls)
        out = pointwise.mlp_max_rows(mlp, rows, pool_fn, start=3)
    assert n_ref == 2 and len(calls) == n_ref + 1
    assert out.shape == (40, 32) and (out > 0).any() and (out == 0).any()
    torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6)
    rows = rows.clone().requires_grad_(True)
    grad_out = pointwise.mlp_max_rows(mlp, rows, pool_fn, start=3)
    assert torch.equal(grad_out.detach(), pool_fn(pointwise.mlp_rows(mlp, rows, start=3)).detach())
    grad_out.sum().backward()
    assert rows.grad is not None and rows.grad.abs().sum() > 0


def test_fusing_leaves_the_original_model_trainable():
    model, batch = _model_and_batch('ia_ssd_cpu', points=1024)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fused = fuse_for_inference(model)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    train_batch = mb.make_batch(1024, 2, 4, with_boxes=True)
    model.train()
    ret, _, _ = model(copy.copy(train_batch))
    ret['loss'].backward()
    assert torch.isfinite(ret['loss'])
    fused.train()
    with pytest.raises(RuntimeError, match='fused for inference'):
        fused(copy.copy(train_batch))


def test_layout_policy():
    # the default ('auto'): rows in both modes; 'channels_first' is the switch back to the original NCHW code
    assert pointwise.current_layout(training=False) == pointwise.current_layout(training=True) == 'rows'
    with pointwise.use_layout('channels_first'):
        assert pointwise.current_layout(training=True) == 'channels_first'
        assert pointwise.current_layout(training=False) == 'channels_first'
    assert pointwise.current_layout(training=True) == 'rows'
    with pytest.raises(ValueError):
        pointwise.set_layout('nhwc')


def _spy_compact(monkeypatch, fill):
    """Force the SA layers' dense (fill -1) or compact (fill 1) rows, layer by layer (not ops.group_mlp_max);
    returns the list of compact calls taken."""
    monkeypatch.setattr(ops, 'group_mlp_max_fast', lambda: False)
    monkeypatch.setattr(SAModuleMSG, 'COMPACT_FILL', fill)
    taken, orig = [], SAModuleMSG._compact_slots

    def spy(self, nb, count):
        out = orig(self, nb, count)
        if out is not None:
            taken.append(len(out[0]) / nb.numel())
        return out
    monkeypatch.setattr(SAModuleMSG, '_compact_slots', spy)
    return taken


@pytest.mark.parametrize('fill', [-1.0, 1.0], ids=['dense_rows', 'compact_rows'])
def test_rows_training_is_the_same_maths_as_channels_first(monkeypatch, fill):
    """float64, so that summation order does not matter: same loss, gradients and BatchNorm statistics, whether the
    rows layout runs every ball's K slots (dense) or only its distinct neighbours with weighted BatchNorm
    statistics (compact)."""
    model, cfg, n_feat = mb.build('pdm_ssd_cpu')
    batch = mb.make_batch(2048, 2, n_feat, with_boxes=True)
    batch['points'], batch['gt_boxes'] = batch['points'].double(), batch['gt_boxes'].double()
    out = {}
    for layout in ('channels_first', 'rows'):
        taken = _spy_compact(monkeypatch, fill if layout == 'rows' else -1.0)
        m = copy.deepcopy(model).double().train()
        with pointwise.use_layout(layout):
            ret, tb, _ = m(copy.copy(batch))
            ret['loss'].backward()
        out[layout] = (ret['loss'].detach(), m)
        # each of the 4 SA stages with balls: 2 scales; this sparse batch leaves most slots repeated
        assert len(taken) == (8 if fill > 0 and layout == 'rows' else 0) and all(t < 0.8 for t in taken)
    (la, ma), (lb, mb_) = out['channels_first'], out['rows']
    torch.testing.assert_close(lb, la, rtol=1e-10, atol=1e-10)
    for (n, p), (_, q) in zip(ma.named_parameters(), mb_.named_parameters()):
        assert (p.grad is None) == (q.grad is None), n
        if p.grad is not None:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-8, atol=1e-10, msg=n)
    sa, sb = ma.state_dict(), mb_.state_dict()
    for k in sa:
        torch.testing.assert_close(sb[k], sa[k], rtol=1e-10, atol=1e-12, msg=k)


@pytest.mark.parametrize('fill', [-1.0, 1.0], ids=['dense_rows', 'compact_rows'])
def test_rows_layout_empty_ball_sees_zero_input(monkeypatch, fill):
    """A centre with no neighbour in its ball: both layouts feed zeros to the MLP (not point 0's data)."""
    torch.manual_seed(0)
    layer = SAModuleMSG(2, -1, 'D-FPS', [0.5, 1.0], [4, 8], [[8, 16], [8, 8]], [12], [6], 3).double()
    for m in layer.modules():
        if isinstance(m, nn.BatchNorm2d) or isinstance(m, nn.BatchNorm1d):
            _random_bn(m, torch.Generator().manual_seed(1))
    layer.eval()
    xyz = torch.rand(2, 40, 3, dtype=torch.float64) * 3
    feats = torch.randn(2, 2, 40, dtype=torch.float64)
    centres = torch.cat([xyz[:, :5], torch.full((2, 2, 3), 50.0, dtype=torch.float64)], 1)   # 2 far away
    res = {}
    taken = _spy_compact(monkeypatch, fill)
    for layout in ('channels_first', 'rows'):
        with torch.no_grad(), pointwise.use_layout(layout):
            res[layout] = layer(xyz, feats, ctr_xyz=centres)
    assert len(taken) == (2 if fill > 0 else 0)
    for a, b in zip(res['channels_first'][1:], res['rows'][1:]):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)


def test_detector_predicts_with_the_fused_model_unless_told_not_to():
    from pdmssd.api import Detector
    cfg = os.path.join(REPO_ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')
    with pytest.warns(UserWarning, match='random initial weights'):
        fused, plain = Detector(cfg), Detector(cfg, fuse=False)
    assert is_fused(fused.inference_model) and not is_fused(fused.model)
    assert plain.inference_model is plain.model


def test_weighted_batchnorm_equals_batchnorm_over_the_expanded_rows():
    """Row r with weight w_r behaves as w_r identical rows: output, running statistics and gradients (the sum over
    the copies) equal nn.BatchNorm1d over the expanded rows, in float64."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(9, 5, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.tensor([3, 1, 1, 4, 1, 2, 1, 1, 5], dtype=torch.float64)
    rows = torch.repeat_interleave(torch.arange(9), w.long())
    ge = torch.randn(len(rows), 5, generator=g, dtype=torch.float64)    # a gradient for every copy
    gy = torch.zeros(9, 5, dtype=torch.float64).index_add_(0, rows, ge)  # a row gets the sum of its copies'
    bn_a, bn_b = nn.BatchNorm1d(5).double(), nn.BatchNorm1d(5).double()
    with torch.no_grad():
        for bn in (bn_a, bn_b):
            bn.weight.copy_(torch.linspace(0.5, 1.5, 5))
            bn.bias.copy_(torch.linspace(-0.2, 0.3, 5))
    y = pointwise.batchnorm_rows(bn_a, x, row_weight=w)
    (y * gy).sum().backward()
    xe = x.detach().repeat_interleave(w.long(), 0).requires_grad_(True)
    ye = bn_b(xe)
    (ye * ge).sum().backward()
    torch.testing.assert_close(y.repeat_interleave(w.long(), 0), ye, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(x.grad, torch.zeros_like(x).index_add_(0, rows, xe.grad), rtol=1e-10, atol=1e-12)
    for name in ('weight', 'bias'):
        torch.testing.assert_close(getattr(bn_a, name).grad, getattr(bn_b, name).grad, rtol=1e-10, atol=1e-12)
    for name in ('running_mean', 'running_var', 'num_batches_tracked'):
        torch.testing.assert_close(getattr(bn_a, name), getattr(bn_b, name), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('name', ['ia_ssd_cpu', 'pdm_ssd_cpu'])
def test_compact_rows_predict_exactly_what_the_dense_rows_predict(monkeypatch, name):
    """Leaving out a ball's repeated slots leaves every max-pool over the same rows: bitwise the same predictions
    (fused inference path, batch of 2 sparse frames)."""
    model, batch = _model_and_batch(name)
    fused = fuse_for_inference(model)
    out = {}
    for fill in (-1.0, 1.0):
        taken = _spy_compact(monkeypatch, fill)
        out[fill] = _predict(fused, batch, 'rows')
        assert len(taken) == (8 if fill > 0 else 0)
    for a, b in zip(out[-1.0], out[1.0]):
        for k in ('pred_boxes', 'pred_scores', 'pred_labels'):
            assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize('name', ['ia_ssd_cpu', 'pdm_ssd_cpu'])
@pytest.mark.parametrize('points', [2048, 8192])
def test_one_pass_scales_predict_what_the_layers_one_by_one_predict(monkeypatch, name, points):
    """ops.group_mlp_max (each grouped scale from its first layer to the max-pool in one kernel, the fused
    model's default on the CPU) against the layers run one by one, on sparse and denser frames: the same
    detections to float rounding. Forced on where the CPU lacks AVX2 (its portable loops then run)."""
    model, batch = _model_and_batch(name, points=points)
    fused = fuse_for_inference(model)
    monkeypatch.setattr(ops, 'group_mlp_max_fast', lambda: True)
    calls, real = [], ops.group_mlp_max
    monkeypatch.setattr(ops, 'group_mlp_max', lambda *a: calls.append(a[3].shape) or real(*a))
    one_pass = _predict(fused, batch, 'rows')
    scales = sum(len(m.mlps) for m in fused.modules() if isinstance(m, SAModuleMSG) and m.mlps is not None)
    assert len(calls) == scales > 4
    monkeypatch.setattr(ops, 'group_mlp_max_fast', lambda: False)
    layer_by_layer = _predict(fused, batch, 'rows')
    assert sum(len(p['pred_boxes']) for p in layer_by_layer) > 0
    _assert_same_predictions(layer_by_layer, one_pass)
    with torch.no_grad():
        calls.clear()
        model.eval()
        _predict(model, batch, 'rows')          # not folded (BatchNorm between the layers): one by one
    assert not calls


def test_traced_graphs_and_unfolded_layers_run_one_by_one(monkeypatch):
    """The one-pass kernel only for folded Linear + ReLU stacks in eager code without autograd: a traced graph
    must not depend on the tracing machine's CPU, and BatchNorm between the layers is not its maths."""
    g = torch.Generator().manual_seed(6)
    mlp, xyz = _fused_mlp(g, (6, 16, 24, 32)), torch.zeros(4, 3)
    monkeypatch.setattr(ops, 'group_mlp_max_fast', lambda: True)
    assert SAModuleMSG._one_pass_layers(mlp, xyz) is None     # autograd on
    with torch.no_grad():
        assert [m.weight.shape[0] for m in SAModuleMSG._one_pass_layers(mlp, xyz)] == [24, 32]
        with_bn = nn.Sequential(*[nn.BatchNorm2d(16) if isinstance(m, nn.Identity) else m for m in mlp])
        assert SAModuleMSG._one_pass_layers(with_bn, xyz) is None
        assert SAModuleMSG._one_pass_layers(mlp, xyz.double()) is None
        monkeypatch.setattr(torch.compiler, 'is_compiling', lambda: True)
        assert SAModuleMSG._one_pass_layers(mlp, xyz) is None
