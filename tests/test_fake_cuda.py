"""Every shipped model on fake CUDA tensors, without a GPU (docs/ops.md, "CUDA code on a machine without a GPU").

Fake tensors (``torch._subclasses.fake_tensor.FakeTensorMode``) carry shape, dtype and device but no data, so the
model code runs as on a GPU up to every point that needs a value. For every shipped config (cfgs/kitti_models and
model_zoo) the cases are: inference on the ``Detector`` path (the dataset's test-time processing, collate, the host
side of ``load_data_to_device``), fused and unfused; and one training step (forward, backward, the configured
optimizer's step) in float32, for the full-size configs also under CUDA autocast float16 and bfloat16 (see CASES
below). Parameters, buffers and inputs are fake
'cuda' tensors, and real tensors are refused in the fake mode, so a CPU tensor made inside a module (a device
mismatch), a host tensor copied to the device at every call, a ``.item()`` / ``int(t)`` / ``.numpy()`` on the
model's path or an AMP dtype mismatch fails a case. Every ``pdmssd::`` op must be reached on fake CUDA tensors,
i.e. through its fake kernel.

The cases run in subprocesses (``python tests/test_fake_cuda.py --out FILE CASE...``): in a CPU-only torch build
autograd on 'cuda' tensors needs the fake CUDA runtime of tests/cuda_emu.py, which has to be loaded before torch.
Tests at the end check that the value checks moved to the host (or skipped for fake tensors) still fire on real
tensors.
"""
import argparse
import copy
import functools
import glob
import json
import os
import subprocess
import sys
import traceback
import warnings

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

TESTS = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(TESTS)
sys.path.insert(0, REPO)
CONFIGS = sorted(glob.glob(os.path.join(REPO, 'cfgs', 'kitti_models', '*.yaml'))) + \
    sorted(glob.glob(os.path.join(REPO, 'model_zoo', '*.yaml')))
# Every config: the Detector path, fused and unfused, and a float32 training step. The full-size configs (the
# models a GPU trains; the *_cpu configs and the zoo's are smaller variants of the same three architectures, the
# same code) also train under autocast float16 and bfloat16. The channels-first MLP layout (tools/train.py
# --mlp_layout channels_first; it changes the SA layers only, the same in every config) trains once.
KINDS = ('infer_fused', 'infer_unfused', 'train_fp32')
AMP_KINDS = ('train_fp16', 'train_bf16')
FULL_SIZE = ('cfgs/kitti_models/ia_ssd.yaml', 'cfgs/kitti_models/pdm_ssd.yaml', 'cfgs/kitti_models/pdm_ssd_aux.yaml')
CHANNELS_FIRST = 'train_fp32_channels_first'
FRAME = os.path.join(TESTS, 'data', 'kitti', 'training', 'velodyne', '000008.bin')
DEVICE = torch.device('cuda', 0)   # with an index: a bare 'cuda' asks the CUDA runtime for the current device


def config_id(path):
    return os.path.relpath(path, REPO).replace(os.sep, '/')


CONFIG_CASES = [[f'{config_id(p)}:{k}' for k in KINDS + (AMP_KINDS if config_id(p) in FULL_SIZE else ())]
                for p in CONFIGS]
CONFIG_CASES[0].append(f'{config_id(CONFIGS[0])}:{CHANNELS_FIRST}')
CASES = [c for cases in CONFIG_CASES for c in cases] + ['ops:direct', 'planted:cpu_tensor']


# ------------------------------------------------------------------------------------------------ worker side
class OpRecorder(TorchDispatchMode):
    """Names of the ``pdmssd::`` ops dispatched inside it (on fake tensors: their fake kernels), and the dtypes
    the matrix products and convolutions computed in (autocast's choice)."""
    MATMULS = ('aten::mm', 'aten::addmm', 'aten::bmm', 'aten::convolution')

    def __init__(self):
        super().__init__()
        self.seen = set()
        self.matmul_dtypes = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func._schema.name
        if func.namespace == 'pdmssd':
            self.seen.add(name.split('::')[1])
        out = func(*args, **(kwargs or {}))
        if name in self.MATMULS:
            self.matmul_dtypes.add(str(out.dtype).replace('torch.', ''))
        return out


def new_mode():
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.fx.experimental.symbolic_shapes import ShapeEnv
    # a shape environment: boolean masks and nonzero give symbolic (data-dependent) sizes; real inputs refused
    return FakeTensorMode(shape_env=ShapeEnv(), allow_non_fake_inputs=False)


def to_fake(mode, value):
    """Tensors (also inside dicts / lists) -> fake tensors on DEVICE; anything else unchanged."""
    if isinstance(value, torch.Tensor):
        fake = mode.from_tensor(value.detach(), static_shapes=True)
        with mode:
            return fake.to(DEVICE)
    if isinstance(value, dict):
        return {k: to_fake(mode, v) for k, v in value.items()}
    if type(value) in (list, tuple):
        return type(value)(to_fake(mode, v) for v in value)
    return value


def fake_module(mode, module):
    """A copy of ``module`` whose parameters and buffers are fake tensors on DEVICE."""
    return copy.deepcopy(module)._apply(lambda t: to_fake(mode, t))


def all_tensors(value):
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from all_tensors(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from all_tensors(v)


def check_on_device(what, value):
    off = [tuple(t.shape) for t in all_tensors(value) if t.device != DEVICE]
    assert not off, f'{what}: tensors not on {DEVICE}: shapes {off[:5]}'


class autocast_cuda:  # noqa: N801 - used like torch.autocast
    """CUDA autocast also where torch.autocast('cuda') refuses (it disables itself without a CUDA device): the
    same switches, set directly."""

    def __init__(self, dtype):
        self.dtype = dtype

    def __enter__(self):
        self.prev = torch.is_autocast_enabled('cuda'), torch.get_autocast_dtype('cuda')
        torch.set_autocast_enabled('cuda', self.dtype is not None)
        if self.dtype is not None:
            torch.set_autocast_dtype('cuda', self.dtype)
        torch.autocast_increment_nesting()

    def __exit__(self, *exc):
        if torch.autocast_decrement_nesting() == 0:
            torch.clear_autocast_cache()
        torch.set_autocast_enabled('cuda', self.prev[0])
        torch.set_autocast_dtype('cuda', self.prev[1])


def checkpoint_of(path):
    ckpt = os.path.splitext(path)[0] + '.pth'
    return ckpt if config_id(path).startswith('model_zoo/') and os.path.isfile(ckpt) else None


@functools.lru_cache(maxsize=None)
def detector_and_batch(path):
    """A Detector (fused; ``.model`` is the unfused one) and a batch of two frames made on its path: its test-time
    processing, collate and the host side of load_data_to_device (which reads the point layout)."""
    from pdmssd.api import Detector
    from pdmssd.models import load_data_to_device
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')   # random weights for the configs without a checkpoint
        det = Detector(path, ckpt=checkpoint_of(path), device='cpu', fuse=True)
    pts = det.load_points(FRAME)
    frames = [det.frames.prepare(pts, fid) for fid in ('000008', '000009')]
    return det, load_data_to_device(det.frames.template.collate_batch(frames), 'cpu')


@functools.lru_cache(maxsize=None)
def training_setup(path, kitti_root):
    """(cfg, model in train mode, a batch of two frames of the config's training pipeline)."""
    from pdmssd.datasets import build_dataloader
    from pdmssd.models import build_detector, load_data_to_device
    from test_shipped_configs import _load   # the config on the bundled frame, as the CPU tests train it
    cfg = _load(path, kitti_root)
    torch.manual_seed(0)
    train_set, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, workers=0, training=True,
                                       seed=0)
    model = build_detector(cfg.MODEL, len(cfg.CLASS_NAMES), dataset=train_set).train()
    return cfg, model, load_data_to_device(train_set.collate_batch([train_set[0], train_set[0]]), 'cpu')


def run_inference(path, fuse, recorder):
    """The Detector's (fused / unfused) inference model on fake CUDA parameters and inputs."""
    det, batch = detector_and_batch(path)
    mode = new_mode()
    model = fake_module(mode, det.inference_model if fuse else det.model)
    fbatch = to_fake(mode, batch)
    with mode, recorder, torch.no_grad():
        preds, _ = model(fbatch)
    assert len(preds) == 2
    for p in preds:
        check_on_device('predictions', p)
        assert p['pred_boxes'].shape[1] == 7 and p['pred_labels'].dtype == torch.long


def run_train_step(path, kitti_root, amp, recorder):
    """One training step of the config's model on a batch of its training pipeline: forward (autocast ``amp``),
    backward, the configured optimizer's step; every parameter gets a float32 CUDA gradient."""
    from pdmssd.train.optimization import build_optimizer
    cfg, model, batch = training_setup(path, kitti_root)
    mode = new_mode()
    model, fbatch = fake_module(mode, model), to_fake(mode, batch)
    with mode, recorder:
        optimizer = build_optimizer(model, cfg.OPTIMIZATION)
        with autocast_cuda(amp):
            ret, tb_dict, _ = model(fbatch)
        want = {'float32'} if amp is None else {str(amp).replace('torch.', '')}
        assert recorder.matmul_dtypes == want, f'products computed in {recorder.matmul_dtypes}, expected {want}'
        loss = ret['loss']
        assert loss.device == DEVICE and loss.dtype == torch.float32 and loss.dim() == 0, (loss.device, loss.dtype)
        loss.backward()
        params = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        missing = [n for n, p in params if p.grad is None]
        assert not missing, f'parameters without gradient: {missing[:5]}'
        bad = [(n, p.grad.device, p.grad.dtype) for n, p in params
               if p.grad.device != DEVICE or p.grad.dtype != torch.float32]
        assert not bad, f'gradients off device or not float32: {bad[:5]}'
        optimizer.step()
        check_on_device('parameters after the step', [p for _, p in params])
        check_on_device('optimizer state', [s for st in optimizer.state.values() for s in st.values()
                                            if isinstance(s, torch.Tensor) and s.dim() > 0])
    assert 'loss' in tb_dict


def run_ops_directly(recorder):
    """Every public op once on fake CUDA inputs (the models reach most, not all: the IoU ops serve evaluation)."""
    import pdmssd.ops as ops
    mode = new_mode()
    with mode, recorder:
        xyz = torch.empty(2, 500, 3, device=DEVICE)
        feats = torch.empty(2, 8, 500, device=DEVICE, requires_grad=True)
        boxes = torch.empty(6, 7, device=DEVICE)
        idx = ops.furthest_point_sample(xyz, 64)
        nb = ops.ball_query(0.8, 16, xyz, ops.gather_operation(xyz.transpose(1, 2).contiguous(), idx)
                            .transpose(1, 2).contiguous())
        out = ops.grouping_operation(feats, nb).sum() + ops.gather_operation(feats, idx).sum()
        out.backward()
        results = [idx, nb, feats.grad, ops.topk_indices(torch.empty(2, 500, device=DEVICE), 32),
                   ops.points_in_boxes(xyz, boxes[None].expand(2, 6, 7).contiguous()),
                   ops.boxes_iou_bev(boxes, boxes), ops.boxes_iou3d(boxes, boxes),
                   ops.nms_bev(boxes, torch.empty(6, device=DEVICE), 0.1)]
        nb1, count = ops.ball_query(0.8, 16, xyz[:1], xyz[:1, :32].contiguous(), return_count=True)
        pp, c = torch.empty(500, 8, device=DEVICE), torch.empty(8, device=DEVICE)   # one SA scale, 8 -> 12
        results.append(ops.group_mlp_max(pp, xyz[0], xyz[0, :32], nb1[0], count[0], torch.empty(8, 3, device=DEVICE),
                                         c, [torch.empty(12, 8, device=DEVICE)], [torch.empty(12, device=DEVICE)]))
        check_on_device('op outputs', results)


def run_planted_cpu_tensor(recorder):
    """The harness itself: a module that makes a CPU tensor inside forward (the classic first-GPU-run failure)
    must fail the inference case."""
    from pdmssd.models.backbones.vote_layer import VoteLayer
    forward = VoteLayer.forward

    def planted(self, xyz, features):
        votes, offsets = forward(self, xyz, features)
        return votes + torch.zeros(votes.shape[-1]), offsets   # torch.zeros without device=: on the CPU
    VoteLayer.forward = planted
    try:
        run_inference(CONFIGS[0], True, recorder)
    finally:
        VoteLayer.forward = forward


def run_case(case, kitti_root):
    recorder = OpRecorder()
    target, kind = case.rsplit(':', 1)
    try:
        if target == 'ops':
            run_ops_directly(recorder)
        elif target == 'planted':
            run_planted_cpu_tensor(recorder)
        elif kind.startswith('infer'):
            run_inference(os.path.join(REPO, target), kind == 'infer_fused', recorder)
        else:
            from pdmssd.models.model_utils import pointwise
            amp = {'fp32': None, 'fp16': torch.float16, 'bf16': torch.bfloat16}[kind.split('_')[1]]
            with pointwise.use_layout('channels_first' if kind == CHANNELS_FIRST else 'auto'):
                run_train_step(os.path.join(REPO, target), kitti_root, amp, recorder)
        result = {'ok': True}
    except Exception as err:  # noqa: BLE001 - the test on the pytest side shows it
        tb = traceback.extract_tb(err.__traceback__)
        where = [f'{os.path.relpath(f.filename, REPO)}:{f.lineno}' for f in tb
                 if f.filename.startswith(REPO) and '.venv' not in f.filename]
        result = {'ok': False, 'error': f'{type(err).__name__}: {str(err)[:1500]}', 'where': where[-6:]}
    result['ops'] = sorted(recorder.seen)
    return result


def worker_main(argv):
    ap = argparse.ArgumentParser(description='run fake-CUDA cases, write their results as JSON')
    ap.add_argument('--out', required=True)
    ap.add_argument('--kitti-root', required=True)
    ap.add_argument('cases', nargs='+')
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    results = {case: run_case(case, args.kitti_root) for case in args.cases}
    with open(args.out, 'w') as f:
        json.dump(results, f, indent=1)


# ------------------------------------------------------------------------------------------------ pytest side
@pytest.fixture(scope='module')
def results(kitti_frame_root, tmp_path_factory):
    """Every case, in two subprocesses side by side (CI has two cores), each with the fake CUDA runtime."""
    import cuda_emu
    env = cuda_emu.fake_cuda_env()
    env['OMP_NUM_THREADS'] = '1'
    out_dir = tmp_path_factory.mktemp('fake_cuda')
    procs = []
    parts = [[c for cases in CONFIG_CASES[i::2] for c in cases] for i in range(2)]
    parts[0].append('ops:direct')
    parts[1].append('planted:cpu_tensor')
    for i, part in enumerate(parts):
        out, log = out_dir / f'part{i}.json', out_dir / f'part{i}.log'
        cmd = [sys.executable, __file__, '--out', str(out), '--kitti-root', kitti_frame_root, *part]
        with open(log, 'w') as f:   # a file, not a pipe: a full pipe would stall a worker while the other runs
            procs.append((out, log, subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT)))
    merged = {}
    for out, log, proc in procs:
        proc.wait(timeout=900)
        assert proc.returncode == 0 and out.is_file(), f'fake-CUDA worker failed:\n{log.read_text()[-4000:]}'
        merged.update(json.loads(out.read_text()))
    return merged


@pytest.mark.subprocess
@pytest.mark.parametrize('case', [c for c in CASES if not c.startswith('planted')])
def test_case_runs_on_fake_cuda(results, case):
    r = results[case]
    assert r['ok'], f"{case}: {r['error']}\n  at {' <- '.join(reversed(r['where']))}"


@pytest.mark.subprocess
def test_every_pdmssd_op_reaches_its_fake_kernel(results):
    import pdmssd.ops  # noqa: F401 - registers the ops
    registered = {n.split('::')[1] for n in torch._C._dispatch_get_all_op_names() if n.startswith('pdmssd::')}
    seen = set().union(*(r['ops'] for r in results.values()))
    assert registered and registered <= seen, f'never reached on fake CUDA tensors: {sorted(registered - seen)}'
    # the models alone reach the sampling, grouping and box ops in training and inference
    model_ops = set().union(*(r['ops'] for c, r in results.items() if c.startswith('cfgs/')))
    assert {'furthest_point_sample', 'ball_query', 'grouping_operation', 'gather_operation', 'gather_backward',
            'points_in_boxes', 'topk_indices', 'nms_bev'} <= model_ops


@pytest.mark.subprocess
def test_a_cpu_tensor_made_in_a_module_fails_the_case(results):
    r = results['planted:cpu_tensor']
    assert not r['ok'] and 'DeviceMismatch' in r['error'] and 'cuda:0 and cpu' in r['error'], r
    assert any('test_fake_cuda.py' in w for w in r['where'])


# ------------------------------------------------------------------------------------------------ real tensors
def _points(counts, seed=0):
    """(sum N, 5) points [frame, x, y, z, intensity] with ``counts[b]`` rows of frame b."""
    rng = np.random.default_rng(seed)
    rows = [np.concatenate([np.full((n, 1), b), rng.uniform([0, -20, -2, 0], [40, 20, 1, 1], (n, 4))], 1)
            for b, n in enumerate(counts)]
    return np.concatenate(rows).astype(np.float32)


def test_load_data_to_device_checks_points_on_the_host_naming_the_frame():
    """The layout and the NaN/Inf rows are read on the host; the IA-SSD backbone refuses NaN/Inf naming the frame
    (another detector may leave them to the NaN guard, so load_data_to_device itself only records them)."""
    from pdmssd.models import load_data_to_device
    pts = _points([50, 40])
    batch = load_data_to_device({'points': pts, 'batch_size': 2, 'frame_id': np.array(['a', 'b'])}, 'cpu')
    layout = batch['point_layout']
    assert layout.counts.tolist() == [50, 40] and layout.frames_sorted and isinstance(batch['points'], torch.Tensor)
    assert layout.nonfinite is None
    bad = pts.copy()
    bad[60, 3] = np.nan
    batch = load_data_to_device({'points': bad, 'batch_size': 2, 'frame_id': np.array(['a', 'b'])}, 'cpu')
    assert batch['point_layout'].nonfinite == (1, 1)
    with pytest.raises(ValueError, match=r"IASSD_Backbone: frame 'b' \(batch index 1\) has 1 points with NaN"):
        _model()(batch)
    with pytest.raises(ValueError, match=r'frame indices in points\[:, 0\] span \[0, 1\] but batch_size is 1'):
        load_data_to_device({'points': torch.from_numpy(pts), 'batch_size': 1}, 'cpu')


def _model(name='ia_ssd_cpu'):
    sys.path.insert(0, os.path.join(REPO, 'benchmarks'))
    import model_bench_inputs as mbi
    return mbi.build(name)[0].eval()


def test_model_reads_the_layout_from_the_tensor_without_load_data_to_device():
    """A batch made on the device by the caller (no point_layout): the model reads the layout itself and its checks
    fire as before; with the layout of load_data_to_device the predictions are the same, also for ragged frames."""
    from pdmssd.models import load_data_to_device
    model = _model()
    pts = _points([900, 300, 0])
    with torch.no_grad():
        direct, _ = model({'points': torch.from_numpy(pts), 'batch_size': 3})
        hosted, _ = model(load_data_to_device({'points': pts, 'batch_size': 3}, 'cpu'))
    for a, b in zip(direct, hosted):
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert direct[2]['pred_boxes'].shape == (0, 7)   # the frame without points
    bad = torch.from_numpy(pts).clone()
    bad[5, 2] = float('inf')
    with pytest.raises(ValueError, match=r"IASSD_Backbone: frame 'f0' \(batch index 0\) has 1 points with NaN/Inf"):
        model({'points': bad, 'batch_size': 3, 'frame_id': np.array(['f0', 'f1', 'f2'])})
    with pytest.raises(ValueError, match=r'IASSD_Backbone: frame indices .* span \[0, 1\] but batch_size is 1'):
        model({'points': torch.from_numpy(pts), 'batch_size': 1})


def test_a_stale_layout_is_not_used():
    """A layout that no longer matches the points (rows changed after load_data_to_device) is read again."""
    from pdmssd.models import load_data_to_device
    model = _model()
    batch = load_data_to_device({'points': _points([600, 600]), 'batch_size': 2}, 'cpu')
    batch['points'] = batch['points'][:1000]
    with torch.no_grad():
        preds, _ = model(batch)
        fresh, _ = model({'points': batch['points'], 'batch_size': 2})
    assert all(torch.equal(a[k], b[k]) for a, b in zip(preds, fresh) for k in a)


def test_fake_points_without_a_layout_get_a_clear_error():
    from torch._subclasses.fake_tensor import FakeTensorMode
    model = _model()
    mode = FakeTensorMode()
    fake = mode.from_tensor(torch.from_numpy(_points([100, 100])))
    with mode, pytest.raises(ValueError, match=r"no values to read .*load_data_to_device"):
        model.backbone_3d.split_points({'points': fake, 'batch_size': 2})


def test_value_checks_skipped_for_fake_tensors_still_fire_on_real_ones():
    """The class-id checks of the head and the box coder are skipped on fake tensors only."""
    from pdmssd.models.model_utils.box_coder import PointResidualBinOriCoder
    coder = PointResidualBinOriCoder(12, True)
    with pytest.raises(ValueError, match=r'class ids must lie in \[1, 3\]'):
        coder.decode_torch(torch.zeros(2, 30), torch.zeros(2, 3), torch.tensor([1, 4]))
    model = _model().train()
    batch = {'points': torch.from_numpy(_points([500, 500])), 'batch_size': 2,
             'gt_boxes': torch.tensor([[[10.0, 0, 0, 4, 2, 1.5, 0, 7]], [[10.0, 0, 0, 4, 2, 1.5, 0, 1]]])}
    with pytest.raises(ValueError, match='gt_boxes hold class id 7 but the model has 3 classes'):
        model(batch)


def test_box_coder_mean_sizes_move_with_the_model():
    """The mean sizes are a buffer of the head (not a host tensor copied at every call), outside the state dict."""
    model = _model()
    names = [n for n, _ in model.named_buffers()]
    assert 'point_head.box_coder.mean_size' in names
    assert 'point_head.box_coder.mean_size' not in model.state_dict()


if __name__ == '__main__':
    worker_main(sys.argv[1:])
