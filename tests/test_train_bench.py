"""benchmarks/train_bench.py: seconds per step of tools/train.py for this tree and a git revision, side by side."""
import os
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import train_bench  # noqa: E402

SCRIPT = os.path.join(REPO_ROOT, 'benchmarks', 'train_bench.py')
LOG = """2026-12-23 21:33:30,000   INFO  epoch 1 it 20: loss=9.5 lr=4.7e-04 time=0.20s
epoch 2/20:   2%|  | 1/60 [00:00<00:12,  4.73it/s]2026-12-23 21:33:34,960   INFO  epoch 2 it 40: loss=7.1982 lr=4.7e-04
2026-12-23 21:33:34,990   INFO  saved /tmp/x/ckpt/checkpoint_iter_40.pth
2026-12-23 21:33:39,360   INFO  epoch 2 it 60: loss=5.9021 lr=5.667e-04 grad_norm=42.139
2026-12-23 21:33:43,664   INFO  stopping early (max_iters) at TrainState(epoch=1, it=100, batch_in_epoch=40)
"""


def test_step_times_read_the_intervals_between_log_lines():
    times = train_bench.step_times(LOG)
    # the line after a progress bar (carriage-return output) does not start the log line: it is not counted
    assert [(s, round(t, 4), loss) for s, t, loss in times] == [(60, round(9.36 / 40, 4), 5.9021)]
    assert train_bench.step_times('') == []


def test_table_gives_every_round_the_medians_and_the_ratios():
    rounds = {('baseline (abc)', 2): [(0.30, 5.0), (0.20, 5.0), (0.25, 5.0)],
              ('baseline (abc)', 1): [(0.20, 5.0), (0.20, 5.0), (0.20, 5.0)],
              ('this tree', 2): [(0.10, 5.0), (0.2, 5.0), (0.125, 5.0)],
              ('this tree', 1): [(0.1, 5.0), (0.1, 5.0), (0.1, 5.0)]}
    meta = {'cfg': 'c.yaml', 'steps': 140, 'threads': [2, 1], 'repeats': 3, 'frames': 'd', 'machine': 'm',
            'load': 0.5, 'baseline_label': 'baseline (abc)'}
    text = '\n'.join(train_bench.table_lines(rounds, meta))
    assert '| baseline (abc) | 2 | 0.300 · 0.200 · 0.250 | 0.250 |' in text
    assert '| this tree | 2 | 0.100 · 0.200 · 0.125 | 0.125 |' in text
    assert '- 2 threads: **2.00x**' in text and '- 1 thread: **2.00x**' in text
    assert 'fastest thread count (1) against the baseline at 2: **2.50x**' in text


@pytest.mark.slow
@pytest.mark.subprocess
def test_train_bench_against_head_runs_both_and_removes_its_worktree(tmp_path):
    if subprocess.run(['git', '-C', REPO_ROOT, 'rev-parse', 'HEAD'], capture_output=True).returncode != 0:
        pytest.skip('not a git checkout')
    doc = tmp_path / 'doc.md'
    doc.write_text(f'before\n{train_bench.DOC_BEGIN}\nold\n{train_bench.DOC_END}\nafter\n')
    proc = subprocess.run([sys.executable, SCRIPT, '--baseline', 'HEAD', '--frames', '8', '--steps', '60',
                           '--repeats', '1', '--threads', '1', '--data', str(tmp_path / 'data'), '--make-data',
                           '--doc', str(doc)],
                          capture_output=True, text=True, timeout=900, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert '| baseline (' in proc.stdout and '| this tree |' in proc.stdout and 'x** the baseline' in proc.stdout
    text = doc.read_text()
    assert text.startswith('before\n') and text.endswith('after\n') and 'old' not in text and '| this tree |' in text
    listed = subprocess.run(['git', '-C', REPO_ROOT, 'worktree', 'list'], capture_output=True, text=True).stdout
    assert 'train_bench_' not in listed
