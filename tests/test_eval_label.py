"""KITTI label_2 text IO: read / write / round trip / errors."""
import os

import numpy as np
import pytest

from pdmssd.datasets.kitti.kitti_label import (annos_from_lines, annos_to_lines, empty_annos, read_label,
                                              write_label)

LABEL_008 = os.path.join(os.path.dirname(__file__), 'data', 'eval', '000008.txt')


def test_read_000008_fields_and_order():
    a = read_label(LABEL_008)
    assert len(a['name']) == 10
    assert list(a['name'][:6]) == ['Car'] * 6 and list(a['name'][6:]) == ['DontCare'] * 4
    assert a['bbox'].shape == (10, 4) and a['dimensions'].shape == (10, 3) and a['location'].shape == (10, 3)
    # first row: "Car 0.88 3 -0.69 0.00 192.37 402.31 374.00 1.60 1.57 3.23 -2.70 1.74 3.68 -1.29"
    np.testing.assert_allclose(a['dimensions'][0], [3.23, 1.60, 1.57])  # l, h, w
    np.testing.assert_allclose(a['location'][0], [-2.70, 1.74, 3.68])
    np.testing.assert_allclose(a['bbox'][0], [0.00, 192.37, 402.31, 374.00])
    assert a['truncated'][0] == 0.88 and a['occluded'][0] == 3 and a['alpha'][0] == -0.69
    assert a['rotation_y'][0] == -1.29
    assert np.all(a['score'] == -1.0)
    assert a['occluded'][6] == -1 and a['location'][6, 0] == -1000


def test_round_trip_is_byte_identical(tmp_path):
    a = read_label(LABEL_008)
    out = tmp_path / 'x.txt'
    write_label(out, a)
    assert out.read_text() == open(LABEL_008).read()


def test_scores_give_16_columns_and_read_back(tmp_path):
    a = read_label(LABEL_008)
    a['score'] = np.linspace(0.9, 0.1, 10)
    out = tmp_path / 'sub' / 'y.txt'
    write_label(out, a)
    lines = out.read_text().splitlines()
    assert all(len(ln.split(' ')) == 16 for ln in lines)
    assert '  ' not in out.read_text()
    b = read_label(out)
    np.testing.assert_allclose(b['score'], a['score'], atol=5e-5)
    np.testing.assert_allclose(b['dimensions'], a['dimensions'])
    assert len(annos_to_lines(a, with_score=False)[0].split()) == 15


def test_empty_file_and_empty_annos(tmp_path):
    p = tmp_path / 'e.txt'
    p.write_text('')
    a = read_label(p)
    for k, v in empty_annos().items():
        assert a[k].shape == v.shape, k
    assert a['bbox'].shape == (0, 4) and a['dimensions'].shape == (0, 3)
    write_label(tmp_path / 'w.txt', empty_annos())
    assert (tmp_path / 'w.txt').read_text() == ''
    # trailing blank lines are fine
    assert len(annos_from_lines(open(LABEL_008).readlines() + ['\n', '  \n'])['name']) == 10


@pytest.mark.parametrize('line,msg', [
    ('Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2', 'got 13'),
    ('Car 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 x 0.1', "non-numeric field 'x'"),
    ('Car 0.00 0 nan 1 2 3 4 1.5 1.6 3.9 1 2 3 0.1', 'non-finite'),
    ('0.5 0.00 0 1.0 1 2 3 4 1.5 1.6 3.9 1 2 3 0.1', 'class name'),
])
def test_malformed_line_names_file_and_line(tmp_path, line, msg):
    p = tmp_path / 'bad.txt'
    p.write_text(open(LABEL_008).readline() + line + '\n')
    with pytest.raises(ValueError) as err:
        read_label(p)
    assert str(p) + ':2:' in str(err.value) and msg in str(err.value)


def test_write_rejects_inconsistent_annos(tmp_path):
    a = read_label(LABEL_008)
    a['location'] = a['location'][:3]
    with pytest.raises(ValueError, match='location'):
        write_label(tmp_path / 'x.txt', a)
    b = read_label(LABEL_008)
    del b['rotation_y']
    with pytest.raises(ValueError, match='rotation_y'):
        write_label(tmp_path / 'x.txt', b)
    with pytest.raises(FileNotFoundError):
        read_label(tmp_path / 'missing.txt')
