"""Spinning 64-beam LiDAR model (HDL-64E-like) for the synthetic KITTI generator.

The LiDAR-frame origin is 1.73 m above the road, the beams' emitters a little above it. Each frame casts B x C rays
(B = 64 beams, C azimuth columns) with :mod:`.raycast`, then turns hits into points with
range noise, physically motivated dropout and a reflectance value:

* geometry, measured on KITTI's 000008 (its file stores the points ring by ring, so each laser's ring can be
  cut out; ``MEASURED_ELEVATIONS``): every ring satisfies ``z = h + rho tan(el)`` (rho the horizontal range) to
  0.7 mm, so a least-squares line of z against rho gives the beam's elevation (to about 0.002 deg) and the height h
  of its emitter above the LiDAR origin: 0.198-0.209 m for the upper block (beams 0-31, +1.94 to -8.71 deg, mean
  step 0.343 deg) and 0.121-0.126 m for the lower block (from -9.03 deg, mean step 0.510 deg); the block means
  ``EMITTER_Z`` (0.203, 0.124 m) are used. Those 46 beams reach image_2; the 18 lower beams below it are spread
  evenly from the last measured one down to the data sheet's -24.8 deg (0.508 deg apart). Each ray leaves its
  emitter ``(0, 0, h)``, so a ground hit lies nearer, and higher in the camera's view, than from the origin.
  ``NUM_COLUMNS`` = 2156 columns, also measured on 000008: the usual azimuth step along a ring is 0.177-0.180 deg,
  but about every seventh step is a half step of 0.09 deg, so a ring holds one point per 0.167 deg on average
  (2156 per revolution; the usual step alone gives 2048, the default of versions 1 and 2; the data sheet's
  1.33 M points/s at 10 Hz would give 2083). About 21.1k rays enter image_2 of 000008;
* detection: received signal ``s = albedo * (f + (1 - f) cos i) * (R_ref / r)^2`` (i = incidence angle, 1/r^2
  energy; f = ``grazing_floor`` 0.18, the share of the signal a rough surface still scatters back at grazing
  incidence); a return is detected with probability ``1 - exp(-(s / s_th)^2)``, times ``1 - base_dropout`` (2 %,
  random misses; a modelling choice) and ``1 - material dropout``. s_th comes from the HDL-64E data sheet's
  ranges, 50 m on pavement and 120 m on cars and foliage, read as the ranges at which the target is still detected
  with probability ``SPEC_DETECTION`` = 0.9 (the usual way LiDAR range specifications are stated; the HDL-64E
  sheet itself gives no probability, so this reading is an assumption); the weaker of the two targets, a
  0.4-albedo road seen at its grazing angle at 50 m (s = 0.083), gives s_th = 0.083 / sqrt(ln 10) = 0.055, and a
  0.8-albedo car or hedge at 120 m (s = 0.14) is then detected with probability ~1. (Generator version 2 put the
  50 % point at the pavement range, s_th = 0.1, and so lost half of the echoes at the data sheet's ranges.)
* reflectance: the sensor reports a range-compensated estimate of the surface's diffuse reflectivity less
  its dark level, ``albedo * cos(i)^e - 0.03 + N(0, 0.03)`` (e: the material's gloss exponent, 0.15 for the
  road, 0.3 for other diffuse surfaces, 1-5 for car paint and glass, so specular paint seen off-normal reads
  near 0), clipped to [0, 1] and quantised to 0.01 like the KITTI files. A weak return, whose diffuse
  signal ``albedo * cos(i)^e * (R_ref / r)^2`` is below the intensity floor ``zero_threshold`` (0.45, measured
  on the calibration frames: the floor at which the synthetic road turns to 0 with range as the real one does,
  ``benchmarks/realism.py --calibrate``; versions 2-4 had 0.2), reads exactly 0: it was detected, but carries
  no intensity above the lowest code.
  The intensity floor is a property of the intensity read-out, not of the detector, so it does not move with
  s_th: the detection floor lies below it, and every echo between the two is a detected point that reads 0.
  Dark paint, glass, specular surfaces seen off-normal and far surfaces therefore read 0;
* range noise N(0, 2 cm) along the ray (the data sheet's 2 cm accuracy); hits beyond ``max_range`` (120 m)
  are dropped.
"""
import math
from dataclasses import dataclass

import numpy as np

from .raycast import angular_windows, cast_ground, cast_primitives

SPEC_DETECTION = 0.9        # detection probability at a data-sheet range (an assumption: module docstring)
SPEC_ROAD = (0.4, 50.0)     # (albedo, range m) of the data sheet's pavement target, seen at its grazing angle


def spec_threshold(mount_height=1.73, ref_range=50.0, grazing_floor=0.18):
    """Detection threshold s_th (module docstring) that detects the data sheet's pavement target (``SPEC_ROAD``,
    a flat road seen from ``mount_height``) with probability ``SPEC_DETECTION``: about 0.055."""
    albedo, r = SPEC_ROAD
    cosi = mount_height / math.hypot(r, mount_height)
    s = albedo * (grazing_floor + (1 - grazing_floor) * cosi) * (ref_range / r) ** 2
    return s / math.sqrt(-math.log(1.0 - SPEC_DETECTION))


# elevations (deg) of the 46 beams with points in image_2 of 000008, top down (module docstring)
MEASURED_ELEVATIONS = (
    1.937, 1.574, 1.305, 0.872, 0.579, 0.181, -0.089, -0.452, -0.803, -1.201, -1.494, -1.833, -2.208, -2.547,
    -2.874, -3.236, -3.539, -3.936, -4.215, -4.588, -4.914, -5.251, -5.610, -5.958, -6.329, -6.676, -6.999, -7.287,
    -7.679, -8.058, -8.310, -8.711,                                                  # upper block: beams 0-31
    -9.026, -9.573, -10.063, -10.471, -10.957, -11.599, -12.115, -12.563, -13.040, -13.485, -14.048, -14.599,
    -15.189, -15.654)                                                                # lower block: beams 32-45
UPPER_BEAMS = 32
EMITTER_Z = (0.203, 0.124)    # emitter height above the LiDAR origin (m), upper and lower block, measured on 000008
LOWEST_ELEVATION = -24.8      # the data sheet's lower edge of the vertical field of view (deg)
# azimuth columns per revolution, measured along the rings of 000008: mean spacing 0.167 deg, the half steps
# (0.09 deg, about one step in seven) included; the usual step alone (0.177-0.180 deg) would give 2048
NUM_COLUMNS = 2156


def hdl64_elevations():
    """(64,) beam elevations in degrees, descending: the 46 measured on 000008 (``MEASURED_ELEVATIONS``), then 18
    lower-block beams spread evenly down to the data sheet's -24.8 deg (0.508 deg apart; measured step 0.510)."""
    measured = np.array(MEASURED_ELEVATIONS)
    rest = np.linspace(measured[-1], LOWEST_ELEVATION, 64 - len(measured) + 1)[1:]
    return np.concatenate([measured, rest])


def hdl64_emitter_heights():
    """(64,) height (m) above the LiDAR origin of each beam's emitter: ``EMITTER_Z`` of its block."""
    return np.repeat(np.array(EMITTER_Z), (UPPER_BEAMS, 64 - UPPER_BEAMS))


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

    ``num_columns`` defaults to ``NUM_COLUMNS`` (2156, 0.167 deg mean azimuth step): the mean spacing measured
    along the rings of the real frame 000008 (the HDL-64E at 10 Hz), its half steps included; 4500 columns
    (0.08 deg) is the sensor's 5 Hz mode and gives about twice KITTI's point density.
    """
    num_columns: int = NUM_COLUMNS
    mount_height: float = 1.73
    range_noise: float = 0.02
    base_dropout: float = 0.02
    max_range: float = 120.0
    ref_range: float = 50.0
    grazing_floor: float = 0.18
    detect_threshold: float = None     # None: spec_threshold() of this mounting (about 0.055)
    zero_threshold: float = 0.45     # the intensity floor (module docstring), measured on the calibration frames
    dark_level: float = 0.03
    intensity_noise: float = 0.03

    def __post_init__(self):
        if int(self.num_columns) < 16:
            raise ValueError(f'LidarModel: num_columns must be >= 16, got {self.num_columns}')
        self.elevations_deg = hdl64_elevations()
        self.emitter_z = hdl64_emitter_heights()
        if self.detect_threshold is None:
            self.detect_threshold = spec_threshold(self.mount_height, self.ref_range, self.grazing_floor)

    def directions(self, az_offset=0.0):
        """(B, C, 3) unit ray directions; column c has azimuth -pi + az_offset + 2 pi c / C."""
        el = np.radians(self.elevations_deg)
        az = -np.pi + az_offset + 2 * np.pi * np.arange(self.num_columns) / self.num_columns
        ce = np.cos(el)[:, None]
        return np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None],
                         np.broadcast_to(np.sin(el)[:, None], (el.size, az.size))], axis=-1)

    def cast(self, scene, az_offset=0.0):
        """Geometric ray cast (no noise): depth (B,C) from each beam's emitter, so a hit lies at ``(0, 0,
        emitter_z[b]) + depth * dir``; prim (B,C) (-1 none, -2 ground, else the primitive index), normal (B,C,3),
        alone (G,), plus the primitive arrays used."""
        arr, group = scene.primitive_arrays()
        dirs = self.directions(az_offset)
        radius = scene.bounding_radius()
        g = scene.ground
        B, C = dirs.shape[:2]
        depth, prim, normal = np.empty((B, C)), np.empty((B, C), np.int32), np.empty((B, C, 3))
        alone = np.zeros(len(scene.objects), np.int64)
        starts = np.r_[0, np.flatnonzero(np.diff(self.emitter_z)) + 1, B]
        for b0, b1 in zip(starts[:-1], starts[1:]):     # each block of beams that share an emitter height
            lift = np.array([0.0, 0.0, self.emitter_z[b0]])
            center = arr['center'] - lift                # the scene as seen from that emitter
            d = np.ascontiguousarray(dirs[b0:b1])
            windows = angular_windows(center, radius, np.radians(self.elevations_deg[b0:b1]), self.num_columns,
                                      az_offset)
            dep, pri, nor, alo = cast_primitives(d, arr['ptype'], center, arr['rot'], arr['half'], group, *windows,
                                                 float(self.max_range), len(scene.objects))
            cast_ground(d, g.plane - lift, g.bump_k, g.bump_phase, g.bump_amp, g.road_array(),
                        float(self.max_range), dep, pri, nor)
            depth[b0:b1], prim[b0:b1], normal[b0:b1] = dep, pri, nor
            alone += alo
        return dirs, depth, prim, normal, alone, arr, group

    def reflectance(self, albedo, cosi, r, gloss, noise):
        """(N,) reported reflectance of returns with albedo, cos(incidence), range (m), gloss exponent and
        intensity noise (all (N,)): the diffuse estimate ``albedo cos^gloss - dark_level + noise`` in [0, 1] at
        0.01 steps, exactly 0 for weak returns (module docstring)."""
        diffuse = albedo * np.maximum(cosi, 1e-6) ** gloss
        weak = diffuse * (self.ref_range / np.maximum(r, 1.0)) ** 2 < self.zero_threshold
        return np.where(weak, 0.0, np.round(np.clip(diffuse - self.dark_level + noise, 0.0, 1.0), 2))

    def detection_probability(self, albedo, cosi, r, drop):
        """(N,) probability that a hit with albedo, cos(incidence), range (m) and material dropout (all (N,)) gives
        a point (module docstring): the signal law times the base and material dropouts."""
        gain = (self.ref_range / np.maximum(r, 1.0)) ** 2
        sig = albedo * (self.grazing_floor + (1 - self.grazing_floor) * cosi) * gain
        return (1 - np.exp(-(sig / self.detect_threshold) ** 2)) * (1 - self.base_dropout) * (1 - drop)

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
        lift = np.broadcast_to(self.emitter_z[:, None], hit.shape)[hit]   # (N,) emitter height of each hit
        is_obj = p >= 0
        pg = np.where(is_obj, group[np.maximum(p, 0)] if len(group) else -1, -1).astype(np.int32)
        visible = np.bincount(pg[is_obj], minlength=len(scene.objects)).astype(np.int64)

        pts_xyz = d * r[:, None]
        pts_xyz[:, 2] += lift
        albedo = np.empty(r.shape)
        extra_drop = np.zeros(r.shape)
        if len(group):
            albedo[is_obj] = arr['albedo'][p[is_obj]]
            extra_drop[is_obj] = arr['drop'][p[is_obj]]
        albedo[~is_obj] = scene.ground.albedo(pts_xyz[~is_obj, :2], rng)
        cosi = np.abs(np.einsum('ij,ij->i', n, d))
        keep = rng.random(r.shape) < self.detection_probability(albedo, cosi, r, extra_drop)
        r_noisy = r + rng.normal(0.0, self.range_noise, size=r.shape)
        keep &= (r_noisy > 0.5) & (r_noisy <= self.max_range)
        gloss = np.full(r.shape, 0.15)  # the road: nearly angle-independent reflectance
        if len(group):
            gloss[is_obj] = arr['gloss'][p[is_obj]]
        inten = self.reflectance(albedo, cosi, r, gloss, rng.normal(0, self.intensity_noise, r.shape))
        xyz = d[keep] * r_noisy[keep, None]
        xyz[:, 2] += lift[keep]
        points = np.concatenate([xyz, inten[keep, None]], axis=1).astype(np.float32)
        return ScanResult(points=points, group=pg[keep], alone=alone, visible=visible)
