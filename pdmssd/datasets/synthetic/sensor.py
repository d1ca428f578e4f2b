"""Spinning 64-beam LiDAR model (HDL-64E-like) for the synthetic KITTI generator.

The sensor sits at the LiDAR-frame origin (1.73 m above the road). Each frame casts B x C rays
(B = 64 beams, C azimuth columns) with :mod:`.raycast`, then turns hits into points with
range noise, physically motivated dropout and a reflectance value:

* received signal ``s = albedo * (f + (1 - f) cos i) * (R_ref / r)^2`` (i = incidence angle, 1/r^2 energy;
  f = ``grazing_floor``, the share of the signal a rough surface still scatters back at grazing incidence);
  a return is detected with probability ``1 - exp(-(s / s_th)^2)``, times ``1 - base_dropout`` and
  ``1 - material dropout``. The numbers follow the HDL-64E data sheet: 50 m range on pavement, 120 m on cars
  and foliage (a 0.8-albedo target at 120 m gets s = 0.14, above s_th = 0.1; f = 0.18 puts the 50 % point of a
  0.4-albedo road, seen at its grazing angle, at 50 m);
* reflectance: the sensor reports a range-compensated estimate of the surface's diffuse reflectivity less
  its dark level, ``albedo * cos(i)^e - 0.03 + N(0, 0.03)`` (e: the material's gloss exponent, 0.15 for the
  road, 0.3 for other diffuse surfaces, 1-5 for car paint and glass, so specular paint seen off-normal reads
  near 0), clipped to [0, 1] and quantised to 0.01 like the KITTI files. A weak return, whose diffuse
  signal ``albedo * cos(i)^e * (R_ref / r)^2`` is below ``zero_threshold``, reads exactly 0: the sensor
  compensates range, but an echo that barely clears detection carries no intensity above the lowest code
  (twice the detection threshold is a modelling choice, not a published figure). Dark paint, glass, specular
  surfaces seen off-normal and far surfaces therefore read 0;
* range noise N(0, 2 cm) along the ray; hits beyond ``max_range`` (120 m) are dropped.
"""
from dataclasses import dataclass

import numpy as np

from .raycast import angular_windows, cast_ground, cast_primitives


def hdl64_elevations():
    """(64,) beam elevations in degrees, descending: upper block +2.0 .. -8.33 (32 beams, ~1/3 deg
    apart), lower block -8.87 .. -24.9 (32 beams, ~1/2 deg apart), with fixed per-beam
    calibration offsets of a few hundredths of a degree (the real beams are not evenly spaced)."""
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.87, -24.9, 32)
    jitter = np.random.default_rng(64).uniform(-0.04, 0.04, size=64)
    jitter[[0, -1]] = 0.0
    return np.concatenate([upper, lower]) + jitter


@dataclass
class ScanResult:
    """Output of :meth:`LidarModel.scan`.

    points: (N, 4) float32 x, y, z, reflectance (LiDAR frame).
    group: (N,) int32 scene-object index of each point (-1 = ground).
    alone: (G,) int64 rays that would hit object g if it were alone in the scene.
    visible: (G,) int64 rays whose nearest hit is object g (before dropout).
    """
    points: np.ndarray
    group: np.ndarray
    alone: np.ndarray
    visible: np.ndarray


@dataclass
class LidarModel:
    """HDL-64E-like spinning LiDAR.

    ``num_columns`` defaults to 2048 (0.176 deg azimuth step): the spacing measured along single
    beams of the real frame 000008 is 0.177-0.180 deg (the HDL-64E at 10 Hz); 4500 columns
    (0.08 deg) is the sensor's 5 Hz mode and gives about twice KITTI's point density.
    """
    num_columns: int = 2048
    mount_height: float = 1.73
    range_noise: float = 0.02
    base_dropout: float = 0.02
    max_range: float = 120.0
    ref_range: float = 50.0
    detect_threshold: float = 0.1
    grazing_floor: float = 0.18
    zero_threshold: float = 0.2
    dark_level: float = 0.03
    intensity_noise: float = 0.03

    def __post_init__(self):
        if int(self.num_columns) < 16:
            raise ValueError(f'LidarModel: num_columns must be >= 16, got {self.num_columns}')
        self.elevations_deg = hdl64_elevations()

    def directions(self, az_offset=0.0):
        """(B, C, 3) unit ray directions; column c has azimuth -pi + az_offset + 2 pi c / C."""
        el = np.radians(self.elevations_deg)
        az = -np.pi + az_offset + 2 * np.pi * np.arange(self.num_columns) / self.num_columns
        ce = np.cos(el)[:, None]
        return np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None],
                         np.broadcast_to(np.sin(el)[:, None], (el.size, az.size))], axis=-1)

    def cast(self, scene, az_offset=0.0):
        """Geometric ray cast (no noise): depth (B,C), prim (B,C) (-1 none, -2 ground, else the
        primitive index), normal (B,C,3), alone (G,), plus the primitive arrays used."""
        arr, group = scene.primitive_arrays()
        dirs = self.directions(az_offset)
        radius = scene.bounding_radius()
        col0, ncol, b0, b1 = angular_windows(arr['center'], radius, np.radians(self.elevations_deg),
                                             self.num_columns, az_offset)
        depth, prim, normal, alone = cast_primitives(
            dirs, arr['ptype'], arr['center'], arr['rot'], arr['half'], group, col0, ncol, b0, b1,
            float(self.max_range), len(scene.objects))
        g = scene.ground
        cast_ground(dirs, g.plane, g.bump_k, g.bump_phase, g.bump_amp, g.road_array(), float(self.max_range),
                    depth, prim, normal)
        return dirs, depth, prim, normal, alone, arr, group

    def reflectance(self, albedo, cosi, r, gloss, noise):
        """(N,) reported reflectance of returns with albedo, cos(incidence), range (m), gloss exponent and
        intensity noise (all (N,)): the diffuse estimate ``albedo cos^gloss - dark_level + noise`` in [0, 1] at
        0.01 steps, exactly 0 for weak returns (module docstring)."""
        diffuse = albedo * np.maximum(cosi, 1e-6) ** gloss
        weak = diffuse * (self.ref_range / np.maximum(r, 1.0)) ** 2 < self.zero_threshold
        return np.where(weak, 0.0, np.round(np.clip(diffuse - self.dark_level + noise, 0.0, 1.0), 2))

    def scan(self, scene, rng, az_offset=None):
        """Simulate one revolution over ``scene`` (a :class:`.scene.Scene`); returns ScanResult."""
        if az_offset is None:
            az_offset = float(rng.uniform(0, 2 * np.pi / self.num_columns))
        dirs, depth, prim, normal, alone, arr, group = self.cast(scene, az_offset)
        hit = prim != -1
        p = prim[hit]
        d = dirs[hit]
        r = depth[hit]
        n = normal[hit]
        is_obj = p >= 0
        pg = np.where(is_obj, group[np.maximum(p, 0)] if len(group) else -1, -1).astype(np.int32)
        visible = np.bincount(pg[is_obj], minlength=len(scene.objects)).astype(np.int64)

        pts_xyz = d * r[:, None]
        albedo = np.empty(r.shape)
        extra_drop = np.zeros(r.shape)
        if len(group):
            albedo[is_obj] = arr['albedo'][p[is_obj]]
            extra_drop[is_obj] = arr['drop'][p[is_obj]]
        albedo[~is_obj] = scene.ground.albedo(pts_xyz[~is_obj, :2], rng)
        cosi = np.abs(np.einsum('ij,ij->i', n, d))
        gain = (self.ref_range / np.maximum(r, 1.0)) ** 2
        sig = albedo * (self.grazing_floor + (1 - self.grazing_floor) * cosi) * gain
        p_det = (1 - np.exp(-(sig / self.detect_threshold) ** 2)) * (1 - self.base_dropout) * (1 - extra_drop)
        keep = rng.random(r.shape) < p_det
        r_noisy = r + rng.normal(0.0, self.range_noise, size=r.shape)
        keep &= (r_noisy > 0.5) & (r_noisy <= self.max_range)
        gloss = np.full(r.shape, 0.15)  # the road: nearly angle-independent reflectance
        if len(group):
            gloss[is_obj] = arr['gloss'][p[is_obj]]
        inten = self.reflectance(albedo, cosi, r, gloss, rng.normal(0, self.intensity_noise, r.shape))
        xyz = d[keep] * r_noisy[keep, None]
        points = np.concatenate([xyz, inten[keep, None]], axis=1).astype(np.float32)
        return ScanResult(points=points, group=pg[keep], alone=alone, visible=visible)
