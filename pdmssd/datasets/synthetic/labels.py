"""KITTI label_2 rows for a ray-cast synthetic scene.

For every label candidate (a :class:`.scene.SceneObject` with a class name):

* **truncation** = fraction of a 10x10x10 grid of points filling the 3D box that does not project
  into image_2 (outside the image or behind the camera);
* candidates with truncation > ``MAX_TRUNCATION`` (0.95) or with no LiDAR ray reaching them
  are not labelled (KITTI annotates only objects visible in the image; their points stay in
  the cloud);
* **occlusion** from the visible fraction f = (rays whose nearest hit is the object) / (rays that
  hit it when it is cast alone), both counted geometrically before dropout:
  f >= 0.75 -> 0 (fully visible), 0.35 <= f < 0.75 -> 1 (partly), 0.10 <= f < 0.35 -> 2
  (largely), f < 0.10 -> 3 (unknown);
* **bbox**: the 8 corners of the camera box as written in the label (rect frame; clipped
  against the plane 0.1 m in front of the camera when the box crosses it) projected with P2
  (division by w as OpenPCDet), min/max, clipped to [0, W-1] x [0, H-1] -- for boxes in front
  of the camera exactly OpenPCDet's ``boxes3d_kitti_camera_to_imageboxes``;
* rows whose 2D box is lower than ``MIN_BOX_HEIGHT_PX`` (15 px, ~70 m for a car) become
  DontCare rows (written after all others, as in KITTI);
* location / dimensions / rotation_y from :func:`boxes3d_lidar_to_kitti_camera`; alpha =
  ry - atan2(x, z) of the bottom centre (KITTI devkit definition), wrapped to [-pi, pi).
"""
import numpy as np

from pdmssd.utils.box_utils import boxes3d_lidar_to_kitti_camera, boxes3d_to_corners3d_kitti_camera, limit_period

MAX_TRUNCATION = 0.95
MIN_BOX_HEIGHT_PX = 15.0
OCCLUSION_THRESHOLDS = (0.75, 0.35, 0.10)
_NEAR = 0.1
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def occlusion_level(visible, alone):
    """KITTI occlusion level 0..3 from visible / alone ray counts (thresholds in module doc)."""
    f = visible / max(alone, 1)
    for level, thr in enumerate(OCCLUSION_THRESHOLDS):
        if f >= thr:
            return level
    return 3


def truncation(box_lidar, calib, image_shape, n=10):
    """Fraction of the box volume (n^3 grid) outside image_2 or behind the camera."""
    g = (np.arange(n) + 0.5) / n - 0.5
    loc = np.stack(np.meshgrid(g, g, g, indexing='ij'), -1).reshape(-1, 3) * box_lidar[3:6]
    c, s = np.cos(box_lidar[6]), np.sin(box_lidar[6])
    pts = loc @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]]) + box_lidar[:3]
    uv, depth = calib.lidar_to_img(pts)
    h, w = image_shape
    inside = (depth > _NEAR) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return 1.0 - float(inside.mean())


def image_box(corners_rect, calib, image_shape):
    """(4,) clipped 2D box of one box's (8, 3) rect corners, or None if it is entirely behind the
    near plane. Corners behind the near plane are replaced by the edge crossings."""
    z = corners_rect[:, 2]
    pts = [corners_rect[z >= _NEAR]]
    for i, j in _EDGES:
        if (z[i] >= _NEAR) != (z[j] >= _NEAR):
            t = (_NEAR - z[i]) / (z[j] - z[i])
            pts.append((corners_rect[i] + t * (corners_rect[j] - corners_rect[i]))[None])
    pts = np.concatenate(pts)
    if len(pts) == 0:
        return None
    q = pts @ calib.P2[:, :3].T + calib.P2[:, 3]
    uv = q[:, :2] / q[:, 2:3]
    h, w = image_shape
    x1, y1 = np.clip(uv.min(0), 0, [w - 1, h - 1])
    x2, y2 = np.clip(uv.max(0), 0, [w - 1, h - 1])
    return np.array([x1, y1, x2, y2])


def compute_labels(scene, scan, calib, image_shape):
    """Label rows for a scanned scene.

    Args:
        scene: :class:`.scene.Scene`; scan: :class:`.sensor.ScanResult` of that scene.
        calib: :class:`pdmssd.datasets.kitti.calibration.Calibration`; image_shape: (H, W).
    Returns:
        annos: dict for :func:`pdmssd.datasets.kitti.kitti_label.write_label` (dimensions l, h, w),
            labelled rows first, DontCare rows last;
        boxes_lidar: (K, 7) generator LiDAR boxes of the non-DontCare rows (same order);
        obj_index: (K,) index into ``scene.objects`` of those rows.
    """
    rows, dontcare = [], []
    cand = [i for i, o in enumerate(scene.objects) if o.name is not None]
    if cand:
        boxes = np.stack([scene.objects[i].box for i in cand]).astype(np.float64)
        cam = boxes3d_lidar_to_kitti_camera(boxes, calib)                       # (M,7) x y z l h w ry
        corners = boxes3d_to_corners3d_kitti_camera(cam)                        # (M,8,3) rect
    for k, i in enumerate(cand):
        obj = scene.objects[i]
        if scan.visible[i] == 0:
            continue
        trunc = truncation(obj.box, calib, image_shape)
        if trunc > MAX_TRUNCATION:
            continue
        bbox = image_box(corners[k].astype(np.float64), calib, image_shape)
        if bbox is None:
            continue
        x, y, z, l, h, w, ry = cam[k]
        ry = float(limit_period(ry))
        alpha = float(limit_period(ry - np.arctan2(x, z)))
        row = dict(name=obj.name, truncated=trunc, occluded=occlusion_level(scan.visible[i], scan.alone[i]),
                   alpha=alpha, bbox=bbox, dimensions=np.array([l, h, w]), location=np.array([x, y, z]),
                   rotation_y=ry, index=i)
        if bbox[3] - bbox[1] < MIN_BOX_HEIGHT_PX:
            dontcare.append(row)
        else:
            rows.append(row)
    annos = {'name': [], 'truncated': [], 'occluded': [], 'alpha': [], 'bbox': [], 'dimensions': [],
             'location': [], 'rotation_y': []}
    for r in rows:
        for key in annos:
            annos[key].append(r[key])
    for r in dontcare:
        vals = dict(name='DontCare', truncated=-1.0, occluded=-1, alpha=-10.0, bbox=r['bbox'],
                    dimensions=np.array([-1.0, -1.0, -1.0]), location=np.array([-1000.0, -1000.0, -1000.0]),
                    rotation_y=-10.0)
        for key in annos:
            annos[key].append(vals[key])
    out = {
        'name': np.array(annos['name'], dtype='<U10'),
        'truncated': np.array(annos['truncated'], np.float64),
        'occluded': np.array(annos['occluded'], np.float64),
        'alpha': np.array(annos['alpha'], np.float64),
        'bbox': np.array(annos['bbox'], np.float64).reshape(-1, 4),
        'dimensions': np.array(annos['dimensions'], np.float64).reshape(-1, 3),
        'location': np.array(annos['location'], np.float64).reshape(-1, 3),
        'rotation_y': np.array(annos['rotation_y'], np.float64),
        'score': np.full(len(annos['name']), -1.0),
    }
    idx = np.array([r['index'] for r in rows], np.int64)
    boxes_lidar = np.stack([scene.objects[i].box for i in idx]) if len(idx) else np.zeros((0, 7))
    return out, boxes_lidar, idx
