"""Point-cloud readers: .bin, .npy, .pcd (ascii / binary / binary_compressed) and the folder iterator."""
import os
import struct

import numpy as np
import pytest

from pdmssd.utils import point_io
from pdmssd.utils.point_io import (PointFileError, iter_point_clouds, list_point_files, lzf_compress,
                                   lzf_decompress, read_pcd, read_points, write_pcd)

KITTI_BIN = os.path.join(os.path.dirname(__file__), 'data', 'kitti', 'training', 'velodyne', '000008.bin')


def _cloud(n=257, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-40, -40, -3, 0], [70, 40, 1, 1], size=(n, 4)).astype(np.float32)
    pts[::7, 3] = 0.0                                 # repeated bytes -> LZF back references
    return pts


def _pcd_header(fields, sizes, types, counts, n, data):
    return ('VERSION 0.7\n'
            f'FIELDS {" ".join(fields)}\nSIZE {" ".join(map(str, sizes))}\nTYPE {" ".join(types)}\n'
            f'COUNT {" ".join(map(str, counts))}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n'
            f'POINTS {n}\nDATA {data}\n').encode()


# ----------------------------------------------------------------------------------------- .bin / .npy
def test_bin_roundtrip_and_bad_size(tmp_path):
    pts = _cloud()
    f = tmp_path / 'a.bin'
    pts.tofile(f)
    np.testing.assert_array_equal(read_points(f), pts)
    bad = tmp_path / 'bad.bin'
    bad.write_bytes(pts.tobytes()[:-6])
    with pytest.raises(PointFileError, match='bad.bin.*multiple of 16'):
        read_points(bad)
    with pytest.raises(PointFileError, match='missing.bin: no such file'):
        read_points(tmp_path / 'missing.bin')


def test_bin_five_features(tmp_path):
    pts = np.arange(50, dtype=np.float32).reshape(10, 5)
    pts.tofile(tmp_path / 'five.bin')
    np.testing.assert_array_equal(read_points(tmp_path / 'five.bin', num_features=5), pts)
    with pytest.raises(PointFileError, match='five.bin.*not a multiple of 16'):     # 200 bytes, 200 % 16 = 8
        read_points(tmp_path / 'five.bin', num_features=4)


def test_real_kitti_bin():
    pts = read_points(KITTI_BIN)
    assert pts.shape == (17238, 4) and pts.dtype == np.float32


def test_npy(tmp_path):
    pts = _cloud().astype(np.float64)
    np.save(tmp_path / 'a.npy', pts)
    out = read_points(tmp_path / 'a.npy')
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, pts, rtol=1e-6)
    np.save(tmp_path / 'flat.npy', np.zeros(12))
    with pytest.raises(PointFileError, match=r'flat.npy: expected an \(N, 3\+C\) array'):
        read_points(tmp_path / 'flat.npy')
    (tmp_path / 'junk.npy').write_bytes(b'not numpy')
    with pytest.raises(PointFileError, match='junk.npy'):
        read_points(tmp_path / 'junk.npy')


def test_unknown_extension(tmp_path):
    (tmp_path / 'a.ply').write_text('ply')
    with pytest.raises(PointFileError, match=r"a.ply: unsupported point-cloud extension '.ply'"):
        read_points(tmp_path / 'a.ply')


# ----------------------------------------------------------------------------------------- .pcd
@pytest.mark.parametrize('encoding', ['ascii', 'binary', 'binary_compressed'])
def test_pcd_encodings_agree(tmp_path, encoding):
    pts = _cloud()
    f = write_pcd(tmp_path / f'{encoding}.pcd', pts, encoding=encoding)
    np.testing.assert_array_equal(read_pcd(f), pts)


def test_pcd_written_by_hand_mixed_types(tmp_path):
    """A binary PCD as PCL writes it with extra fields (uint16 ring, COUNT 2 field, double time)."""
    n = 5
    rec = np.zeros(n, dtype=[('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', '<f4'), ('ring', '<u2'),
                             ('n', '<f4', (2,)), ('t', '<f8')])
    rec['x'], rec['y'], rec['z'] = np.arange(n), -np.arange(n), 0.5
    rec['intensity'], rec['ring'], rec['t'] = 0.25, 7, 1e9
    rec['n'] = [[1, 2]] * n
    head = _pcd_header(['x', 'y', 'z', 'intensity', 'ring', 'n', 't'], [4, 4, 4, 4, 2, 4, 8],
                       ['F', 'F', 'F', 'F', 'U', 'F', 'F'], [1, 1, 1, 1, 1, 2, 1], n, 'binary')
    (tmp_path / 'b.pcd').write_bytes(head + rec.tobytes())
    out = read_pcd(tmp_path / 'b.pcd')
    np.testing.assert_array_equal(out, np.stack([rec['x'], rec['y'], rec['z'], rec['intensity']], 1))
    ring = read_pcd(tmp_path / 'b.pcd', fields=['x', 'ring', 'n_1', 't'])
    np.testing.assert_array_equal(ring[:, 1], 7)
    np.testing.assert_array_equal(ring[:, 2], 2)
    assert ring[0, 3] == np.float32(1e9)
    # The same cloud as binary_compressed: column (field-by-field) layout, COUNT-2 values kept together.
    cols = b''.join(np.ascontiguousarray(rec[name]).tobytes() for name in rec.dtype.names)
    comp = lzf_compress(cols)
    head_c = head.replace(b'DATA binary', b'DATA binary_compressed')
    (tmp_path / 'c.pcd').write_bytes(head_c + struct.pack('<II', len(comp), len(cols)) + comp)
    np.testing.assert_array_equal(read_pcd(tmp_path / 'c.pcd', fields=['x', 'ring', 'n_1', 't']), ring)


def test_pcd_xyz_only_and_nan_rows(tmp_path):
    text = _pcd_header(['x', 'y', 'z'], [4, 4, 4], ['F'] * 3, [1] * 3, 3, 'ascii') + \
        b'1 2 3\nnan nan nan\n4 5 6\n'
    (tmp_path / 'o.pcd').write_bytes(text)
    np.testing.assert_array_equal(read_pcd(tmp_path / 'o.pcd'), [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize('mutate, message', [
    (lambda h: h.replace(b'DATA ascii', b'DATA binary_lz4'), "unsupported PCD DATA encoding 'binary_lz4'"),
    (lambda h: h.replace(b'TYPE F F F', b'TYPE F F X'), "unsupported TYPE X"),
    (lambda h: h.replace(b'SIZE 4 4 4', b'SIZE 4 4'), "3 FIELDS but 2 SIZE"),
    (lambda h: h.replace(b'FIELDS x y z', b'FIELDS a b c'), "no x/y/z field"),
    (lambda h: h.replace(b'DATA ascii\n', b''), "ends before its DATA line"),
    (lambda h: h.replace(b'WIDTH 3', b'WIDTH 9').replace(b'POINTS 3', b'POINTS 9'),
     "3 data lines, header says POINTS 9"),
    (lambda h: h.replace(b'POINTS 3', b'POINTS 2'), "WIDTH 3 x HEIGHT 1 = 3 but POINTS 2"),
    (lambda h: h.replace(b'FIELDS x y z', b'FIELDS x y x'), "field(s) ['x'] more than once"),
    (lambda h: h.replace(b'1 2 3\n', b'1 2 oops\n'), "non-numeric"),
])
def test_pcd_bad_headers(tmp_path, mutate, message):
    good = _pcd_header(['x', 'y', 'z'], [4, 4, 4], ['F'] * 3, [1] * 3, 3, 'ascii') + b'1 2 3\n4 5 6\n7 8 9\n'
    f = tmp_path / 'bad.pcd'
    f.write_bytes(mutate(good))
    with pytest.raises(PointFileError, match='bad.pcd') as err:
        read_pcd(f)
    assert message in str(err.value)


def test_pcd_truncated_binary_and_corrupt_lzf(tmp_path):
    pts = _cloud(40)
    raw = open(write_pcd(tmp_path / 'b.pcd', pts, encoding='binary'), 'rb').read()
    (tmp_path / 't.pcd').write_bytes(raw[:-10])
    with pytest.raises(PointFileError, match=r't.pcd: binary PCD data is .* bytes.*truncated'):
        read_pcd(tmp_path / 't.pcd')
    raw = open(write_pcd(tmp_path / 'c.pcd', pts, encoding='binary_compressed'), 'rb').read()
    body_at = raw.index(b'DATA binary_compressed\n') + len(b'DATA binary_compressed\n')
    corrupt = bytearray(raw)
    corrupt[body_at + 8] = 0xFF                   # first control byte -> back reference before the start
    (tmp_path / 'x.pcd').write_bytes(bytes(corrupt))
    with pytest.raises(PointFileError, match='x.pcd: corrupt LZF data'):
        read_pcd(tmp_path / 'x.pcd')


def test_lzf_known_stream_and_roundtrip():
    # Hand-encoded stream: literal 'abc' then a back reference (distance 3, length 6) -> 'abcabcabc'
    # (an overlapping copy), then literal 'Z'.
    stream = bytes([2]) + b'abc' + bytes([(4 << 5) | 0, 2]) + bytes([0]) + b'Z'
    assert lzf_decompress(stream, 10) == b'abcabcabcZ'
    data = (b'0123456789' * 300) + bytes(range(256)) * 3
    comp = lzf_compress(data)
    assert len(comp) < len(data) / 3
    assert lzf_decompress(comp, len(data)) == data
    with pytest.raises(ValueError, match='decompressed'):
        lzf_decompress(comp, len(data) + 1)


# ----------------------------------------------------------------------------------------- folders
def test_folder_iterator(tmp_path):
    a, b = _cloud(10, 1), _cloud(12, 2)
    a.tofile(tmp_path / '000001.bin')
    write_pcd(tmp_path / '000000.pcd', b, encoding='binary')
    (tmp_path / 'notes.txt').write_text('x')
    assert [os.path.basename(f) for f in list_point_files(tmp_path)] == ['000000.pcd', '000001.bin']
    assert [os.path.basename(f) for f in list_point_files(tmp_path, ext='pcd')] == ['000000.pcd']
    got = dict(iter_point_clouds(tmp_path, ext='.bin'))
    assert list(got) == ['000001']
    np.testing.assert_array_equal(got['000001'], a)
    seq = list(iter_point_clouds([a, b]))
    assert [name for name, _ in seq] == ['000000', '000001'] and seq[1][1].shape == (12, 4)
    with pytest.raises(PointFileError, match='no .npy files'):
        list_point_files(tmp_path, ext='.npy')
    with pytest.raises(PointFileError, match='nope: no such file or folder'):
        list_point_files(tmp_path / 'nope')
    assert point_io.SUPPORTED_EXTENSIONS == ('.bin', '.npy', '.pcd')
