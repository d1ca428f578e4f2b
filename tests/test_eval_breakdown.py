"""Breakdown tables by distance and by LiDAR points: consistent sums and hand-checked bin rules."""
import json

import numpy as np
import pytest

from pdmssd.datasets.kitti.eval import evaluate
from pdmssd.datasets.kitti.eval.breakdown import BreakdownConfig, distance_bins, points_bins
from pdmssd.datasets.kitti.eval.synthetic_annos import make_dataset
from pdmssd.datasets.kitti.kitti_label import empty_annos


@pytest.fixture(scope='module')
def synthetic():
    return make_dataset(300, seed=11)


def _table(res, kind, cls):
    return next(t for t in res.breakdown if t['kind'] == kind and t['class'] == cls)


def test_sums_over_bins_match_totals(synthetic):
    gt, dt = synthetic
    res = evaluate(gt, dt, ['Car', 'Pedestrian', 'Cyclist'], breakdown=True)
    assert {t['kind'] for t in res.breakdown} == {'dist', 'pts'}
    for t in res.breakdown:
        rows, total = t['rows'][:-1], t['rows'][-1]
        assert total['bin'] == 'all'
        assert total['num_gt'] == res.num_gt[t['class']]['moderate']
        assert sum(r['num_gt'] for r in rows) == total['num_gt']
        for m in ('3d', 'bev'):
            assert sum(r[f'tp_{m}'] for r in rows) == total[f'tp_{m}']
            assert sum(r[f'fn_{m}'] for r in rows) == total[f'fn_{m}']
            if t['kind'] == 'dist':   # every detection has a distance, so FPs partition too
                assert sum(r[f'fp_{m}'] for r in rows) == total[f'fp_{m}']
            else:                     # no num_points_in_det: each FP is counted in every bin
                assert all(r[f'fp_{m}'] == total[f'fp_{m}'] and r['fp_in_every_bin'] for r in rows)
        # the "all" row is the official moderate AP_R40
        assert abs(total['ap_3d'] - res.metrics[f"{t['class']}_3d/moderate_R40"]) < 1e-12
        assert abs(total['ap_bev'] - res.metrics[f"{t['class']}_bev/moderate_R40"]) < 1e-12
    assert 'Car breakdown by distance' in res.text and '* no num_points_in_det' in res.text
    assert 'Car_3d/moderate_R40_dist_0-20' in res.metrics and 'Car_bev/moderate_R40_pts_201+' in res.metrics
    assert 'Pedestrian_recall_3d/moderate_dist_40+' in res.metrics


def test_points_bins_partition_fps_with_det_counts(synthetic):
    gt, dt = synthetic
    rng = np.random.default_rng(0)
    dt2 = []
    for d in dt:
        d = dict(d)
        d['num_points_in_det'] = rng.integers(0, 400, len(d['name']))
        dt2.append(d)
    res = evaluate(gt, dt2, ['Car'], breakdown=BreakdownConfig(points_cuts=(30, 100, 300)))
    t = _table(res, 'pts', 'Car')
    assert [r['bin'] for r in t['rows']] == ['0-30', '31-100', '101-300', '301+', 'all']
    rows, total = t['rows'][:-1], t['rows'][-1]
    assert sum(r['fp_3d'] for r in rows) == total['fp_3d']
    assert not any(r['fp_in_every_bin'] for r in rows)


def _car(x, z, score=None, left=100.0):
    a = empty_annos()
    a['name'] = np.array(['Car'])
    a['truncated'] = np.zeros(1)
    a['occluded'] = np.zeros(1)
    a['alpha'] = np.zeros(1)
    a['bbox'] = np.array([[left, 150.0, left + 80, 200.0]])
    a['dimensions'] = np.array([[3.9, 1.5, 1.6]])
    a['location'] = np.array([[x, 1.6, z]])
    a['rotation_y'] = np.zeros(1)
    a['score'] = np.array([-1.0 if score is None else score])
    return a


def _cat(*parts):
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return out


def test_hand_case_bin_assignment():
    # 41 frames with a car at 10 m and one at 30 m; all detected. One extra FP at 50 m (top score)
    gt = [_cat(_car(0.0, 10.0), _car(5.0, 30.0, left=400.0)) for _ in range(41)]
    dt = [_cat(_car(0.0, 10.0, 0.9 - 0.01 * k), _car(5.0, 30.0, 0.8 - 0.01 * k, left=400.0)) for k in range(41)]
    dt[0] = _cat(dt[0], _car(0.0, 50.0, 0.99, left=800.0))
    gt[1] = _cat(gt[1], _car(-5.0, 45.0, left=900.0))   # a missed GT at 45 m
    res = evaluate(gt, dt, ['Car'], breakdown=BreakdownConfig(points=False))
    assert [t['kind'] for t in res.breakdown] == ['dist']
    rows = {r['bin']: r for r in _table(res, 'dist', 'Car')['rows']}
    assert rows['0-20']['num_gt'] == 41 and rows['20-40']['num_gt'] == 41 and rows['40+']['num_gt'] == 1
    # near bins: perfect, the FP and the miss belong to the 40+ bin only
    for b in ('0-20', '20-40'):
        assert rows[b]['ap_3d'] == 100.0 and rows[b]['fp_3d'] == 0 and rows[b]['recall_3d'] == 1.0
    assert rows['40+']['fp_3d'] == 1 and rows['40+']['fn_3d'] == 1 and rows['40+']['ap_3d'] == 0.0
    assert rows['all']['fp_3d'] == 1 and rows['all']['fn_3d'] == 1


def test_empty_bin_is_nan_and_json_null(tmp_path):
    gt = [_car(0.0, 10.0) for _ in range(3)]
    dt = [_car(0.0, 10.0, 0.5) for _ in range(3)]
    res = evaluate(gt, dt, ['Car'], breakdown=BreakdownConfig(points=False))
    rows = {r['bin']: r for r in _table(res, 'dist', 'Car')['rows']}
    assert np.isnan(rows['40+']['ap_3d']) and np.isnan(res.metrics['Car_3d/moderate_R40_dist_40+'])
    d = json.load(open(res.to_json(tmp_path / 'b.json')))
    assert d['metrics']['Car_3d/moderate_R40_dist_40+'] is None


def test_config_and_missing_counts():
    assert [b[0] for b in distance_bins((20.0, 40.0))] == ['0-20', '20-40', '40+']
    assert [b[0] for b in points_bins((50, 200))] == ['0-50', '51-200', '201+']
    with pytest.raises(ValueError, match='strictly increasing'):
        BreakdownConfig(distance_cuts=(40, 20))
    with pytest.raises(ValueError, match='difficulty'):
        BreakdownConfig(difficulty='medium')
    gt = [_car(0.0, 10.0)]
    dt = [_car(0.0, 10.0, 0.5)]
    with pytest.raises(ValueError, match='num_points_in_gt'):
        evaluate(gt, dt, ['Car'], breakdown=BreakdownConfig(points=True))
    res = evaluate(gt, dt, ['Car'], breakdown=True)   # auto: no counts -> distance only
    assert [t['kind'] for t in res.breakdown] == ['dist']
