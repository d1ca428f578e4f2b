"""Argument checks shared by the ops: bad input raises a ValueError naming the op and the argument."""
import torch

FLOATS = (torch.float32, torch.float64)


def check_tensor(op, name, t, ndim=None, last=None, dtypes=None):
    """Check that ``t`` is a tensor with ``ndim`` dims, last dim ``last`` and a dtype in ``dtypes``."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f'{op}: argument {name!r} must be a torch.Tensor, got {type(t).__name__}')
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f'{op}: argument {name!r} must have {ndim} dims, got shape {tuple(t.shape)}')
    if last is not None and t.shape[-1] != last:
        raise ValueError(f'{op}: argument {name!r} must have last dim {last}, got shape {tuple(t.shape)}')
    if dtypes is not None and t.dtype not in dtypes:
        allowed = ', '.join(str(d).replace('torch.', '') for d in dtypes)
        raise ValueError(f'{op}: argument {name!r} must be {allowed}, got {str(t.dtype).replace("torch.", "")}')
    return t


def check_same(op, names, tensors, what=('device', 'dtype')):
    """All ``tensors`` share device (and dtype); ``names`` name them in the error."""
    first = tensors[0]
    for n, t in zip(names[1:], tensors[1:]):
        for attr in what:
            if getattr(t, attr) != getattr(first, attr):
                raise ValueError(f'{op}: argument {n!r} has {attr} {getattr(t, attr)} but {names[0]!r} has '
                                 f'{attr} {getattr(first, attr)}')


def check_batch(op, names, tensors):
    b = tensors[0].shape[0]
    for n, t in zip(names[1:], tensors[1:]):
        if t.shape[0] != b:
            raise ValueError(f'{op}: batch size of {n!r} ({t.shape[0]}) differs from {names[0]!r} ({b})')


def check_finite(op, name, t):
    if t.numel() and not bool(torch.isfinite(t).all()):
        raise ValueError(f'{op}: argument {name!r} contains NaN or Inf')


def check_int(op, name, v, minimum=0):
    if isinstance(v, torch.SymInt):   # a size inside a traced graph (export, dynamic shapes): checked there
        torch._check(v >= minimum, lambda: f'{op}: argument {name!r} must be >= {minimum}')
        return v
    if isinstance(v, bool) or not isinstance(v, int):
        try:
            import numpy as np
            ok = isinstance(v, np.integer)
        except ImportError:  # pragma: no cover
            ok = False
        if not ok:
            raise ValueError(f'{op}: argument {name!r} must be an int, got {type(v).__name__}')
    v = int(v)
    if v < minimum:
        raise ValueError(f'{op}: argument {name!r} must be >= {minimum}, got {v}')
    return v


def check_index(op, name, idx, n):
    """Indices must lie in [0, n); an out-of-range index would read garbage in a kernel."""
    check_tensor(op, name, idx, dtypes=(torch.int64, torch.int32))
    if idx.numel():
        lo, hi = int(idx.min()), int(idx.max())
        if lo < 0 or hi >= n:
            raise ValueError(f'{op}: argument {name!r} holds indices in [{lo}, {hi}] but must lie in [0, {n})')
