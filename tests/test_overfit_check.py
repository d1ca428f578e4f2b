"""The memorisation check (benchmarks/overfit_ap.py): the metric ceiling, the frozen input, and a short real run."""
import importlib
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bench(name):
    sys.path.insert(0, os.path.join(ROOT, 'benchmarks'))
    return importlib.import_module(name)


def _overfit():
    return _bench('overfit_ap')


class _Infos:
    """Stand-in dataset: infos with annos and the package's KITTI evaluation."""

    def __init__(self, infos):
        self.infos = infos

    def evaluation(self, det_annos, class_names):
        from pdmssd.datasets.kitti.eval import get_official_eval_result
        gt = []
        for info in self.infos:
            a = dict(info['annos'])
            a['frame_id'] = info['point_cloud']['lidar_idx']
            gt.append(a)
        return get_official_eval_result(gt, det_annos, class_names)


def _frame(idx, n_cars):
    """A label set of ``n_cars`` easy cars side by side in front of the camera (camera coordinates)."""
    return {'point_cloud': {'lidar_idx': f'{idx:06d}'}, 'annos': {
        'name': np.array(['Car'] * n_cars), 'truncated': np.zeros(n_cars), 'occluded': np.zeros(n_cars),
        'alpha': np.zeros(n_cars), 'bbox': np.array([[100.0 + 60 * i, 150.0, 150.0 + 60 * i, 250.0]
                                                      for i in range(n_cars)]),
        'dimensions': np.tile([3.9, 1.56, 1.6], (n_cars, 1)),
        'location': np.array([[-8.0 + 4 * i, 1.6, 15.0] for i in range(n_cars)]),
        'rotation_y': np.zeros(n_cars), 'score': np.zeros(n_cars)}}


@pytest.mark.parametrize('n_gt, expect', [(10, 9 / 40 * 100), (60, 100.0)])
def test_gt_as_detections_shows_the_r40_ceiling(n_gt, expect):
    """Perfect detections reach AP_R40 100 only with >= 41 GT; with n < 41 GT the official metric gives (n-1)/40."""
    infos = [_frame(i, 5) for i in range(n_gt // 5)]
    ceiling = _bench('metric_ceiling').gt_as_detections(_Infos(infos), ['Car', 'Pedestrian', 'Cyclist'])
    assert ceiling['Car_3d/easy_R40'] == pytest.approx(expect, abs=1e-3)


def test_frozen_config_switches_off_sampling_and_shuffling(tmp_path):
    from pdmssd.config import load_config
    base = os.path.join(ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')
    cfg = load_config(_overfit().frozen_config(base, str(tmp_path)))
    procs = {p['NAME']: p for p in cfg.DATA_CONFIG.DATA_PROCESSOR}
    assert procs['sample_points']['NUM_POINTS'] == {'train': -1, 'test': -1}
    assert procs['shuffle_points']['SHUFFLE_ENABLED'] == {'train': False, 'test': False}
    assert cfg.MODEL.BACKBONE_3D.SA_CONFIG.NPOINT_LIST == load_config(base).MODEL.BACKBONE_3D.SA_CONFIG.NPOINT_LIST


@pytest.mark.slow
def test_quick_overfit_learns_its_frames(tmp_path):
    """3 frames, 240 steps of the CPU IA-SSD on frozen input: the detector finds most of its own training objects.

    A broken box coder, target assignment, decode or NMS leaves recall at IoU 0.5 near 0 after these steps; the full
    16-frame check (1200 steps) reaches 92 % of the metric's ceiling for Car 3D (docs/benchmark.md)."""
    report = tmp_path / 'docs' / 'memorisation.md'
    rows = _overfit().main(['--quick', '--cfg_file', os.path.join(ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml'),
                            '--out_dir', str(tmp_path), '--log_interval', '1000', '--report', str(report)])
    row = rows[0]
    assert row['steps'] == 240 and row['input'] == 'frozen' and row['seed'] == 0
    assert abs(row['lr'] - 0.01 * (2 / 16) ** 0.5) < 1e-9          # the CPU config's sqrt-scaled peak LR
    md = report.read_text()
    assert 'do not edit by hand' in md and '--quick' in md and '| 1 | ia_ssd_cpu | frozen | 0.003536 | 0 | 240 |' in md
    assert row['recall_0.5'] >= 0.3, row
    assert row['boxes_per_frame'] > 0, row
