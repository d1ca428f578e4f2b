"""KittiDataset end to end: __getitem__, collate, dataloader, determinism, worker RNG streams, bad input."""
import copy
import os
import pickle
import shutil

import numpy as np
import pytest
import torch

from pdmssd.config import ConfigError, load_yaml, resolve_module
from pdmssd.datasets import KittiDataset, build_dataloader, collate_batch
from pdmssd.datasets.kitti.kitti_infos import create_kitti_infos

TESTS = os.path.dirname(os.path.abspath(__file__))
KITTI = os.path.join(TESTS, 'data', 'kitti')
CFG = os.path.join(os.path.dirname(TESTS), 'cfgs', 'dataset_configs', 'kitti_dataset.yaml')
CLASSES = ['Car', 'Pedestrian', 'Cyclist']


@pytest.fixture(scope='module')
def kitti_root(tmp_path_factory):
    root = tmp_path_factory.mktemp('kitti_pipe')
    shutil.copytree(KITTI, root, dirs_exist_ok=True)
    create_kitti_infos(str(root), workers=1)
    return str(root)


def kitti_cfg(road_plane=False, **over):
    cfg = load_yaml(CFG)
    cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][0]['USE_ROAD_PLANE'] = road_plane
    cfg.update(over)
    return cfg


def test_config_resolves_and_rejects_typos():
    cfg = resolve_module(load_yaml(CFG), 'DATASETS', 'DATA_CONFIG')
    assert cfg.DATA_PROCESSOR[1].NUM_POINTS.train == 16384
    assert cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST[0].SAMPLE_GROUPS == ['Car:20', 'Pedestrian:15', 'Cyclist:15']
    bad = load_yaml(CFG)
    bad['FOV_POINT_ONLY'] = True
    with pytest.raises(ConfigError, match="FOV_POINTS_ONLY"):
        resolve_module(bad, 'DATASETS', 'DATA_CONFIG')
    bad = load_yaml(CFG)
    bad['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][1]['ALONG_AXIS'] = ['x']
    with pytest.raises(ConfigError, match='ALONG_AXIS_LIST'):
        resolve_module(bad, 'DATASETS', 'DATA_CONFIG')


def test_train_item_and_collate(kitti_root):
    ds = KittiDataset(kitti_cfg(), CLASSES, training=True, root_path=kitti_root, seed=0)
    assert ds.num_point_features == 4 and ds.point_cloud_range.dtype == np.float32
    item = ds[0]
    assert item['points'].shape == (16384, 4) and item['points'].dtype == np.float32
    assert item['gt_boxes'].shape[1] == 8 and np.all(item['gt_boxes'][:, 7] == 1)
    r = ds.point_cloud_range
    assert np.all(item['points'][:, 0] >= r[0]) and np.all(item['points'][:, 1] <= r[4])
    assert np.all(np.abs(item['gt_boxes'][:, 6]) <= np.pi)
    batch = collate_batch([item, ds[0]])
    assert batch['batch_size'] == 2
    assert batch['points'].shape == (2 * 16384, 5)
    assert set(np.unique(batch['points'][:, 0])) == {0.0, 1.0}
    assert batch['gt_boxes'].shape[0] == 2 and batch['gt_boxes'].shape[2] == 8
    assert batch['frame_id'].tolist() == ['000008', '000008']
    assert batch['image_shape'].tolist() == [[375, 1242]] * 2 and len(batch['calib']) == 2
    assert batch['use_lead_xyz'].tolist() == [True, True]


def test_collate_pads_gt_and_never_empty():
    a = {'points': np.ones((3, 4), np.float32), 'gt_boxes': np.ones((2, 8), np.float32), 'frame_id': 'a'}
    b = {'points': np.ones((1, 4), np.float32), 'gt_boxes': np.zeros((0, 8), np.float32), 'frame_id': 'b'}
    batch = collate_batch([a, b])
    assert batch['gt_boxes'].shape == (2, 2, 8) and np.all(batch['gt_boxes'][1] == 0)
    assert batch['points'][:, 0].tolist() == [0, 0, 0, 1]
    empty = collate_batch([b, b])
    assert empty['gt_boxes'].shape == (2, 1, 8) and not empty['gt_boxes'].any()


def test_test_mode_is_deterministic_and_keeps_far_points(kitti_root):
    cfg = kitti_cfg()
    ds1 = KittiDataset(cfg, CLASSES, training=False, root_path=kitti_root)
    ds2 = KittiDataset(cfg, CLASSES, training=False, root_path=kitti_root, seed=123)
    p1, p2 = ds1[0]['points'], ds2[0]['points']
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(p1, ds1[0]['points'])
    _, loader, _ = build_dataloader(cfg, CLASSES, batch_size=1, root_path=kitti_root, workers=1, training=False)
    np.testing.assert_array_equal(next(iter(loader))['points'][:, 1:], p1)
    # the 40 m rule: every FOV point in x/y range and >= 40 m away survives the subsampling
    raw = ds1.get_lidar('000008')
    calib = ds1.get_calib('000008')
    raw = raw[calib.fov_flag(raw, (375, 1242))]
    far = raw[(np.linalg.norm(raw[:, :3], axis=1) >= 40) & (raw[:, 0] <= 70.4)]
    assert len(far) > 0
    kept = {tuple(p) for p in p1}
    assert all(tuple(p) in kept for p in far)
    assert 'gt_boxes' in ds1[0]          # test mode keeps GT (class-filtered) for evaluation/recall


def test_worker_streams_differ_and_are_reproducible(kitti_root):
    cfg = kitti_cfg()
    cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'] = cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][1:]   # no db needed

    def run(seed, epoch=0):
        ds, loader, _ = build_dataloader(cfg, CLASSES, batch_size=1, root_path=kitti_root, workers=2,
                                         training=True, seed=seed)
        ds.infos = ds.infos * 2           # the same frame twice: one per worker
        loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=2, shuffle=False,
                                             collate_fn=ds.collate_batch, worker_init_fn=loader.worker_init_fn)
        ds.set_epoch(epoch)
        return [b['gt_boxes'] for b in loader]
    a = run(7)
    assert not np.allclose(a[0], a[1])        # the two workers drew different augmentations
    b = run(7)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = run(7, epoch=1)
    assert not np.allclose(a[0], c[0])        # a new epoch gives new streams


def test_main_process_streams(kitti_root):
    ds = KittiDataset(kitti_cfg(), CLASSES, training=True, root_path=kitti_root, seed=3)
    draws = {}
    for wid in (None, 0, 1):
        ds.reseed(wid)
        draws[wid] = ds.rng.random(4)
    assert not np.allclose(draws[0], draws[1]) and not np.allclose(draws[None], draws[0])
    ds.reseed(0)
    np.testing.assert_array_equal(ds.rng.random(4), draws[0])
    state = np.random.get_state()[1].copy()
    ds[0]
    np.testing.assert_array_equal(np.random.get_state()[1], state)    # the global RNG is never used


def _mutated_root(tmp_path, kitti_root):
    root = tmp_path / 'k'
    shutil.copytree(kitti_root, root)
    return root


def test_empty_and_dontcare_labels_are_kept(tmp_path, kitti_root):
    root = _mutated_root(tmp_path, kitti_root)
    with open(root / 'kitti_infos_train.pkl', 'rb') as f:
        infos = pickle.load(f)
    dc = copy.deepcopy(infos[0])
    keep = dc['annos']['name'] == 'DontCare'
    dc['annos'] = {k: (v[keep] if k != 'gt_boxes_lidar' else v[:0]) for k, v in dc['annos'].items()}
    empty = copy.deepcopy(infos[0])
    empty['annos'] = {k: v[:0] for k, v in empty['annos'].items()}
    with open(root / 'kitti_infos_train.pkl', 'wb') as f:
        pickle.dump([dc, empty], f)
    cfg = kitti_cfg()
    cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'] = cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][1:]
    ds = KittiDataset(cfg, CLASSES, training=True, root_path=str(root), seed=0)
    items = [ds[0], ds[1]]
    for it in items:
        assert it['gt_boxes'].shape == (0, 8) and it['points'].shape == (16384, 4)
    batch = collate_batch(items)
    assert batch['gt_boxes'].shape == (2, 1, 8)


def test_resample_empty_frames_option(tmp_path, kitti_root, caplog):
    root = _mutated_root(tmp_path, kitti_root)
    with open(root / 'kitti_infos_train.pkl', 'rb') as f:
        infos = pickle.load(f)
    empty = copy.deepcopy(infos[0])
    empty['annos'] = {k: v[:0] for k, v in empty['annos'].items()}
    with open(root / 'kitti_infos_train.pkl', 'wb') as f:
        pickle.dump([empty, infos[0]], f)
    cfg = kitti_cfg(RESAMPLE_EMPTY_FRAMES=True)
    cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'] = cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][1:]
    ds = KittiDataset(cfg, CLASSES, training=True, root_path=str(root), seed=0)
    with caplog.at_level('INFO', logger='pdmssd.datasets'):
        it = ds[0]
    assert len(it['gt_boxes']) == 6 and 'RESAMPLE_EMPTY_FRAMES' in caplog.text


def test_frame_without_points_in_range(tmp_path, kitti_root, caplog):
    root = _mutated_root(tmp_path, kitti_root)
    far = np.array([[500.0, 0.0, 0.0, 0.5]] * 10, np.float32)       # all outside the x range
    far.tofile(root / 'training' / 'velodyne' / '000008.bin')
    cfg = kitti_cfg(FOV_POINTS_ONLY=False)
    ds = KittiDataset(cfg, CLASSES, training=False, root_path=str(root))
    with caplog.at_level('WARNING', logger='pdmssd.datasets'):
        it = ds[0]
    assert it['points'].shape == (16384, 4) and 'frame 000008: no point left' in caplog.text
    np.testing.assert_array_equal(it['points'][0], [0, -40, -3, 0])
    ds = KittiDataset(kitti_cfg(FOV_POINTS_ONLY=False, EMPTY_FRAME_POLICY='error'), CLASSES, training=False,
                      root_path=str(root))
    with pytest.raises(ValueError, match='frame 000008: no point left after mask_points_and_boxes_outside_range'):
        ds[0]


def test_bad_files(tmp_path, kitti_root, caplog):
    root = _mutated_root(tmp_path, kitti_root)
    velo = root / 'training' / 'velodyne' / '000008.bin'
    pts = np.fromfile(velo, dtype=np.float32).reshape(-1, 4)
    pts[:5, 0] = np.nan
    pts[5:7, 2] = np.inf
    pts.tofile(velo)
    ds = KittiDataset(kitti_cfg(), CLASSES, training=False, root_path=str(root))
    with caplog.at_level('WARNING', logger='pdmssd.datasets'):
        it = ds[0]
    assert np.isfinite(it['points']).all() and 'dropped 7 of 17238 points' in caplog.text
    with pytest.raises(ValueError, match='NaN/inf'):
        KittiDataset(kitti_cfg(NONFINITE_POINTS='error'), CLASSES, training=False, root_path=str(root))[0]
    with open(velo, 'ab') as f:
        f.write(b'\x00' * 6)                       # corrupt: size no longer a multiple of 16
    with pytest.raises(ValueError, match='000008.bin: size .* not a multiple of 16'):
        ds[0]
    os.remove(velo)
    with pytest.raises(FileNotFoundError, match='velodyne/000008.bin'):
        ds[0]
    with pytest.raises(FileNotFoundError, match='kitti_infos_nope.pkl'):
        KittiDataset(kitti_cfg(INFO_PATH={'train': ['x'], 'test': ['kitti_infos_nope.pkl']}), CLASSES,
                     training=False, root_path=str(root))
    with pytest.raises(ConfigError, match='planes'):
        KittiDataset(kitti_cfg(road_plane=True), CLASSES, training=True, root_path=str(root))
    with pytest.raises(FileNotFoundError, match='kitti_dbinfos_train.pkl'):
        os.remove(root / 'kitti_dbinfos_train.pkl')
        KittiDataset(kitti_cfg(), CLASSES, training=True, root_path=str(root))


def test_prediction_dicts_and_evaluation(tmp_path, kitti_root):
    ds = KittiDataset(kitti_cfg(), CLASSES, training=False, root_path=kitti_root)
    batch = collate_batch([ds[0]])
    calib = batch['calib'][0]
    gt = ds.infos[0]['annos']['gt_boxes_lidar']
    preds = [{'pred_boxes': torch.from_numpy(gt.copy()), 'pred_scores': torch.linspace(0.9, 0.4, len(gt)),
              'pred_labels': torch.ones(len(gt), dtype=torch.long)}]
    annos = ds.generate_prediction_dicts(batch, preds, CLASSES, output_path=str(tmp_path / 'res'))
    a = annos[0]
    assert a['frame_id'] == '000008' and a['name'].tolist() == ['Car'] * 6
    np.testing.assert_allclose(a['location'], ds.infos[0]['annos']['location'][:6], atol=1e-4)
    np.testing.assert_allclose(a['dimensions'], ds.infos[0]['annos']['dimensions'][:6], atol=1e-4)
    assert (tmp_path / 'res' / '000008.txt').read_text().count('\n') == 6
    assert calib is not None
    result_str, result = ds.evaluation(annos, ['Car'])
    # perfect predictions score exactly like the GT labels used as detections (on one frame the official
    # 41-point curve quantises AP, so the value itself is not 100)
    from pdmssd.datasets.kitti.eval import get_official_eval_result
    gt_as_dt = copy.deepcopy(ds.infos[0]['annos'])
    keep = gt_as_dt['name'] != 'DontCare'
    gt_as_dt = {k: np.asarray(v)[keep] for k, v in gt_as_dt.items() if k != 'gt_boxes_lidar'}
    gt_as_dt['score'] = a['score']
    _, ref = get_official_eval_result([copy.deepcopy(ds.infos[0]['annos'])], [gt_as_dt], ['Car'])
    assert 'Car' in result_str and result['Car_3d/moderate_R40'] > 0
    for key in ('Car_3d/easy_R40', 'Car_3d/moderate_R40', 'Car_bev/hard_R40', 'Car_image/moderate_R40'):
        assert result[key] == pytest.approx(ref[key]), key


def test_unlabelled_test_split(tmp_path, kitti_root):
    root = tmp_path / 'k'
    shutil.copytree(KITTI, root)
    shutil.copytree(root / 'training', root / 'testing')
    shutil.rmtree(root / 'testing' / 'label_2')
    (root / 'ImageSets' / 'test.txt').write_text('000008\n')
    written = create_kitti_infos(str(root), workers=1, with_gt_database=False)
    assert 'test' in written
    info = pickle.load(open(written['test'], 'rb'))[0]
    assert 'annos' not in info and info['image']['image_shape'].tolist() == [375, 1242]
    cfg = kitti_cfg(DATA_SPLIT={'train': 'train', 'test': 'test'},
                    INFO_PATH={'train': ['kitti_infos_train.pkl'], 'test': ['kitti_infos_test.pkl']})
    ds = KittiDataset(cfg, CLASSES, training=False, root_path=str(root))
    assert ds.root_split_path.endswith('testing')
    batch = collate_batch([ds[0]])
    assert 'gt_boxes' not in batch and batch['points'].shape == (16384, 5)
    with pytest.raises(ValueError, match='no labels'):
        ds.evaluation([{}], CLASSES)


def test_distributed_samplers(tmp_path, kitti_root):
    import torch.distributed as dist
    from pdmssd.datasets.dataloader import ResumableSampler, SeededDataset
    # evaluation shards: no padding, no frame twice; training shards: padded to equal length
    shards = [[i for i, _ in ResumableSampler(5, shuffle=False, rank=r, world_size=2, pad=False)] for r in range(2)]
    assert shards == [[0, 2, 4], [1, 3]]
    assert [len(ResumableSampler(5, False, rank=r, world_size=2, pad=False)) for r in range(2)] == [3, 2]
    padded = [[i for i, _ in ResumableSampler(5, shuffle=False, rank=r, world_size=2)] for r in range(2)]
    assert padded == [[0, 2, 4], [1, 3, 0]]
    owner = not dist.is_initialized()          # another test may have left a group behind: reuse it
    if owner:
        dist.init_process_group('gloo', init_method=f'file://{tmp_path}/pg', rank=0, world_size=1)
    try:
        cfg = kitti_cfg()
        cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'] = cfg['DATA_AUGMENTOR']['AUG_CONFIG_LIST'][1:]
        ds, loader, sampler = build_dataloader(cfg, CLASSES, 1, dist=True, root_path=kitti_root, workers=0,
                                               training=True, seed=0)
        assert isinstance(sampler, ResumableSampler) and sampler.shuffle and sampler.pad
        test_set, test_loader, test_sampler = build_dataloader(cfg, CLASSES, 1, dist=True, root_path=kitti_root,
                                                               workers=0, training=False)
        assert isinstance(test_sampler, ResumableSampler) and not test_sampler.shuffle and not test_sampler.pad
        assert next(iter(loader))['points'].shape == (16384, 5)
        # what OpenPCDet-style code reads from loader.dataset reaches the dataset itself
        assert isinstance(test_loader.dataset, SeededDataset) and test_loader.dataset.class_names == CLASSES
        assert test_loader.dataset.evaluation == test_set.evaluation and len(test_loader.dataset) == len(test_set)
        np.testing.assert_array_equal(test_loader.dataset[0]['points'], test_set[0]['points'])
    finally:
        if owner:
            dist.destroy_process_group()


def test_corners_torch_matches_numpy():
    from pdmssd.utils import box_utils
    rng = np.random.default_rng(0)
    boxes = np.c_[rng.normal(size=(5, 3)), rng.uniform(1, 3, (5, 3)), rng.uniform(-3, 3, 5)]
    np.testing.assert_allclose(box_utils.boxes3d_to_corners3d(torch.from_numpy(boxes)).numpy(),
                               box_utils.boxes3d_to_corners3d(boxes), atol=1e-12)


def test_set_sample_seed_makes_items_pure(kitti_root):
    ds = KittiDataset(kitti_cfg(), CLASSES, training=True, root_path=kitti_root, seed=0)
    ds.set_sample_seed(5)
    a = ds[0]
    ds[0]
    ds.set_sample_seed(5)
    b = ds[0]
    np.testing.assert_array_equal(a['points'], b['points'])
    np.testing.assert_array_equal(a['gt_boxes'], b['gt_boxes'])
    assert all(aug.stateless for aug in ds.data_augmentor.augmentors if hasattr(aug, 'stateless'))


def _blas_threads():
    from threadpoolctl import threadpool_info
    return [d['num_threads'] for d in threadpool_info() if d['user_api'] == 'blas']


def test_frames_load_with_numpy_blas_on_one_thread(kitti_root, monkeypatch):
    # numpy's OpenBLAS workers spin after each call on the cores torch's threads need (numpy_blas_limit): a frame
    # is read and prepared with one BLAS thread, and the caller's setting is back afterwards
    from threadpoolctl import threadpool_limits
    ds = KittiDataset(kitti_cfg(), CLASSES, training=True, root_path=kitti_root, seed=0)
    seen = {}
    read, prepare = ds.get_input_dict, ds.prepare_data
    monkeypatch.setattr(ds, 'get_input_dict', lambda i: (seen.setdefault('read', _blas_threads()), read(i))[1])
    monkeypatch.setattr(ds, 'prepare_data', lambda d, r: (seen.setdefault('prep', _blas_threads()), prepare(d, r))[1])
    with threadpool_limits(2, user_api='blas'):
        assert set(_blas_threads()) == {2}
        ds[0]
        assert set(_blas_threads()) == {2}
    assert set(seen['read']) == {1} and set(seen['prep']) == {1}
