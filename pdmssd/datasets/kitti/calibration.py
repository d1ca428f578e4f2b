"""KITTI calibration: LiDAR <-> rectified camera 0 <-> image_2.

Frames (see docs/data.md): LiDAR x forward / y left / z up; rect camera x right / y down / z forward.

    p_rect  = (R0 . V2C . [p_lidar; 1])[:3]          R0, V2C padded to 4x4
    p_lidar = ((R0 . V2C)^-1 . [p_rect; 1])[:3]
    [u w, v w, w] = P2 . [p_rect; 1]

:meth:`Calibration.rect_to_img` divides by the rect depth z (as OpenPCDet's ``rect_to_img`` and
its FOV filter do); :meth:`Calibration.corners3d_to_img_boxes` divides by w (as OpenPCDet's 2D
box projection does). The two differ by P2[2,3] (~3 mm on KITTI), i.e. below a pixel.
"""
import os

import numpy as np

__all__ = ['Calibration', 'pad_to_4x4', 'get_fov_flag']

_FILE_KEYS = ('P0', 'P1', 'P2', 'P3', 'R0_rect', 'Tr_velo_to_cam', 'Tr_imu_to_velo')
# Alternative spellings seen in KITTI raw/tracking calib files.
_ALIASES = {'R_rect': 'R0_rect', 'R0': 'R0_rect', 'Tr_velo_cam': 'Tr_velo_to_cam', 'Tr_imu_velo': 'Tr_imu_to_velo'}
MIN_FOCAL_PX = 1.0      # a camera focal length in pixels is hundreds or thousands; below one pixel P2 is broken


def pad_to_4x4(mat, where='matrix'):
    """(3,3), (3,4) or (4,4) -> (4,4) float64 with [0 0 0 1] as last row (3x3 also gets a zero column)."""
    m = np.asarray(mat, dtype=np.float64)
    if m.shape == (4, 4):
        return m.copy()
    out = np.eye(4, dtype=np.float64)
    if m.shape == (3, 3):
        out[:3, :3] = m
    elif m.shape == (3, 4):
        out[:3, :] = m
    elif m.size == 9:
        out[:3, :3] = m.reshape(3, 3)
    elif m.size == 12:
        out[:3, :] = m.reshape(3, 4)
    else:
        raise ValueError(f'{where}: expected a 3x3, 3x4 or 4x4 matrix, got shape {m.shape}')
    return out


def _as_points(pts, where):
    p = np.asarray(pts)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f'{where}: expected points of shape (N, 3), got {p.shape}')
    return p[:, :3]


class Calibration:
    """Camera-2 calibration of one KITTI frame.

    Args:
        P2: (3,4) or (4,4) projection rect cam-0 -> image_2.
        R0: (3,3) or (4,4) rectifying rotation (``R0_rect``).
        V2C: (3,4) or (4,4) LiDAR -> unrectified cam 0 (``Tr_velo_to_cam``).
        extra: optional dict with the other file matrices (``P0, P1, P3, Tr_imu_to_velo``), kept only
            so that :meth:`to_file` writes them back; missing ones are written as P2 / identity.
        source: name used in error messages.

    Attributes (float64): ``P2`` (3,4), ``R0`` (3,3), ``V2C`` (3,4), and the camera intrinsics
    ``cu, cv, fu, fv, tx, ty`` of P2 (OpenPCDet names).
    """

    def __init__(self, P2, R0, V2C, extra=None, source='<calib>'):
        self.source = source
        self.P2 = pad_to_4x4(P2, f'{source}: P2')[:3]
        self.R0 = pad_to_4x4(R0, f'{source}: R0_rect')[:3, :3]
        self.V2C = pad_to_4x4(V2C, f'{source}: Tr_velo_to_cam')[:3]
        for name, m in (('P2', self.P2), ('R0_rect', self.R0), ('Tr_velo_to_cam', self.V2C)):
            if not np.all(np.isfinite(m)):
                raise ValueError(f'{source}: {name} contains NaN/inf')
        self.extra = {k: pad_to_4x4(v, f'{source}: {k}')[:3] for k, v in (extra or {}).items()}
        self._lidar_to_rect = pad_to_4x4(self.R0) @ pad_to_4x4(self.V2C)          # (4,4)
        if abs(np.linalg.det(self._lidar_to_rect[:3, :3])) < 1e-6:
            raise ValueError(f'{source}: R0_rect . Tr_velo_to_cam is singular; the calib file is broken')
        # P2 = K [I | t] of the rectified camera: focal lengths in pixels (KITTI: ~721) and a depth row; an
        # all-zero or degenerate P2 would put NaN/inf into every projected 2D box and field-of-view test
        if not (self.P2[0, 0] >= MIN_FOCAL_PX and self.P2[1, 1] >= MIN_FOCAL_PX
                and abs(np.linalg.det(self.P2[:, :3])) > 1e-6):
            raise ValueError(f'{source}: P2 is degenerate (focal lengths fu = P2[0,0] = {self.P2[0, 0]:g}, '
                             f'fv = P2[1,1] = {self.P2[1, 1]:g}, need >= {MIN_FOCAL_PX:g} px, and a non-singular '
                             f'left 3x3 block); the calib file is broken')
        self._rect_to_lidar = np.linalg.inv(self._lidar_to_rect)
        self.cu, self.cv = self.P2[0, 2], self.P2[1, 2]
        self.fu, self.fv = self.P2[0, 0], self.P2[1, 1]
        self.tx = self.P2[0, 3] / (-self.fu)
        self.ty = self.P2[1, 3] / (-self.fv)

    # ------------------------------------------------------------------ IO
    @classmethod
    def from_file(cls, path):
        """Read a KITTI ``calib/NNNNNN.txt``.

        Matrices are looked up by key (``P2:``, ``R0_rect:``, ``Tr_velo_to_cam:``); for the standard
        7-line files this is the same as OpenPCDet's by-position reading. Files without keys fall back
        to the standard line positions (2, 4, 5).
        Raises FileNotFoundError / ValueError naming the file.
        """
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f'calibration file not found: {path}')
        with open(path) as f:
            lines = [ln.strip() for ln in f if ln.strip()]
        mats, positional = {}, []
        for lineno, line in enumerate(lines, 1):
            key, sep, rest = line.partition(':')
            text = rest if sep else line
            try:
                vals = np.array([float(v) for v in text.split()], dtype=np.float64)
            except ValueError:
                raise ValueError(f'{path}:{lineno}: non-numeric value in calibration line {line!r}') from None
            positional.append(vals)
            if sep:
                mats[_ALIASES.get(key.strip(), key.strip())] = vals
        if not mats:   # key-less file: OpenPCDet's positions
            mats = {k: positional[i] for i, k in enumerate(_FILE_KEYS) if i < len(positional)}
        need = {'P2': 12, 'R0_rect': 9, 'Tr_velo_to_cam': 12}
        for key, size in need.items():
            if key not in mats:
                raise ValueError(f'{path}: missing {key} (found keys {sorted(mats)})')
            if mats[key].size != size:
                raise ValueError(f'{path}: {key} has {mats[key].size} values, expected {size}')
        extra = {k: mats[k] for k in ('P0', 'P1', 'P3', 'Tr_imu_to_velo') if k in mats and mats[k].size == 12}
        return cls(mats['P2'].reshape(3, 4), mats['R0_rect'].reshape(3, 3),
                   mats['Tr_velo_to_cam'].reshape(3, 4), extra=extra, source=path)

    @classmethod
    def from_info(cls, calib_info, source='<info>'):
        """Build from an infos ``calib`` dict (``P2``, ``R0_rect``, ``Tr_velo_to_cam``, 4x4 each)."""
        try:
            return cls(calib_info['P2'], calib_info['R0_rect'], calib_info['Tr_velo_to_cam'], source=source)
        except KeyError as err:
            raise ValueError(f'{source}: calib info lacks {err.args[0]!r}') from None

    def to_file(self, path):
        """Write a standard 7-line KITTI calib txt (``%.12e``, key order P0 P1 P2 P3 R0_rect Tr_velo_to_cam
        Tr_imu_to_velo). Matrices not known (P0/P1/P3, Tr_imu_to_velo) are written as P2 / [I|0]."""
        mats = {'P0': self.extra.get('P0', self.P2), 'P1': self.extra.get('P1', self.P2), 'P2': self.P2,
                'P3': self.extra.get('P3', self.P2), 'R0_rect': self.R0, 'Tr_velo_to_cam': self.V2C,
                'Tr_imu_to_velo': self.extra.get('Tr_imu_to_velo', np.eye(4)[:3])}
        path = os.fspath(path)
        if os.path.dirname(path):
            os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, 'w') as f:
            for k in _FILE_KEYS:
                f.write(k + ': ' + ' '.join('%.12e' % v for v in np.asarray(mats[k]).reshape(-1)) + '\n')
            f.write('\n')

    def to_info(self):
        """Infos ``calib`` dict as OpenPCDet stores it: ``P2``, ``R0_rect``, ``Tr_velo_to_cam``, each (4,4)."""
        return {'P2': pad_to_4x4(self.P2), 'R0_rect': pad_to_4x4(self.R0), 'Tr_velo_to_cam': pad_to_4x4(self.V2C)}

    def __repr__(self):
        return f'Calibration({self.source})'

    # ------------------------------------------------------------------ transforms
    @staticmethod
    def _apply(mat, pts, dtype):
        out = pts.astype(np.float64) @ mat[:3, :3].T + mat[:3, 3]
        return out.astype(dtype, copy=False)

    @staticmethod
    def _out_dtype(pts):
        return pts.dtype if pts.dtype in (np.float32, np.float64) else np.float64

    def lidar_to_rect(self, pts_lidar):
        """(N,3+) LiDAR points -> (N,3) rect camera coordinates (float32 in -> float32 out)."""
        p = _as_points(pts_lidar, 'lidar_to_rect')
        return self._apply(self._lidar_to_rect, p, self._out_dtype(p))

    def rect_to_lidar(self, pts_rect):
        """(N,3) rect camera coordinates -> (N,3) LiDAR points."""
        p = _as_points(pts_rect, 'rect_to_lidar')
        return self._apply(self._rect_to_lidar, p, self._out_dtype(p))

    def rect_to_img(self, pts_rect):
        """(N,3) rect points -> ``(uv (N,2), depth (N,))``; u, v divided by rect z, depth = rect z
        (OpenPCDet: w - P2[2,3])."""
        p = _as_points(pts_rect, 'rect_to_img')
        dtype = self._out_dtype(p)
        q = p.astype(np.float64) @ self.P2[:, :3].T + self.P2[:, 3]              # (N,3) u w, v w, w
        depth = q[:, 2] - self.P2[2, 3]
        with np.errstate(divide='ignore', invalid='ignore'):
            uv = q[:, :2] / p[:, 2:3].astype(np.float64)
        return uv.astype(dtype, copy=False), depth.astype(dtype, copy=False)

    def lidar_to_img(self, pts_lidar):
        """(N,3+) LiDAR points -> ``(uv (N,2), depth (N,))`` in image_2 (see :meth:`rect_to_img`)."""
        return self.rect_to_img(self.lidar_to_rect(pts_lidar))

    def img_to_rect(self, u, v, depth_rect):
        """Back-project pixels (N,), (N,), rect depth (N,) -> (N,3) rect points."""
        u, v, d = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (u, v, depth_rect))
        x = ((u - self.cu) * d) / self.fu + self.tx
        y = ((v - self.cv) * d) / self.fv + self.ty
        return np.stack([x, y, d], axis=1)

    def corners3d_to_img_boxes(self, corners3d):
        """(N,8,3) rect corners -> ``(boxes (N,4) x1 y1 x2 y2, corners_img (N,8,2))``; divides by w."""
        c = np.asarray(corners3d, dtype=np.float64).reshape(-1, 8, 3)
        q = c @ self.P2[:, :3].T + self.P2[:, 3]                                   # (N,8,3)
        with np.errstate(divide='ignore', invalid='ignore'):
            img = q[..., :2] / q[..., 2:3]
        boxes = np.concatenate([img.min(axis=1), img.max(axis=1)], axis=1) if len(c) else np.zeros((0, 4))
        return boxes, img

    def fov_flag(self, pts_lidar, img_shape):
        """Boolean (N,) mask: point projects into image_2 (0 <= u < W, 0 <= v < H) with rect depth >= 0
        (OpenPCDet ``get_fov_flag``). ``img_shape`` = (H, W)."""
        return get_fov_flag(pts_lidar, img_shape, self)


def get_fov_flag(pts_lidar, img_shape, calib):
    """See :meth:`Calibration.fov_flag`. Points with NaN coordinates are outside.

    Only the points a cheap float32 test cannot rule out (:func:`_fov_candidates`, about 1.1x the points in the
    image) go through the exact projection; the mask is the one the exact projection of every point gives."""
    p = _as_points(pts_lidar, 'fov_flag')
    h, w = int(img_shape[0]), int(img_shape[1])
    idx = np.flatnonzero(_fov_candidates(p, h, w, calib))
    uv, depth = calib.lidar_to_img(p[idx])
    flag = np.zeros(len(p), dtype=bool)
    with np.errstate(invalid='ignore'):
        flag[idx] = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (depth >= 0)
    return flag


# Margin of the candidate test: a point is ruled out only if it lies this many pixels outside the image (or at a
# negative depth) by more than FOV_TOL times an upper bound of the magnitudes summed in its projection. float32
# rounding of that sum is below 3e-7 of the bound, so 1e-4 leaves a factor of about 300.
FOV_MARGIN_PX = 1.0
FOV_TOL = 1e-4


def _fov_candidates(p, h, w, calib):
    """(N,) bool superset of the image_2 field of view of LiDAR points p (N, 3), from one float32 product.

    With rect coordinates r = L [p; 1] and q = P2 [r; 1], the exact test is depth = P2[2, :3] r >= 0 and, for
    r_z > 0, -m <= q_u / r_z < W + m (same for v): each is the sign of a linear function of p, e.g.
    q_u - (W + m) r_z. Those are evaluated in float32; a point is dropped only where a sign is certain."""
    if len(p) == 0:
        return np.zeros(0, dtype=bool)
    L = calib._lidar_to_rect[:3]                                   # (3, 4): r = L [p; 1]
    P = np.vstack([calib.P2, np.zeros((1, 4))])                    # rows u w, v w, w, and r_z
    P[3, 2] = 1.0
    m = FOV_MARGIN_PX
    # rows of F (over [r; 1]): depth, r_z, q_u + m r_z, q_u - (W + m) r_z, q_v + m r_z, q_v - (H + m) r_z
    G = np.stack([P[2] - np.array([0, 0, 0, P[2, 3]]), P[3], P[0] + m * P[3], P[0] - (w + m) * P[3],
                  P[1] + m * P[3], P[1] - (h + m) * P[3]])          # (6, 4)
    F = G[:, :3] @ L                                                # (6, 4) over [p; 1]
    F[:, 3] += G[:, 3]
    p32 = np.asarray(p, dtype=np.float32)
    with np.errstate(invalid='ignore'):
        pmax = float(np.abs(p32).max())                             # NaN/inf: bound NaN/inf, nothing dropped
    bound = np.abs(G[:, :3]) @ (np.abs(L[:, :3]).sum(axis=1) * pmax + np.abs(L[:, 3])) + np.abs(G[:, 3]) \
        + np.abs(F[:, :3]).sum(axis=1) * pmax + np.abs(F[:, 3])
    tol = FOV_TOL * bound
    f = F[:, :3].astype(np.float32) @ p32.T                         # (6, N): contiguous rows for the tests
    c = (F[:, 3] - tol).astype(np.float32)                          # f + c > 0: surely positive
    d = (F[:, 3] + tol).astype(np.float32)                          # f + d < 0: surely negative
    with np.errstate(invalid='ignore'):
        sure_out = f[0] < -d[0]                                     # depth < 0
        front = f[1] > -c[1]                                        # r_z > 0: the image tests are sign tests
        sure_out |= front & ((f[2] < -d[2]) | (f[3] > -c[3]) | (f[4] < -d[4]) | (f[5] > -c[5]))
    return ~sure_out
