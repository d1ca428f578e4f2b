"""Camera side of the synthetic KITTI frames: per-frame calibration (the real frame 000008's
calibration with small jitter), image size, and a simple depth-coloured rendering for image_2.
"""
import numpy as np

from pdmssd.datasets.kitti.calibration import Calibration

from .shapes import rot_zyx

# Calibration of KITTI training frame 000008 (drive 2011_09_26), used as the template.
_K = np.array([[7.215377e+02, 0.0, 6.095593e+02], [0.0, 7.215377e+02, 1.728540e+02], [0.0, 0.0, 1.0]])
_P_COL4 = {  # 4th columns of P0..P3: the stereo baselines (pixels x metres)
    'P0': np.array([0.0, 0.0, 0.0]),
    'P1': np.array([-3.875744e+02, 0.0, 0.0]),
    'P2': np.array([4.485728e+01, 2.163791e-01, 2.745884e-03]),
    'P3': np.array([-3.395242e+02, 2.199936e+00, 2.729905e-03]),
}
R0_TEMPLATE = np.array([[9.999239e-01, 9.837760e-03, -7.445048e-03],
                        [-9.869795e-03, 9.999421e-01, -4.278459e-03],
                        [7.402527e-03, 4.351614e-03, 9.999631e-01]])
V2C_TEMPLATE = np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
                         [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
                         [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01]])
I2V_TEMPLATE = np.array([[9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01],
                         [-7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01],
                         [2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01]])

# (H, W) of the KITTI drives and how often each is drawn
IMAGE_SHAPES = ((375, 1242), (370, 1224), (374, 1238), (376, 1241))
IMAGE_SHAPE_P = (0.7, 0.1, 0.1, 0.1)


def sample_camera(rng, jitter=True):
    """Draw (Calibration, image_shape (H, W)).

    With ``jitter``: focal length x (1 + N(0, 0.4 %)), principal point + N(0, 2 px), the
    LiDAR->camera rotation perturbed by N(0, 0.15 deg) per axis and its translation by N(0, 1 cm);
    the image size is one of the KITTI drive sizes. Without: exactly frame 000008 (375 x 1242).
    """
    K = _K.copy()
    V2C = V2C_TEMPLATE.copy()
    shape = IMAGE_SHAPES[0]
    if jitter:
        f = 1.0 + float(rng.normal(0, 0.004))
        K[0, 0] *= f
        K[1, 1] *= f
        shape = IMAGE_SHAPES[int(rng.choice(len(IMAGE_SHAPES), p=IMAGE_SHAPE_P))]
        K[0, 2] += float(rng.normal(0, 2.0)) + (shape[1] - 1242) / 2
        K[1, 2] += float(rng.normal(0, 2.0)) + (shape[0] - 375) / 2
        d = rot_zyx(*np.radians(rng.normal(0, 0.15, size=3)))
        V2C[:, :3] = V2C[:, :3] @ d
        V2C[:, 3] += rng.normal(0, 0.01, size=3)
    mats = {}
    for key, col in _P_COL4.items():
        # P_i = K [I | t_i]: keep the template baselines t_i = K0^-1 col4
        t = np.linalg.solve(_K, col)
        mats[key] = np.concatenate([K, (K @ t)[:, None]], axis=1)
    calib = Calibration(mats['P2'], R0_TEMPLATE, V2C,
                        extra={'P0': mats['P0'], 'P1': mats['P1'], 'P3': mats['P3'], 'Tr_imu_to_velo': I2V_TEMPLATE},
                        source='<synthetic>')
    return calib, shape


def rect_plane(ground, calib):
    """Road plane (a, b, c, d) in rect camera coordinates, KITTI planes/ convention: unit normal
    pointing up (b < 0), a x + b y + c z + d = 0."""
    n_l = ground.lidar_plane()
    # rigid LiDAR -> rect transform p_rect = R p_l + t, read off the public API
    t = calib.lidar_to_rect(np.zeros((1, 3)))[0].astype(np.float64)
    R = (calib.lidar_to_rect(np.eye(3)).astype(np.float64) - t).T
    n_r = R @ n_l[:3]
    d_r = n_l[3] - n_r @ t
    plane = np.concatenate([n_r, [d_r]]) / np.linalg.norm(n_r)
    if plane[1] > 0:
        plane = -plane
    return plane


def render_image(points, calib, image_shape):
    """(H, W, 3) uint8 picture: grey background, sky tint above the horizon, LiDAR points in the
    image drawn as 2x2 dots coloured by depth (red near -> blue far, 0-60 m)."""
    h, w = int(image_shape[0]), int(image_shape[1])
    img = np.full((h, w, 3), 96, np.uint8)
    img[: int(0.42 * h)] = (150, 160, 175)
    if len(points) == 0:
        return img
    uv, depth = calib.lidar_to_img(points[:, :3])
    ok = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < h - 1)
    u = uv[ok, 0].astype(np.int64)
    v = uv[ok, 1].astype(np.int64)
    t = np.clip(depth[ok] / 60.0, 0, 1)
    order = np.argsort(-t)  # far first so near points are drawn on top
    u, v, t = u[order], v[order], t[order]
    col = np.stack([255 * (1 - t), 255 * np.clip(1 - np.abs(2 * t - 1), 0, 1), 255 * t], 1).astype(np.uint8)
    for du in (0, 1):
        for dv in (0, 1):
            img[v + dv, u + du] = col
    return img

