"""Custom LiDAR-only dataset end to end (incl. xyz-only), validate_dataset, and a synthetic KITTI set."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from pdmssd.config import load_yaml
from pdmssd.datasets import CustomDataset, KittiDataset, build_dataloader
from pdmssd.datasets.custom import create_custom_infos, read_custom_label, write_custom_label
from pdmssd.datasets.kitti.kitti_infos import create_kitti_infos
from pdmssd.datasets.validate import validate_dataset
from pdmssd.utils import box_utils

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CFG = os.path.join(REPO, 'cfgs', 'dataset_configs', 'custom_dataset.yaml')
CLASSES = ['Vehicle', 'Pedestrian']


def _scene(rng, n_obj):
    """Ground points plus dense points on n_obj non-overlapping boxes; returns (points (N,4), boxes, names)."""
    boxes, names = [], []
    for i in range(n_obj):
        cls = 'Vehicle' if i % 2 == 0 else 'Pedestrian'
        dims = [4.0, 1.8, 1.6] if cls == 'Vehicle' else [0.8, 0.7, 1.8]
        boxes.append([-30 + 12 * i, rng.uniform(-10, 10), -1.0 + dims[2] / 2 - 0.6, *dims, rng.uniform(-3, 3)])
        names.append(cls)
    boxes = np.array(boxes, np.float32).reshape(-1, 7)
    ground = np.c_[rng.uniform(-40, 40, (3000, 2)), np.full(3000, -1.6), rng.uniform(0, 1, 3000)]
    objs = []
    for b in boxes:
        local = rng.uniform(-0.45, 0.45, (200, 3)) * b[3:6]
        c, s = np.cos(b[6]), np.sin(b[6])
        objs.append(np.c_[local[:, 0] * c - local[:, 1] * s + b[0], local[:, 0] * s + local[:, 1] * c + b[1],
                          local[:, 2] + b[2], rng.uniform(0, 1, 200)])
    pts = np.concatenate([ground] + objs).astype(np.float32)
    return pts, boxes, np.array(names)


@pytest.fixture(scope='module')
def custom_root(tmp_path_factory):
    root = tmp_path_factory.mktemp('custom')
    rng = np.random.default_rng(0)
    os.makedirs(root / 'points')
    os.makedirs(root / 'ImageSets')
    ids = [f'{i:04d}' for i in range(4)]
    for k, fid in enumerate(ids):
        pts, boxes, names = _scene(rng, 4 if k < 3 else 0)
        if k % 2:
            np.save(root / 'points' / f'{fid}.npy', pts.astype(np.float64))    # any float dtype
        else:
            pts.tofile(root / 'points' / f'{fid}.bin')
        write_custom_label(root / 'labels' / f'{fid}.txt', boxes, names)
    (root / 'ImageSets' / 'train.txt').write_text('\n'.join(ids[:3]) + '\n')
    (root / 'ImageSets' / 'val.txt').write_text('\n'.join(ids[2:]) + '\n')
    written = create_custom_infos(str(root), num_features=4, workers=1)
    assert set(written) == {'train', 'val', 'dbinfos_train'}
    return root


def custom_cfg(xyz_only=False):
    cfg = load_yaml(CFG)
    groups = cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][0]
    groups['SAMPLE_GROUPS'] = ['Vehicle:6', 'Pedestrian:4']
    for p in cfg['DATA_PROCESSOR']:
        if p['NAME'] == 'sample_points':
            p['NUM_POINTS'] = {'train': 2048, 'test': 2048}
    if xyz_only:
        cfg['POINT_FEATURE_ENCODING']['used_feature_list'] = ['x', 'y', 'z']
    return cfg


def test_label_format_round_trip_and_errors(tmp_path):
    boxes = np.array([[1, 2, 3, 4, 5, 6, 0.5]], np.float32)
    write_custom_label(tmp_path / 'a.txt', boxes, ['Vehicle'])
    b, n = read_custom_label(tmp_path / 'a.txt')
    np.testing.assert_allclose(b, boxes) and n.tolist() == ['Vehicle']
    (tmp_path / 'b.txt').write_text('# comment\n\n1 2 3 4 5 6 0 Car\n1 2 3 4 5 Car\n')
    with pytest.raises(ValueError, match=r'b.txt:4: expected 8 fields'):
        read_custom_label(tmp_path / 'b.txt')
    (tmp_path / 'c.txt').write_text('1 2 3 4 0 6 0 Car\n')
    with pytest.raises(ValueError, match=r'c.txt:1: box sizes'):
        read_custom_label(tmp_path / 'c.txt')
    (tmp_path / 'd.txt').write_text('1 2 3 4 1 6 0 7\n')
    with pytest.raises(ValueError, match='class name'):
        read_custom_label(tmp_path / 'd.txt')
    (tmp_path / 'e.txt').write_text('')
    assert read_custom_label(tmp_path / 'e.txt')[0].shape == (0, 7)


@pytest.mark.parametrize('xyz_only', [False, True])
def test_custom_end_to_end(custom_root, xyz_only):
    ds, loader, _ = build_dataloader(custom_cfg(xyz_only), CLASSES, batch_size=2, root_path=str(custom_root),
                                     workers=0, training=True, seed=0)
    assert isinstance(ds, CustomDataset) and ds.num_point_features == (3 if xyz_only else 4)
    batch = next(iter(loader))
    assert batch['points'].shape == (2 * 2048, 1 + ds.num_point_features)
    assert batch['gt_boxes'].shape[0] == 2 and batch['gt_boxes'].shape[2] == 8
    assert 'calib' not in batch and 'image_shape' not in batch
    assert set(np.unique(batch['gt_boxes'][..., 7])) <= {0.0, 1.0, 2.0}
    # GT sampling from the custom database pasted objects: more boxes than the 4 labelled ones
    counts = [len(ds[i]['gt_boxes']) for i in range(3)]
    assert max(counts) > 4
    test_ds = CustomDataset(custom_cfg(xyz_only), CLASSES, training=False, root_path=str(custom_root))
    np.testing.assert_array_equal(test_ds[1]['points'], test_ds[1]['points'])
    assert test_ds[1]['points'].shape == (2048, ds.num_point_features)
    assert test_ds[1]['gt_boxes'].shape == (0, 8)                          # the frame without labels is kept


def test_custom_prediction_and_evaluation(custom_root):
    ds = CustomDataset(custom_cfg(), CLASSES, training=False, root_path=str(custom_root))
    batch = ds.collate_batch([ds[0], ds[1]])
    preds = []
    for info in ds.infos:
        gt = info['annos']['gt_boxes_lidar']
        labels = np.array([CLASSES.index(n) + 1 for n in info['annos']['name']])
        preds.append({'pred_boxes': torch.from_numpy(gt), 'pred_scores': torch.full((len(gt),), 0.9),
                      'pred_labels': torch.from_numpy(labels)})
    annos = ds.generate_prediction_dicts(batch, preds, CLASSES)
    assert annos[0]['name'].tolist() == ds.infos[0]['annos']['name'].tolist()
    _, res = ds.evaluation(annos, CLASSES)
    _, res_none = ds.evaluation([{'frame_id': a['frame_id'], 'name': a['name'][:0], 'score': a['score'][:0],
                                  'boxes_lidar': a['boxes_lidar'][:0]} for a in annos], CLASSES)
    assert res['Car_3d/moderate_R40'] > res_none['Car_3d/moderate_R40'] == 0


def test_custom_config_errors(custom_root):
    cfg = custom_cfg()
    cfg['POINT_FEATURE_ENCODING']['src_feature_list'] = ['x', 'y', 'z']
    cfg['POINT_FEATURE_ENCODING']['used_feature_list'] = ['x', 'y', 'z']
    with pytest.raises(Exception, match='infos were created with 4 point features'):
        CustomDataset(cfg, CLASSES, training=False, root_path=str(custom_root))
    cfg = custom_cfg()
    cfg['POINT_FEATURE_ENCODING']['used_feature_list'] = ['x', 'y', 'z', 'ring']
    with pytest.raises(Exception, match="'ring'"):
        CustomDataset(cfg, CLASSES, training=False, root_path=str(custom_root))


@pytest.mark.subprocess
def test_validate_dataset(custom_root, tmp_path):
    rep = validate_dataset(str(custom_root), point_cloud_range=[-20, -40, -3, 70.4, 40, 1])
    assert rep['format'] == 'custom' and not rep['errors']
    assert rep['num_frames'] == 4 and rep['splits'] == {'train': 3, 'val': 2}
    assert rep['class_counts'] == {'Vehicle': 6, 'Pedestrian': 6}        # frame 0002 (train and val) counted once
    assert any('several splits: 0002 (train, val)' in w for w in rep['warnings'])
    assert rep['frames_without_boxes'] == ['val/0003']
    assert any('centre outside' in w for w in rep['warnings'])           # the boxes at x = -30
    assert rep['point_range']['min'][0] < -39
    tool = os.path.join(REPO, 'tools', 'validate_dataset.py')
    ok = subprocess.run([sys.executable, tool, '--data-path', str(custom_root)], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert 'boxes per class: Pedestrian: 6, Vehicle: 6' in ok.stdout
    # a broken copy: corrupt .bin, bad label line, a box with no points
    import shutil
    bad = tmp_path / 'bad'
    shutil.copytree(custom_root, bad)
    with open(bad / 'points' / '0000.bin', 'ab') as f:
        f.write(b'\x00\x00')
    (bad / 'labels' / '0001.txt').write_text('1 2 3 Car\n')
    (bad / 'labels' / '0002.txt').write_text('100 100 0 1 1 1 0 Vehicle\n')
    rep = validate_dataset(str(bad))
    assert any('0000.bin' in e and 'multiple of 16' in e for e in rep['errors'])
    assert any('0001.txt:1' in e for e in rep['errors'])
    assert any('box 0 (Vehicle)' in b for b in rep['boxes_without_points'])
    res = subprocess.run([sys.executable, tool, '--data-path', str(bad)], capture_output=True, text=True)
    assert res.returncode == 1 and 'ERROR' in res.stdout


def test_synthetic_kitti_set(tmp_path):
    """3 train + 1 val frames from SYNTH's ray-cast generator: infos, db, road planes, a batch."""
    gen = pytest.importorskip('pdmssd.datasets.synthetic.generate')
    root = str(tmp_path / 'synth')
    gen.generate_dataset(root, 3, 1, seed=0, workers=1, num_columns=512)
    create_kitti_infos(root, workers=1)
    cfg = load_yaml(os.path.join(REPO, 'cfgs', 'dataset_configs', 'kitti_dataset.yaml'))   # USE_ROAD_PLANE True
    ds, loader, _ = build_dataloader(cfg, ['Car', 'Pedestrian', 'Cyclist'], batch_size=2, root_path=root,
                                     workers=0, training=True, seed=0)
    assert ds.use_road_plane
    batch = next(iter(loader))
    assert batch['points'].shape == (2 * 16384, 5) and batch['gt_boxes'].shape[0] == 2
    for i in range(2):
        g = batch['gt_boxes'][i]
        g = g[g[:, 7] > 0]
        assert np.all(np.isin(g[:, 7], [1, 2, 3]))
        ov = box_utils.boxes_bev_overlap(g, g)
        np.fill_diagonal(ov, False)
        assert not ov.any()
    val = KittiDataset(cfg, ['Car', 'Pedestrian', 'Cyclist'], training=False, root_path=root)
    np.testing.assert_array_equal(val[0]['points'], val[0]['points'])
    rep = validate_dataset(root)
    assert rep['format'] == 'kitti' and not rep['errors']


def test_custom_three_column_files(tmp_path):
    """xyz-only files (N, 3): infos, GT database with 3 features and a training batch."""
    rng = np.random.default_rng(5)
    root = tmp_path / 'xyz'
    os.makedirs(root / 'points')
    os.makedirs(root / 'ImageSets')
    for fid in ('a', 'b'):
        pts, boxes, names = _scene(rng, 3)
        np.save(root / 'points' / f'{fid}.npy', pts[:, :3])
        write_custom_label(root / 'labels' / f'{fid}.txt', boxes, names)
    (root / 'ImageSets' / 'train.txt').write_text('a\nb\n')
    create_custom_infos(str(root), num_features=3, workers=1)
    cfg = custom_cfg(xyz_only=True)
    cfg['POINT_FEATURE_ENCODING']['src_feature_list'] = ['x', 'y', 'z']
    cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][0]['NUM_POINT_FEATURES'] = 3
    ds, loader, _ = build_dataloader(cfg, CLASSES, batch_size=2, root_path=str(root), workers=0, seed=1)
    batch = next(iter(loader))
    assert ds.num_point_features == 3 and batch['points'].shape == (4096, 4)
    assert max(len(ds[i]['gt_boxes']) for i in range(2)) > 3          # objects pasted from the 3-column db


def test_items_never_modify_infos(custom_root):
    ds = CustomDataset(custom_cfg(), CLASSES, training=True, root_path=str(custom_root), seed=0)
    before = [info['annos']['gt_boxes_lidar'].copy() for info in ds.infos]
    for i in range(len(ds)):
        ds[i]
    for b, info in zip(before, ds.infos):
        np.testing.assert_array_equal(b, info['annos']['gt_boxes_lidar'])


def test_create_custom_infos_cli(custom_root, tmp_path, capsys):
    from conftest import load_tool
    tool = load_tool('create_custom_infos')
    assert tool.main(['--data-path', str(custom_root), '--save-path', str(tmp_path), '--workers', '1',
                      '--splits', 'train']) == 0
    out = capsys.readouterr().out
    assert (tmp_path / 'custom_infos_train.pkl').is_file() and 'custom_infos_train.pkl' in out
    with pytest.raises(SystemExit):
        tool.main(['--data-path', str(custom_root), '--num-features', '2'])
    assert tool.main(['--data-path', str(tmp_path), '--splits', 'nosuchsplit']) == 1
