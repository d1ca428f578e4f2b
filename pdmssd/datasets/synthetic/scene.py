"""Random street scenes for the synthetic KITTI generator.

A scene is a ground surface (gently sloped plane + centimetre bumps, a kerb that raises the sidewalks and
terrain, painted as road / lane markings / sidewalk / terrain) and a list of :class:`SceneObject` s in the
LiDAR frame: road users (Car, Van, Truck, Pedestrian, Cyclist, Misc; label candidates) and unlabelled clutter
(building facades out to the sensor's range, a far end of the street, fences, hedges and garden walls, poles
with signs, trees, bushes, street furniture). Objects stand on the ground and never overlap in bird's-eye view
(oriented-rectangle separating-axis test with a margin).

The street runs roughly along LiDAR +x (yaw within +-0.15 rad) and rises ahead by the slope measured on the
calibration frames (``ROAD_SLOPE``); the ego vehicle is in one of its lanes. It is one of three KITTI street types
(``STREETS``: residential, city, road), which set its width, the buildings and front-garden boundaries along it
and the share of parked vehicles; parked vehicles stand in rows of parallel stalls along the kerbs. The road users
inside the camera's view follow KITTI's per-frame class counts (``KITTI_RATES``), spread uniformly along the street
out to the labelled range; as many again stand on the rest of the street, out of the view, and distant traffic lies
beyond the labelled range.
"""
import math
from dataclasses import dataclass, field

import numpy as np

from . import shapes
from .shapes import Primitives, rot_zyx

# Road users per frame in the camera's view. KITTI's training set (7481 frames) labels 28 742 Car, 2 914 Van,
# 1 094 Truck, 4 487 Pedestrian, 1 627 Cyclist and 973 Misc objects: the means below. Counts are negative
# binomial (a gamma-mixed Poisson, shape k; None = Poisson): KITTI's drives go from empty roads to streets lined
# with parked cars, and the dataset's own description says up to 15 cars and 30 pedestrians are visible in one
# image, a tail a Poisson law of mean 3.8 / 0.6 does not have. People come in groups (shape 0.25 / 0.3), so most
# frames have none.
KITTI_RATES = {'Car': (3.84, 2.0), 'Van': (0.39, None), 'Truck': (0.146, None), 'Pedestrian': (0.60, 0.25),
               'Cyclist': (0.217, 0.3), 'Misc': (0.13, None)}
MAX_COUNT = {'Car': 15, 'Pedestrian': 30}     # KITTI: "up to 15 cars and 30 pedestrians visible per image"
CLASS_ORDER = ('Truck', 'Van', 'Car', 'Cyclist', 'Pedestrian', 'Misc')   # big first: they are the hardest to fit
CAMERA_HALF_FOV = math.radians(40.0)   # image_2: 1242 px at f ~ 721 px -> atan(621 / 721) = 40.7 deg
VIEW_SPAN = (3.0, 70.0)     # m along the road: a 1.5 m car is 15 px tall (the DontCare limit) at ~72 m
PERSON_RANGE = 50.0         # m: a 1.7 m person is 25 px tall (KITTI's smallest evaluated box) at ~50 m
BEHIND_SPAN = (-45.0, 40.0)  # the rest of the street, placed outside the camera view
FAR_SPAN = (72.0, 110.0)    # distant traffic, within the sensor's 120 m
FAR_VEHICLES = 1.5          # KITTI: 11 295 DontCare rows over 7481 frames
CURB_HEIGHT = (0.10, 0.15)  # m: the usual kerb reveal of urban streets
STREET_END = 120.0          # m: facades line the street out to the sensor's 120 m range
P_HEDGE_ROW = 0.6           # chance that a side gets a(nother) hedge or garden wall
FURNITURE_PER_SIDE = 4.0    # bins, benches, bollards, cabinets, bicycle stands per side of the street
P_STREET_END = 0.5          # chance of buildings / trees across the far end of the street
END_SPAN = (60.0, 110.0)    # m along the road of that far end
P_CURB = 0.85               # the rest: roads without a raised kerb (rural roads, KITTI's "Road" drives)
# The road as seen from the sensor rises ahead: ROAD_SLOPE is the mean slope along x of the road 4-15 m ahead on
# the calibration frames 000008 and 000010 (``python benchmarks/realism.py --calibrate``, docs/synthetic.md "Z
# conventions"; tests/test_realism.py re-measures it). Whether it is the LiDAR's mounting pitch or the grade of
# Karlsruhe's streets the yaw-only KITTI labels cannot tell; objects here stand upright on the sloped road.
ROAD_SLOPE = 0.012
ROAD_PITCH_MEAN = math.atan(ROAD_SLOPE)
ROAD_PITCH_STD = math.radians(0.3)


@dataclass(frozen=True)
class StreetType:
    """How one kind of KITTI street is built (``STREETS``)."""
    share: float              # of the frames
    road_half: tuple          # m: half the carriageway width, kerb to kerb
    sidewalk: tuple           # m: sidewalk width behind the kerb
    p_buildings: float        # chance that a side is lined with buildings
    setback: tuple            # m: from the back of the sidewalk to the facades
    p_boundary: float         # chance that a side has front-garden boundaries (hedges, garden walls, fences)
    parked: float             # share of the vehicles that are parked at the kerb, in rows
    p_trees: float            # chance that a side has a row of street trees


# KITTI's drives are filed as City, Residential, Road, Campus and Person (Geiger et al., IJRR 2013); the object
# benchmark's frames come mostly from the first three. The shares are a judgement, not fitted. Residential:
# German access streets are 4.5-6.5 m between the kerbs with cars parked along one or both (German street design
# guideline RASt 06), front gardens behind a hedge, garden wall or fence at the back of the sidewalk, houses a few
# metres behind; city: wider streets, facades at the back of the sidewalk; road: a wide road between fields or
# verges, few buildings, vegetation. Parallel parking stalls are 5.7 m long (German parking guideline EAR 05), so
# parked cars stand in rows about 5.2-6.5 m apart.
STREETS = {
    'residential': StreetType(0.45, (2.5, 4.0), (1.5, 3.0), 0.8, (2.0, 8.0), 0.85, 0.65, 0.6),
    'city': StreetType(0.35, (3.5, 7.0), (2.0, 4.5), 0.95, (0.0, 0.5), 0.2, 0.45, 0.4),
    'road': StreetType(0.20, (3.5, 8.0), (0.5, 2.0), 0.3, (4.0, 20.0), 0.3, 0.15, 0.5),
}
STALL_PITCH = (5.2, 6.5)    # m between the centres of neighbouring parking stalls along a kerb


@dataclass
class Ground:
    """Ground surface ``z = a x + b y + c + sum_k amp_k sin(k_k . (x, y) + phase_k)`` (LiDAR frame)
    and its paint (road, lane markings, sidewalk, terrain) for the reflectance model."""
    plane: np.ndarray                  # (3,) a, b, c
    bump_k: np.ndarray                 # (K, 2)
    bump_phase: np.ndarray             # (K,)
    bump_amp: np.ndarray               # (K,)
    road_yaw: float = 0.0
    ego_u: float = 0.0                 # lateral position of the sensor in the road frame
    road_half: float = 5.0
    lane_width: float = 3.5
    sidewalk: float = 2.5
    asphalt: float = 0.2
    concrete: float = 0.35
    terrain: float = 0.25
    curb_h: float = 0.0                # kerb height: everything beyond the road edge is raised by it
    street: str = 'city'               # the ``STREETS`` type the scene was built as

    def height(self, xy):
        """(N,) ground z at (N, 2) points (plane + bumps, + the kerb height off the road)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        z = xy @ self.plane[:2] + self.plane[2]
        ph = xy @ self.bump_k.T + self.bump_phase
        if self.curb_h > 0:
            z = z + self.curb_h * (np.abs(self.road_coords(xy)[1]) > self.road_half)
        return z + np.sin(ph) @ self.bump_amp

    def road_array(self):
        """(5,) (cos yaw, sin yaw, ego_u, road_half, curb_h): the kerb line for :func:`.raycast.cast_ground`."""
        return np.array([math.cos(self.road_yaw), math.sin(self.road_yaw), self.ego_u, self.road_half,
                         self.curb_h], np.float64)

    def road_coords(self, xy):
        """(s, u): along-road and lateral road coordinates of (N, 2) LiDAR points."""
        c, s = math.cos(self.road_yaw), math.sin(self.road_yaw)
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return xy[:, 0] * c + xy[:, 1] * s, -xy[:, 0] * s + xy[:, 1] * c + self.ego_u

    def to_xy(self, s_coord, u):
        c, s = math.cos(self.road_yaw), math.sin(self.road_yaw)
        du = u - self.ego_u
        return np.array([s_coord * c - du * s, s_coord * s + du * c])

    def albedo(self, xy, rng):
        """(N,) ground albedo at (N, 2) points, with per-point texture noise."""
        s, u = self.road_coords(xy)
        au = np.abs(u)
        alb = np.where(au <= self.road_half, self.asphalt,
                       np.where(au <= self.road_half + self.sidewalk, self.concrete, self.terrain))
        edge = np.abs(au - (self.road_half - 0.3)) < 0.08
        k = (u + self.road_half) / self.lane_width
        lane_line = (np.abs(k - np.round(k)) * self.lane_width < 0.07) & (au < self.road_half - 1.0) \
            & (np.mod(s, 9.0) < 3.0)
        alb = np.where(edge | lane_line, 0.75, alb)
        return np.clip(alb + rng.normal(0, 0.04, size=alb.shape), 0.01, 1.0)

    def lidar_plane(self):
        """(4,) (nx, ny, nz, d) of the mean plane n . p + d = 0, unit normal pointing up."""
        a, b, c = self.plane
        n = np.array([-a, -b, 1.0])
        k = np.linalg.norm(n)
        return np.array([n[0], n[1], n[2], -c]) / k


@dataclass
class SceneObject:
    """One object. ``name`` is a KITTI class for label candidates and None for distractors;
    ``box`` the LiDAR box (x, y, z centre, dx, dy, dz, heading); ``prims`` its primitives in the
    LiDAR frame."""
    name: object
    box: np.ndarray
    prims: Primitives


@dataclass
class Scene:
    ground: Ground
    objects: list = field(default_factory=list)

    def primitive_arrays(self):
        """(dict of stacked primitive arrays, (P,) int32 group ids), objects in list order."""
        parts = [o.prims.arrays() for o in self.objects]
        group = [np.full(len(o.prims), i, np.int32) for i, o in enumerate(self.objects)]
        if not parts or sum(len(o.prims) for o in self.objects) == 0:
            return Primitives().arrays(), np.zeros(0, np.int32)
        arr = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return arr, np.concatenate(group)

    def bounding_radius(self):
        rs = [o.prims.bounding_radius() for o in self.objects if len(o.prims)]
        return np.concatenate(rs) if rs else np.zeros(0)

    def add(self, name, local, center_xy, yaw, size_lwh):
        """Place a locally built object with its bottom centre on the ground at ``center_xy``."""
        l, w, h = size_lwh
        z0 = float(self.ground.height(np.asarray(center_xy)[None])[0])
        prims = local.transformed(rot_zyx(yaw), np.array([center_xy[0], center_xy[1], z0]))
        box = np.array([center_xy[0], center_xy[1], z0 + h / 2, l, w, h, yaw], np.float64)
        self.objects.append(SceneObject(name, box, prims))
        return self.objects[-1]


def flat_ground(mount_height=1.73):
    """A level, bump-free ground (for controlled test scenes)."""
    return Ground(plane=np.array([0.0, 0.0, -mount_height]), bump_k=np.zeros((0, 2)),
                  bump_phase=np.zeros(0), bump_amp=np.zeros(0))


def _rect_corners(fp):
    x, y, l, w, yaw = fp
    c, s = math.cos(yaw), math.sin(yaw)
    loc = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2]])
    return loc @ np.array([[c, s], [-s, c]]) + (x, y)


def bev_overlap(fp_a, fp_b, margin=0.0):
    """True if two BEV rectangles (x, y, l, w, yaw), each grown by ``margin``, overlap (SAT)."""
    a = _rect_corners((fp_a[0], fp_a[1], fp_a[2] + 2 * margin, fp_a[3] + 2 * margin, fp_a[4]))
    b = _rect_corners((fp_b[0], fp_b[1], fp_b[2] + 2 * margin, fp_b[3] + 2 * margin, fp_b[4]))
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            ax = np.array([-e[1], e[0]])
            pa, pb = a @ ax, b @ ax
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


class _Placer:
    """Keeps the BEV footprints placed so far and rejects overlapping candidates."""

    def __init__(self, ego_footprint):
        self.fps = [ego_footprint]

    def try_add(self, fp, margin):
        if math.hypot(fp[0], fp[1]) > 100.0:
            return False
        # cheap radius pre-check before the exact SAT test
        ra = 0.5 * math.hypot(fp[2], fp[3]) + margin
        for q in self.fps:
            rb = 0.5 * math.hypot(q[2], q[3]) + margin
            if math.hypot(fp[0] - q[0], fp[1] - q[1]) < ra + rb and bev_overlap(fp, q, margin):
                return False
        self.fps.append(fp)
        return True


def _sample_ground(rng, mount_height, street):
    st = STREETS[street]
    pitch = ROAD_PITCH_MEAN + float(np.clip(rng.normal(0, ROAD_PITCH_STD), -math.radians(1.0), math.radians(1.0)))
    roll = float(np.clip(rng.normal(0, math.radians(0.3)), -math.radians(1.0), math.radians(1.0)))
    nk = 4
    lam = rng.uniform(6.0, 40.0, size=nk)
    ang = rng.uniform(0, 2 * np.pi, size=nk)
    k = (2 * np.pi / lam)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    road_half = float(rng.uniform(*st.road_half))
    n_lanes = max(2, int(round(2 * road_half / 3.3)))
    lane_w = 2 * road_half / n_lanes
    ego_lane = int(rng.integers(0, n_lanes // 2)) if rng.random() < 0.8 else int(rng.integers(0, n_lanes))
    ego_u = -road_half + (ego_lane + 0.5) * lane_w + float(rng.normal(0, 0.2))
    # the sensor is at the origin 1.73 m above the ground directly below it: c = -h (bumps aside)
    return Ground(plane=np.array([math.tan(pitch), math.tan(roll), -mount_height]), bump_k=k,
                  bump_phase=rng.uniform(0, 2 * np.pi, size=nk), bump_amp=rng.uniform(0.003, 0.015, size=nk),
                  road_yaw=float(rng.uniform(-0.15, 0.15)), ego_u=ego_u, road_half=road_half, lane_width=lane_w,
                  sidewalk=float(rng.uniform(*st.sidewalk)), asphalt=float(rng.uniform(0.3, 0.5)),
                  concrete=float(rng.uniform(0.3, 0.5)), terrain=float(rng.uniform(0.15, 0.35)),
                  curb_h=float(rng.uniform(*CURB_HEIGHT)) if rng.random() < P_CURB else 0.0, street=street)


def sample_street(rng):
    """A ``STREETS`` name drawn with the types' shares."""
    names = list(STREETS)
    p = np.array([STREETS[n].share for n in names])
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def sample_counts(rng):
    """{class: count} of one frame's road users in the camera view (``KITTI_RATES``, capped by ``MAX_COUNT``)."""
    out = {}
    for name in CLASS_ORDER:
        mean, k = KITTI_RATES[name]
        n = rng.poisson(mean) if k is None else rng.negative_binomial(k, k / (k + mean))
        out[name] = int(min(n, MAX_COUNT.get(name, 10)))
    return out


def _in_view(xy):
    """True if a BEV point lies inside the camera's horizontal field of view (ahead, |azimuth| <= CAMERA_HALF_FOV)."""
    return xy[0] > 0 and abs(math.atan2(xy[1], xy[0])) <= CAMERA_HALF_FOV


def _place(scene, placer, rng, size, sampler, margin, span, view=None, tries=25):
    """Sample a pose with ``sampler(rng, l, w, s_lo, s_hi) -> (s, u, yaw_rel)`` (s: along the road within
    ``span`` = (s_lo, s_hi)) until it fits; ``view`` True / False also requires the centre inside / outside the
    camera's field of view. Returns (xy, yaw) or None after ``tries`` rejections."""
    g = scene.ground
    l, w, _ = size
    for _ in range(tries):
        s_c, u, yaw_rel = sampler(rng, l, w, *span)
        xy = g.to_xy(s_c, u)
        if math.hypot(xy[0], xy[1]) < 3.5 or (view is not None and _in_view(xy) != view):
            continue
        yaw = float(np.arctan2(np.sin(g.road_yaw + yaw_rel), np.cos(g.road_yaw + yaw_rel)))
        if placer.try_add((xy[0], xy[1], l, w, yaw), margin):
            return xy, yaw
    return None


def _add_labelled(scene, placer, rng, name, sampler, margin, span, view):
    size = shapes.sample_size(name, rng)
    pose = _place(scene, placer, rng, size, sampler, margin, span, view)
    if pose is None:
        return None
    local = shapes.CLASS_BUILDERS[name](*size, rng)
    return scene.add(name, local, pose[0], pose[1], size)


def _front_gardens(scene, placer, rng, side):
    """Front-garden boundaries along one side, at the back of the sidewalk from 45 m behind to 90 m ahead:
    hedges, low garden walls (``shapes.make_hedge``) and fences 0.6-1.8 m high, 6-25 m long, with gaps of 1-4 m
    (gates, driveways)."""
    g = scene.ground
    s_c = float(rng.uniform(-45.0, -35.0))
    while s_c < 90.0:
        length = float(rng.uniform(6.0, 25.0))
        height = float(rng.uniform(0.6, 1.8))
        if rng.random() < 0.25:
            depth, local = 0.06, shapes.make_fence(length, height, rng)
        else:
            depth = float(rng.uniform(0.3, 1.0))
            local = shapes.make_hedge(length, depth, height, rng)
        xy = g.to_xy(s_c + length / 2, side * (g.road_half + g.sidewalk + depth / 2 + 0.05))
        if placer.try_add((xy[0], xy[1], length, depth, g.road_yaw), 0.05):
            scene.add(None, local, xy, g.road_yaw, (length, depth, height))
        s_c += length + float(rng.uniform(1.0, 4.0))


def sample_scene(rng, mount_height=1.73, street=None):
    """Draw a random street scene (see module docstring) from numpy Generator ``rng``; ``street``: a
    ``STREETS`` name (None: drawn with their shares)."""
    street = sample_street(rng) if street is None else street
    if street not in STREETS:
        raise ValueError(f'street type {street!r} is not one of {sorted(STREETS)}')
    st = STREETS[street]
    g = _sample_ground(rng, mount_height, street)
    scene = Scene(ground=g)
    placer = _Placer((-0.4, 0.0, 5.0, 2.0, 0.0))
    rh, sw = g.road_half, g.sidewalk
    rel = lambda: float(rng.normal(0, 0.03))  # noqa: E731

    # 1. along both sides: buildings (behind front gardens in residential streets), front-garden boundaries at the
    # back of the sidewalk (hedges, garden walls, fences: car-sized hard negatives right behind the parked cars),
    # or an optional fence
    for side in (-1, 1):
        if rng.random() < st.p_buildings:
            s_c = -60.0
            setback = float(rng.uniform(*st.setback))
            while s_c < STREET_END:
                seg = float(rng.uniform(6.0, 30.0))
                if rng.random() > 0.25:
                    depth, height = float(rng.uniform(4, 12)), float(rng.uniform(3, 15))
                    u = side * (rh + sw + setback + depth / 2)
                    xy = g.to_xy(s_c + seg / 2, u)
                    if placer.try_add((xy[0], xy[1], seg, depth, g.road_yaw), 0.0):
                        wall = shapes.make_wall(seg, depth, height, rng)
                        if side < 0:  # windows face the street
                            wall = wall.transformed(rot_zyx(math.pi), np.zeros(3))
                        scene.add(None, wall, xy, g.road_yaw, (seg, depth, height))
                s_c += seg + (float(rng.uniform(1.0, 8.0)) if rng.random() < 0.4 else 0.0)
        elif rng.random() < 0.5:
            u = side * (rh + sw + float(rng.uniform(0.5, 3.0)))
            s_c = float(rng.uniform(-30, 10))
            length = float(rng.uniform(10, 40))
            xy = g.to_xy(s_c + length / 2, u)
            if placer.try_add((xy[0], xy[1], length, 0.1, g.road_yaw), 0.0):
                scene.add(None, shapes.make_fence(length, float(rng.uniform(0.8, 2.0)), rng), xy, g.road_yaw,
                          (length, 0.06, 1.0))
        if rng.random() < st.p_boundary:
            _front_gardens(scene, placer, rng, side)
    # the street's far end: a junction or a bend within the sensor's range puts buildings or trees across the
    # view (a modelling assumption: city streets seldom run straight for 120 m)
    if rng.random() < P_STREET_END:
        s_c = float(rng.uniform(*END_SPAN))
        u = float(rng.uniform(-12.0, 12.0))
        width = float(rng.uniform(20.0, 60.0))
        depth, height = float(rng.uniform(6, 15)), float(rng.uniform(4, 18))
        xy = g.to_xy(s_c + depth / 2, u)
        if placer.try_add((xy[0], xy[1], depth, width, g.road_yaw), 0.0):
            if rng.random() < 0.6:
                wall = shapes.make_wall(width, depth, height, rng).transformed(rot_zyx(-math.pi / 2), np.zeros(3))
            else:
                wall = shapes.make_hedge(width, depth, height, rng).transformed(rot_zyx(math.pi / 2), np.zeros(3))
            scene.add(None, wall, xy, g.road_yaw, (depth, width, height))

    n_lanes = int(round(2 * rh / g.lane_width))

    def lane_sampler(r, l, w, s_lo, s_hi):
        k = int(r.integers(0, n_lanes))
        u = -rh + (k + 0.5) * g.lane_width + float(r.normal(0, 0.25))
        yaw = (0.0 if u < 0 else math.pi) + rel()
        return float(r.uniform(s_lo, s_hi)), u, yaw

    # parallel parking stalls along each kerb, one pitch per side: parked cars stand in rows
    stalls = {side: np.arange(float(rng.uniform(-50.0, -44.0)), STREET_END, float(rng.uniform(*STALL_PITCH)))
              for side in (-1, 1)}

    def parked_sampler(r, l, w, s_lo, s_hi):
        side = -1 if r.random() < 0.6 else 1
        if r.random() < 0.1:  # perpendicular parking just off the road
            return (float(r.uniform(s_lo, s_hi)), side * (rh + sw * 0.2 + l / 2),
                    math.pi / 2 + rel() + (math.pi if r.random() < .5 else 0))
        free = stalls[side][(stalls[side] >= s_lo) & (stalls[side] <= s_hi)]
        s_c = float(r.choice(free)) + float(r.normal(0, 0.2)) if len(free) else float(r.uniform(s_lo, s_hi))
        u = side * (rh - w / 2 - float(r.uniform(0.05, 0.3)))
        return s_c, u, (math.pi if r.random() < 0.3 else 0.0) + rel()

    def free_sampler(r, l, w, s_lo, s_hi):
        return float(r.uniform(s_lo, s_hi)), float(r.uniform(-40, 40)), float(r.uniform(-math.pi, math.pi))

    def vehicle_sampler(r, l, w, s_lo, s_hi):
        m = r.random()
        sampler = parked_sampler if m < st.parked else free_sampler if m > 0.95 else lane_sampler
        return sampler(r, l, w, s_lo, s_hi)

    def ped_sampler(r, l, w, s_lo, s_hi):
        if r.random() < 0.75:
            u = (-1 if r.random() < 0.5 else 1) * float(r.uniform(rh + 0.3, rh + max(sw - 0.3, 0.4)))
        else:
            u = float(r.uniform(-rh, rh))
        return float(r.uniform(s_lo, min(s_hi, PERSON_RANGE))), u, float(r.uniform(-math.pi, math.pi))

    park = 2.0 if st.parked >= 0.4 else 0.0    # cyclists ride beside the row of parked cars, not through it

    def cyc_sampler(r, l, w, s_lo, s_hi):
        side = -1 if r.random() < 0.6 else 1
        edge = max(rh - park, 0.8)
        u = side * float(r.uniform(edge - 1.2, edge - 0.4)) if r.random() < 0.8 else float(r.uniform(-rh, rh))
        return (float(r.uniform(s_lo, min(s_hi, PERSON_RANGE))), u,
                (math.pi if side > 0 else 0.0) + float(r.normal(0, 0.1)))

    # 2. road users, big first (they are the hardest to fit): KITTI's per-frame counts inside the camera's view
    # (these get label rows), as many again on the rest of the street (behind and beside the car: unlabelled, as
    # in KITTI), and distant traffic beyond the labelled range (DontCare rows or none)
    samplers = {'Truck': (vehicle_sampler, 0.3), 'Van': (vehicle_sampler, 0.3), 'Car': (vehicle_sampler, 0.3),
                'Cyclist': (cyc_sampler, 0.2), 'Pedestrian': (ped_sampler, 0.08), 'Misc': (vehicle_sampler, 0.2)}
    for view, span, counts in ((True, VIEW_SPAN, sample_counts(rng)), (False, BEHIND_SPAN, sample_counts(rng)),
                               (True, FAR_SPAN, {'Car': int(rng.poisson(FAR_VEHICLES))})):
        for name in CLASS_ORDER:
            for _ in range(counts.get(name, 0)):
                _add_labelled(scene, placer, rng, name, *samplers[name], span, view)

    # 3. poles and trees along the sidewalks, bushes anywhere off the road
    for side in (-1, 1):
        s_c = float(rng.uniform(-50, -30))
        while s_c < 80:
            s_c += float(rng.uniform(8, 30))
            u = side * (rh + float(rng.uniform(0.3, 0.8)))
            xy = g.to_xy(s_c, u)
            rad = float(rng.uniform(0.05, 0.15))
            if placer.try_add((xy[0], xy[1], 2 * rad, 2 * rad, 0.0), 0.1):
                scene.add(None, shapes.make_pole(float(rng.uniform(3, 8)), rad, rng, sign=rng.random() < 0.35),
                          xy, 0.0, (2 * rad, 2 * rad, 5.0))
        if rng.random() < st.p_trees:
            s_c = float(rng.uniform(-50, -30))
            while s_c < 80:
                s_c += float(rng.uniform(7, 22))
                u = side * (rh + sw * float(rng.uniform(0.3, 0.9)))
                xy = g.to_xy(s_c, u)
                crown = float(rng.uniform(1.0, 2.5))
                if placer.try_add((xy[0], xy[1], 1.4 * crown, 1.4 * crown, 0.0), 0.1):
                    trunk = float(rng.uniform(1.8, 3.5))
                    blob = shapes.make_blob(crown, trunk + crown * 0.6, int(rng.integers(15, 35)), rng, trunk=True)
                    scene.add(None, blob, xy, 0.0, (2 * crown, 2 * crown, trunk + 2 * crown))
        # hedges / low garden walls in front of the buildings or the open ground, and street furniture
        s_c = float(rng.uniform(-40, 0))
        while s_c < 90 and rng.random() < P_HEDGE_ROW:
            length = float(rng.uniform(4.0, 20.0))
            depth = float(rng.uniform(0.5, 1.2))
            u = side * (rh + sw + depth / 2 + 0.05)
            xy = g.to_xy(s_c + length / 2, u)
            if placer.try_add((xy[0], xy[1], length, depth, g.road_yaw), 0.05):
                height = float(rng.uniform(0.6, 1.8))
                scene.add(None, shapes.make_hedge(length, depth, height, rng), xy, g.road_yaw, (length, depth, height))
            s_c += length + float(rng.uniform(2.0, 25.0))
        for _ in range(int(rng.poisson(FURNITURE_PER_SIDE))):
            xy = g.to_xy(float(rng.uniform(-40, 80)), side * (rh + float(rng.uniform(0.3, max(sw - 0.3, 0.5)))))
            size = shapes.furniture_size(rng)
            yaw = g.road_yaw + (0.0 if rng.random() < 0.7 else math.pi / 2)
            if placer.try_add((xy[0], xy[1], size[0], size[1], yaw), 0.1):
                scene.add(None, shapes.make_furniture(*size, rng), xy, yaw, size)
    for _ in range(int(rng.integers(0, 9))):
        side = -1 if rng.random() < 0.5 else 1
        rad = float(rng.uniform(0.4, 1.5))
        u = side * (rh + sw + float(rng.uniform(0.0, 12.0)))
        xy = g.to_xy(float(rng.uniform(-40, 70)), u)
        if placer.try_add((xy[0], xy[1], 2 * rad, 2 * rad, 0.0), 0.1):
            scene.add(None, shapes.make_blob(rad, 0.6 * rad, int(rng.integers(8, 22)), rng), xy, 0.0,
                      (2 * rad, 2 * rad, 1.5 * rad))
    return scene
