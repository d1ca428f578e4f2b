"""benchmarks/layout_check.py: the side-by-side table of the two layouts' finished accuracy runs."""
import json
import os
import sys

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import layout_check  # noqa: E402


def _result(root, layout, seed, car, real, minutes):
    res = root / layout / 'full_1200f_1200steps' / 'results' / f'ia_ssd_seed{seed}'
    res.mkdir(parents=True)
    (res / 'final.json').write_text(json.dumps({'metrics': {'Car_3d/moderate_R40': car,
                                                            'Pedestrian_3d/moderate_R40': None}}))
    (res / 'real_split.json').write_text(json.dumps({'real_split': {'ap': {'Car': {'3D strict': real,
                                                                                  'BEV loose': 10 * real}}}}))
    (res / 'train.json').write_text(json.dumps({'segments': [{'minutes': minutes / 2}] * 2, 'done': True}))


def test_table_pairs_the_layouts_with_their_seed_spread(tmp_path):
    _result(tmp_path, 'channels_first', 0, 30.0, 1.0, 10.0)
    _result(tmp_path, 'channels_first', 1, 40.0, 3.0, 12.0)
    _result(tmp_path, 'rows', 0, 35.5, 2.0, 8.0)          # seed 1 of rows not finished: left out, not zero
    (tmp_path / 'rows' / 'full_1200f_120steps').mkdir()   # another budget's work folder: ignored
    doc = tmp_path / 'layout_check.md'
    assert layout_check.main(['--out', str(tmp_path), '--doc', str(doc), '--report-only']) == 0
    text = doc.read_text()
    assert '| channels_first | ia_ssd | 1 | 40.0 | - | - | - | - | 3.0 | 30.0 | 12.0 |' in text
    assert '| **channels_first** | mean (min–max) | 2 runs | 35.0 (30.0–40.0) | - |' in text
    assert '| **rows** | mean (min–max) | 1 runs | 35.5 (35.5–35.5) |' in text
    assert 'PDMSSD_MLP_LAYOUT=rows python benchmarks/accuracy.py --models ia_ssd --steps 1200 --seeds 0 1' in text


def test_each_layout_runs_accuracy_on_one_shared_data_folder(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(layout_check.subprocess, 'run',
                        lambda cmd, env: calls.append((cmd, env['PDMSSD_MLP_LAYOUT'])) or
                        type('R', (), {'returncode': 0})())
    layout_check.main(['--out', str(tmp_path), '--doc', str(tmp_path / 'd.md'), '--seeds', '3', '--steps', '8'])
    assert [layout for _, layout in calls] == ['channels_first', 'rows']
    for cmd, layout in calls:
        assert cmd[cmd.index('--out') + 1] == str(tmp_path / layout) and cmd[cmd.index('--seeds') + 1] == '3'
        assert os.path.realpath(tmp_path / layout / 'data') == os.path.realpath(tmp_path / 'data')
