"""tools/demo.py on a .bin inside a KITTI layout (calib, image, labels found) and on a raw .pcd."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from pdmssd.datasets.kitti.kitti_label import read_label
from pdmssd.utils.point_io import write_pcd
from conftest import load_tool
from test_api_detector import write_tiny_config

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KITTI = os.path.join(REPO, 'tests', 'data', 'kitti')
pytestmark = pytest.mark.filterwarnings("ignore:Detector. no checkpoint given")


demo = load_tool('demo')


@pytest.fixture(scope='module')
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp('demo')
    cfg = write_tiny_config(str(root))
    kitti = root / 'kitti'
    shutil.copytree(KITTI, kitti)
    return root, cfg, kitti


def test_demo_on_kitti_layout_bin(setup):
    root, cfg, kitti = setup
    out = root / 'out_bin'
    results = demo.main(['--cfg_file', cfg, '--data_path', str(kitti / 'training' / 'velodyne' / '000008.bin'),
                         '--out_dir', str(out), '--save_json', '--save_kitti', '--vis', '--quiet',
                         '--vis_thresh', '0.0'])
    assert len(results) == 1
    pred, paths = results[0]
    assert set(paths) == {'json', 'kitti', 'bev', 'image', 'pdm'}
    with open(paths['json']) as f:
        js = json.load(f)
    assert js['frame_id'] == '000008' and len(js['boxes_lidar']) == len(pred['boxes']) == len(js['scores'])
    np.testing.assert_allclose(np.array(js['boxes_lidar']).reshape(-1, 7), pred['boxes'], atol=1e-4)
    annos = read_label(paths['kitti'])                      # written through kitti_label, read back
    assert len(annos['name']) == len(pred['boxes']) and (annos['score'] >= 0).all()
    assert (annos['bbox'][:, 2] <= 1242 + 1e-6).all()        # 2D boxes from the real calibration, clipped
    for kind in ('bev', 'image', 'pdm'):
        im = Image.open(paths[kind])
        im.load()
        assert im.format == 'PNG' and min(im.size) > 300
    assert Image.open(paths['image']).size[0] == 1242


@pytest.mark.subprocess
def test_demo_cli_on_pcd_folder(setup):
    root, cfg, kitti = setup
    raw = root / 'raw'
    raw.mkdir()
    pts = np.fromfile(kitti / 'training' / 'velodyne' / '000008.bin', dtype=np.float32).reshape(-1, 4)
    write_pcd(raw / 'scan_a.pcd', pts, encoding='binary')
    write_pcd(raw / 'scan_b.pcd', pts[::2, :3], fields=('x', 'y', 'z'), encoding='ascii')
    pts[::3].tofile(raw / 'scan_c.bin')                        # not taken with --ext .pcd
    (raw / 'scan_0_broken.pcd').write_bytes(b'not a pcd file\n')    # sorted first: the run must go on past it
    out = root / 'out_pcd'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    # score threshold 0: the random-weight model then has detections, so the KITTI-file check below is not vacuous
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'demo.py'), '--cfg_file', cfg,
                           '--data_path', str(raw), '--ext', '.pcd', '--out_dir', str(out), '--save_json',
                           '--save_kitti', '--batch_size', '4', '--set', 'MODEL.POST_PROCESSING.SCORE_THRESH', '0.0'],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 1, proc.stderr[-3000:]                     # a bad file: non-zero exit ...
    assert '1 of 3 file(s) could not be read' in proc.stderr and 'scan_0_broken.pcd' in proc.stderr
    assert 'frame scan_a:' in proc.stdout and 'frame scan_b:' in proc.stdout and 'scan_c' not in proc.stdout
    assert "filling ['intensity'] with 0" in proc.stderr                 # the xyz-only cloud is flagged
    assert sorted(os.listdir(out / 'json')) == ['scan_a.json', 'scan_b.json']   # ... after the good files ran
    lidar_only = read_label(out / 'kitti' / 'scan_a.txt')                # no calib: LiDAR-only form
    assert len(lidar_only['name']) > 0
    np.testing.assert_allclose(lidar_only['bbox'], np.tile([0, 0, 50, 50], (len(lidar_only['name']), 1)))


def test_demo_errors_name_the_input(setup, tmp_path):
    root, cfg, _ = setup
    from pdmssd.utils.point_io import PointFileError
    with pytest.raises(PointFileError, match='no .bin files'):
        demo.main(['--cfg_file', cfg, '--data_path', str(tmp_path), '--ext', '.bin'])
    (tmp_path / 'broken.bin').write_bytes(b'\0' * 10)
    with pytest.raises(PointFileError, match='broken.bin'):
        demo.main(['--cfg_file', cfg, '--data_path', str(tmp_path / 'broken.bin'), '--out_dir', str(tmp_path)])


def test_demo_folder_goes_past_bad_files_and_keeps_same_stems_apart(setup, tmp_path):
    """Batch of 4 with a bad file in it: the good frames are written, the bad one listed; x.bin and x.npy
    get two outputs."""
    root, cfg, kitti = setup
    pts = np.fromfile(kitti / 'training' / 'velodyne' / '000008.bin', dtype=np.float32).reshape(-1, 4)[::4]
    pts.tofile(tmp_path / 'x.bin')
    np.save(tmp_path / 'x.npy', pts[::2])
    (tmp_path / 'a_broken.bin').write_bytes(b'\0' * 10)
    pts[::3].tofile(tmp_path / 'z.bin')
    out = tmp_path / 'out'
    results = demo.main(['--cfg_file', cfg, '--data_path', str(tmp_path), '--out_dir', str(out), '--save_json',
                         '--quiet', '--batch_size', '4'])
    assert [f for f, _ in results.failed] == [str(tmp_path / 'a_broken.bin')]
    assert 'multiple of 16' in results.failed[0][1]
    assert sorted(os.listdir(out / 'json')) == ['x_bin.json', 'x_npy.json', 'z.json']
    assert [p['frame_id'] for p, _ in results] == ['x_bin', 'x_npy', 'z']
