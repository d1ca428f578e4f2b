"""benchmarks/model_bench.py --quick runs end to end on a tiny input and writes its markdown report."""
import os
import sys

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import model_bench as mb  # noqa: E402


def test_quick_run_writes_the_report(tmp_path):
    out = tmp_path / 'performance.md'
    # the allocator table of benchmarks/malloc_bench.py lives in the same file: a rewrite keeps it
    out.write_text('\n'.join(mb.allocator_section(None)).replace('Not measured yet', '| kept table |'))
    res = mb.main(['--quick', '--points', '1024', '--batch', '2', 'ia_ssd_cpu', '--out', str(out),
                   '--train-data', str(tmp_path / 'frames')])
    text = out.read_text()
    for heading in ('# Performance', '## Inference, batch 1', '## Batch and threads', '## Input size',
                    '## Training step', 'Target (inference / floor', 'The training target'):
        assert heading in text, heading
    assert '## Allocator: glibc keeps freed memory' in text and '| kept table |' in text
    assert '- machine: ' in text and '- command: `python benchmarks/model_bench.py --quick' in text
    (row,) = res['inference']
    assert row['db'] is not None and row['db'] < 1e-3 and row['ds'] < 1e-4   # same predictions
    assert row['dense'] > row['executed'] > 0 and row['new_ms'] > 0 and row['rate'] > 0
    (train,) = res['train']
    assert all(train[f'{v}_fps'] > 0 for v in ('reference', 'channels_first', 'default', 'with_data'))
    assert train['compiled_fps'] is None            # --quick skips the compile (tests/test_train_compile.py)
    assert 'on its fixed batch (so this ratio also pays for the data pipeline): ia_ssd_cpu ' in text
