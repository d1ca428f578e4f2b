"""Seeding, deterministic mode, RNG state capture and the training logger.

Reproducibility contract (see docs/training.md):
* :func:`set_random_seed` seeds Python, numpy and torch on every device.
* :func:`set_deterministic` turns on ``torch.use_deterministic_algorithms`` (and the cuDNN / cuBLAS settings
  it needs); ops without a deterministic kernel then raise instead of silently differing run to run.
* :func:`get_rng_state` / :func:`set_rng_state` capture and restore every global RNG as plain tensors and
  ints, so a checkpoint holding them loads with ``torch.load(weights_only=True)``.
* :func:`derive_seed` mixes (seed, rank, epoch, worker id, ...) into one seed; ``pdmssd.datasets.worker_init_fn``
  seeds dataloader workers with it instead of the identical numpy state forked workers would otherwise share.
"""
import logging
import os
import platform
import random
import sys

import numpy as np
import torch


def cpu_model_name():
    """The CPU's model name from /proc/cpuinfo (platform's guess where that file does not exist)."""
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


_BLAS = None   # the ThreadpoolController of numpy_blas_limit, made on first use


def numpy_blas_limit(threads=1):
    """Context manager: numpy's BLAS (the OpenBLAS numpy ships) runs on at most ``threads`` threads inside it.

    The data pipeline's matmuls are small (points (N, 3) by a 3 x 3 rotation). More BLAS threads gain nothing
    there, and after each call OpenBLAS's workers keep spinning for a while on the cores that torch's intra-op
    threads need next: on 2 cores that made a training step of ia_ssd_cpu 1.5x slower (docs/training.md).
    torch's own BLAS is not touched."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=threads, user_api='blas')


KEEP_FREED_BYTES = 1 << 30   # glibc's mmap and trim thresholds under keep_freed_memory
MALLOC_ENV = ('MALLOC_MMAP_THRESHOLD_', 'MALLOC_TRIM_THRESHOLD_', 'GLIBC_TUNABLES')   # the user's own malloc settings
_KEPT = [False]


def keep_freed_memory():
    """Let glibc's malloc keep freed memory for the next allocation instead of handing it back to the system.

    By default glibc serves an allocation above its mmap threshold (adaptive, at most 32 MiB) with a fresh mapping
    and unmaps it when it is freed, so every forward pass faults in the pages of its large activations again: one
    page fault per 4 KiB, several milliseconds per pass for the (8192, 1024) output of the last SA layer's widest
    matmul alone. With both thresholds at ``KEEP_FREED_BYTES`` the heap keeps the memory and the next pass reuses
    it (``benchmarks/malloc_bench.py`` measures the gain, docs/performance.md). The cost: the process's resident
    memory stays at its peak instead of shrinking between passes.

    Process-wide, once; ``tools/train.py``, ``tools/test.py``, ``tools/demo.py`` and ``pdmssd.api.Detector`` call
    it. Returns whether it changed the setting: not where the C library is not glibc, not when the environment
    already sets one of ``MALLOC_ENV`` (the user's own choice) and not with ``PDMSSD_KEEP_FREED_MEMORY=0``."""
    if _KEPT[0] or os.environ.get('PDMSSD_KEEP_FREED_MEMORY', '1') == '0' or platform.libc_ver()[0] != 'glibc':
        return False
    if any(k in os.environ for k in MALLOC_ENV):
        return False
    import ctypes
    libc = ctypes.CDLL(None)
    m_trim_threshold, m_mmap_threshold = -1, -3   # mallopt parameter numbers of <malloc.h>
    _KEPT[0] = bool(libc.mallopt(m_mmap_threshold, KEEP_FREED_BYTES)) and bool(
        libc.mallopt(m_trim_threshold, KEEP_FREED_BYTES))
    return _KEPT[0]


def set_random_seed(seed):
    """Seed Python's ``random``, numpy's global RNG and torch (CPU and every CUDA device)."""
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)   # also seeds all CUDA devices


def set_deterministic(enabled=True):
    """Make torch pick deterministic kernels (error on ops that have none); ``False`` undoes it.

    On CUDA this also disables cuDNN autotuning and sets ``CUBLAS_WORKSPACE_CONFIG`` (must happen before the
    first cuBLAS call). Atomic-add based custom ops (if any) stay non-deterministic on GPU; see docs/training.md.
    """
    if enabled:
        os.environ.setdefault('CUBLAS_WORKSPACE_CONFIG', ':4096:8')
    torch.use_deterministic_algorithms(bool(enabled), warn_only=False)
    torch.backends.cudnn.deterministic = bool(enabled)
    if enabled:   # autotuning picks kernels by timing, i.e. differently run to run
        torch.backends.cudnn.benchmark = False


def derive_seed(*parts):
    """A 63-bit seed mixed from integers (SplitMix64 steps): distinct inputs give unrelated seeds."""
    x = 0x9E3779B97F4A7C15
    mask = (1 << 64) - 1
    for p in parts:
        x = (x ^ (int(p) & mask)) & mask
        x = (x + 0x9E3779B97F4A7C15) & mask
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        x = z ^ (z >> 31)
    return x >> 1


# ----------------------------------------------------------------------------------------- RNG states
def _np_state_to_plain(state):
    name, keys, pos, has_gauss, cached = state
    return {'name': name, 'keys': torch.from_numpy(np.asarray(keys, dtype=np.int64)), 'pos': int(pos),
            'has_gauss': int(has_gauss), 'cached_gaussian': float(cached)}


def _np_state_from_plain(d):
    return (d['name'], d['keys'].numpy().astype(np.uint32), d['pos'], d['has_gauss'], d['cached_gaussian'])


def get_rng_state():
    """Every global RNG as a dict of tensors / ints (safe for ``torch.load(weights_only=True)``)."""
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        'python': {'version': py_version, 'internal': torch.tensor(py_internal, dtype=torch.int64),
                   'gauss_next': py_gauss},
        'numpy': _np_state_to_plain(np.random.get_state()),
        'torch': torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state['cuda'] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state):
    """Restore what :func:`get_rng_state` captured (CUDA states only when CUDA is available)."""
    py = state['python']
    random.setstate((py['version'], tuple(int(v) for v in py['internal'].tolist()), py['gauss_next']))
    np.random.set_state(_np_state_from_plain(state['numpy']))
    torch.set_rng_state(state['torch'])
    if 'cuda' in state and torch.cuda.is_available():
        cuda_states = state['cuda']
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)
        else:   # another machine: seed what exists from the first saved state rather than fail
            for i in range(torch.cuda.device_count()):
                torch.cuda.set_rng_state(cuda_states[min(i, len(cuda_states) - 1)], i)


def pick_rng_state(saved, rank):
    """The state of ``rank`` in what a checkpoint stored: :func:`get_rng_state`'s dict, or ``{'per_rank': [...]}``
    under DDP (a rank beyond the saved ones takes rank 0's). None stays None."""
    if saved is None:
        return None
    if 'per_rank' in saved:
        states = saved['per_rank']
        return states[rank] if rank < len(states) else states[0]
    return saved


# ----------------------------------------------------------------------------------------- logging
def create_logger(log_file=None, rank=0, level=logging.INFO, name='pdmssd'):
    """Logger writing to stdout and, on rank 0, to ``log_file``; other ranks only log errors.

    Calling it again replaces the handlers (so tests and repeated ``main()`` calls don't duplicate lines).
    """
    logger = logging.getLogger(name)
    logger.setLevel(level if rank == 0 else logging.ERROR)
    logger.propagate = False
    for h in list(logger.handlers):
        logger.removeHandler(h)
        h.close()
    fmt = logging.Formatter('%(asctime)s  %(levelname)5s  %(message)s')
    console = logging.StreamHandler(sys.stdout)
    console.setFormatter(fmt)
    logger.addHandler(console)
    if log_file is not None and rank == 0:
        os.makedirs(os.path.dirname(os.path.abspath(log_file)), exist_ok=True)
        fh = logging.FileHandler(log_file)
        fh.setFormatter(fmt)
        logger.addHandler(fh)
    return logger


def log_config_to_file(cfg, logger, prefix='cfg'):
    """Log every leaf of a (nested) config as ``prefix.A.B: value``, OpenPCDet style."""
    for key, val in cfg.items():
        if isinstance(val, dict):
            log_config_to_file(val, logger, prefix=f'{prefix}.{key}')
        else:
            logger.info(f'{prefix}.{key}: {val}')
