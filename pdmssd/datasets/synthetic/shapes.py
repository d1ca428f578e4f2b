"""Object primitives for the synthetic scenes: cars, vans, trucks, pedestrians, cyclists, misc
objects and distractors (poles, walls, fences, vegetation blobs), built from boxes, cylinders
and ellipsoids.

Every builder returns a :class:`Primitives` set in the object's local frame: x along the length
(forward), y to the left, z up, origin at the **bottom centre** of the labelled box. Every part
of a labelled object stays inside its box ``|x| <= l/2, |y| <= w/2, 0 <= z <= h`` so the box is a
tight label. Materials are (albedo in [0,1], extra dropout probability): glass and tyres are
dark, licence plates and signs are retro-reflective, vegetation and spokes lose many returns.
"""
import math

import numpy as np

from .raycast import BOX, CYLINDER, ELLIPSOID

# (albedo, extra dropout[, gloss exponent]) of the materials used below
DIFFUSE_GLOSS = 0.3
GLASS = (0.05, 0.6, 4.0)
TYRE = (0.06, 0.05)
PLATE = (0.95, 0.0)
LIGHT = (0.75, 0.0)
SKIN = (0.40, 0.0)
METAL = (0.40, 0.02)
SPOKES = (0.15, 0.6)
SIGN = (0.90, 0.0)


def rot_zyx(yaw=0.0, pitch=0.0, roll=0.0):
    """(3,3) rotation R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (local -> parent)."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def _cross(a, b):
    # np.cross is ~50x slower than this for single 3-vectors
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _frame_from_axis(axis):
    """Rotation whose local z is the unit vector ``axis``."""
    z = np.asarray(axis, np.float64)
    z = z / math.sqrt(z @ z)
    ref = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = _cross(ref, z)
    x /= math.sqrt(x @ x)
    y = _cross(z, x)
    return np.stack([x, y, z], axis=1)


class Primitives:
    """A growable set of primitives (see :mod:`.raycast` for the encoding) with materials."""

    def __init__(self):
        self.ptype, self.center, self.rot, self.half, self.albedo, self.drop, self.gloss = [], [], [], [], [], [], []

    def __len__(self):
        return len(self.ptype)

    def _add(self, t, center, rot, half, material):
        self.ptype.append(t)
        self.center.append(np.asarray(center, np.float64))
        self.rot.append(np.asarray(rot, np.float64))
        self.half.append(np.asarray(half, np.float64))
        self.albedo.append(float(material[0]))
        self.drop.append(float(material[1]))
        self.gloss.append(float(material[2]) if len(material) > 2 else DIFFUSE_GLOSS)

    def box(self, lo, hi, material, yaw=0.0, pitch=0.0):
        """Axis-aligned box [lo, hi] (then rotated about its own centre by yaw/pitch)."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        self._add(BOX, (lo + hi) / 2, rot_zyx(yaw, pitch), (hi - lo) / 2, material)

    def cylinder(self, p0, p1, radius, material):
        """Solid cylinder from point p0 to p1."""
        p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
        ax = p1 - p0
        self._add(CYLINDER, (p0 + p1) / 2, _frame_from_axis(ax), (radius, radius, np.linalg.norm(ax) / 2),
                  material)

    def ellipsoid(self, center, semi, material, yaw=0.0, pitch=0.0):
        self._add(ELLIPSOID, center, rot_zyx(yaw, pitch), semi, material)

    def bounding_radius(self):
        """(P,) radius of a sphere around each primitive's centre that contains it."""
        h = np.asarray(self.half).reshape(-1, 3)
        t = np.asarray(self.ptype)
        r = np.where(t == BOX, np.linalg.norm(h, axis=1),
                     np.where(t == CYLINDER, np.hypot(h[:, 0], h[:, 2]), h.max(axis=1) if len(h) else 0))
        return r

    def transformed(self, rot, trans):
        """Copy moved into the parent frame: p_parent = rot @ p_local + trans."""
        out = Primitives()
        rot = np.asarray(rot, np.float64)
        for i in range(len(self)):
            out._add(self.ptype[i], rot @ self.center[i] + trans, rot @ self.rot[i], self.half[i],
                     (self.albedo[i], self.drop[i], self.gloss[i]))
        return out

    def arrays(self):
        """Dict of stacked arrays: ptype (P,), center (P,3), rot (P,3,3), half (P,3), albedo, drop, gloss."""
        n = len(self)
        return dict(ptype=np.asarray(self.ptype, np.int32).reshape(n),
                    center=np.asarray(self.center, np.float64).reshape(n, 3),
                    rot=np.asarray(self.rot, np.float64).reshape(n, 3, 3),
                    half=np.asarray(self.half, np.float64).reshape(n, 3),
                    albedo=np.asarray(self.albedo, np.float64).reshape(n),
                    drop=np.asarray(self.drop, np.float64).reshape(n),
                    gloss=np.asarray(self.gloss, np.float64).reshape(n))


def _wheels(pr, xs, w, r, width=0.2, material=TYRE):
    for x in xs:
        for s in (-1, 1):
            y_out = s * (w / 2 - 0.005)
            pr.cylinder((x, y_out - s * width, r), (x, y_out, r), r, material)


def _plates(pr, l, y_half, z, paint):
    """Licence plates (front and rear) and rear lights, flush with the bumpers."""
    for s in (-1, 1):
        pr.box((s * l / 2 - 0.03 if s > 0 else -l / 2, -0.26, z - 0.06),
               (l / 2 if s > 0 else -l / 2 + 0.03, 0.26, z + 0.06), PLATE)
    for yy in (-1, 1):
        lo_y, hi_y = sorted((yy * (y_half - 0.05), yy * (y_half - 0.30)))
        pr.box((-l / 2, lo_y, z + 0.12), (-l / 2 + 0.03, hi_y, z + 0.27), LIGHT)


CAR_CLEARANCE = (0.13, 0.19)     # metres from the road up to a car body's lower edge (sills, bumpers), per car
ROOF_CROWN = (0.08, 0.14)        # metres from a car roof's edge at the glass up to its peak, per car
CAR_TOP_MARGIN = (0.040, 0.015)  # metres from a car's roof peak up to its label's top: (mean, sd), docs/synthetic.md


def _top_margin(rng):
    """A car label's top above the car's highest point (m, >= 0): KITTI's annotators leave a few centimetres above
    the roof, measured on the calibration frames (docs/synthetic.md, "Z conventions")."""
    mean, sd = CAR_TOP_MARGIN
    return float(np.clip(rng.normal(mean, sd), 0.0, 2 * mean))


def make_car(l, w, h, rng):
    """Car: lower body, glass cabin under a crowned painted roof, four wheels, plates and rear lights."""
    pr = Primitives()
    # dark / metallic paints lose returns: up to 35 % extra dropout (real cars carry about half the
    # points their geometry allows)
    paint = (float(rng.uniform(0.15, 0.8)), float(rng.uniform(0.02, 0.35)), float(rng.uniform(1.5, 5.0)))
    r = float(np.clip(0.21 * h, 0.27, 0.38))
    z_belt = float(rng.uniform(0.56, 0.64) * h)
    pr.box((-l / 2 + 0.02, -w / 2 + 0.01, float(rng.uniform(*CAR_CLEARANCE))), (l / 2 - 0.02, w / 2 - 0.01, z_belt),
           paint)
    front = float(rng.uniform(0.10, 0.22)) * l
    back = float(rng.uniform(0.30, 0.42)) * l
    cw = 0.86 * w / 2
    peak = h - _top_margin(rng)
    crown = float(rng.uniform(*ROOF_CROWN))
    pr.box((-back, -cw, z_belt), (front, cw, peak - crown), GLASS)
    # the roof is the upper half of an ellipsoid standing on the cabin's glass: cambered across and curving down
    # into the windscreen and the rear window, so a ring crossing it far from its middle lands below the peak
    pr.ellipsoid(((front - back) / 2, 0.0, peak - crown), ((front + back) / 2, cw, crown), paint)
    _wheels(pr, (-0.31 * l, 0.31 * l), w, r)
    _plates(pr, l, w / 2, 0.5 * z_belt + 0.3 * r, paint)
    return pr


def make_van(l, w, h, rng):
    """Van: tall body box, short hood, glass windscreen, four wheels, plates."""
    pr = Primitives()
    paint = (float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.02, 0.3)), float(rng.uniform(1.0, 4.0)))
    r = float(np.clip(0.16 * h, 0.3, 0.42))
    hood = 0.14 * l
    pr.box((-l / 2 + 0.02, -w / 2 + 0.01, 0.6 * r), (l / 2 - hood, w / 2 - 0.01, h), paint)
    pr.box((l / 2 - hood, -w / 2 + 0.05, 0.6 * r), (l / 2 - 0.02, w / 2 - 0.05, 0.5 * h), paint)
    pr.box((l / 2 - hood - 0.05, -w / 2 + 0.1, 0.5 * h), (l / 2 - hood + 0.02, w / 2 - 0.1, 0.85 * h), GLASS)
    _wheels(pr, (-0.33 * l, 0.30 * l), w, r, width=0.22)
    _plates(pr, l, w / 2, 1.2 * r, paint)
    return pr


def make_truck(l, w, h, rng):
    """Truck: cab in front, a gap, a cargo box behind, six wheels."""
    pr = Primitives()
    cab = (float(rng.uniform(0.25, 0.8)), 0.02, float(rng.uniform(1.0, 4.0)))
    cargo = (float(rng.uniform(0.2, 0.8)), 0.02)
    r = float(np.clip(0.15 * h, 0.45, 0.55))
    cab_l = min(2.3, 0.3 * l)
    pr.box((l / 2 - cab_l, -w / 2 + 0.05, 0.8 * r), (l / 2 - 0.02, w / 2 - 0.05, 0.8 * h), cab)
    pr.box((l / 2 - cab_l - 0.01, -w / 2 + 0.15, 0.5 * h), (l / 2 - cab_l + 0.1, w / 2 - 0.15, 0.75 * h), GLASS)
    pr.box((-l / 2 + 0.02, -w / 2 + 0.01, 1.3 * r), (l / 2 - cab_l - 0.3, w / 2 - 0.01, h), cargo)
    _wheels(pr, (l / 2 - 0.6 * cab_l, -l / 2 + 2.2 * r, -l / 2 + 4.5 * r), w, r, width=0.3)
    return pr


def make_pedestrian(l, w, h, rng):
    """Pedestrian: two legs and two arms (cylinders, walking stride), torso ellipsoid, head sphere."""
    pr = Primitives()
    cloth = (float(rng.uniform(0.08, 0.6)), 0.0)
    trousers = (float(rng.uniform(0.05, 0.5)), 0.0)
    leg_r = 0.075
    hip = 0.48 * h
    stride = float(rng.uniform(-1, 1)) * max(l / 2 - leg_r - 0.02, 0.0)
    for s in (-1, 1):
        foot = (s * stride, s * 0.09, 0.0)
        pr.cylinder(foot, (0.25 * s * stride, s * 0.09, hip), leg_r, trousers)
    torso_h = 0.17 * h
    ty = min(0.19, w / 2 - 0.12)
    pr.ellipsoid((0.0, 0.0, hip + torso_h), (min(0.13, l / 2 - 0.02), ty, torso_h), cloth)
    head_r = min(0.105, 0.06 * h)
    pr.ellipsoid((0.0, 0.0, h - head_r), (head_r, 0.85 * head_r, head_r), SKIN)
    arm_y = min(ty + 0.06, w / 2 - 0.045)
    swing = -0.6 * stride
    for s in (-1, 1):
        sh = (0.0, s * arm_y, hip + 1.75 * torso_h)
        pr.cylinder(sh, (s * swing, s * arm_y, hip + 0.1 * h), 0.04, cloth)
    return pr


def make_cyclist(l, w, h, rng):
    """Cyclist: bicycle (two spoked wheels, frame, handlebar) plus a leaning rider."""
    pr = Primitives()
    bike = (float(rng.uniform(0.2, 0.6)), 0.1)
    cloth = (float(rng.uniform(0.08, 0.6)), 0.0)
    r = float(np.clip(0.19 * l, 0.3, 0.36))
    xf, xr = l / 2 - r, -l / 2 + r
    for x in (xf, xr):
        pr.cylinder((x, -0.02, r), (x, 0.02, r), r, SPOKES)
    pr.cylinder((xr, 0, r), (0.05 * l, 0, 0.58 * r + 0.4), 0.025, bike)  # chain stay / seat tube
    pr.cylinder((0.05 * l, 0, 0.58 * r + 0.4), (xf, 0, r + 0.35), 0.025, bike)  # top tube
    seat = (-0.12 * l, 0.0, 2 * r + 0.22)
    bar = (xf - 0.12, 0.0, 2 * r + 0.45)
    pr.box((bar[0] - 0.02, -w / 2 + 0.03, bar[2] - 0.02), (bar[0] + 0.02, w / 2 - 0.03, bar[2] + 0.02), METAL)
    head_r = 0.11
    head = (0.18 * l, 0.0, h - head_r)
    shoulder = (0.1 * l, 0.0, h - 2.4 * head_r)
    hipc = np.array(seat) + (0, 0, 0.08)
    mid = (np.array(shoulder) + hipc) / 2
    ax = np.array(shoulder) - hipc
    pitch = math.atan2(ax[0], ax[2])
    pr.ellipsoid(mid, (0.12, min(0.18, w / 2 - 0.04), np.linalg.norm(ax) / 2 + 0.05), cloth, pitch=pitch)
    pr.ellipsoid(head, (head_r, 0.9 * head_r, head_r), SKIN)
    crank = float(rng.uniform(0, 2 * math.pi))
    for s in (-1, 1):
        pedal = (0.02 * l + 0.15 * math.cos(crank + (s > 0) * math.pi), s * 0.12,
                 r + 0.15 * math.sin(crank + (s > 0) * math.pi))
        pr.cylinder(hipc + (0, s * 0.1, 0), pedal, 0.065, cloth)
        pr.cylinder(np.array(shoulder) + (0, s * min(0.17, w / 2 - 0.05), 0),
                    (bar[0], s * min(0.2, w / 2 - 0.045), bar[2]), 0.04, cloth)
    return pr


def make_misc(l, w, h, rng):
    """Misc: a trailer / container-like box with two wheels or a plain crate."""
    pr = Primitives()
    mat = (float(rng.uniform(0.15, 0.8)), 0.02)
    if rng.random() < 0.5:
        r = min(0.3, 0.25 * h)
        pr.box((-l / 2, -w / 2 + 0.01, 0.7 * r), (l / 2, w / 2 - 0.01, h), mat)
        _wheels(pr, (0.0,), w, r, width=0.15)
    else:
        pr.box((-l / 2, -w / 2, 0.0), (l / 2, w / 2, h), mat)
    return pr


CLASS_BUILDERS = {'Car': make_car, 'Van': make_van, 'Truck': make_truck, 'Pedestrian': make_pedestrian,
                  'Cyclist': make_cyclist, 'Misc': make_misc}

# KITTI-like size distributions: mean and std of (l, w, h) in metres, and clipping bounds
SIZE_STATS = {
    'Car': ((3.89, 1.62, 1.53), (0.40, 0.10, 0.13), (3.0, 1.4, 1.25), (5.2, 2.0, 1.95)),
    'Van': ((5.10, 1.90, 2.20), (0.50, 0.13, 0.25), (4.2, 1.65, 1.8), (6.3, 2.3, 2.8)),
    'Truck': ((10.0, 2.55, 3.25), (2.5, 0.18, 0.40), (6.0, 2.2, 2.5), (16.5, 2.9, 4.0)),
    'Pedestrian': ((0.80, 0.64, 1.76), (0.18, 0.12, 0.11), (0.45, 0.45, 1.3), (1.2, 0.95, 2.0)),
    'Cyclist': ((1.76, 0.60, 1.74), (0.15, 0.10, 0.09), (1.45, 0.45, 1.5), (2.1, 0.85, 1.95)),
    'Misc': ((2.5, 1.4, 1.6), (1.0, 0.4, 0.5), (0.8, 0.6, 0.6), (5.0, 2.4, 3.0)),
}


def sample_size(name, rng):
    """(l, w, h) drawn from the class's clipped normal distribution."""
    mean, std, lo, hi = (np.asarray(v) for v in SIZE_STATS[name])
    return tuple(float(v) for v in np.clip(rng.normal(mean, std), lo, hi))


def make_pole(height, radius, rng, sign=False):
    pr = Primitives()
    pr.cylinder((0, 0, 0), (0, 0, height), radius, METAL)
    if sign:
        s = float(rng.uniform(0.3, 0.5))
        pr.box((radius, -s, height - 2 * s), (radius + 0.03, s, height), SIGN)
    return pr


def make_wall(length, depth, height, rng):
    """Building facade (long box) with a few dark window panes and an entrance recess."""
    pr = Primitives()
    mat = (float(rng.uniform(0.15, 0.6)), 0.0)
    # the base reaches 1 m into the ground so long facades on a sloped road leave no gap below
    pr.box((-length / 2, -depth / 2, -1.0), (length / 2, depth / 2, height), mat)
    nwin = int(rng.integers(0, int(length // 3) + 1))
    for _ in range(nwin):
        x = float(rng.uniform(-length / 2 + 1, length / 2 - 1))
        z = float(rng.uniform(0.8, max(height - 1.5, 0.9)))
        pr.box((x - 0.6, -depth / 2 - 0.02, z), (x + 0.6, -depth / 2 + 0.01, min(z + 1.2, height)), GLASS)
    return pr


def make_fence(length, height, rng):
    pr = Primitives()
    pr.box((-length / 2, -0.03, -0.5), (length / 2, 0.03, height), (float(rng.uniform(0.2, 0.5)), 0.5))
    return pr


def make_blob(radius, height, n, rng, trunk=False):
    """Vegetation-like clutter: ``n`` random small ellipsoids around (0, 0, height) (a bush or
    a tree crown); with ``trunk`` a cylinder trunk carries the crown."""
    pr = Primitives()
    leaf = (float(rng.uniform(0.12, 0.3)), 0.3)
    if trunk:
        pr.cylinder((0, 0, 0), (0, 0, height), float(rng.uniform(0.1, 0.25)), (0.25, 0.0))
    for _ in range(n):
        dirv = rng.normal(size=3)
        dirv /= np.linalg.norm(dirv) + 1e-9
        rr = radius * float(rng.random()) ** (1 / 3)
        c = dirv * rr * np.array([1, 1, 0.7]) + (0, 0, height)
        # a tree crown stays above the trunk's lower part (cars may park under it)
        c[2] = max(c[2], 0.75 * height if trunk else 0.2)
        s = rng.uniform(0.15, 0.45, size=3) * min(1.0, radius)
        pr.ellipsoid(c, s, leaf, yaw=float(rng.uniform(0, math.pi)))
    return pr


def make_hedge(length, depth, height, rng):
    """Hedge (vegetation: a few boxes of uneven height) or, one time in three, a low garden wall."""
    pr = Primitives()
    if rng.random() < 1 / 3:
        pr.box((-length / 2, -depth / 2, -0.3), (length / 2, depth / 2, min(height, 1.2)),
               (float(rng.uniform(0.2, 0.5)), 0.0))
        return pr
    leaf = (float(rng.uniform(0.12, 0.3)), 0.3)
    n = max(1, int(length // 2))
    edges = np.linspace(-length / 2, length / 2, n + 1)
    for a, b in zip(edges[:-1], edges[1:]):
        pr.box((a, -depth / 2, -0.3), (b, depth / 2, height * float(rng.uniform(0.8, 1.0))), leaf)
    return pr


# street furniture: (l, w, h) ranges of a bin, a bench, a bollard, a utility cabinet and a bicycle stand
FURNITURE = (((0.5, 0.7), (0.5, 0.7), (0.9, 1.2)), ((1.5, 2.0), (0.5, 0.7), (0.45, 0.9)),
             ((0.12, 0.2), (0.12, 0.2), (0.8, 1.1)), ((0.6, 1.2), (0.3, 0.5), (1.0, 1.6)),
             ((1.5, 3.0), (0.05, 0.1), (0.7, 0.9)))


def furniture_size(rng):
    """(l, w, h) of a random street-furniture item (``FURNITURE``)."""
    return tuple(float(rng.uniform(*r)) for r in FURNITURE[int(rng.integers(0, len(FURNITURE)))])


def make_furniture(l, w, h, rng):
    """A street-furniture item: one painted-metal or concrete box."""
    pr = Primitives()
    pr.box((-l / 2, -w / 2, 0.0), (l / 2, w / 2, h), (float(rng.uniform(0.1, 0.6)), 0.02, float(rng.uniform(0.3, 2.0))))
    return pr
