"""Bad input of the point readers, configs, calibrations and the KITTI evaluation: each case gets a clear error (or
warning) naming the file, never a crash inside a library, a hang or a silent wrong answer. The table of these
cases is docs/bad_input.md."""
import os
import re
import shutil
import struct
import time

import numpy as np
import pytest

from conftest import REPO_ROOT, TEST_DATA, load_tool
from pdmssd.config import ConfigError, load_config, load_yaml
from pdmssd.utils.point_io import LARGE_CLOUD_POINTS, PointFileError, read_points, write_pcd
from test_api_detector import write_tiny_config

KITTI = os.path.join(TEST_DATA, 'kitti')
BIN = os.path.join(KITTI, 'training', 'velodyne', '000008.bin')
LABEL = os.path.join(TEST_DATA, 'eval', '000008.txt')


def _cloud(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-40, -40, -3, 0], [70, 40, 1, 1], size=(n, 4)).astype(np.float32)


def _pcd(fields, sizes, types, width, height, points, body, data='binary'):
    return (f'VERSION 0.7\nFIELDS {" ".join(fields)}\nSIZE {" ".join(map(str, sizes))}\nTYPE {" ".join(types)}\n'
            f'COUNT {" ".join(["1"] * len(fields))}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n'
            f'POINTS {points}\nDATA {data}\n').encode() + body


def _save(path, arr, **kw):
    with open(path, 'wb') as f:           # np.save(name) would append .npy
        np.save(f, arr, **kw)


def _npz(path):
    with open(path, 'wb') as f:
        np.savez(f, points=_cloud())


# ----------------------------------------------------------------------------------------- point files
BAD_FILES = {
    'npz_named.npy': (_npz, 'zip archive'),
    'npy_named.bin': (lambda p: _save(p, _cloud()), 'the file is a NumPy .npy array, not a .bin point file'),
    'zip_named.bin': (_npz, 'zip archive'),
    'pcd_named.npy': (lambda p: write_pcd(p, _cloud()), 'the file is a PCD file'),
    'pickle.npy': (lambda p: open(p, 'wb').write(b'\x80\x04K\x01.'), 'does not start with the NumPy signature'),
    'empty.npy': (lambda p: open(p, 'wb').close(), 'empty file'),
    'object.npy': (lambda p: _save(p, np.array([[1, 2, 3]], dtype=object), allow_pickle=True), 'Object arrays'),
    'truncated.npy': (lambda p: (_save(p, _cloud()), open(p, 'r+b').truncate(400)), 'Failed to read all data'),
    'flat.npy': (lambda p: _save(p, _cloud().ravel()), 'expected an (N, 3+C) array'),
    'text.npy': (lambda p: _save(p, np.array([['a', 'b', 'c']])), 'expected a real numeric array'),
    'string_field.npy': (lambda p: _save(p, np.zeros(3, [('x', 'f4'), ('y', 'f4'), ('z', 'U3')])),
                         "field 'z' is <U3, not a real number"),
    'vector_field.npy': (lambda p: _save(p, np.zeros(3, [('x', 'f4', (2,)), ('y', 'f4'), ('z', 'f4')])),
                         "field 'x' is"),
    'odd_size.bin': (lambda p: open(p, 'wb').write(b'\0' * 15), 'not a multiple of 16'),
    'width_height.pcd': (lambda p: open(p, 'wb').write(_pcd('xyz', [4] * 3, 'FFF', 4, 2, 2, b'\0' * 24)),
                         'WIDTH 4 x HEIGHT 2 = 8 but POINTS 2'),
    'twice_x.pcd': (lambda p: open(p, 'wb').write(_pcd('xyx', [4] * 3, 'FFF', 2, 1, 2, b'\0' * 24)),
                    "field(s) ['x'] more than once"),
    # 2^26 points declared by 8 compressed bytes: refused before a 1 GiB buffer is allocated
    'lzf_bomb.pcd': (lambda p: open(p, 'wb').write(_pcd('xyzi', [4] * 4, 'FFFF', 1 << 26, 1, 1 << 26,
                                                        struct.pack('<II', 8, 16 << 26) + b'\0' * 8,
                                                        'binary_compressed')), 'more than LZF can expand to'),
}


@pytest.mark.parametrize('name', sorted(BAD_FILES))
def test_malformed_point_file_is_a_reader_error_naming_it(tmp_path, name):
    make, message = BAD_FILES[name]
    path = tmp_path / name
    make(str(path))
    with pytest.raises(PointFileError, match=name) as err:
        read_points(path)
    assert message in str(err.value)


def test_any_failure_inside_a_reader_is_the_reader_error_naming_the_file(tmp_path, monkeypatch):
    _cloud().tofile(tmp_path / 'a.bin')

    def out_of_memory(*args, **kwargs):
        raise MemoryError('Unable to allocate 1.46 TiB')
    monkeypatch.setattr(np, 'fromfile', out_of_memory)
    with pytest.raises(PointFileError, match=r'a.bin: cannot be read \(MemoryError: Unable to allocate'):
        read_points(tmp_path / 'a.bin')


@pytest.fixture(scope='module')
def tiny_cfg(tmp_path_factory):
    return write_tiny_config(str(tmp_path_factory.mktemp('cfg')))


@pytest.fixture(scope='module')
def det(tiny_cfg):
    from pdmssd.api import Detector
    with pytest.warns(UserWarning, match='random initial weights'):
        return Detector(tiny_cfg)


@pytest.mark.filterwarnings('ignore:Detector. no checkpoint given')
def test_demo_folder_goes_past_a_npz_named_npy_and_the_api_raises_the_reader_error(tiny_cfg, det, tmp_path):
    pts = np.fromfile(BIN, dtype=np.float32).reshape(-1, 4)[::4]
    data = tmp_path / 'data'
    data.mkdir()
    pts.tofile(data / 'x.bin')
    _npz(data / 'a_bad.npy')                   # sorted first: the folder run must go on past it
    _save(data / 'y.npy', pts[::2])
    out = tmp_path / 'out'
    results = load_tool('demo').main(['--cfg_file', tiny_cfg, '--data_path', str(data), '--out_dir', str(out),
                                      '--save_json', '--quiet', '--batch_size', '4'])
    assert [f for f, _ in results.failed] == [str(data / 'a_bad.npy')]
    assert 'zip archive' in results.failed[0][1]
    assert sorted(os.listdir(out / 'json')) == ['x.json', 'y.json']
    with pytest.raises(PointFileError, match='a_bad.npy: the file is a zip archive'):
        det.predict(str(data / 'a_bad.npy'))


def test_large_cloud_and_off_scale_intensity_warn(det, tmp_path):
    big = np.zeros((LARGE_CLOUD_POINTS + 1, 4), np.float32)
    with pytest.warns(UserWarning, match=f'points: {LARGE_CLOUD_POINTS + 1} points, more than {LARGE_CLOUD_POINTS}'):
        det.load_points(big)
    # an 8-bit intensity field (0-255) given to a model trained on KITTI reflectance (0-1)
    pts = np.fromfile(BIN, dtype=np.float32).reshape(-1, 4)[:500]
    rec = np.zeros(len(pts), [('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', 'u1')])
    for k, f in enumerate('xyz'):
        rec[f] = pts[:, k]
    rec['intensity'] = np.round(pts[:, 3] * 255).astype(np.uint8)
    n = len(rec)
    (tmp_path / 'u8.pcd').write_bytes(_pcd(['x', 'y', 'z', 'intensity'], [4, 4, 4, 1], 'FFFU', n, 1, n,
                                           rec.tobytes()))
    with pytest.warns(UserWarning, match=r'u8.pcd: \d+ of 500 intensity values are outside \[0, 1\].*divided by 255'):
        det.load_points(str(tmp_path / 'u8.pcd'))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter('error')       # the KITTI frame itself (reflectance in [0, 1]) gives no warning
        det.load_points(BIN)


# ----------------------------------------------------------------------------------------- configs
def _bomb(levels=9):
    """Nested YAML aliases: level k is a list of 9 aliases of level k - 1 (9 ** levels values expanded)."""
    items = ['&a0 [' + ', '.join(['lol'] * 9) + ']']
    items += [f'&a{k} [' + ', '.join([f'*a{k - 1}'] * 9) + ']' for k in range(1, levels)]
    return items


def test_yaml_bomb_fails_fast_naming_the_file(tmp_path):
    path = tmp_path / 'bomb.yaml'
    path.write_text('CLASS_NAMES: [Car]\n' + ''.join(f'a{k}: {item}\n' for k, item in enumerate(_bomb())))
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"bomb.yaml: unknown key 'a8' at line 10.*its aliases also expand to "
                                          r"\d+ values"):
        load_config(str(path))
    assert time.perf_counter() - t0 < 5
    # under a known root key: the size is the error
    path.write_text('CLASS_NAMES: [Car]\nMODEL:\n' + ''.join(f'  a{k}: {item}\n' for k, item in enumerate(_bomb())))
    with pytest.raises(ConfigError, match=r"bomb.yaml: the YAML expands to \d+ values with its aliases followed "
                                          r"\(most under 'MODEL', line 3\), more than 100000"):
        load_config(str(path))
    # as a base of another file, and as a --set value
    (tmp_path / 'top.yaml').write_text(f'_BASE_CONFIG_: {path}\n')
    with pytest.raises(ConfigError, match='bomb.yaml: the YAML expands to'):
        load_yaml(str(tmp_path / 'top.yaml'))
    cfg = write_tiny_config(str(tmp_path))
    with pytest.raises(ConfigError, match='--set value .*the YAML expands to'):
        load_config(cfg, ['CLASS_NAMES', '[' + ', '.join(_bomb()) + ']'])
    (tmp_path / 'loop.yaml').write_text('A: &a [1, *a]\n')
    with pytest.raises(ConfigError, match='loop.yaml: recursive YAML alias at line 1'):
        load_yaml(str(tmp_path / 'loop.yaml'))
    # a few aliases stay fine
    (tmp_path / 'ok.yaml').write_text('A: &a [1, 2]\nB: *a\nC: {x: *a, y: *a}\n')
    assert load_yaml(str(tmp_path / 'ok.yaml')) == {'A': [1, 2], 'B': [1, 2], 'C': {'x': [1, 2], 'y': [1, 2]}}


@pytest.mark.parametrize('value, ok', [("{'train': 0, 'test': 16384}", False), ("{'train': 2048, 'test': -2}", False),
                                       ("{'train': 2.5, 'test': 16}", False), ('0', False),
                                       ("{'train': -1, 'test': 16}", True), ('64', True)])
def test_sample_points_count_must_be_minus_one_or_positive(tmp_path, value, ok):
    from pdmssd.datasets.processor.data_processor import DataProcessor
    base = os.path.join(REPO_ROOT, 'cfgs', 'kitti_models', 'pdm_ssd.yaml')
    (tmp_path / 'c.yaml').write_text(f'_BASE_CONFIG_: {base}\nDATA_CONFIG:\n  DATA_PROCESSOR:\n'
                                     f'    - NAME: mask_points_and_boxes_outside_range\n'
                                     f'    - NAME: sample_points\n      NUM_POINTS: {value}\n')
    cfg = load_config(str(tmp_path / 'c.yaml'))
    procs = cfg.DATA_CONFIG.DATA_PROCESSOR
    assert procs[1].NAME == 'sample_points'
    pcr = np.asarray(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, np.float32)
    if ok:
        DataProcessor(procs, pcr, training=True)
        return
    with pytest.raises(ConfigError, match=r'sample_points.NUM_POINTS .* is not valid; the points per frame are -1 '
                                          r'\(no sampling\) or a positive integer'):
        DataProcessor(procs, pcr, training=True)


# ----------------------------------------------------------------------------------------- calibration
def _p2(text, values):
    lines = [ln if not ln.startswith('P2:') else 'P2: ' + ' '.join(map(str, values)) for ln in text.splitlines()]
    return '\n'.join(lines) + '\n'


@pytest.mark.parametrize('p2, what', [([0] * 12, 'fu = P2[0,0] = 0'),
                                      ([-721, 0, 609, 0, 0, 721, 172, 0, 0, 0, 1, 0], 'fu = P2[0,0] = -721'),
                                      ([721, 0, 609, 0, 0, 1e-3, 172, 0, 0, 0, 1, 0], 'fv = P2[1,1] = 0.001'),
                                      ([721, 0, 609, 0, 0, 721, 172, 0, 0, 0, 0, 0], 'non-singular')])
def test_degenerate_p2_is_an_error_in_the_reader_and_the_validator(tmp_path, p2, what):
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.validate import validate_dataset
    root = tmp_path / 'kitti'
    src = os.path.join(KITTI, 'training')
    for sub, ext in (('calib', '.txt'), ('image_2', '.png'), ('label_2', '.txt'), ('velodyne', '.bin')):
        os.makedirs(root / 'training' / sub)
        for i in (1, 2):
            shutil.copy(os.path.join(src, sub, '000008' + ext), root / 'training' / sub / f'00000{i}{ext}')
    calib = root / 'training' / 'calib' / '000002.txt'
    calib.write_text(_p2(calib.read_text(), p2))
    with pytest.raises(ValueError, match=f'000002.txt: P2 is degenerate.*{re.escape(what)}'):
        Calibration.from_file(calib)
    rep = validate_dataset(str(root))
    assert rep['num_frames'] == 1 and len(rep['errors']) == 1
    assert rep['errors'][0].startswith(f'all/000002: {calib}: P2 is degenerate')


def test_nan_or_singular_calibration_is_an_error_naming_the_file(tmp_path):
    from pdmssd.datasets.kitti.calibration import Calibration
    text = open(os.path.join(KITTI, 'training', 'calib', '000008.txt')).read()
    calib = tmp_path / 'c.txt'
    calib.write_text(text.replace('R0_rect: 9.999239000000e-01', 'R0_rect: nan'))
    with pytest.raises(ValueError, match='c.txt: R0_rect contains NaN/inf'):
        Calibration.from_file(calib)
    calib.write_text(''.join('Tr_velo_to_cam: ' + ' '.join(['0'] * 12) + '\n' if ln.startswith('Tr_velo_to_cam')
                             else ln + '\n' for ln in text.splitlines()))
    with pytest.raises(ValueError, match=r'c.txt: R0_rect . Tr_velo_to_cam is singular'):
        Calibration.from_file(calib)


# ----------------------------------------------------------------------------------------- evaluation
def test_negative_box_size_in_annos_is_an_error_naming_the_frame():
    from pdmssd.datasets.kitti.eval import evaluate
    from pdmssd.datasets.kitti.kitti_label import read_label
    gt = read_label(LABEL)
    gt['frame_id'] = '000008'
    dt = {k: np.array(v, copy=True) for k, v in gt.items()}
    dt['score'] = np.full(len(dt['name']), 0.9)
    dt['dimensions'][1, 0] = -3.68
    with pytest.raises(ValueError, match=r'predictions of frame 000008: box 1 has a negative size'):
        evaluate([gt], [dt], ['Car'])
    dt['dimensions'][1, 0] = 3.68                              # the DontCare rows' -1 sizes are fine
    assert evaluate([gt], [dt], ['Car']).metrics['Car_3d/moderate_R40'] > 0


@pytest.fixture
def eval_folders(tmp_path):
    (tmp_path / 'label').mkdir()
    (tmp_path / 'pred').mkdir()
    lines = open(LABEL).read().splitlines()
    cars = [ln for ln in lines if ln.startswith('Car')]
    for f in ('000001', '000002'):
        (tmp_path / 'label' / f'{f}.txt').write_text('\n'.join(lines) + '\n')
        (tmp_path / 'pred' / f'{f}.txt').write_text(''.join(f'{ln} 0.9\n' for ln in cars))
    args = ['--label-dir', str(tmp_path / 'label'), '--pred-dir', str(tmp_path / 'pred'), '--classes', 'Car',
            '--no-breakdown']
    return tmp_path, lines, cars, args


@pytest.mark.parametrize('side', ['label', 'pred'])
def test_negative_box_size_is_an_error_naming_file_and_line(eval_folders, side):
    tmp_path, lines, cars, args = eval_folders
    f = tmp_path / side / '000002.txt'
    rows = f.read_text().splitlines()
    fields = rows[1].split()
    fields[10] = '-3.68'                                       # l < 0
    rows[1] = ' '.join(fields)
    f.write_text('\n'.join(rows) + '\n')
    with pytest.raises(ValueError, match=r'000002.txt:2: negative box size \(h w l = 1.57 1.50 -3.68\)'):
        load_tool('kitti_eval').main(args)


def test_unknown_class_names_are_counted_in_a_warning(eval_folders, capsys):
    tmp_path, lines, cars, args = eval_folders
    (tmp_path / 'label' / '000002.txt').write_text('\n'.join(ln.replace('Car', 'Cars', 1) if k < 2 else ln
                                                             for k, ln in enumerate(lines)) + '\n')
    (tmp_path / 'pred' / '000001.txt').write_text(''.join(f'{ln.replace("Car", "Automobile", 1)} 0.9\n'
                                                          for ln in cars[:3]) + ''.join(f'{ln} 0.9\n'
                                                                                        for ln in cars[3:]))
    assert load_tool('kitti_eval').main(args) == 0
    out = capsys.readouterr().out
    assert "WARNING: ground truth: 2 boxes have a class name the KITTI metric does not know, and are ignored: " \
           "{'Cars': 2}" in out
    assert "WARNING: predictions: 3 boxes have a class name the KITTI metric does not know, and are ignored: " \
           "{'Automobile': 3}" in out
    assert out.count('Automobile') == 1                        # printed once (not again from the caught warnings)
