"""benchmarks/infer_bench.py: inference latency of this tree against a baseline revision, in fresh processes."""
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import infer_bench  # noqa: E402


def _preds(shift=0.0, n=3, labels=None):
    out = {}
    for what in infer_bench.INPUTS:
        out[f'{what}_boxes'] = np.arange(n * 7, dtype=np.float32).reshape(n, 7) + shift
        out[f'{what}_scores'] = np.linspace(0.9, 0.5, n).astype(np.float32) + shift / 10
        out[f'{what}_labels'] = np.ones(n, np.int64) if labels is None else labels
    return out


def test_prediction_delta_and_table():
    d = infer_bench.prediction_delta(_preds(), _preds(1e-3))
    assert d['real'][0] == pytest.approx(1e-3, rel=1e-2) and d['real'][1] == pytest.approx(1e-4, rel=1e-2)
    assert infer_bench.prediction_delta(_preds(), _preds(n=2))['real'] is None                 # one box fewer
    assert infer_bench.prediction_delta(_preds(), _preds(labels=np.array([1, 2, 1])))['synthetic'] is None
    rows = {'ia_ssd': {'baseline': [{'real': 0.30, 'synthetic': 0.10}, {'real': 0.20, 'synthetic': 0.12},
                                    {'real': 0.22, 'synthetic': 0.11}],
                       'this tree': [{'real': 0.20, 'synthetic': 0.10}] * 3,
                       'delta': {'real': (2e-6, 1e-7), 'synthetic': None}}}
    text = '\n'.join(infer_bench.table_lines(rows, {'repeats': 3, 'threads': 2, 'machine': 'm', 'load': 0.5,
                                                    'baseline': 'abc1234'}))
    assert '| ia_ssd | real | 220 | 200 | 1.10x | 2.0e-06 / 1.0e-07 |' in text
    assert '| ia_ssd | synthetic | 110 | 100 | 1.10x | different boxes |' in text
    assert 'median over 3 interleaved rounds' in text and '--baseline abc1234' in text


@pytest.mark.slow
@pytest.mark.subprocess
def test_children_of_a_baseline_worktree_and_this_tree_give_the_same_boxes(tmp_path):
    """HEAD as the baseline: a worktree with this tree's compiled ops (csrc/ unchanged); the two children
    predict the same boxes, each in its own process."""
    if not any(f.startswith('_ext') for f in os.listdir(os.path.join(REPO_ROOT, 'pdmssd', 'ops'))):
        pytest.skip('compiled extension not built')
    if subprocess.run(['git', '-C', REPO_ROOT, 'rev-parse', 'HEAD'], capture_output=True).returncode != 0:
        pytest.skip('not a git checkout')
    base = infer_bench.baseline_tree('HEAD', str(tmp_path))
    try:
        assert any(f.startswith('_ext') for f in os.listdir(os.path.join(base, 'pdmssd', 'ops')))
        outs = [str(tmp_path / 'a.npz'), str(tmp_path / 'b.npz')]
        times = [infer_bench.run_child(root, 'ia_ssd_cpu', 1, out) for root, out in zip((base, REPO_ROOT), outs)]
    finally:
        subprocess.run(['git', '-C', REPO_ROOT, 'worktree', 'remove', '--force', base], capture_output=True)
    assert all(0 < t[w] < 30 for t in times for w in infer_bench.INPUTS)
    d = infer_bench.prediction_delta(*(np.load(o) for o in outs))
    assert d['real'] is not None and d['real'][0] < 1e-5 and d['synthetic'] is not None


def test_pair_delta_pairs_detections_whose_scores_swap_order():
    """Two detections a rounding apart in score may come in either order: they are paired by position."""
    import torch
    from model_bench import pair_delta
    boxes = torch.tensor([[0.1, 8.4, -1.5, 4, 1.7, 1.5, 0.0], [70.2, 30.9, -1.6, 4, 1.7, 1.5, 1.0]])
    scores, labels = torch.tensor([0.9139, 0.9139001]), torch.tensor([1, 2])
    db, ds = pair_delta(boxes, scores, labels, boxes.flip(0) + 1e-6, scores.flip(0), labels.flip(0))
    assert db < 1e-5 and ds < 1e-6
    assert pair_delta(boxes, scores, labels, boxes, scores, torch.tensor([1, 1])) == (None, None)
    assert pair_delta(boxes, scores, labels, boxes[:1], scores[:1], labels[:1]) == (None, None)
