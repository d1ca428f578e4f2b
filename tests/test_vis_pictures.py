"""Pictures: BEV, camera image with projected boxes, the PDM-SSD figure; geometry helpers; lazy Open3D."""
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from pdmssd.vis.bev import save_bev_png
from pdmssd.vis.common import box_corners_3d, box_corners_bev, clean_boxes, to_uv
from pdmssd.vis.image import project_boxes, read_image, save_image_png
from pdmssd.vis.pdm_figure import coverage_image, pdm_maps_from_batch, save_pdm_figure
from pdmssd.vis.pictures import save_frame_pictures

KITTI = os.path.join(os.path.dirname(__file__), 'data', 'kitti', 'training')


@pytest.fixture(scope='module')
def frame():
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_label import read_label
    from pdmssd.utils.box_utils import boxes3d_kitti_camera_to_lidar
    calib = Calibration.from_file(os.path.join(KITTI, 'calib', '000008.txt'))
    annos = read_label(os.path.join(KITTI, 'label_2', '000008.txt'))
    keep = annos['name'] != 'DontCare'
    cam = np.concatenate([annos['location'], annos['dimensions'], annos['rotation_y'][:, None]], 1)[keep]
    points = np.fromfile(os.path.join(KITTI, 'velodyne', '000008.bin'), dtype=np.float32).reshape(-1, 4)
    return {'calib': calib, 'gt': boxes3d_kitti_camera_to_lidar(cam, calib), 'points': points,
            'image': os.path.join(KITTI, 'image_2', '000008.png'), 'annos': annos, 'keep': keep}


def _png(path):
    with open(path, 'rb') as f:
        assert f.read(8) == b'\x89PNG\r\n\x1a\n'
    im = Image.open(path)
    im.load()
    return im


def _fake_pred(gt):
    boxes = gt.copy().astype(np.float32)
    boxes[:, 0] += 0.4
    return {'boxes': boxes, 'scores': np.linspace(0.9, 0.2, len(boxes)).astype(np.float32),
            'labels': np.ones(len(boxes), np.int64), 'names': np.array(['Car'] * len(boxes))}


# ----------------------------------------------------------------------------------------- geometry
def test_bev_corners_and_heading():
    box = np.array([[10.0, 5.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2]])     # facing +y (left)
    c = box_corners_bev(box)[0]
    # front-left, rear-left, rear-right, front-right of a box whose front points to +y
    np.testing.assert_allclose(c, [[9, 7], [9, 3], [11, 3], [11, 7]], atol=1e-9)
    np.testing.assert_allclose(to_uv(np.array([10.0, 5.0])), [-5.0, 10.0])
    c3 = box_corners_3d(box)[0]
    np.testing.assert_allclose(c3[:4, 2], -0.75)
    np.testing.assert_allclose(c3[4:, 2], 0.75)
    np.testing.assert_allclose(c3[4:, :2], c3[:4, :2])


def test_corners_agree_with_box_utils():
    """Same 8 points as DATA's boxes3d_to_corners3d (order aside)."""
    from pdmssd.utils.box_utils import boxes3d_to_corners3d
    rng = np.random.default_rng(0)
    boxes = np.c_[rng.uniform(-20, 20, (5, 3)), rng.uniform(0.5, 5, (5, 3)), rng.uniform(-3, 3, 5)]
    ours, theirs = box_corners_3d(boxes), boxes3d_to_corners3d(boxes)
    for a, b in zip(ours, theirs):
        d = np.linalg.norm(a[:, None] - b[None], axis=-1)
        assert (d.min(axis=1) < 1e-6).all()


def test_clean_boxes_drops_zero_padding():
    padded = np.zeros((1, 4, 8), np.float32)
    padded[0, 1] = [1, 2, 3, 4, 5, 6, 0, 1]
    assert clean_boxes(padded).shape == (1, 8)
    assert clean_boxes(None).shape == (0, 7)


def test_projection_matches_the_label_2d_boxes(frame):
    """Projected GT corners span (close to) the annotated 2D boxes of the unoccluded cars."""
    uv, depth = project_boxes(frame['gt'], frame['calib'])
    assert (depth > 0).all()
    bbox = frame['annos']['bbox'][frame['keep']]
    occluded = frame['annos']['occluded'][frame['keep']]
    proj = np.c_[uv.min(1), uv.max(1)]
    for p, b, occ in zip(proj, bbox, occluded):
        if occ == 0:
            assert np.abs(p - b).max() < 25, (p, b)


# ----------------------------------------------------------------------------------------- pictures
def test_bev_png(tmp_path, frame):
    pred = _fake_pred(frame['gt'])
    path = save_bev_png(tmp_path / 'bev.png', frame['points'], frame['gt'], pred['boxes'], pred['scores'],
                        pred['labels'], ['Car'], title='000008', size_px=(800, 700))
    im = _png(path)
    assert im.size == (800, 700)
    rgb = np.asarray(im.convert('RGB')).astype(int)
    green = (rgb[..., 1] > 150) & (rgb[..., 0] < 80) & (rgb[..., 2] < 140)       # GT colour #00c853
    red = (rgb[..., 0] > 200) & (rgb[..., 1] < 110) & (rgb[..., 2] < 60)          # Car colour #ff3d00
    assert green.sum() > 200 and red.sum() > 200
    # empty inputs are a valid picture too
    assert _png(save_bev_png(tmp_path / 'empty.png')).size == (900, 900)


def test_image_png(tmp_path, frame):
    pred = _fake_pred(frame['gt'])
    path = save_image_png(tmp_path / 'img.png', frame['image'], frame['calib'], frame['gt'], pred['boxes'],
                          pred['scores'], pred['labels'], ['Car'], title='000008', width_px=1242)
    im = _png(path)
    assert im.size == (1242, 375 + 22)
    src = read_image(frame['image'])
    assert src.shape == (375, 1242, 3) and 0 <= src.min() and src.max() <= 1
    with pytest.raises(FileNotFoundError, match='nope.png: image file not found'):
        read_image(tmp_path / 'nope.png')
    (tmp_path / 'bad.png').write_bytes(b'garbage')
    with pytest.raises(ValueError, match='bad.png: cannot read image'):
        read_image(tmp_path / 'bad.png')


def test_pdm_figure_and_maps(tmp_path, frame):
    import torch
    h, w = 200, 176
    occ = torch.zeros(2, h, w, dtype=torch.bool)
    occ[1, 50:52, 20:22] = True
    mask = torch.nn.functional.max_pool2d(occ[:, None].float(), 5, 1, 2)[:, 0] > 0
    logits = torch.full((2, 3, h, w), -5.0)
    logits[1, 2, 51, 21] = 5.0
    batch = {'pdm_bev_mask': mask, 'pdm_occupancy': occ, 'pdm_heatmap': logits}
    maps = pdm_maps_from_batch(batch, index=1)
    assert set(maps) == {'coverage', 'centres', 'pred_heatmap'}
    assert maps['coverage'].sum() == 36 and maps['centres'].sum() == 4
    assert maps['pred_heatmap'][51, 21] == pytest.approx(1 / (1 + np.exp(-5.0)), rel=1e-5)
    assert pdm_maps_from_batch({'points': None}) is None                   # IA-SSD / auxiliary inference
    cov = coverage_image(maps['coverage'], maps['centres'])
    np.testing.assert_allclose(np.unique(cov), [0.0, 0.55, 1.0], rtol=1e-6)
    pred = _fake_pred(frame['gt'])
    maps['gt_heatmap'] = maps['pred_heatmap'] * 0.5
    with_image = save_pdm_figure(tmp_path / 'pdm.png', maps, frame['points'], frame['gt'], pred['boxes'],
                                 pred['scores'], pred['labels'], ['Car'], image=frame['image'],
                                 calib=frame['calib'], title='t', width_px=1500)
    im = _png(with_image)
    assert im.size[0] == 1500 and 900 < im.size[1] < 1300
    no_image = save_pdm_figure(tmp_path / 'pdm_bev.png', {'coverage': maps['coverage'],
                                                          'pred_heatmap': maps['pred_heatmap']},
                               frame['points'], frame['gt'], width_px=1200)
    assert _png(no_image).size[0] == 1200


def test_heatmap_panel_orientation(tmp_path):
    """A hot cell at x = 60 m, y = +30 m (far, left) lands in the upper-left of its panel."""
    from pdmssd.vis.common import new_figure, save_png
    from pdmssd.vis.pdm_figure import draw_grid_map
    grid = np.zeros((200, 176), np.float32)
    iy, ix = int((30 + 40) / 0.4), int(60 / 0.4)
    grid[iy - 3:iy + 3, ix - 3:ix + 3] = 1.0
    fig = new_figure(800, 704)                    # same aspect as the 80 m x 70.4 m range
    fig.set_facecolor('black')
    ax = fig.add_axes([0, 0, 1, 1])
    draw_grid_map(ax, grid, (0, -40, -3, 70.4, 40, 1), None, cmap='gray')
    ax.set_axis_off()
    gray = np.asarray(_png(save_png(fig, tmp_path / 'o.png')).convert('L'))
    ys, xs = np.nonzero(gray > 128)
    assert len(xs) > 50
    assert abs(xs.mean() - (40 - 30) / 80 * 800) < 8 and abs(ys.mean() - (70.4 - 60) / 70.4 * 704) < 8


def test_save_frame_pictures(tmp_path, frame):
    pred = _fake_pred(frame['gt'])
    maps = {'coverage': np.ones((200, 176)), 'pred_heatmap': np.zeros((200, 176))}
    paths = save_frame_pictures(tmp_path, '000008', frame['points'], pred, ['Car'], (0, -40, -3, 70.4, 40, 1),
                                frame['gt'], frame['image'], frame['calib'], maps, score_thresh=0.5)
    assert set(paths) == {'bev', 'image', 'pdm'}
    for p in paths.values():
        _png(p)
    assert set(save_frame_pictures(tmp_path / 'b', 'x', frame['points'], pred, ['Car'],
                                   (0, -40, -3, 70.4, 40, 1))) == {'bev'}


@pytest.mark.subprocess
def test_open3d_is_lazy():
    code = ('import sys, pdmssd.vis, pdmssd.vis.open3d_viewer, pdmssd.api; '
            'assert "open3d" not in sys.modules and "matplotlib.pyplot" not in sys.modules')
    subprocess.run([sys.executable, '-c', code], check=True)
    from pdmssd.vis import open3d_viewer
    try:
        import open3d  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match='needs open3d'):
            open3d_viewer.show(np.zeros((3, 4)))
    sets = open3d_viewer.box_line_sets(np.array([[0, 0, 0, 2, 1, 1, 0.0]]), ['#ff0000'])
    assert sets[0][0].shape == (8, 3) and sets[0][1].shape == (16, 2) and sets[0][2] == [1.0, 0, 0]
