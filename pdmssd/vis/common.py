"""Shared drawing helpers: headless figures, PNG saving, box corners and colours.

Figures are built with ``matplotlib.figure.Figure`` on an Agg canvas, never through ``pyplot``: no
display is needed, no global backend is switched, and figures are freed as soon as they are saved.
The saved PNG has exactly ``width_px x height_px`` pixels (no ``bbox_inches='tight'``).

BEV convention used by every BEV panel: the LiDAR x axis (forward) points up the picture and the
y axis (left) points left, i.e. the plot's horizontal coordinate is ``u = -y`` and its vertical one
``v = x`` (the view of a driver looking down on the scene). Tick labels show the true y.
"""
import os

import numpy as np

GT_COLOR = '#00c853'
CLASS_COLORS = ('#ff3d00', '#2979ff', '#ffd600', '#d500f9', '#00e5ff', '#ff9100', '#76ff03')


def class_color(label):
    """Colour of 1-based class ``label``."""
    return CLASS_COLORS[(int(label) - 1) % len(CLASS_COLORS)]


def new_figure(width_px, height_px, dpi=100):
    """Headless figure of ``width_px x height_px`` pixels. Returns ``matplotlib.figure.Figure``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path):
    """Write ``fig`` as a PNG at its own size and dpi (parent folders are created). Returns ``path``."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, format='png', dpi=fig.dpi, facecolor=fig.get_facecolor())
    return path


def as_numpy(x):
    """Tensor / list / None -> numpy array (None stays None)."""
    if x is None:
        return None
    if hasattr(x, 'detach'):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def clean_boxes(boxes):
    """(M, 7+) boxes with all-zero padding rows removed; None -> (0, 7)."""
    boxes = as_numpy(boxes)
    if boxes is None or boxes.size == 0:
        return np.zeros((0, 7), dtype=np.float32)
    boxes = boxes.reshape(-1, boxes.shape[-1])
    keep = np.abs(boxes[:, 3:6]).sum(axis=1) > 0      # zero-padded rows of gt_boxes have no size
    return boxes[keep]


def box_corners_bev(boxes):
    """(M, 7) LiDAR boxes -> (M, 4, 2) x, y BEV corners: front-left, rear-left, rear-right, front-right."""
    return box_corners_3d(boxes)[:, [0, 3, 2, 1], :2]


def box_corners_3d(boxes):
    """(M, 7) LiDAR boxes (z = geometric centre) -> (M, 8, 3) float64, DATA's ``boxes3d_to_corners3d``
    order: 4 bottom corners (front-left, front-right, rear-right, rear-left) then the 4 top ones (so
    corner 0-3 / 4-7 edges and k <-> k+4 verticals)."""
    from pdmssd.utils.box_utils import boxes3d_to_corners3d
    boxes = np.asarray(boxes, dtype=np.float64)
    boxes = boxes.reshape(-1, boxes.shape[-1])[:, :7] if boxes.size else np.zeros((0, 7))
    return boxes3d_to_corners3d(boxes)


BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
FRONT_EDGES = ((0, 1), (4, 5), (0, 5), (1, 4))      # front face (+dx side) with a cross to show the heading


def to_uv(xy):
    """LiDAR (..., 2) x, y -> BEV plot coordinates (..., 2) u = -y, v = x (see module docstring)."""
    xy = np.asarray(xy)
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def setup_bev_axes(ax, pc_range, title=None):
    """Limits, aspect, labels (true x / y in metres) of a BEV axes for ``pc_range`` (6,)."""
    from matplotlib.ticker import FuncFormatter
    x0, y0, _, x1, y1, _ = [float(v) for v in pc_range]
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect('equal')
    ax.xaxis.set_major_formatter(FuncFormatter(lambda u, _: f'{-u:g}'))
    ax.set_xlabel('y [m] (left +)', fontsize=8)
    ax.set_ylabel('x [m] (forward)', fontsize=8)
    ax.tick_params(labelsize=7)
    if title:
        ax.set_title(title, fontsize=9)
