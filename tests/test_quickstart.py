"""tools/quickstart.py: the planning helpers, and the whole pipeline end to end in --smoke form (~1 min)."""
import json
import os
import subprocess
import sys

import pytest
from PIL import Image

from conftest import load_tool

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
qs = load_tool('quickstart')


def test_defaults_and_smoke_arguments():
    a = qs.parse_args([])
    assert (a.minutes, a.train_frames, a.val_frames, a.smoke, a.from_scratch) == (12.0, 80, 16, False, False)
    assert a.cfg_file == qs.ZOO_CFG and os.path.isfile(a.cfg_file) and os.path.isfile(qs.ZOO_CKPT)
    assert a.seed != qs.ZOO_DATA_SEED               # the fine-tuned model is evaluated on frames it never saw
    f = qs.parse_args(['--from-scratch'])
    assert f.cfg_file.endswith(os.path.join('cfgs', 'kitti_models', 'pdm_ssd_cpu.yaml')) and os.path.isfile(f.cfg_file)
    s = qs.parse_args(['--smoke'])
    assert (s.minutes, s.train_frames, s.val_frames) == (1.5, 4, 2)
    assert qs.parse_args(['--minutes', '3']).minutes == 3.0
    with pytest.raises(SystemExit):
        qs.parse_args(['--minutes', '0'])


def test_epoch_plan_fits_the_budget():
    # 1.5 s per step, 60 steps per epoch, 8 minutes planned at 80 % -> 4 complete epochs (384 s / 90 s)
    assert qs.plan_epochs(1.5, 60, 480, smoke=False) == 4
    assert qs.plan_epochs(30.0, 60, 480, smoke=False) == 1        # too slow: one (truncated) epoch, never 0
    assert qs.plan_epochs(1.5, 60, 480, smoke=True) == 2


@pytest.mark.skipif(not os.path.isdir('/proc/self/task'), reason='Linux scheduler statistics only')
def test_cpu_wait_counts_this_process_threads():
    """``sched_times`` adds up the threads' on-CPU and waiting time: 0.1 s of CPU spent spinning shows in it
    (the spin runs until the process has had that CPU time, however busy the machine)."""
    import time
    a, c = qs.sched_times(), time.process_time()
    while time.process_time() - c < 0.1:
        pass
    b = qs.sched_times()
    assert a is not None and all(v >= 0 for v in a) and b[1] >= a[1]
    assert b[0] - a[0] >= 0.05e9


def test_history_summary():
    hist = [(i, 10.0 - i * 0.1, {}, True) for i in range(50)] + [(50, float('nan'), {}, False)]
    s = qs.summarize_history(hist)
    assert s['steps'] == 50 and s['loss_first'] > s['loss_last']
    assert qs.summarize_history([]) is None


def test_smoke_config_is_a_valid_smaller_model(tmp_path):
    from pdmssd.config import load_config
    path = qs.write_smoke_config(str(tmp_path), qs.DEFAULT_CFG)
    cfg = load_config(path)
    assert cfg.MODEL.NAME == 'PDMSSD' and cfg.MODEL.NECK.MODE == 'joint'
    assert cfg.MODEL.BACKBONE_3D.SA_CONFIG.NPOINT_LIST[:4] == [256, 128, 64, 32]
    assert cfg.DATA_CONFIG.DATA_PROCESSOR[1].NUM_POINTS == {'train': 1024, 'test': 1024}


def test_real_frame_is_shipped():
    for sub, ext in (('velodyne', '.bin'), ('calib', '.txt'), ('image_2', '.png'), ('label_2', '.txt')):
        assert os.path.isfile(os.path.join(qs.REAL_FRAME_ROOT, 'training', sub, qs.REAL_FRAME + ext))


@pytest.mark.slow
@pytest.mark.subprocess
def test_smoke_end_to_end(tmp_path):
    out = tmp_path / 'qs'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'quickstart.py'), '--smoke',
                           '--out_dir', str(out), '--workers', '1'], capture_output=True, text=True, env=env,
                          timeout=600, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert 'quickstart finished in' in proc.stdout
    with open(out / 'summary.json') as f:
        s = json.load(f)
    assert set(s['stage_seconds']) == {'data', 'plan', 'train', 'eval', 'real', 'pictures'}
    assert s['start'] == qs.ZOO_CKPT and set(s['real']) == {'trained', 'zoo'}
    assert s['real']['trained']['frames'] == 9 and 'real frames, this model' in proc.stdout
    assert s['train']['stopped'] == 'done' and os.path.isfile(s['train']['checkpoint'])
    assert s['train']['loss']['steps'] == s['plan']['epochs'] * s['plan']['steps_per_epoch'] == 4
    assert s['plan']['cpu_wait'] is None or 0.0 <= s['plan']['cpu_wait'] <= 1.0
    assert 'Car_3d/moderate_R40' in s['eval']['metrics']                 # the KITTI metric ran
    with open(out / 'metrics.json') as f:
        assert len(json.load(f)) > 20
    assert os.path.isfile(out / 'data' / 'kitti_synthetic' / 'kitti_infos_train.pkl')
    assert os.path.isdir(out / 'data' / 'kitti_synthetic' / 'gt_database')
    real = s['pictures']['real_kitti_000008']
    assert set(real) >= {'bev', 'image', 'pdm', 'json', 'kitti'}
    for name, pics in s['pictures'].items():
        for kind in ('bev', 'image', 'pdm'):
            im = Image.open(pics[kind])
            im.load()
            assert im.format == 'PNG' and im.size[0] >= 900, (name, kind, im.size)
    assert Image.open(real['image']).size == (1242, 375 + 22)
    # everything stayed under --out_dir (nothing in the working directory)
    assert sorted(os.listdir(tmp_path)) == ['qs']
