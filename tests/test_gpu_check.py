"""tools/gpu_check.sh and its python half, as far as a machine without a GPU can run them."""
import os
import subprocess
import sys

import pytest
import torch

from conftest import REPO_ROOT, load_tool

NO_CUDA = not torch.cuda.is_available()


@pytest.mark.skipif(not NO_CUDA, reason='a GPU is present: the script would run the real check')
def test_script_skips_cleanly_without_cuda():
    env = dict(os.environ, PDMSSD_PYTHON=sys.executable)
    r = subprocess.run(['bash', os.path.join(REPO_ROOT, 'tools', 'gpu_check.sh')], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert '[gpu_check] SKIP: ' in r.stdout
    reason = r.stdout.split('SKIP: ', 1)[1]
    assert 'CPU-only' in reason or 'no GPU' in reason or 'nvcc' in reason


@pytest.mark.skipif(not NO_CUDA, reason='a GPU is present')
def test_model_checks_report_skip_without_cuda(tmp_path, capsys):
    tool = load_tool('gpu_check')
    rows = tmp_path / 'rows.tsv'
    rows.write_text('CUDA build\tok\tarchs 9.0, 60 s\n')
    assert tool.main(['--summary-in', str(rows), '--out', str(tmp_path / 's.txt')]) == 0
    text = (tmp_path / 's.txt').read_text()
    assert 'CUDA build' in text and 'models on GPU' in text and 'SKIP' in text


def test_model_checks_run_on_cpu(tmp_path):
    """The timing and AMP code paths (bfloat16 autocast on CPU) on a tiny input."""
    tool = load_tool('gpu_check')
    out = tmp_path / 's.txt'
    assert tool.main(['--device', 'cpu', '--configs', 'ia_ssd_cpu', '--points', '1024', '--repeats', '1',
                      '--warmup', '0', '--big-batch', '2', '--amp-steps', '1', '--out', str(out)]) == 0
    text = out.read_text()
    assert 'ia_ssd_cpu inference  ok' in text and 'ia_ssd_cpu AMP train' in text and 'FAIL' not in text
