"""Deterministic, batch-invariant sums of rows that share a target index (scatter-add without atomics).

``index_put_(accumulate=True)`` and ``scatter_add_`` may add the rows of one target in any order: on CPU with more
than one thread and from 32768 elements on, torch takes a parallel path, and on CUDA atomics. The float32 sums
then differ in the last bits from run to run and between a frame alone and the same frame in a batch. Here the
rows are sorted by target once (a stable sort, so rows of one target keep their input order) and every target's
rows are summed one after the other in that order: the same rows in the same order give the same bits, whatever
the thread count, the load or the other frames of the batch.

    plan = SegmentPlan(index, num_segments)      # sort once ...
    feats = plan.sum(values)                      # ... reduce any number of (R, C) value tensors
    count = plan.count(dtype)                     # rows per target, exact
"""
import torch
from torch.autograd.function import once_differentiable
from torch.fx.experimental.symbolic_shapes import guard_or_true


class _SortedSegmentSum(torch.autograd.Function):
    """Forward: per-segment sums in row order. Backward: every row receives its target's gradient (a gather)."""

    @staticmethod
    def forward(ctx, values, plan):
        ctx.plan = plan
        out = values.new_zeros((plan.num_segments,) + values.shape[1:])
        if guard_or_true(plan.order.numel() != 0):   # traced: an unknown size takes this path, correct for 0 too
            out[plan.targets] = torch.segment_reduce(values[plan.order], 'sum', lengths=plan.lengths, axis=0,
                                                     unsafe=True)   # distinct targets: an order-free write
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        plan = ctx.plan
        g = grad.new_zeros((plan.num_rows,) + grad.shape[1:])
        g[plan.order] = grad[plan.row_target]     # rows that were left out (index < 0) get no gradient
        return g, None


class SegmentPlan:
    """The sort of one index vector, reusable for several value tensors.

    Args:
        index: (R,) long target of every row, in [0, num_segments); rows with a negative index are left out.
        num_segments: number of output rows.
    """

    def __init__(self, index, num_segments):
        if index.dim() != 1:
            raise ValueError(f'SegmentPlan: index must be 1-D, got shape {tuple(index.shape)}')
        self.num_rows = index.numel()
        # a SymInt stays one inside a traced graph (export: the number of occupied cells depends on the data)
        self.num_segments = num_segments if isinstance(num_segments, torch.SymInt) else int(num_segments)
        keep = index >= 0
        # negative (dropped) rows are moved past every real target so that they sort last and can be cut off
        key = torch.where(keep, index, torch.full_like(index, self.num_segments))
        order = torch.argsort(key, stable=True)
        num_kept = keep.sum().item()      # int in eager; a data-dependent size when traced
        self.order = order.narrow(0, 0, num_kept)   # = order[:num_kept]; AOTInductor mis-generates that slice
        self.row_target = key[self.order]
        self.targets, lengths = torch.unique_consecutive(self.row_target, return_counts=True)
        self.lengths = lengths

    def sum(self, values):
        """(R, ...) values -> (num_segments, ...) sums of the rows of each target (0 where none); differentiable."""
        if values.shape[0] != self.num_rows:
            raise ValueError(f'SegmentPlan.sum: values have {values.shape[0]} rows, the index has {self.num_rows}')
        return _SortedSegmentSum.apply(values, self)

    def count(self, dtype=torch.float32):
        """(num_segments,) number of rows of each target, as ``dtype``."""
        out = torch.zeros(self.num_segments, dtype=dtype, device=self.lengths.device)
        out[self.targets] = self.lengths.to(dtype)
        return out
