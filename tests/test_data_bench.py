"""benchmarks/data_bench.py: times the training frames of this tree and of a git revision and checks that both
produce the same frames."""
import os
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

SCRIPT = os.path.join(REPO_ROOT, 'benchmarks', 'data_bench.py')


@pytest.mark.slow
@pytest.mark.subprocess
def test_data_bench_against_head_reports_identical_frames(tmp_path):
    if subprocess.run(['git', '-C', REPO_ROOT, 'rev-parse', 'HEAD'], capture_output=True).returncode != 0:
        pytest.skip('not a git checkout')
    env = dict(os.environ, OMP_NUM_THREADS='1')
    data = tmp_path / 'data'
    proc = subprocess.run([sys.executable, SCRIPT, '--frames', '3', '--repeats', '1', '--data', str(data),
                           '--make-data'], capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert '| baseline (' in out and '| this tree |' in out and '| speed-up |' in out
    assert 'identical frames (points, boxes, names) in every run: yes' in out
    listed = subprocess.run(['git', '-C', REPO_ROOT, 'worktree', 'list'], capture_output=True, text=True).stdout
    assert 'data_bench_' not in listed            # the temporary worktree is removed
