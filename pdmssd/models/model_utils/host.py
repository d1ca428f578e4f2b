"""Tensor values on the host: the point layout read once per batch before the device, and the few places a model
still reads a value.

Reading a CUDA tensor's value (``int(t)``, ``bool(t.any())``, ``.item()``) waits for the GPU. Some tensors have no
values at all: fake tensors (``torch._subclasses.fake_tensor.FakeTensorMode``: shape, dtype and device only;
tests/test_fake_cuda.py runs every shipped model on fake CUDA tensors) and the tensors of a graph traced for
``torch.export``. So:

* the batch layout (points per frame, frame-index range, NaN/Inf) is checked where the data is, on the host:
  :func:`point_layout`, called by ``pdmssd.models.load_data_to_device`` (``batch_dict['point_layout']``);
* a check that needs values is skipped where there are none (:func:`values_known`), and a branch that only skips a
  no-op is taken (:func:`may_be_true`);
* loss values and counts for the tb_dict are read with :func:`host_item` (NaN for fake tensors).
"""
from typing import NamedTuple

import numpy as np
import torch
from torch._subclasses.fake_tensor import is_fake


def values_known(t):
    """True when ``t``'s values can be read on the host: not a fake tensor, not a graph traced for torch.export.
    (Under torch.compile a read stays a read: dynamo breaks the graph there, as before.)"""
    if torch.compiler.is_exporting():
        return False
    return torch.compiler.is_compiling() or not is_fake(t)


def may_be_true(mask):
    """``bool(mask.any())``, or True where the values are unknown: for branches that skip work which changes nothing
    when the mask is all False (so taking the branch is always correct)."""
    return not values_known(mask) or bool(mask.any())


def host_item(x):
    """A one-element tensor's value as a python number (``.item()``: int or float) for the tb_dict; NaN for a
    tensor without values; numbers pass through."""
    if not isinstance(x, torch.Tensor):
        return x
    return x.detach().item() if values_known(x) else float('nan')


class PointLayout(NamedTuple):
    """How the rows of ``batch_dict['points']`` split into frames (read on the host)."""
    counts: np.ndarray      # (B,) int64 points per frame
    frames_sorted: bool     # rows are ordered by frame index (as collate_batch writes them)
    nonfinite: tuple = None  # (batch index of the first frame with NaN/Inf rows, such rows in it) or None

    @property
    def rows(self):
        return int(self.counts.sum())


def point_layout(points, batch_size, frame_ids=None, where='load_data_to_device', finite=True):
    """Check the frame column and values of (sum N, 1 + C) host points and return their :class:`PointLayout`.

    Args:
        points: numpy array or CPU tensor, frame index in column 0.
        batch_size: B; every frame index must lie in [0, B).
        frame_ids: optional (B,) frame names for the error messages.
        where: who checks (the prefix of the messages).
        finite: raise for NaN/Inf rows; False records them in ``nonfinite`` for the model to judge
            (``load_data_to_device``: a detector may let its NaN guard handle them).
    Raises:
        ValueError: a frame index outside [0, B), or (``finite``) NaN/Inf in a row, naming the first such frame.
    """
    pts = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    B = int(batch_size)
    bidx = pts[:, 0].astype(np.int64)             # as the model's .long(): truncation
    if len(bidx) and (bidx.min() < 0 or bidx.max() >= B):
        raise ValueError(f'{where}: frame indices in points[:, 0] span [{bidx.min()}, {bidx.max()}] but batch_size '
                         f'is {B}')
    bad = ~np.isfinite(pts[:, 1:]).all(axis=1)
    nonfinite = None
    if bad.any():
        b = int(bidx[bad][0])
        nonfinite = (b, int((bad & (bidx == b)).sum()))
    counts = np.bincount(bidx, minlength=B).astype(np.int64)
    layout = PointLayout(counts, bool(len(bidx) < 2 or (bidx[1:] >= bidx[:-1]).all()), nonfinite)
    if finite:
        check_finite(layout, frame_ids, where)
    return layout


def check_finite(layout, frame_ids=None, where='load_data_to_device'):
    """ValueError naming the first frame of ``layout`` with NaN/Inf rows (``layout.nonfinite``), if any."""
    if layout.nonfinite is not None:
        b, n = layout.nonfinite
        name = str(frame_ids[b]) if frame_ids is not None else str(b)
        raise ValueError(f'{where}: frame {name!r} (batch index {b}) has {n} points with NaN/Inf coordinates or '
                         f'features')
