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


def test_the_three_full_size_models_are_timed_beside_the_papers_fps():
    """Defaults: IA-SSD, PDM-SSD(A), PDM-SSD(J) at batch 1 and 16 on 16384 points; the batch-1 FPS is printed
    beside the paper's (Table 8: 84 / 84 / 68 on an RTX 3090)."""
    tool = load_tool('gpu_check')
    assert tool.DEFAULT_CONFIGS == ['ia_ssd', 'pdm_ssd_aux', 'pdm_ssd']
    assert tool.PAPER_FPS == {'ia_ssd': 84, 'pdm_ssd_aux': 84, 'pdm_ssd': 68}
    row = tool.inference_row('pdm_ssd', 0.02, 0.16, 16)
    assert row == ('pdm_ssd inference', 'ok', 'batch 1: 20.0 ms = 50.0 FPS (paper: 68 FPS on an RTX 3090); '
                                              'batch 16: 100.0 frames/s')
    assert 'paper' not in tool.inference_row('ia_ssd_cpu', 0.1, 0.2, 2)[2]
    text = open(os.path.join(REPO_ROOT, 'tools', 'gpu_check.sh')).read()
    assert 'tests/test_fake_cuda.py tests/test_cuda_emu.py' in text and 'tests/test_ops_cuda.py' in text
