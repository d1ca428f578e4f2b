"""The one point reader (pdmssd/utils/point_io.py): plausibility of headerless .bin files, one NaN rule for every
format, used by datasets and API alike (custom datasets read .pcd)."""
import ast
import importlib
import os

import numpy as np
import pytest

from pdmssd.utils import point_io
from pdmssd.utils.point_io import PointFileError, read_points, read_points_bin, write_pcd

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRAME = os.path.join(REPO, 'tests', 'data', 'kitti', 'training', 'velodyne', '000008.bin')


def _kitti_points():
    return np.fromfile(FRAME, dtype=np.float32).reshape(-1, 4)


def test_float64_bin_is_an_error_naming_the_file(tmp_path):
    pts = _kitti_points()
    path = tmp_path / 'double.bin'
    pts.astype(np.float64).tofile(path)                   # 32 bytes per point: also a multiple of 16
    with pytest.raises(PointFileError, match=r'double\.bin: implausible points: .* beyond 10000 m') as err:
        read_points_bin(path)
    assert "dtype='float64'" in str(err.value)
    np.testing.assert_array_equal(read_points(path, dtype='float64'), pts)    # the explicit dtype reads it


def test_five_column_bin_read_as_four_warns(tmp_path, caplog):
    pts = _kitti_points()[:17236]                          # a multiple of 4 rows: 20-byte rows fill 16-byte rows
    ring = np.random.default_rng(0).integers(0, 64, (len(pts), 1)).astype(np.float32)
    path = tmp_path / 'five.bin'
    np.concatenate([pts, ring], 1).tofile(path)
    with caplog.at_level('WARNING', logger='pdmssd.points'):
        read_points_bin(path, 4)
    assert 'five.bin' in caplog.text and 'negative 4th value' in caplog.text and 'num_features' in caplog.text
    caplog.clear()
    with caplog.at_level('WARNING', logger='pdmssd.points'):
        out = read_points_bin(path, 5)
    assert out.shape == (len(pts), 5) and caplog.text == ''
    with caplog.at_level('WARNING', logger='pdmssd.points'):
        read_points_bin(FRAME)                              # the real frame is plausible
    assert caplog.text == ''


def test_one_nonfinite_rule_for_every_format(tmp_path, caplog):
    pts = np.arange(20, dtype=np.float32).reshape(5, 4)
    pts[1, 0], pts[3, 3] = np.nan, np.inf                 # a bad coordinate and a bad intensity
    pts.tofile(tmp_path / 'p.bin')
    np.save(tmp_path / 'p.npy', pts)
    write_pcd(tmp_path / 'p.pcd', pts, encoding='ascii')
    for name in ('p.bin', 'p.npy', 'p.pcd'):
        caplog.clear()
        with caplog.at_level('WARNING', logger='pdmssd.points'):
            out = read_points(tmp_path / name)
        np.testing.assert_array_equal(out, pts[[0, 2, 4]], err_msg=name)
        assert f'{name}: dropped 2 of 5' in caplog.text, name
        with pytest.raises(PointFileError, match=f'{name}: 2 of 5 points contain NaN/inf'):
            read_points(tmp_path / name, nonfinite='error')


def test_datasets_and_api_share_the_reader(tmp_path):
    from pdmssd.datasets.custom.custom_io import find_point_file, read_custom_points
    from pdmssd.datasets.kitti import kitti_readers
    assert kitti_readers.read_points_bin is point_io.read_points_bin
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module('pdmssd.datasets.points_io')
    # the lower layer (the readers, their checks, the PCD format) imports nothing of pdmssd but itself
    from pdmssd.utils import pcd_io, point_checks
    for mod in (point_io, pcd_io, point_checks):
        tree = ast.parse(open(mod.__file__).read())
        imported = [('.' * n.level) + (n.module or '') for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)] + \
            [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert all(m in ('.pcd_io', '.point_checks') or not m.startswith(('pdmssd', '.')) for m in imported), imported
    # a custom dataset frame stored as .pcd
    (tmp_path / 'points').mkdir()
    pts = _kitti_points()[:100]
    write_pcd(tmp_path / 'points' / '000001.pcd', pts, encoding='binary_compressed')
    path = find_point_file(str(tmp_path), '000001')
    assert path.endswith('000001.pcd')
    np.testing.assert_array_equal(read_custom_points(path, 4), pts)
    with pytest.raises(ValueError, match='000001.pcd: has 4 columns'):
        read_custom_points(path, 5)
