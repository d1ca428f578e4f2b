"""Backend selection for pdmssd.ops: compiled extension ('ext') or pure torch ('torch').

The extension ``pdmssd.ops._ext`` is optional. Import never fails because of it: when it is missing
(or ``PDMSSD_OPS_BACKEND=torch``) every op runs its pure-torch implementation, which returns the same
indices / values. Exactly one log line on the 'pdmssd' logger names the backend chosen at import.
"""
import contextlib
import importlib
import logging
import os
import warnings

import torch  # before the extension: it loads libc10 / libtorch, which the extension links against

logger = logging.getLogger('pdmssd')

_VALID = ('auto', 'ext', 'torch')

# The ops with a CUDA kernel in csrc/cuda: a CUDA build of the extension lists exactly these in cuda_ops(). The
# others (topk_indices, the IoU ops, nms_bev: small or host-bound work) run torch ops on the GPU by design.
CUDA_KERNELS = ('furthest_point_sample', 'ball_query', 'grouping_operation', 'gather_operation', 'points_in_boxes')


# What pdmssd.ops calls in the extension. A build from older sources (a `git pull` without `pip install -e .`)
# lacks some: it is then not used at all, with the reason in the log, rather than failing in the middle of a model.
EXT_FUNCTIONS = ('furthest_point_sample', 'ball_query', 'gather_forward', 'gather_backward', 'group_first_layer',
                 'group_mlp_max', 'group_mlp_max_simd', 'topk_indices', 'points_in_boxes', 'boxes_iou', 'nms_bev',
                 'has_cuda', 'cuda_ops', 'cuda_arch_list')


class _State:
    ext = None            # the loaded extension module, or None
    ext_error = None      # why it could not be loaded
    backend = 'torch'     # what CPU tensors use now
    warned = set()        # one-time warnings already given
    arch_ok = {}          # device -> compiled arch list usable on it


state = _State()


def check_cuda_kernels(ext):
    """Warn (at import) when a CUDA build of the extension lacks kernels of CUDA_KERNELS, e.g. built from other
    sources: those ops would use the pure-torch ops on CUDA tensors. Returns the missing op names."""
    missing = sorted(set(CUDA_KERNELS) - set(ext.cuda_ops())) if ext.has_cuda() else []
    if missing:
        logger.warning('pdmssd.ops: the CUDA build of the extension has no kernel for %s; CUDA tensors use the '
                       'pure-torch ops there (rebuild with `pip install -e .`)', ', '.join(missing))
    return missing


def _load():
    requested = os.environ.get('PDMSSD_OPS_BACKEND', 'auto').strip().lower() or 'auto'
    if requested not in _VALID:
        raise ValueError(f"PDMSSD_OPS_BACKEND={requested!r} is not one of {_VALID}")
    try:
        state.ext = importlib.import_module('pdmssd.ops._ext')  # compiled by setup.py
    except (ImportError, OSError) as err:  # missing .so, an ABI mismatch after a torch upgrade, a missing lib
        state.ext_error = f'{type(err).__name__}: {err}'
    missing = [f for f in EXT_FUNCTIONS if state.ext is not None and not hasattr(state.ext, f)]
    if missing:
        state.ext, state.ext_error = None, (f'the build at {getattr(state.ext, "__file__", "?")} is older than the '
                                            f'sources (it lacks {", ".join(missing)})')
    if requested == 'torch':
        state.backend = 'torch'
        logger.info('pdmssd.ops backend: torch (forced by PDMSSD_OPS_BACKEND=torch)')
    elif state.ext is not None:
        state.backend = 'ext'
        cuda = 'CUDA kernels for ' + state.ext.cuda_arch_list() if state.ext.has_cuda() else 'no CUDA kernels'
        logger.info('pdmssd.ops backend: ext (compiled C++ CPU kernels, %s)', cuda)
        check_cuda_kernels(state.ext)
    elif requested == 'ext':
        raise ImportError('PDMSSD_OPS_BACKEND=ext but the compiled extension pdmssd.ops._ext could not be '
                          f'loaded ({state.ext_error}); rebuild with `pip install -e .`')
    else:
        state.backend = 'torch'
        logger.warning('pdmssd.ops backend: torch (compiled extension not available: %s; '
                       'run `pip install -e .` to build it)', state.ext_error)


_load()


def available_backends():
    """Backends usable in this process: ['torch'] or ['ext', 'torch']."""
    return (['ext'] if state.ext is not None else []) + ['torch']


def set_backend(name):
    """Switch the CPU backend at run time ('ext' or 'torch'); returns the previous one.

    Meant for tests and benchmarks that compare backends in one process."""
    if name not in ('ext', 'torch'):
        raise ValueError(f"backend must be 'ext' or 'torch', got {name!r}")
    if name == 'ext' and state.ext is None:
        raise RuntimeError(f'the compiled extension is not available ({state.ext_error})')
    previous, state.backend = state.backend, name
    return previous


@contextlib.contextmanager
def use_backend(name):
    """Context manager form of :func:`set_backend`."""
    previous = set_backend(name)
    try:
        yield
    finally:
        state.backend = previous


def _first_time(key):
    """True the first time ``key`` is seen: one-time messages."""
    if key in state.warned:
        return False
    state.warned.add(key)
    return True


def _warn_once(key, message):
    if _first_time(key):
        warnings.warn(message, RuntimeWarning, stacklevel=4)
        logger.warning(message)


def _cuda_arch_ok(device):
    """True if the extension holds SASS or PTX usable on this GPU (else 'no kernel image' at launch)."""
    major, minor = torch.cuda.get_device_capability(device)
    cap = major * 10 + minor
    archs = state.ext.cuda_arch_list()  # e.g. 'sm_80;sm_90;compute_90'
    if not archs:  # unknown at build time: let the kernel launch decide
        return True
    for tok in filter(None, archs.split(';')):
        kind, _, num = tok.partition('_')
        num = int(num)
        # SASS runs on the same major with minor >= its own; PTX is JIT-compiled for any newer GPU.
        if (kind == 'sm' and num // 10 == major and num <= cap) or (kind == 'compute' and num <= cap):
            return True
    return False


def use_ext(op, tensor):
    """Decide whether ``op`` on ``tensor`` runs in the compiled extension (True) or pure torch (False)."""
    if state.backend != 'ext':
        if tensor.device.type == 'cuda' and state.ext is None:
            _warn_once('noext-cuda', f'pdmssd.ops: compiled extension not available ({state.ext_error}); CUDA '
                                     'tensors use the pure-torch ops on the GPU (slower)')
        return False
    if tensor.device.type == 'cpu':
        return True
    if tensor.device.type == 'cuda':
        ext = state.ext
        if not ext.has_cuda():
            _warn_once('nocuda', 'pdmssd.ops: the extension was built without CUDA kernels; CUDA tensors use '
                                 'the pure-torch ops on the GPU (slower). Rebuild with FORCE_CUDA=1 and '
                                 'TORCH_CUDA_ARCH_LIST set for your GPU.')
            return False
        if op not in ext.cuda_ops():
            if op in CUDA_KERNELS:   # the build lacks a kernel it should have: never a silent fallback
                _warn_once('missing:' + op, f'pdmssd.ops.{op}: the extension was built without its CUDA kernel; '
                                            'CUDA tensors use the pure-torch op (slower). Rebuild with '
                                            '`pip install -e .`')
            elif _first_time('info:' + op):   # by design (small ops): torch on the GPU is the implementation
                logger.info('pdmssd.ops.%s: no CUDA kernel by design, using the torch op on the GPU', op)
            return False
        dev = str(tensor.device)
        if dev not in state.arch_ok:
            state.arch_ok[dev] = _cuda_arch_ok(tensor.device)
            if not state.arch_ok[dev]:
                cap = '.'.join(map(str, torch.cuda.get_device_capability(tensor.device)))
                _warn_once('arch:' + dev, f'pdmssd.ops: the extension was compiled for {ext.cuda_arch_list()} but '
                                          f'this GPU is sm {cap} ("no kernel image is available"); using the '
                                          f'pure-torch ops. Rebuild with TORCH_CUDA_ARCH_LIST="{cap}" pip install -e .')
        return state.arch_ok[dev]
    return False
