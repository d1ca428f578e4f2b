"""Submission files, folder evaluation CLI, and LiDAR-prediction -> annos conversion."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pdmssd.datasets.kitti.eval import KittiEvalWarning, evaluate
from pdmssd.datasets.kitti.eval.submission import (lidar_predictions_to_annos, read_labels, read_predictions,
                                                   read_split, write_predictions)
from pdmssd.datasets.kitti.eval.synthetic_annos import make_dataset
from pdmssd.datasets.kitti.kitti_label import empty_annos, read_label
from conftest import load_tool

DATA = os.path.join(os.path.dirname(__file__), 'data', 'eval')
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _perfect_008():
    gt = read_label(os.path.join(DATA, '000008.txt'))
    keep = gt['name'] != 'DontCare'
    dt = {k: v[keep].copy() for k, v in gt.items()}
    dt['score'] = np.linspace(0.9, 0.4, keep.sum())
    return gt, dt


def _label_dir(tmp_path, frame_ids):
    """tmp_path/label with a copy of 000008.txt under every frame id."""
    lab = tmp_path / 'label'
    lab.mkdir()
    for f in frame_ids:
        shutil.copy(os.path.join(DATA, '000008.txt'), lab / f'{f}.txt')
    return lab


def test_write_read_predictions_round_trip(tmp_path):
    gt, dt = make_dataset(30, seed=2)
    dt[4] = empty_annos()
    ids = [g['frame_id'] for g in gt]
    paths = write_predictions(tmp_path / 'pred', dt, ids)
    assert len(paths) == 30 and os.path.getsize(paths[4]) == 0
    first = next(p for p in paths if os.path.getsize(p))
    line = open(first).readline().rstrip('\n').split(' ')
    assert len(line) == 16 and line[1] == '-1' and line[2] == '-1'
    back, missing = read_predictions(tmp_path / 'pred', ids)
    assert missing == []
    for a, b in zip(dt, back):
        assert list(a['name']) == list(b['name'])
        np.testing.assert_allclose(b['location'], a['location'], atol=6e-5)
        np.testing.assert_allclose(b['score'], a['score'], atol=6e-5)
    r1 = evaluate(gt, [dict(d, frame_id=i) for d, i in zip(dt, ids)], ['Car']).metrics
    r2 = evaluate(gt, back, ['Car']).metrics
    for k in r1:
        assert abs(r1[k] - r2[k]) < 0.5, k   # 4-decimal rounding may move an IoU across a threshold
    # score threshold drops detections
    write_predictions(tmp_path / 'thr', dt, ids, score_thresh=0.99)
    assert all(len(read_label(p)['name']) == int((d['score'] >= 0.99).sum())
               for p, d in zip(sorted((tmp_path / 'thr').iterdir()), dt))


def test_missing_files(tmp_path):
    lab = _label_dir(tmp_path, ('000008', '000009'))
    _, dt = _perfect_008()
    write_predictions(tmp_path / 'pred', [dt], ['000008'])
    with pytest.warns(KittiEvalWarning, match='1 of 2 frames have no prediction file'):
        preds, missing = read_predictions(tmp_path / 'pred', ['000008', '000009'])
    assert missing == ['000009'] and len(preds[1]['name']) == 0
    with pytest.raises(FileNotFoundError, match=r"1 label file\(s\) missing.*000010"):
        read_labels(lab, ['000008', '000010'])
    split = tmp_path / 'val.txt'
    split.write_text('000008\n000009')          # no trailing newline
    assert read_split(split) == ['000008', '000009']
    split.write_text('000008\n000008\n')
    with pytest.raises(ValueError, match='duplicate'):
        read_split(split)


@pytest.mark.subprocess
def test_cli_folder_evaluation(tmp_path):
    lab = _label_dir(tmp_path, ('000008', '000009'))
    _, dt = _perfect_008()
    write_predictions(tmp_path / 'pred', [dt, dt], ['000008', '000009'])
    os.remove(tmp_path / 'pred' / '000009.txt')
    split = tmp_path / 'split.txt'
    split.write_text('000008\n000009\n')
    out = tmp_path / 'm.json'
    env = dict(os.environ, OMP_NUM_THREADS='1')
    proc = subprocess.run([sys.executable, os.path.join(REPO, 'tools', 'kitti_eval.py'), '--label-dir', str(lab),
                           '--pred-dir', str(tmp_path / 'pred'), '--split-file', str(split), '--classes', 'Car',
                           '--json', str(out)], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert 'Car AP_R40@0.70, 0.70, 0.70:' in proc.stdout and 'Car breakdown by distance' in proc.stdout
    assert '1 of 2 frames have no prediction file' in proc.stdout
    d = json.load(open(out))
    assert d['missing_prediction_files'] == ['000009'] and d['num_frames'] == 2
    assert d['headline']['key'] == 'Car_3d/moderate_R40'
    # 8 moderate positives, 4 found without FP: 4 thresholds, P = 1 at entries 0..3 -> R40 = 3/40
    assert d['num_gt']['Car']['moderate'] == 8
    assert d['metrics']['Car_3d/moderate_R40'] == 7.5
    # a missing label file is an error naming the frame (in-process: saves a second interpreter start)
    cli = load_tool('kitti_eval')
    split.write_text('000008\n000123\n')
    with pytest.raises(FileNotFoundError, match='000123'):
        cli.main(['--label-dir', str(lab), '--pred-dir', str(tmp_path / 'pred'), '--split-file', str(split)])


def test_cli_with_infos_and_score_thresh(tmp_path, capsys):
    import pickle
    gt, dt = make_dataset(50, seed=4)
    ids = [g['frame_id'] for g in gt]
    infos = [{'point_cloud': {'num_features': 4, 'lidar_idx': f}, 'image': {'image_idx': f},
              'annos': {k: v for k, v in g.items() if k != 'frame_id'}} for f, g in zip(ids, gt)]
    with open(tmp_path / 'infos.pkl', 'wb') as f:
        pickle.dump(infos, f)
    write_predictions(tmp_path / 'pred', dt, ids)
    cli = load_tool('kitti_eval')
    assert cli.main(['--infos', str(tmp_path / 'infos.pkl'), '--pred-dir', str(tmp_path / 'pred'),
                     '--classes', 'Car', '--json', str(tmp_path / 'a.json')]) == 0
    out = capsys.readouterr().out
    assert 'Car breakdown by LiDAR points in the GT box' in out and 'Headline' in out
    full = json.load(open(tmp_path / 'a.json'))
    assert full['num_frames'] == 50 and 'Car_3d/moderate_R40_pts_201+' in full['metrics']
    cli.main(['--infos', str(tmp_path / 'infos.pkl'), '--pred-dir', str(tmp_path / 'pred'), '--classes', 'Car',
              '--score-thresh', '0.95', '--no-breakdown', '--json', str(tmp_path / 'b.json')])
    out = capsys.readouterr().out
    assert 'breakdown' not in out
    strict = json.load(open(tmp_path / 'b.json'))
    assert strict['metrics']['Car_3d/moderate_R40'] < full['metrics']['Car_3d/moderate_R40']


def test_lidar_predictions_to_annos_reproduces_labels():
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.utils import box_utils
    calib = Calibration.from_file(os.path.join(DATA, '000008_calib.txt'))
    gt = read_label(os.path.join(DATA, '000008.txt'))
    m = gt['name'] == 'Car'
    cam = np.concatenate([gt['location'][m], gt['dimensions'][m], gt['rotation_y'][m, None]], 1)
    lidar = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    scores = np.linspace(0.9, 0.5, m.sum())
    annos = lidar_predictions_to_annos(lidar, scores, np.array([1, 1, 1, 1, 1, 1]), ['Car', 'Pedestrian'],
                                       calib, (375, 1242), frame_id='000008')
    np.testing.assert_allclose(annos['location'], gt['location'][m], atol=1e-6)
    np.testing.assert_allclose(annos['dimensions'], gt['dimensions'][m], atol=1e-9)
    np.testing.assert_allclose(annos['rotation_y'], gt['rotation_y'][m], atol=1e-9)
    np.testing.assert_allclose(annos['alpha'], gt['alpha'][m], atol=0.02)      # labels: 2 decimals
    np.testing.assert_allclose(annos['bbox'], gt['bbox'][m], atol=2.5)         # projected vs annotated box
    assert annos['bbox'][:, 2].max() <= 1241 and annos['bbox'][:, 3].max() <= 374 and annos['bbox'].min() >= 0
    # fed back into the evaluator as perfect predictions: the documented 000008 figures
    res = evaluate([gt], [annos], ['Car'])
    assert res.metrics['Car_3d/moderate_R40'] == 7.5
    empty = lidar_predictions_to_annos(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int), ['Car'], calib, (375, 1242))
    assert empty['bbox'].shape == (0, 4) and empty['dimensions'].shape == (0, 3)
    with pytest.raises(ValueError, match='1-based'):
        lidar_predictions_to_annos(lidar, scores, np.zeros(6, int), ['Car'], calib, (375, 1242))
    with pytest.raises(ValueError, match=r'\(K, 7\)'):
        lidar_predictions_to_annos(lidar[:, :5], scores, np.ones(6, int), ['Car'], calib, (375, 1242))
