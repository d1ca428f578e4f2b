"""Optional interactive 3D viewer (Open3D). Open3D is imported only when :func:`show` is called, never at
package import, so headless machines and CI never need it; the PNG pictures of :mod:`pdmssd.vis` are
the headless path.
"""
import numpy as np

from pdmssd.vis.common import BOX_EDGES, FRONT_EDGES, GT_COLOR, as_numpy, box_corners_3d, class_color, clean_boxes


def _import_open3d():
    try:
        import open3d
    except ImportError:
        raise ImportError('the interactive viewer needs open3d (pip install open3d); on a headless machine use '
                          'the PNG pictures instead (tools/demo.py --vis)') from None
    return open3d


def _hex_to_rgb(color):
    color = color.lstrip('#')
    return [int(color[i:i + 2], 16) / 255.0 for i in (0, 2, 4)]


def box_line_sets(boxes, colors):
    """(M, 7) boxes -> list of (points (8, 3), lines (E, 2), rgb) to draw as line sets (front face crossed)."""
    out = []
    corners = box_corners_3d(boxes) if len(boxes) else np.zeros((0, 8, 3))
    lines = np.array(BOX_EDGES + FRONT_EDGES, dtype=np.int64)
    for k in range(len(corners)):
        out.append((corners[k], lines, _hex_to_rgb(colors[k])))
    return out


def show(points, pred_boxes=None, pred_labels=None, gt_boxes=None, window_name='pdmssd'):
    """Open an Open3D window with the points (grey), GT boxes (green) and predicted boxes (class colours)."""
    o3d = _import_open3d()
    points = as_numpy(points)
    geoms = []
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.asarray(points[:, :3], np.float64))
    cloud.paint_uniform_color([0.45, 0.45, 0.45])
    geoms.append(cloud)
    gt = clean_boxes(gt_boxes)[:, :7]
    pb = np.zeros((0, 7)) if pred_boxes is None else as_numpy(pred_boxes).reshape(-1, 7)
    labels = np.ones(len(pb), np.int64) if pred_labels is None else as_numpy(pred_labels).reshape(-1)
    sets = box_line_sets(gt, [GT_COLOR] * len(gt)) + box_line_sets(pb, [class_color(l) for l in labels])
    for pts, lines, rgb in sets:
        ls = o3d.geometry.LineSet(points=o3d.utility.Vector3dVector(pts), lines=o3d.utility.Vector2iVector(lines))
        ls.paint_uniform_color(rgb)
        geoms.append(ls)
    o3d.visualization.draw_geometries(geoms, window_name=window_name)
