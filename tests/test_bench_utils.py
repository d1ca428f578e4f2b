"""The benchmarks' shared helpers have one home each, named for what they are: tools/ scripts as modules
(tool_modules.py), small synthetic datasets (synthetic_frames.py), the metric's ceiling (metric_ceiling.py), tables
written into documents between markers (doc_tables.py), the commit (pdmssd/utils/provenance.py); and no script or
test puts tools/ on sys.path, where ``test``, ``train`` and ``export`` would shadow modules of those names."""
import os
import re
import sys

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import doc_tables  # noqa: E402
import overfit_ap  # noqa: E402
import tool_modules  # noqa: E402

BEGIN, END = '<!-- table: written by a script -->', '<!-- end of table -->'


def _sources(*tops):
    for top in tops:
        for folder, _, files in os.walk(os.path.join(REPO_ROOT, top)):
            for f in files:
                if f.endswith('.py'):
                    yield os.path.join(folder, f)


def test_each_helper_lives_in_the_module_named_for_it():
    import metric_ceiling
    import synthetic_frames
    from pdmssd.utils import provenance
    assert overfit_ap.load_tool is tool_modules.load_tool
    assert overfit_ap.make_frames is synthetic_frames.make_frames
    assert overfit_ap.gt_as_detections is metric_ceiling.gt_as_detections
    assert overfit_ap.git_commit is provenance.git_commit
    hits = [p for p in _sources('benchmarks') if re.search(r'^from overfit_ap import', open(p).read(), re.M)]
    assert hits == [], 'the memorisation check is no utility module'


def test_one_marker_table_writer():
    """Every benchmark that writes a table into a document between markers goes through doc_tables."""
    own = [os.path.relpath(p, REPO_ROOT) for p in _sources('benchmarks', 'tools')
           if re.search(r'\.count\((TABLE_)?BEGIN|\.count\(begin\)', open(p).read())]
    assert own == [os.path.join('benchmarks', 'doc_tables.py')]


def test_write_between_markers_keeps_the_text_around_and_names_a_file_without_markers(tmp_path):
    doc = tmp_path / 'doc.md'
    doc.write_text(f'head\n{BEGIN}\nold\n{END}\ntail\n')
    for _ in range(2):                                             # idempotent
        doc_tables.write_between_markers(str(doc), BEGIN, END, ['new 1', 'new 2'])
    assert doc.read_text() == f'head\n{BEGIN}\nnew 1\nnew 2\n{END}\ntail\n'
    for text in ('no markers\n', f'{END}\n{BEGIN}\n', f'{BEGIN}\n{BEGIN}\n{END}\n'):
        doc.write_text(text)
        with pytest.raises(ValueError, match='doc.md: needs exactly one line'):
            doc_tables.write_between_markers(str(doc), BEGIN, END, ['x'])
        assert doc.read_text() == text


def test_no_script_or_test_puts_tools_on_sys_path():
    pattern = re.compile(r"sys\.path.*['\"]tools['\"]")
    hits = [f'{os.path.relpath(p, REPO_ROOT)}:{i}' for p in _sources('benchmarks', 'tests', 'tools')
            for i, line in enumerate(open(p), 1) if pattern.search(line)]
    assert hits == []
    assert os.path.join(REPO_ROOT, 'tools') not in sys.path


def test_tools_load_under_a_private_name():
    mod = tool_modules.load_tool('export')
    assert mod.__name__ == 'pdmssd_tool_export' and 'export' not in sys.modules
