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


def test_demo_cli_on_pcd_folder(setup):
    root, cfg, kitti = setup
    raw = root / 'raw'
    raw.mkdir()
    pts = np.fromfile(kitti / 'training' / 'velodyne' / '000008.bin', dtype=np.float32).reshape(-1, 4)
    write_pcd(raw / 'scan_a.pcd', pts, encoding='binary')
    write_pcd(raw / 'scan_b.pcd', pts[::2, :3], fields=('x', 'y', 'z'), encoding='ascii')
    pts[::3].tofile(raw / 'scan_c.bin')                        # not taken with --ext .pcd
    out = root / 'out_pcd'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'demo.py'), '--cfg_file', cfg,
                           '--data_path', str(raw), '--ext', '.pcd', '--out_dir', str(out), '--save_json',
                           '--save_kitti'], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'frame scan_a:' in proc.stdout and 'frame scan_b:' in proc.stdout and 'scan_c' not in proc.stdout
    assert "filling ['intensity'] with 0" in proc.stderr                 # the xyz-only cloud is flagged
    assert sorted(os.listdir(out / 'json')) == ['scan_a.json', 'scan_b.json']
    lidar_only = read_label(out / 'kitti' / 'scan_a.txt')                # no calib: LiDAR-only form
    if len(lidar_only['name']):
        np.testing.assert_allclose(lidar_only['bbox'], np.tile([0, 0, 50, 50], (len(lidar_only['name']), 1)))


def test_demo_errors_name_the_input(setup, tmp_path):
    root, cfg, _ = setup
    from pdmssd.utils.point_io import PointFileError
    with pytest.raises(PointFileError, match='no .bin files'):
        demo.main(['--cfg_file', cfg, '--data_path', str(tmp_path), '--ext', '.bin'])
    (tmp_path / 'broken.bin').write_bytes(b'\0' * 10)
    with pytest.raises(PointFileError, match='broken.bin'):
        demo.main(['--cfg_file', cfg, '--data_path', str(tmp_path / 'broken.bin'), '--out_dir', str(tmp_path)])
