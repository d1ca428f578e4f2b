"""pdmssd.api.Detector: predictions on raw clouds without dataset infos (random weights and checkpoints)."""
import os
import numpy as np
import pytest
import torch

from pdmssd.api import Detector, lidar_only_calibration, prediction_to_kitti_annos
from pdmssd.utils.point_io import write_pcd

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KITTI = os.path.join(REPO, 'tests', 'data', 'kitti', 'training')
BIN = os.path.join(KITTI, 'velodyne', '000008.bin')


def write_tiny_config(folder, base='pdm_ssd.yaml', num_points=2048):
    """The repo's config with fewer points / centres, so a CPU forward takes about a second."""
    path = os.path.join(folder, f'tiny_{base}')
    head = 'POINT_HEAD:\n    NUM_PSEUDO_CENTERS: 64\n' if base.startswith('pdm') else ''
    with open(path, 'w') as f:
        f.write(f"""_BASE_CONFIG_: {os.path.join(REPO, 'cfgs', 'kitti_models', base)}
DATA_CONFIG:
  DATA_PROCESSOR:
    - NAME: mask_points_and_boxes_outside_range
      REMOVE_OUTSIDE_BOXES: True
    - NAME: sample_points
      NUM_POINTS: {{'train': {num_points}, 'test': {num_points}}}
    - NAME: shuffle_points
      SHUFFLE_ENABLED: {{'train': True, 'test': False}}
MODEL:
  BACKBONE_3D:
    SA_CONFIG:
      NPOINT_LIST: [512, 256, 128, 64, -1, -1]
""" + ''.join('  ' + line + '\n' for line in head.splitlines()))
    return path


@pytest.fixture(scope='module')
def tiny_cfg(tmp_path_factory):
    return write_tiny_config(str(tmp_path_factory.mktemp('cfg')))


@pytest.fixture(scope='module')
def det(tiny_cfg):
    torch.manual_seed(0)
    with pytest.warns(UserWarning, match='random initial weights'):
        return Detector(tiny_cfg)


@pytest.fixture(scope='module')
def cloud():
    return np.fromfile(BIN, dtype=np.float32).reshape(-1, 4)


def _check_prediction(pred, class_names):
    k = len(pred['boxes'])
    assert pred['boxes'].shape == (k, 7) and pred['boxes'].dtype == np.float32
    assert pred['scores'].shape == (k,) and pred['labels'].shape == (k,) and pred['names'].shape == (k,)
    assert pred['labels'].dtype == np.int64
    assert np.isfinite(pred['boxes']).all() and np.isfinite(pred['scores']).all()
    if k:
        assert pred['labels'].min() >= 1 and pred['labels'].max() <= len(class_names)
        assert list(pred['names']) == [class_names[i - 1] for i in pred['labels']]
        assert (np.diff(pred['scores']) <= 0).all()                   # sorted by score
        assert (pred['boxes'][:, 3:6] > 0).all()


def test_predict_array_well_formed_and_deterministic(det, cloud):
    a = det.predict(cloud, frame_id='000008')
    _check_prediction(a, det.class_names)
    assert len(a['boxes']) > 0            # random weights and score threshold 0.1 still give boxes
    inside = (cloud[:, 0] >= 0) & (cloud[:, 0] <= 70.4) & (np.abs(cloud[:, 1]) <= 40)
    assert a['num_points'] == inside.sum() < len(cloud)     # a few returns lie beyond 70.4 m
    b = det.predict(cloud.copy(), frame_id='000008')
    for key in ('boxes', 'scores', 'labels'):
        np.testing.assert_array_equal(a[key], b[key])
    # the same frame from its file gives the same answer (frame id = file stem)
    c = det.predict(BIN)
    assert c['frame_id'] == '000008'
    np.testing.assert_array_equal(a['boxes'], c['boxes'])
    assert not det.model.training


def test_predict_pcd_file_and_xyz_only(det, cloud, tmp_path):
    write_pcd(tmp_path / '000008.pcd', cloud, encoding='binary_compressed')
    a = det.predict(str(tmp_path / '000008.pcd'))
    np.testing.assert_array_equal(a['boxes'], det.predict(cloud, frame_id='000008')['boxes'])
    with pytest.warns(UserWarning, match=r"3 columns, the model reads 4 .*filling \['intensity'\] with 0"):
        xyz = det.predict(cloud[:, :3], frame_id='000008')
    _check_prediction(xyz, det.class_names)
    with pytest.warns(UserWarning, match='dropping the rest'):
        det.predict(np.concatenate([cloud, cloud[:, :1]], 1), frame_id='000008')


def test_zero_points_in_range_gives_zero_predictions(det):
    behind = np.array([[-5.0, 0, 0, 0.5], [-20, 3, -1, 0.1]], np.float32)      # x < 0: outside the range
    for pts in (behind, np.zeros((0, 4), np.float32)):
        with pytest.warns(UserWarning, match='no point inside the point cloud range'):
            pred = det.predict(pts, frame_id='empty')
        _check_prediction(pred, det.class_names)
        assert len(pred['boxes']) == 0 and pred['num_points'] == 0


def test_bad_inputs_are_clear_errors(det, tmp_path):
    with pytest.raises(ValueError, match=r'expected points of shape \(N, 3\+C\)'):
        det.predict(np.zeros((10, 2), np.float32))
    with pytest.raises(ValueError, match='nope.bin: no such file'):
        det.predict(str(tmp_path / 'nope.bin'))
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="device 'cuda' requested but torch has no CUDA"):
            Detector._check_device('cuda')


def test_predict_batch_matches_single_frames(det, cloud):
    rng = np.random.default_rng(3)
    other = (rng.uniform([5, -20, -2, 0], [50, 20, 0.5, 1], size=(3000, 4))).astype(np.float32)
    empty = np.full((4, 4), -50.0, np.float32)
    with pytest.warns(UserWarning, match='frame 000001: no point inside'):
        res = det.predict_batch([cloud, empty, other], frame_ids=['000008', '000001', '000002'], batch_size=3)
    assert [r['frame_id'] for r in res] == ['000008', '000001', '000002']
    assert len(res[1]['boxes']) == 0
    for r, pts, fid in ((res[0], cloud, '000008'), (res[2], other, '000002')):
        single = det.predict(pts, frame_id=fid)
        np.testing.assert_allclose(r['boxes'], single['boxes'], atol=1e-4)
        np.testing.assert_allclose(r['scores'], single['scores'], atol=1e-5)
    with pytest.raises(ValueError, match='2 point clouds but 1 frame ids'):
        det.predict_batch([cloud, other], frame_ids=['a'])


def test_pdm_maps_from_the_batch(det, cloud):
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_label import read_label
    from pdmssd.utils.box_utils import boxes3d_kitti_camera_to_lidar
    calib = Calibration.from_file(os.path.join(KITTI, 'calib', '000008.txt'))
    annos = read_label(os.path.join(KITTI, 'label_2', '000008.txt'))
    keep = annos['name'] != 'DontCare'
    gt = boxes3d_kitti_camera_to_lidar(np.concatenate([annos['location'], annos['dimensions'],
                                                       annos['rotation_y'][:, None]], 1)[keep], calib)
    pred, batch = det.predict(cloud, frame_id='000008', gt_boxes=gt, gt_names=annos['name'][keep],
                              return_batch_dict=True)
    np.testing.assert_array_equal(pred['boxes'], det.predict(cloud, frame_id='000008')['boxes'])  # GT is inert
    maps = det.pdm_maps(batch)
    h, w = det.model.neck.grid.H, det.model.neck.grid.W
    assert set(maps) == {'coverage', 'centres', 'pred_heatmap', 'gt_heatmap', 'votes', 'pseudo_centers'}
    assert maps['votes'].shape == (64, 3) and maps['pseudo_centers'].shape == (64, 3)     # tiny config: 64 + 64
    for key in ('coverage', 'centres', 'pred_heatmap', 'gt_heatmap'):
        v = maps[key]
        assert v.shape == (h, w) and v.min() >= 0 and v.max() <= 1
    assert (maps['centres'] <= maps['coverage']).all()          # every centre is covered by its own dilation
    assert maps['coverage'].sum() > maps['centres'].sum()
    # random weights put the 64 F4 points anywhere: the car Gaussians are only partly covered
    assert maps['gt_heatmap'].max() > 0
    assert (maps['gt_heatmap'][maps['coverage'] == 0] == 0).all()  # sparse heatmap: covered cells only


def test_checkpoint_roundtrip(det, cloud, tiny_cfg, tmp_path):
    """A checkpoint in TRAIN's format (model_state + cfg) restores the same predictions, with or without cfg_file."""
    from pdmssd.train.checkpoint import atomic_torch_save, build_checkpoint
    path = str(tmp_path / 'checkpoint_epoch_1.pth')
    atomic_torch_save(build_checkpoint(det.model, epoch=1, it=10, cfg=det.cfg), path)
    ref = det.predict(cloud, frame_id='000008')
    torch.manual_seed(123)                                   # other random init: weights must come from the file
    for d in (Detector(tiny_cfg, ckpt=path), Detector(None, ckpt=path)):
        got = d.predict(cloud, frame_id='000008')
        np.testing.assert_array_equal(got['boxes'], ref['boxes'])
        np.testing.assert_array_equal(got['scores'], ref['scores'])
    ia_cfg = write_tiny_config(str(tmp_path), 'ia_ssd.yaml')
    with pytest.raises(ValueError, match='does not match the model'):
        Detector(ia_cfg, ckpt=path)


def test_kitti_annos_lidar_only_and_with_calib(det, cloud):
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_label import annos_to_lines
    from pdmssd.utils.box_utils import boxes3d_kitti_camera_to_lidar
    pred = {'boxes': np.array([[10.0, 2.0, -0.8, 4.0, 1.7, 1.5, 0.3]], np.float32), 'scores': np.array([0.9]),
            'names': np.array(['Car'])}
    lo = prediction_to_kitti_annos(pred)
    np.testing.assert_allclose(lo['location'][0], [-2.0, 0.8 + 0.75, 10.0], atol=1e-6)   # bottom centre
    np.testing.assert_allclose(lo['dimensions'][0], [4.0, 1.5, 1.7])                    # l, h, w
    np.testing.assert_allclose(lo['bbox'][0], [0, 0, 50, 50])
    cam = np.concatenate([lo['location'], lo['dimensions'], lo['rotation_y'][:, None]], 1)
    np.testing.assert_allclose(boxes3d_kitti_camera_to_lidar(cam, lidar_only_calibration())[0, :6],
                               pred['boxes'][0, :6], atol=1e-5)
    assert -np.pi <= lo['rotation_y'][0] < np.pi and -np.pi <= lo['alpha'][0] < np.pi
    calib = Calibration.from_file(os.path.join(KITTI, 'calib', '000008.txt'))
    real = prediction_to_kitti_annos(pred, calib, image_shape=(375, 1242))
    x1, y1, x2, y2 = real['bbox'][0]
    assert 0 <= x1 < x2 <= 1242 and 0 <= y1 < y2 <= 375
    line = annos_to_lines(real, with_score=True)[0].split()
    assert line[0] == 'Car' and len(line) == 16


def test_frames_are_prepared_with_numpy_blas_on_one_thread(det, cloud, monkeypatch):
    # as a dataset's frames (tests/test_data_pipeline.py): numpy's BLAS workers would spin against torch's threads
    from threadpoolctl import threadpool_info, threadpool_limits
    seen = []
    prepare = det.frames.template.prepare_data

    def spy(data, rng):
        seen.extend(d['num_threads'] for d in threadpool_info() if d['user_api'] == 'blas')
        return prepare(data, rng)
    monkeypatch.setattr(det.frames.template, 'prepare_data', spy)
    with threadpool_limits(2, user_api='blas'):
        det.predict(cloud)
        assert {d['num_threads'] for d in threadpool_info() if d['user_api'] == 'blas'} == {2}
    assert seen and set(seen) == {1}
