"""Official KITTI metric: GT-vs-GT, hand-computed cases, frame 000008 figures, API errors, output keys."""
import json
import os

import numpy as np
import pytest

from pdmssd.datasets.kitti.eval import KittiEvalWarning, evaluate, get_official_eval_result
from pdmssd.datasets.kitti.eval.synthetic_annos import make_dataset
from pdmssd.datasets.kitti.kitti_label import empty_annos, read_label

LABEL_008 = os.path.join(os.path.dirname(__file__), 'data', 'eval', '000008.txt')
ALL = ['Car', 'Pedestrian', 'Cyclist', 'Van', 'Person_sitting', 'Truck']


def _annos(rows):
    """rows: dicts with name, x, z, h_px (bbox height), occ, trunc, score, alpha, top, left."""
    a = empty_annos()
    if not rows:
        return a
    a['name'] = np.array([r.get('name', 'Car') for r in rows])
    a['truncated'] = np.array([r.get('trunc', 0.0) for r in rows])
    a['occluded'] = np.array([float(r.get('occ', 0)) for r in rows])
    a['alpha'] = np.array([r.get('alpha', 0.2) for r in rows])
    a['bbox'] = np.array([[r.get('left', 100.0), r.get('top', 150.0), r.get('left', 100.0) + 80,
                           r.get('top', 150.0) + r.get('h_px', 50.0)] for r in rows])
    a['dimensions'] = np.tile([3.9, 1.5, 1.6], (len(rows), 1))
    a['location'] = np.array([[r.get('x', 0.0), 1.6, r.get('z', 20.0)] for r in rows])
    a['rotation_y'] = np.full(len(rows), 0.1)
    a['score'] = np.array([r.get('score', -1.0) for r in rows])
    return a


def _perfect_set(n=41):
    """n frames with one easy Car each, detected exactly with distinct scores."""
    gt = [_annos([{}]) for _ in range(n)]
    dt = [_annos([{'score': 0.9 - 0.01 * k}]) for k in range(n)]
    return gt, dt


def _ap(res, cls='Car', metric='3d', diff='easy', pts='R40', loose=False):
    return res.metrics[f'{cls}_{metric}/{diff}_{pts}' + ('_loose' if loose else '')]


def test_gt_against_itself_is_100_where_enough_gt():
    gt, _ = make_dataset(500, seed=3)
    rng = np.random.default_rng(0)
    dt = []
    for g in gt:
        d = {k: np.array(v, copy=True) for k, v in g.items() if k != 'num_points_in_gt'}
        d['score'] = rng.uniform(0.1, 1.0, len(d['name']))  # identical boxes, realistic scores
        dt.append(d)
    res = evaluate(gt, dt, ALL)
    checked = 0
    for cls in ALL:
        for diff in ('easy', 'moderate', 'hard'):
            n = res.num_gt[cls][diff]
            for m in ('image', 'bev', '3d', 'aos'):
                for key in ('R40', 'R11', 'R40_loose', 'R11_loose'):
                    v = res.metrics[f'{cls}_{m}/{diff}_{key}']
                    if n >= 41:
                        assert abs(v - 100.0) < 1e-9, (cls, diff, m, key, v)
                        checked += 1
                    else:
                        assert v <= 100.0
    assert checked >= 4 * 4 * 3 * 3  # Car, Pedestrian, Cyclist, Van have >= 41 boxes at every level
    # difficulty really varies in this set
    assert res.num_gt['Car']['easy'] < res.num_gt['Car']['moderate'] < res.num_gt['Car']['hard']


def test_one_miss():
    gt, dt = _perfect_set(41)
    dt[40] = empty_annos()          # the last frame has no predictions at all
    res = evaluate(gt, dt, ['Car'])
    for m in ('image', 'bev', '3d'):
        assert abs(_ap(res, metric=m) - 97.5) < 1e-9
        assert abs(_ap(res, metric=m, pts='R11') - 100 * 10 / 11) < 1e-9


@pytest.mark.parametrize('fp_score,expected', [(0.99, 100 * 41 / 42), (0.01, 100.0)])
def test_one_false_positive(fp_score, expected):
    gt, dt = _perfect_set(41)
    dt[0] = _annos([{'score': 0.9}, {'score': fp_score, 'x': 15.0, 'left': 500.0}])
    res = evaluate(gt, dt, ['Car'])
    for m in ('image', 'bev', '3d'):
        assert abs(_ap(res, metric=m) - expected) < 1e-9
        assert abs(_ap(res, metric=m, pts='R11') - expected) < 1e-9


@pytest.mark.parametrize('gt_name,expected', [('Van', 100.0), ('Truck', 100 * 41 / 42)])
def test_neighbour_class_detected_as_car_is_not_fp(gt_name, expected):
    gt, dt = _perfect_set(41)
    gt[0] = _annos([{}, {'name': gt_name, 'x': 15.0, 'left': 500.0}])
    dt[0] = _annos([{'score': 0.9}, {'score': 0.99, 'x': 15.0, 'left': 500.0}])
    res = evaluate(gt, dt, ['Car'])
    for m in ('image', 'bev', '3d'):
        assert abs(_ap(res, metric=m) - expected) < 1e-9, m
    # an undetected Van is not a miss either
    gt2, dt2 = _perfect_set(41)
    gt2[3] = _annos([{}, {'name': 'Van', 'x': 15.0, 'left': 500.0}])
    assert abs(_ap(evaluate(gt2, dt2, ['Car'])) - 100.0) < 1e-9


def test_person_sitting_is_pedestrian_neighbour():
    gt = [_annos([{'name': 'Pedestrian'}]) for _ in range(41)]
    dt = [_annos([{'name': 'Pedestrian', 'score': 0.9 - 0.01 * k}]) for k in range(41)]
    gt[0] = _annos([{'name': 'Pedestrian'}, {'name': 'Person_sitting', 'x': 15.0, 'left': 500.0}])
    dt[0] = _annos([{'name': 'Pedestrian', 'score': 0.9}, {'name': 'Pedestrian', 'score': 0.99, 'x': 15.0,
                                                          'left': 500.0}])
    res = evaluate(gt, dt, ['Pedestrian'])
    assert abs(_ap(res, 'Pedestrian') - 100.0) < 1e-9


def test_detection_on_dontcare_is_ignored_for_bbox_only():
    gt, dt = _perfect_set(41)
    gt[0] = _annos([{}, {'name': 'DontCare', 'left': 480.0, 'top': 140.0, 'h_px': 80.0}])
    gt[0]['bbox'][1, 2] = 600.0  # DontCare region 480..600 x 140..220
    dt[0] = _annos([{'score': 0.9}, {'score': 0.99, 'x': 15.0, 'left': 500.0}])  # inside it
    res = evaluate(gt, dt, ['Car'])
    assert abs(_ap(res, metric='image') - 100.0) < 1e-9
    assert abs(_ap(res, metric='bev') - 100 * 41 / 42) < 1e-9   # no DontCare effect in bev / 3d
    assert abs(_ap(res, metric='3d') - 100 * 41 / 42) < 1e-9


def test_min_height_rules():
    gt, dt = _perfect_set(41)
    # an unmatched 30 px detection: neutral at easy (< 40 px), a FP at moderate (>= 25 px)
    dt[0] = _annos([{'score': 0.9}, {'score': 0.99, 'x': 15.0, 'left': 500.0, 'h_px': 30.0}])
    res = evaluate(gt, dt, ['Car'])
    assert abs(_ap(res, diff='easy') - 100.0) < 1e-9
    assert abs(_ap(res, diff='moderate') - 100 * 41 / 42) < 1e-9
    # a missed 30 px GT (occ 0, trunc 0): not a positive at easy, a miss at moderate
    gt2, dt2 = _perfect_set(41)
    gt2[5] = _annos([{}, {'x': 15.0, 'left': 500.0, 'h_px': 30.0}])
    res2 = evaluate(gt2, dt2, ['Car'])
    assert res2.num_gt['Car'] == {'easy': 41, 'moderate': 42, 'hard': 42}
    assert abs(_ap(res2, diff='easy') - 100.0) < 1e-9
    # 41 TPs of 42 positives, no FP: the 41-point rule keeps 40 thresholds -> P = 1 at entries 0..39
    assert abs(_ap(res2, diff='moderate') - 97.5) < 1e-9
    assert abs(_ap(res2, diff='moderate', pts='R11') - 100 * 10 / 11) < 1e-9
    # the GT height limit is <= 40 (a 40.0 px GT is not easy), the detection limit is < 40
    gt3, dt3 = _perfect_set(41)
    gt3[0] = _annos([{}, {'x': 15.0, 'left': 500.0, 'h_px': 40.0}])
    assert evaluate(gt3, dt3, ['Car']).num_gt['Car']['easy'] == 41


def test_empty_frames_do_not_change_results():
    gt, dt = _perfect_set(41)
    gt[2] = _annos([{}, {'x': 15.0, 'left': 500.0}])   # one miss
    base = evaluate(gt, dt, ['Car']).metrics
    gt_e = gt + [empty_annos() for _ in range(5)] + [empty_annos()]
    dt_e = dt + [empty_annos() for _ in range(5)] + [_annos([{'score': 0.01, 'x': 5.0}])]  # low FP, no GT
    more = evaluate(gt_e, dt_e, ['Car']).metrics
    for k in base:
        if 'num_gt' not in k:
            assert abs(base[k] - more[k]) < 1e-9, k
    # all frames empty on one side
    res = evaluate(gt, [empty_annos() for _ in gt], ['Car'])
    assert res.metrics['Car_3d/moderate_R40'] == 0.0 and not res.compute_aos


def test_aos_hand_case():
    gt, dt = _perfect_set(41)
    dt[0]['alpha'] = dt[0]['alpha'] + np.pi   # highest-scoring TP faces the wrong way
    res = evaluate(gt, dt, ['Car'])
    assert abs(_ap(res, metric='image') - 100.0) < 1e-9
    assert abs(_ap(res, metric='aos') - 100 * 40 / 41) < 1e-9
    assert abs(_ap(res, metric='aos', pts='R11') - 100 * 40 / 41) < 1e-9
    # alpha -10 in the predictions: no AOS
    for d in dt:
        d['alpha'][:] = -10
    res = evaluate(gt, dt, ['Car'])
    assert 'aos' not in res.text and not any('_aos/' in k for k in res.metrics)


def test_frame_000008_documented_figures():
    gt = read_label(LABEL_008)
    keep = gt['name'] != 'DontCare'
    dt = {k: v[keep].copy() for k, v in gt.items()}
    dt['score'] = np.linspace(0.9, 0.4, keep.sum())
    text, ret = get_official_eval_result([gt], [dt], ['Car'])
    expected = ('Car AP@0.70, 0.70, 0.70:\n'
                'bbox AP:9.0909, 9.0909, 9.0909\n'
                'bev  AP:9.0909, 9.0909, 9.0909\n'
                '3d   AP:9.0909, 9.0909, 9.0909\n'
                'aos  AP:9.09, 9.09, 9.09\n'
                'Car AP_R40@0.70, 0.70, 0.70:\n'
                'bbox AP:0.0000, 7.5000, 7.5000\n'
                'bev  AP:0.0000, 7.5000, 7.5000\n'
                '3d   AP:0.0000, 7.5000, 7.5000\n'
                'aos  AP:0.00, 7.50, 7.50\n'
                'Car AP@0.70, 0.50, 0.50:\n')
    assert text.startswith(expected)
    official_keys = [f'Car_{m}/{d}_R40' for m in ('aos', '3d', 'bev', 'image') for d in ('easy', 'moderate', 'hard')]
    assert list(ret)[:12] == official_keys
    assert ret['Car_3d/moderate_R40'] == 7.5 and ret['Car_3d/easy_R40'] == 0.0
    assert abs(ret['Car_3d/easy_R11'] - 100 / 11) < 1e-9
    res = evaluate([gt] * 40, [dt] * 40, ['Car'])
    for m in ('image', 'bev', '3d', 'aos'):
        assert abs(_ap(res, metric=m, diff='easy', pts='R11') - 100 * 10 / 11) < 1e-9
        assert abs(_ap(res, metric=m, diff='easy') - 97.5) < 1e-9
        for d in ('moderate', 'hard'):
            assert abs(_ap(res, metric=m, diff=d) - 100.0) < 1e-9
            assert abs(_ap(res, metric=m, diff=d, pts='R11') - 100.0) < 1e-9
    assert res.num_gt['Car'] == {'easy': 40, 'moderate': 160, 'hard': 160}


def test_zero_gt_class_warns_loudly():
    gt, dt = _perfect_set(41)
    with pytest.warns(KittiEvalWarning, match='Cyclist: 0 ground-truth'):
        res = evaluate(gt, dt, ['Car', 'Cyclist'])
    assert 'WARNING: Cyclist: 0 ground-truth' in res.text
    assert res.metrics['Cyclist_num_gt/moderate'] == 0


def test_frame_alignment_errors_and_reordering():
    gt, dt = _perfect_set(41)
    with pytest.raises(ValueError, match='41 ground-truth frames but 40 prediction frames'):
        evaluate(gt, dt[:40], ['Car'])
    ids = ['%06d' % k for k in range(41)]
    for k in range(41):
        gt[k]['frame_id'] = ids[k]
        dt[k]['frame_id'] = ids[k]
    dt[7]['frame_id'] = '999999'
    with pytest.raises(ValueError, match=r"\['000007'\].*\['999999'\]"):
        evaluate(gt, dt, ['Car'])
    dt[7]['frame_id'] = ids[7]
    ref = evaluate(gt, dt, ['Car']).metrics
    perm = np.random.default_rng(0).permutation(41)
    shuffled = evaluate(gt, [dt[i] for i in perm], ['Car']).metrics
    assert ref == shuffled
    with pytest.raises(ValueError, match='unknown class'):
        evaluate(gt, dt, ['Bus'])
    bad = dict(dt[0])
    del bad['score']
    with pytest.raises(ValueError, match='predictions of frame 000000.*score'):
        evaluate(gt[:1], [bad], ['Car'])
    nan = {k: np.array(v, copy=True) for k, v in dt[3].items()}
    nan['location'][0, 2] = np.nan
    with pytest.raises(ValueError, match="predictions of frame 000003: 'location' contains NaN"):
        evaluate(gt[3:4], [nan], ['Car'])


def test_keys_entries_and_json(tmp_path):
    gt, dt = make_dataset(60, seed=5)
    res = evaluate(gt, dt, ['Car', 'Pedestrian'])
    for c in ('Car', 'Pedestrian'):
        for m in ('image', 'bev', '3d', 'aos'):
            for d in ('easy', 'moderate', 'hard'):
                for s in ('R40', 'R11', 'R40_loose', 'R11_loose'):
                    assert f'{c}_{m}/{d}_{s}' in res.metrics
    e = [x for x in res.entries if x['class'] == 'Car' and x['metric'] == '3d' and x['difficulty'] == 'moderate'
         and x['iou_set'] == 'loose' and x['recall_points'] == 40]
    assert len(e) == 1 and e[0]['iou_threshold'] == 0.5 and e[0]['value'] == res.metrics['Car_3d/moderate_R40_loose']
    assert 'Car AP_R40@0.70, 0.50, 0.50:' in res.text and 'Pedestrian AP@0.50, 0.25, 0.25:' in res.text
    with open(res.to_json(tmp_path / 'm.json')) as f:
        d = json.load(f)
    assert d['headline'] == {'key': 'Car_3d/moderate_R40', 'value': res.metrics['Car_3d/moderate_R40']}
    assert 0 < d['headline']['value'] < 100
