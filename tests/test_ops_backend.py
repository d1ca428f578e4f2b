"""Backend selection: import without the compiled extension, PDMSSD_OPS_BACKEND, one log line."""
import os
import subprocess
import sys

import pytest

import pdmssd.ops as ops

SCRIPT = r'''
import logging, sys
records = []
class H(logging.Handler):
    def emit(self, r):
        records.append((r.levelname, r.getMessage()))
logging.getLogger('pdmssd').addHandler(H())
logging.getLogger('pdmssd').setLevel(logging.DEBUG)
if sys.argv[1] == 'hide_ext':
    sys.modules['pdmssd.ops._ext'] = None  # what a missing or unloadable .so looks like
if sys.argv[1] == 'stale_ext':            # a build from older sources: some functions missing
    import types
    sys.modules['pdmssd.ops._ext'] = stale = types.ModuleType('pdmssd.ops._ext')
    stale.furthest_point_sample = stale.ball_query = lambda *a: 1 / 0
import torch
import pdmssd.ops as ops
idx = ops.furthest_point_sample(torch.rand(1, 50, 3), 10)
bq = ops.ball_query(0.5, 4, torch.rand(1, 50, 3), torch.rand(1, 5, 3))
print(ops.BACKEND, len(records), records[0][0] if records else None, repr(records[0][1]) if records else None)
'''


def run(mode, env_backend=None):
    env = dict(os.environ)
    env.pop('PDMSSD_OPS_BACKEND', None)
    if env_backend is not None:
        env['PDMSSD_OPS_BACKEND'] = env_backend
    r = subprocess.run([sys.executable, '-c', SCRIPT, mode], env=env, capture_output=True, text=True, timeout=120)
    return r


@pytest.mark.subprocess
@pytest.mark.parametrize('mode,says', [
    ('hide_ext', ('not available',)),                                          # no .so, or one that cannot load
    ('stale_ext', ('older than the sources', 'group_mlp_max', 'pip install -e .')),   # built from older sources
])
def test_import_without_a_usable_extension_falls_back_with_one_warning(mode, says):
    r = run(mode)
    assert r.returncode == 0, r.stderr
    backend, n, level, msg = r.stdout.split(' ', 3)
    assert backend == 'torch' and n == '1' and level == 'WARNING'
    assert 'backend: torch' in msg and all(s in msg for s in says), msg


@pytest.mark.subprocess
def test_env_forces_torch():
    r = run('normal', 'torch')
    assert r.returncode == 0, r.stderr
    backend, n, level, msg = r.stdout.split(' ', 3)
    assert backend == 'torch' and n == '1' and 'forced by PDMSSD_OPS_BACKEND=torch' in msg


@pytest.mark.subprocess
def test_env_ext_without_extension_is_an_error():
    r = run('hide_ext', 'ext')
    assert r.returncode != 0 and 'PDMSSD_OPS_BACKEND=ext' in r.stderr


@pytest.mark.subprocess
def test_invalid_env_value():
    r = run('normal', 'cuda')
    assert r.returncode != 0 and "PDMSSD_OPS_BACKEND='cuda'" in r.stderr


def test_default_backend_reports_itself():
    r = run('normal')
    assert r.returncode == 0, r.stderr
    backend, n, _, msg = r.stdout.split(' ', 3)
    assert n == '1' and f'backend: {backend}' in msg and backend in ('ext', 'torch')


def test_set_backend_api():
    assert ops.BACKEND in ops.available_backends()
    with pytest.raises(ValueError, match="'ext' or 'torch'"):
        ops.set_backend('gpu')
    with ops.use_backend('torch'):
        assert ops.BACKEND == 'torch'
    if 'ext' in ops.available_backends():
        ext = ops._backend.state.ext
        assert ext.has_cuda() in (True, False) and isinstance(ext.cuda_arch_list(), str)


class _FakeExt:
    """Stands in for a compiled extension so the CUDA dispatch rules can be tested without a GPU."""

    def __init__(self, cuda, archs='', cuda_ops=('ball_query',)):
        self.cuda, self.archs, self.ops = cuda, archs, list(cuda_ops)

    def has_cuda(self):
        return self.cuda

    def cuda_arch_list(self):
        return self.archs

    def cuda_ops(self):
        return self.ops


class _FakeCudaTensor:
    device = __import__('torch').device('cuda:0')


@pytest.fixture
def fake_state(monkeypatch):
    st = ops._backend.state
    monkeypatch.setattr(st, 'backend', 'ext')
    monkeypatch.setattr(st, 'warned', set())
    monkeypatch.setattr(st, 'arch_ok', {})
    return st


def _use(op='ball_query'):
    return ops._backend.use_ext(op, _FakeCudaTensor())


def test_cuda_tensor_without_cuda_kernels_warns_once(fake_state, monkeypatch):
    monkeypatch.setattr(fake_state, 'ext', _FakeExt(cuda=False))
    with pytest.warns(RuntimeWarning, match='without CUDA kernels'):
        assert _use() is False
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert _use() is False  # one-time: no second warning


@pytest.mark.parametrize('archs,cap,ok', [('sm_80;sm_90', (9, 0), True), ('sm_80', (8, 6), True),
                                          ('sm_80', (9, 0), False), ('sm_80;compute_80', (9, 0), True),
                                          ('sm_90', (8, 0), False)])
def test_cuda_arch_check(fake_state, monkeypatch, archs, cap, ok):
    import torch
    monkeypatch.setattr(fake_state, 'ext', _FakeExt(cuda=True, archs=archs))
    monkeypatch.setattr(torch.cuda, 'get_device_capability', lambda device=None: cap)
    if ok:
        assert _use() is True
    else:
        with pytest.warns(RuntimeWarning, match=f'TORCH_CUDA_ARCH_LIST="{cap[0]}.{cap[1]}"'):
            assert _use() is False
        assert _use() is False


def test_op_without_cuda_kernel_uses_torch_quietly(fake_state, monkeypatch):
    import warnings
    monkeypatch.setattr(fake_state, 'ext', _FakeExt(cuda=True, archs='sm_80'))
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert _use('nms_bev') is False


@pytest.mark.subprocess
def test_import_without_torch_first_loads_the_extension():
    """The extension links against libc10/libtorch: pdmssd.ops must import torch before loading it."""
    import importlib.util
    have_so = importlib.util.find_spec('pdmssd.ops._ext') is not None
    env = {k: v for k, v in os.environ.items() if k != 'PDMSSD_OPS_BACKEND'}
    r = subprocess.run([sys.executable, '-c', 'import pdmssd.ops as o; print(o.BACKEND)'], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ('ext' if have_so else 'torch'), r.stderr
