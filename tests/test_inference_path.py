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
    monkeypatch.setattr(pointwise, '_fused_linear_relu', [False])
    monkeypatch.setattr(pointwise, '_fused_conv_relu', [False])
    _assert_same_predictions(ref, _predict(fused, batch, 'rows'))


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


def test_rows_training_is_the_same_maths_as_channels_first():
    """float64, so that summation order does not matter: same loss, gradients and BatchNorm statistics."""
    model, cfg, n_feat = mb.build('pdm_ssd_cpu')
    batch = mb.make_batch(2048, 2, n_feat, with_boxes=True)
    batch['points'], batch['gt_boxes'] = batch['points'].double(), batch['gt_boxes'].double()
    out = {}
    for layout in ('channels_first', 'rows'):
        m = copy.deepcopy(model).double().train()
        with pointwise.use_layout(layout):
            ret, tb, _ = m(copy.copy(batch))
            ret['loss'].backward()
        out[layout] = (ret['loss'].detach(), m)
    (la, ma), (lb, mb_) = out['channels_first'], out['rows']
    torch.testing.assert_close(lb, la, rtol=1e-10, atol=1e-10)
    for (n, p), (_, q) in zip(ma.named_parameters(), mb_.named_parameters()):
        assert (p.grad is None) == (q.grad is None), n
        if p.grad is not None:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-8, atol=1e-10, msg=n)
    sa, sb = ma.state_dict(), mb_.state_dict()
    for k in sa:
        torch.testing.assert_close(sb[k], sa[k], rtol=1e-10, atol=1e-12, msg=k)


def test_rows_layout_empty_ball_sees_zero_input():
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
    for layout in ('channels_first', 'rows'):
        with torch.no_grad(), pointwise.use_layout(layout):
            res[layout] = layer(xyz, feats, ctr_xyz=centres)
    for a, b in zip(res['channels_first'][1:], res['rows'][1:]):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)


def test_detector_predicts_with_the_fused_model_unless_told_not_to():
    from pdmssd.api import Detector
    cfg = os.path.join(REPO_ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')
    with pytest.warns(UserWarning, match='random initial weights'):
        fused, plain = Detector(cfg), Detector(cfg, fuse=False)
    assert is_fused(fused.inference_model) and not is_fused(fused.model)
    assert plain.inference_model is plain.model
