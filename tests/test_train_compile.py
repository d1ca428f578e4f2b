"""tools/train.py --compile: the training forward / backward through torch.compile, run and resume, checkpoints that
hold the plain module's state dict (no ``_orig_mod.`` prefix), losses as in eager mode up to float rounding."""
import pytest
import torch
import yaml

from conftest import load_tool
from test_train_standins import ToyDetector, toy_cfg_dict  # (also registers the stand-ins)

from pdmssd.registry import DETECTORS
from pdmssd.train.checkpoint import unwrap_model

pytestmark = pytest.mark.slow     # compiles (the stand-in detector: tens of seconds on two cores)


@DETECTORS.register('CompileToyDetector')
class CompileToyDetector(ToyDetector):
    """The stand-in detector without its per-frame Python loop (every toy frame has NUM_POINTS points), so that
    torch.compile captures the forward instead of skipping the frame; the loss terms' ``.item()`` still break."""

    def forward(self, batch_dict):
        pts, bs = batch_dict['points'], batch_dict['batch_size']
        f = self.enc(pts[:, 1:])
        pooled = f.view(bs, -1, f.shape[1]).amax(dim=1)
        box, logit = self.box(pooled), self.cls(pooled)
        gt = batch_dict['gt_boxes'][:, 0]
        loss_box = torch.nn.functional.smooth_l1_loss(box, gt[:, :7])
        loss_cls = torch.nn.functional.cross_entropy(logit, gt[:, 7].long() - 1)
        return {'loss': loss_box + loss_cls}, {'loss_box': loss_box.item(), 'loss_cls': loss_cls.item()}, {}


@pytest.fixture(autouse=True)
def _undo_deterministic():
    yield
    torch.use_deterministic_algorithms(False)


def _train(cfg, out, *extra):
    return load_tool('train').main(['--cfg_file', cfg, '--output_dir', str(out), '--workers', '0', '--no_progress',
                                    '--seed', '7', '--skip_eval', *extra])


def test_compile_run_and_resume(tmp_path):
    import torch._dynamo.utils as dynamo_utils
    d = toy_cfg_dict()
    d['OPTIMIZATION'].update(BATCH_SIZE_PER_GPU=3, NUM_EPOCHS=3)
    d['MODEL'].update(NAME='CompileToyDetector', DROPOUT=0.0)   # compiled dropout draws other random numbers
    cfg = tmp_path / 'toy_cpu.yaml'
    cfg.write_text(yaml.safe_dump(d))
    dynamo_utils.counters.clear()
    r1 = _train(str(cfg), tmp_path / 'out', '--compile', '--max_iters', '2')
    assert dynamo_utils.counters['stats']['unique_graphs'] > 0, f'nothing was compiled: {dict(dynamo_utils.counters)}'
    assert r1['reason'] == 'max_iters' and r1['state'].it == 2
    state = torch.load(r1['last_ckpt'], weights_only=True)['model_state']
    assert not any('_orig_mod' in k or k.startswith('module.') for k in state), sorted(state)[:5]
    r2 = _train(str(cfg), tmp_path / 'out', '--compile', '--max_iters', '3')     # auto-resume, compiled again
    assert r2['reason'] == 'max_iters' and [h[0] for h in r2['history']] == [2]
    eager = _train(str(cfg), tmp_path / 'out', '--extra_tag', 'eager', '--max_iters', '3')
    compiled = [h[1] for h in r1['history']] + [h[1] for h in r2['history']]
    assert compiled == pytest.approx([h[1] for h in eager['history']], rel=1e-3)


def test_unwrap_model_removes_compile_and_ddp_wrappers():
    net = torch.nn.Linear(2, 2)
    compiled = torch.compile(net)
    assert unwrap_model(compiled) is net and unwrap_model(net) is net

    class FakeDDP(torch.nn.Module):        # DistributedDataParallel's attribute layout (.module)
        def __init__(self, m):
            super().__init__()
            self.module = m
    assert unwrap_model(FakeDDP(compiled)) is net and unwrap_model(torch.compile(FakeDDP(net))) is net
    assert list(unwrap_model(compiled).state_dict()) == ['weight', 'bias']
