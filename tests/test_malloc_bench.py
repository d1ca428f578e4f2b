"""benchmarks/malloc_bench.py: the allocator setting measured in fresh processes, and its section of
docs/performance.md, which benchmarks/model_bench.py carries over when it rewrites the file."""
import os
import platform
import sys

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import malloc_bench  # noqa: E402
from model_bench_report import MALLOC_BEGIN, MALLOC_END, allocator_section  # noqa: E402


def test_table_has_each_case_with_its_ratio():
    rows = {('ia_ssd', 'real'): {'default': 0.2, 'keep': 0.16}, ('ia_ssd_cpu', 'train'): {'default': 0.1, 'keep': 0.1}}
    text = '\n'.join(malloc_bench.table_lines(rows, {'repeats': 3, 'threads': 2, 'machine': 'm', 'load': 0.3}))
    assert '| ia_ssd | inference path, real frame 000008 | 200 | 160 | 1.25x |' in text
    assert '| ia_ssd_cpu | training step, batch 2, one fixed batch | 100 | 100 | 1.00x |' in text
    assert 'median over 3 interleaved rounds' in text


def test_section_carries_the_table_of_the_document(tmp_path):
    doc = tmp_path / 'performance.md'
    assert 'Not measured yet' in '\n'.join(allocator_section(str(doc)))   # no file yet
    doc.write_text('# old\n\n' + '\n'.join(allocator_section(None)) + '\n')
    from doc_tables import write_between_markers
    write_between_markers(str(doc), MALLOC_BEGIN, MALLOC_END, ['| a | b |', '|---|---|'])
    lines = allocator_section(str(doc))
    i = lines.index(MALLOC_BEGIN)
    assert lines[i + 1:i + 3] == ['| a | b |', '|---|---|'] and lines[i + 3] == MALLOC_END


@pytest.mark.subprocess
@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='keep_freed_memory sets glibc malloc parameters')
def test_a_child_measures_in_its_own_process():
    s = malloc_bench.run_child('keep', 'ia_ssd_cpu', 'train', 1)
    assert 0 < s < 60
