"""The deterministic segment sum of height compression / point projection: exact row-order sums whatever the
thread count, batch invariance, gradients, rows left out; and the PDM neck built on it is bitwise repeatable."""
import contextlib

import numpy as np
import pytest
import torch

from pdmssd.models.model_utils.segment_sum import SegmentPlan


@contextlib.contextmanager
def _threads(n):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _row_order_sums(values, index, num_segments):
    """Reference: every segment's rows added one after the other in float32 (np.add.accumulate is sequential)."""
    v, ix = values.numpy(), index.numpy()
    out = np.zeros((num_segments,) + v.shape[1:], np.float32)
    for s in range(num_segments):
        if (ix == s).any():
            out[s] = np.add.accumulate(v[ix == s], axis=0)[-1]
    return torch.from_numpy(out)


def test_sums_are_exactly_row_order_with_two_threads():
    """400k rows into 7 targets: a parallel scatter-add (index_put_ accumulate) adds them in another order."""
    g = torch.Generator().manual_seed(0)
    values = torch.randn(400_000, 2, generator=g) * 100
    index = torch.randint(0, 7, (400_000,), generator=g)
    ref = _row_order_sums(values, index, 8)             # target 7 has no row: 0
    with _threads(2):
        plan = SegmentPlan(index, 8)
        assert torch.equal(plan.sum(values), ref)
        assert torch.equal(plan.count(), torch.bincount(index, minlength=8).float())


def test_a_prefix_of_rows_sums_alone_as_in_the_batch():
    """Frame 0's rows first, then frame 1's with other targets: frame 0's sums do not depend on frame 1."""
    g = torch.Generator().manual_seed(1)
    v0, v1 = torch.randn(200_000, 2, generator=g) * 100, torch.randn(100_000, 2, generator=g) * 100
    i0, i1 = torch.randint(0, 5, (200_000,), generator=g), torch.randint(5, 9, (100_000,), generator=g)
    with _threads(2):
        alone = SegmentPlan(i0, 5).sum(v0)
        both = SegmentPlan(torch.cat([i0, i1]), 9).sum(torch.cat([v0, v1]))
    assert torch.equal(both[:5], alone)


def test_rows_left_out_and_gradient():
    index = torch.tensor([2, -1, 0, 2, -1, 2])
    values = torch.arange(12, dtype=torch.float64).reshape(6, 2).requires_grad_(True)
    plan = SegmentPlan(index, 4)
    out = plan.sum(values)
    assert out.tolist() == [[4, 5], [0, 0], [0 + 6 + 10, 1 + 7 + 11], [0, 0]]
    assert plan.count().tolist() == [1, 0, 3, 0]
    torch.autograd.gradcheck(lambda v: SegmentPlan(index, 4).sum(v), (values,))
    weight = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]], dtype=torch.float64)
    (out * weight).sum().backward()
    assert values.grad.tolist() == [[5, 6], [0, 0], [1, 2], [5, 6], [0, 0], [5, 6]]


def test_no_rows_and_bad_shapes():
    plan = SegmentPlan(torch.full((3,), -1), 2)
    assert torch.equal(plan.sum(torch.ones(3, 4)), torch.zeros(2, 4))
    with pytest.raises(ValueError, match='1-D'):
        SegmentPlan(torch.zeros(2, 2, dtype=torch.long), 3)
    with pytest.raises(ValueError, match='rows'):
        plan.sum(torch.ones(4, 4))


def test_pdm_neck_is_bitwise_repeatable_with_two_threads():
    """Full-width neck (F4 256 x 256, 5 x 5 element, 176 x 200 grid): same input, same bits, every run."""
    from pdmssd.models.necks.pdm_neck import PDMNeck
    torch.manual_seed(0)
    neck = PDMNeck({'MODE': 'joint'}, 256, 3, [0, -40, -3, 70.4, 40, 1]).eval()
    g = torch.Generator().manual_seed(2)
    xyz = torch.rand(1, 256, 3, generator=g) * torch.tensor([70.4, 80.0, 4.0]) + torch.tensor([0.0, -40.0, -3.0])
    xyz[:, ::2, :2] = xyz[:, ::2, :2] * 0.01 + 10.0             # every other point in one cell: a long sum
    feats = torch.randn(1, 256, 256, generator=g)
    with _threads(2), torch.no_grad():
        runs = [neck({'f4_xyz': xyz, 'f4_features': feats}) for _ in range(3)]
    for r in runs[1:]:
        for k in ('pdm_bev_features', 'pdm_bev_z', 'pdm_heatmap'):
            assert torch.equal(r[k], runs[0][k]), k
