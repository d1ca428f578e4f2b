"""benchmarks/sim_to_real.py: the scene statistics against hand-computed values, and the probe's per-object
matching against a detector that returns the labelled boxes themselves."""
import os
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT, TEST_DATA

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import sim_to_real as s2r  # noqa: E402

REAL_ROOT = os.path.join(TEST_DATA, 'kitti')


def test_ground_mask_flat_ground_and_a_wall():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(0, 20, (500, 2)), np.full(500, -1.7)]
    wall = np.c_[np.full(100, 10.5), rng.uniform(0.1, 3.9, 100), rng.uniform(-1.0, 1.0, 100)]   # 0.7-2.7 m up
    m = s2r.ground_mask(np.r_[ground, wall])
    assert m[:500].all() and not m[500:].any()
    assert s2r.ground_mask(np.zeros((0, 3))).shape == (0,)


def test_scene_stats_of_the_real_frame_match_a_direct_computation():
    pts, info, calib, image = s2r.load_frame(REAL_ROOT, '000008')
    raw = np.fromfile(os.path.join(REAL_ROOT, 'training', 'velodyne', '000008.bin'), np.float32).reshape(-1, 4)
    # camera field of view from the calibration matrices directly: rect = R0 Tr [x y z 1], pixel = P2 rect / z_rect
    # (the KITTI tooling divides by the rectified depth, not by the third row of P2 rect)
    P2, R0, Tr = (np.asarray(info['calib'][k], np.float64) for k in ('P2', 'R0_rect', 'Tr_velo_to_cam'))
    rect = (R0 @ Tr @ np.c_[raw[:, :3], np.ones(len(raw))].T).T
    uvw = (P2 @ rect.T).T
    h, w = info['image']['image_shape'][:2]
    u, v = uvw[:, 0] / rect[:, 2], uvw[:, 1] / rect[:, 2]
    fov = (rect[:, 2] >= 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    assert len(pts) == int(fov.sum()) and image is not None
    st = s2r.scene_stats(pts, info['annos'])
    assert st['fov_points'] == len(pts)
    assert (st['cars'], st['pedestrians'], st['cyclists'], st['other_objects']) == (6, 0, 0, 0)
    assert np.isclose(st['intensity_mean'], raw[fov, 3].mean(), atol=1e-6)
    assert np.isclose(st['intensity_zero'], (raw[fov, 3] <= 0).mean())
    assert np.isclose(st['ground_fraction'] + st['object_fraction'] + st['clutter_fraction'], 1.0, atol=0.05)
    assert -2.0 < st['ground_height_median'] < -1.4          # the Velodyne sits about 1.73 m above the road
    assert set(st) == {k for k, _ in s2r.STATS}


def test_probe_matches_every_object_to_its_own_box(monkeypatch, tmp_path):
    from pdmssd import api

    def predict(self, points, frame_id=None, **_):
        _, info, _, _ = s2r.load_frame(REAL_ROOT, '000008')
        boxes = info['annos']['gt_boxes_lidar']
        extra = np.array([[30.0, 12.0, -1.0, 4.0, 1.7, 1.5, 0.3]], np.float32)   # explains no object
        return {'boxes': np.r_[boxes, extra].astype(np.float32), 'scores': np.linspace(0.9, 0.35, len(boxes) + 1),
                'labels': np.ones(len(boxes) + 1, np.int64), 'names': np.array(['Car'] * (len(boxes) + 1)),
                'frame_id': frame_id, 'num_points': len(points)}

    monkeypatch.setattr(api.Detector, 'predict', predict)
    cfg = os.path.join(REPO_ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')
    with pytest.warns(UserWarning, match='random initial weights'):
        out = s2r.probe(None, str(tmp_path), cfg_file=cfg)
    assert len(out['objects']) == 6 and out['detections'] == 7
    for i, o in enumerate(out['objects']):
        assert np.isclose(o['best_iou3d'], 1.0, atol=1e-4) and np.isclose(o['best_iou_bev'], 1.0, atol=1e-4)
        assert np.isclose(o['score'], np.linspace(0.9, 0.35, 7)[i]) and o['pred_class'] == 'Car'
    assert len(out['unexplained']) == 1 and np.isclose(out['unexplained'][0]['distance'], np.hypot(30, 12))
    assert os.path.getsize(out['pictures']['bev']) > 10_000 and os.path.isfile(out['pictures']['image'])


def test_compare_scenes_rows(tmp_path):
    from pdmssd.datasets.synthetic.generate import generate_dataset
    generate_dataset(str(tmp_path), 2, 2, seed=3, workers=1, num_columns=512)
    res = s2r.compare_scenes(str(tmp_path), frames=2, real_root=REAL_ROOT)
    assert res['frames'] == 2 and [r['key'] for r in res['rows']] == [k for k, _ in s2r.STATS]
    cars = {r['key']: r for r in res['rows']}['cars']
    assert cars['real'] == 6 and cars['synthetic_p10'] <= cars['synthetic_median'] <= cars['synthetic_p90']


REAL_SPLIT = os.path.join(TEST_DATA, 'kitti_real')


def _moderate_positives(cls):
    """Positives at moderate counted from the label files: class ``cls``, occlusion <= 1, truncation <= 0.3 and
    2D box height > 25 px (the KITTI devkit's rule)."""
    n = 0
    for f in sorted(os.listdir(os.path.join(REAL_SPLIT, 'training', 'label_2'))):
        for line in open(os.path.join(REAL_SPLIT, 'training', 'label_2', f)):
            v = line.split()
            if v and v[0] == cls and int(v[2]) <= 1 and float(v[1]) <= 0.3 and float(v[7]) - float(v[5]) > 25:
                n += 1
    return n


def test_ap_r40_ceiling():
    assert [s2r.ap_r40_ceiling(n) for n in (0, 1, 2, 21, 41, 100)] == [0.0, 0.0, 2.5, 50.0, 100.0, 100.0]


def test_evaluate_split_with_the_labels_as_detections_reaches_the_ap_ceiling(monkeypatch):
    from pdmssd import api
    classes = ['Car', 'Pedestrian', 'Cyclist']

    def predict(self, points, frame_id=None, **_):
        _, info, _, _ = s2r.load_frame(REAL_SPLIT, frame_id)
        names = info['annos']['name'][info['annos']['name'] != 'DontCare']
        keep = np.isin(names, classes)
        boxes = info['annos']['gt_boxes_lidar'][keep]
        labels = np.array([classes.index(n) + 1 for n in names[keep]], np.int64)
        scores = np.linspace(0.95, 0.5, len(boxes))
        if frame_id == '000002':   # confident Cars far from every object, the lowest scores: one at 32 m (its
            # image box ~35 px tall: the moderate metric counts it), one at 65 m (~17 px: the metric ignores it)
            boxes = np.r_[boxes, [[30.0, 12.0, -1.0, 4.0, 1.7, 1.5, 0.3], [65.0, 3.0, -1.0, 4.0, 1.7, 1.5, 0.3]]]
            scores, labels = np.r_[scores, 0.31, 0.305], np.r_[labels, 1, 1]
        return {'boxes': boxes.astype(np.float32), 'scores': scores, 'labels': labels,
                'names': np.array([classes[i - 1] for i in labels]), 'frame_id': frame_id,
                'num_points': len(points)}

    monkeypatch.setattr(api.Detector, 'predict', predict)
    cfg = os.path.join(REPO_ROOT, 'cfgs', 'kitti_models', 'ia_ssd_cpu.yaml')
    with pytest.warns(UserWarning, match='random initial weights'):
        out = s2r.evaluate_split(None, None, cfg_file=cfg)
    assert out['frames'] == [f'{i:06d}' for i in range(11)]
    n_car = _moderate_positives('Car')
    car = out['ap']['Car']
    assert car['moderate_positives'] == n_car and 10 < n_car <= 29
    assert np.isclose(car['ap_ceiling'], 100 * (n_car - 1) / 40)
    for label, _ in s2r.AP_KEYS:        # perfect boxes: exactly the ceiling, at 0.7 and at 0.5
        assert np.isclose(car[label], car['ap_ceiling'], atol=1e-3), label
    assert out['ap']['Pedestrian']['moderate_positives'] == _moderate_positives('Pedestrian')
    objects = [o for r in out['per_frame'] for o in r['objects'] if o['name'] in classes]
    assert len(objects) == 34 and all(np.isclose(o['best_iou3d'], 1.0, atol=1e-4) for o in objects)
    fp = out['confident_false_positives']
    assert fp['000002'] == 2 and sum(fp.values()) == 2
    assert out['confident_false_positives_by_class']['000002'] == {'Car': 2, 'Pedestrian': 0, 'Cyclist': 0}
    moderate = out['confident_car_false_positives_moderate']
    assert moderate['000002'] == 1 and sum(moderate.values()) == 1
    heights = sorted(u['bbox_height'] for r in out['per_frame'] if r['frame'] == '000002' for u in r['unexplained'])
    assert 10 < heights[0] < 25 <= heights[1] < 50
    text = '\n'.join(s2r.split_lines(out))
    assert f'ceiling (n-1)/40 = {100 * (n_car - 1) / 40:.1f}' in text and 'total 2' in text


def _pair(gt, shift=(0.0, 0.0, 0.0), dl=0.0, dh=0.0, dyaw=0.0, iou_bev=0.8, iou3d=0.6):
    pred = [gt[0] + shift[0], gt[1] + shift[1], gt[2] + shift[2] + dh / 2, gt[3] + dl, gt[4], gt[5] + dh,
            gt[6] + dyaw]
    return {'iou_bev': iou_bev, 'iou3d': iou3d, 'score': 0.9, 'gt_box': list(gt), 'pred_box': pred}


def test_box_error_row_and_its_table_line():
    """Medians of hand-made pairs; the length slope tells boxes of one length from boxes that follow the cars."""
    lengths = [3.0, 3.5, 4.0, 4.5]
    fixed = [_pair([10.0 + 5 * k, 2.0, -1.0, L, 1.6, 1.5, 0.1], dl=3.8 - L, dh=0.04, dyaw=np.radians(3.0) * (k + 1))
             for k, L in enumerate(lengths)]                       # every prediction 3.8 m long
    objects = [{'name': 'Car', 'pair': p} for p in fixed] + [{'name': 'Car', 'pair': None},
                                                              {'name': 'Pedestrian', 'pair': None}]
    result = {'per_frame': [{'objects': objects}], 'confident_false_positives': {'a': 2, 'b': 1},
              'confident_false_positives_by_class': {'a': {'Car': 1, 'Pedestrian': 0, 'Cyclist': 1},
                                                     'b': {'Car': 0, 'Pedestrian': 0, 'Cyclist': 1}},
              'confident_car_false_positives_moderate': {'a': 1, 'b': 0}}
    row = s2r.box_error_row(result)
    assert row['pairs'] == 4 and row['cars'] == 5 and row['fp_per_frame'] == 1.5
    assert row['fp_per_frame_by_class'] == {'Car': 0.5, 'Pedestrian': 0.0, 'Cyclist': 1.0}
    assert row['car_fp_moderate_per_frame'] == 0.5
    assert row['length_slope'] == pytest.approx(0.0, abs=1e-9) and row['dl_cm'] == pytest.approx(5.0)   # 30, -20 cm
    assert row['bottom_cm'] == pytest.approx(0.0, abs=1e-6) and row['dh_cm'] == pytest.approx(4.0)
    assert row['heading_deg'] == pytest.approx(7.5) and (row['tight_bev'], row['loose_3d']) == (4, 4)
    follow = [_pair(p['gt_box'], dl=0.1) for p in fixed]
    row2 = s2r.box_error_row({'per_frame': [{'objects': [{'name': 'Car', 'pair': p} for p in follow]}],
                              'confident_false_positives': {}})
    assert row2['length_slope'] == pytest.approx(1.0) and row2['dl_cm'] == pytest.approx(10.0)
    # the cars ahead show the sensor their ends only (within 1 m of their side planes); beside the road, 6 m to the
    # left, they show a side: only those count for the side slope (and 30 m away is beyond its range)
    assert row['side_pairs'] == 0 and row['length_slope_side'] is None
    beside = [_pair([x, 6.0, -1.0, L, 1.6, 1.5, 0.0], dl=0.1) for x, L in zip((5.0, 10.0, 15.0, 30.0), lengths)]
    row3 = s2r.box_error_row({'per_frame': [{'objects': [{'name': 'Car', 'pair': p} for p in fixed + beside]}],
                              'confident_false_positives': {}})
    assert row3['side_pairs'] == 3 and row3['length_slope_side'] == pytest.approx(1.0)
    few = s2r.box_error_row({'per_frame': [{'objects': [{'name': 'Car', 'pair': p} for p in follow[:2]]}],
                             'confident_false_positives': {}})
    assert few['length_slope'] is None
    ap = {'3D strict': 0.0, 'BEV strict': 1.0, '3D loose': 2.0, 'BEV loose': 3.0, 'moderate_positives': 5,
          'ap_ceiling': 10.0}
    lines = s2r.zoo_lines([{'model': 'M', 'frames': ['000001'], 'ap': ap, 'errors': row},
                           {'model': 'N', 'frames': ['000001'], 'ap': ap, 'errors': few}], 'title')
    assert row['end_pairs'] == 4 and row['near_end_cm'] == pytest.approx(row['far_end_cm'])   # centred boxes
    assert (f"| M | 4 / 5 | +0.0 | +5.0 | 0.00 | – (0 pairs) | {row['near_end_cm']:+.1f} / {row['far_end_cm']:+.1f} "
            "(4 pairs) | +0.0 | +4.0 | 7.5 | 4 of 4 | 1.5 (0.5 / 0.0 / 1.0) | 0.5 |") in lines
    assert any(line.startswith('| N | 2 / 2 |') and '| – |' in line for line in lines)
    empty = s2r.error_table([{'model': 'E', 'errors': {'cars': 3, 'pairs': 0, 'fp_per_frame': 0.5}}], 'errors')
    assert empty[2].startswith('| E | 0 / 3 | – |') and empty[2].count('|') == empty[0].count('|')
    assert not any('synthetic val frames' in line for line in lines)
    both = s2r.zoo_lines([{'model': 'M', 'frames': ['000001'], 'ap': ap, 'errors': row, 'synthetic_errors': row2,
                           'synthetic_frames': 40, 'generator_version': 5}], 'title')
    i = next(k for k, line in enumerate(both) if '40 synthetic val frames of this tree\'s generator (version 5' in line)
    assert both[i + 4].startswith('| M | 4 / 4 | +0.0 | +10.0 | 1.00 | – (0 pairs) |')   # the synthetic table's row


def test_near_and_far_end_errors():
    """The ends along the label's length axis: a box shifted away from the sensor falls short of the near end and
    reaches beyond the far one, whichever way the label or the prediction points; cars beside the sensor or beyond
    END_RANGE do not count."""
    def ends(pairs):
        row = s2r.box_error_row({'per_frame': [{'objects': [{'name': 'Car', 'pair': p} for p in pairs]}],
                                 'confident_false_positives': {}})
        return row['end_pairs'], row['near_end_cm'], row['far_end_cm']
    ahead = [10.0, 0.0, -1.0, 3.5, 1.6, 1.5, 0.0]
    away = (0.3, 0.0, 0.0)                                           # 30 cm further from the sensor
    assert ends([_pair(ahead, away)]) == (1, pytest.approx(-30.0), pytest.approx(30.0))
    assert ends([_pair(ahead[:6] + [np.pi], away)]) == (1, pytest.approx(-30.0), pytest.approx(30.0))
    assert ends([_pair(ahead, away, dyaw=np.pi)]) == (1, pytest.approx(-30.0), pytest.approx(30.0))
    turned = _pair(ahead, away, dyaw=np.pi / 2)
    turned['pred_box'][3:5] = [1.6, 3.5]                             # the same box, length and width swapped
    assert ends([turned]) == (1, pytest.approx(-30.0), pytest.approx(30.0))
    # a heading error is not length: the midpoints of the turned box's end faces, not its corners, are its ends
    tilted = 100 * (np.cos(np.radians(10.0)) - 1) * 3.5 / 2
    assert ends([_pair(ahead, dyaw=np.radians(10.0))]) == (1, pytest.approx(tilted), pytest.approx(tilted))
    longer = _pair([-12.0, 3.0, -1.0, 3.5, 1.6, 1.5, 0.2], dl=0.4)   # behind the sensor, 40 cm longer, centred
    assert ends([longer]) == (1, pytest.approx(20.0), pytest.approx(20.0))
    beside = _pair([0.5, 5.0, -1.0, 3.5, 1.6, 1.5, 0.0], away)     # the sensor within the car's length span
    far_away = _pair([40.0, 0.0, -1.0, 3.5, 1.6, 1.5, 0.0], away)
    assert ends([beside, far_away]) == (0, None, None)


def test_compare_puts_checkpoints_side_by_side_on_the_same_frames(monkeypatch, tmp_path, capsys):
    """--compare: every LABEL=CKPT through report_rows with one synthetic split; a missing file is refused."""
    seen = {}
    ap = {'3D strict': 1.0, 'BEV strict': 2.0, '3D loose': 3.0, 'BEV loose': 4.0, 'moderate_positives': 5,
          'ap_ceiling': 10.0}
    errors = {'cars': 3, 'pairs': 0, 'fp_per_frame': 0.5}

    def rows(models, root=None, log=None, synthetic_root=None):
        seen['models'], seen['synthetic_root'] = models, synthetic_root
        return [{'model': m, 'file': 'f', 'frames': ['000001'], 'ap': ap, 'errors': errors,
                 'synthetic_errors': errors, 'synthetic_ap': dict(ap, **{'3D strict': 7.0 + k}),
                 'synthetic_frames': 12, 'generator_version': 5} for k, (m, _, _) in enumerate(models)]
    monkeypatch.setattr(s2r, 'report_rows', rows)
    monkeypatch.setattr(s2r, 'synthetic_split', lambda out, frames: seen.setdefault('frames', frames) and out)
    a, b = tmp_path / 'a.pth', tmp_path / 'b.pth'
    a.write_bytes(b'x')
    b.write_bytes(b'x')
    out = s2r.main(['--compare', f'zoo={a}', f'w2={b}', '--synthetic-frames', '12', '--out', str(tmp_path)])
    assert [m[0] for m in seen['models']] == ['zoo', 'w2'] and [m[2] for m in seen['models']] == [str(a), str(b)]
    assert seen['frames'] == 12 and len(out) == 2
    text = capsys.readouterr().out
    assert '| zoo | 7.0 | 2.0 | 3.0 | 4.0 |' in text and '| w2 | 8.0 | 2.0 | 3.0 | 4.0 |' in text
    assert (tmp_path / 'compare.json').is_file()
    doc = tmp_path / 'doc.md'
    doc.write_text('# d\n<!-- sim-to-real: w2 -->\nold\n<!-- end of sim-to-real: w2 -->\n')
    s2r.main(['--compare', f'zoo={a}', f'w2={b}', '--out', str(tmp_path), '--doc', str(doc), '--section', 'w2',
              '--title', 'Size weights'])
    text = doc.read_text()
    assert 'old' not in text and 'Size weights, written by' in text and '| w2 | 8.0 | 2.0 | 3.0 | 4.0 |' in text
    with pytest.raises(SystemExit, match='not LABEL=CHECKPOINT'):
        s2r.main(['--compare', f'x={tmp_path / "missing.pth"}', '--out', str(tmp_path)])
