"""Synthetic LiDAR: ray-primitive intersections, angular culling, ground, density, occlusion."""
import numpy as np
import pytest

from pdmssd.datasets.synthetic import shapes
from pdmssd.datasets.synthetic.generate import generate_frame
from pdmssd.datasets.synthetic.raycast import (BOX, CYLINDER, ELLIPSOID, _intersect_local, angular_windows,
                                               cast_primitives)
from pdmssd.datasets.synthetic.scene import Scene, flat_ground
from pdmssd.datasets.synthetic.sensor import LidarModel
from pdmssd.utils.box_utils import enlarge_box3d, points_in_boxes_mask

H = 1.73


def _hit(ptype, o, d, half):
    return _intersect_local(ptype, np.asarray(o, float), np.asarray(d, float), np.asarray(half, float))


@pytest.mark.parametrize('ptype,o,d,half,t,n', [
    (BOX, (-5, 0, 0), (1, 0, 0), (1, 1, 1), 4.0, (-1, 0, 0)),
    (BOX, (0, 0, 6), (0, 0, -1), (2, 1, 0.5), 5.5, (0, 0, 1)),
    (BOX, (-5, 0, 0), (2, 0, 0), (1, 1, 1), 2.0, (-1, 0, 0)),          # t in units of |d|
    (CYLINDER, (-5, 0, 0), (1, 0, 0), (1, 1, 2), 4.0, (-1, 0, 0)),     # side
    (CYLINDER, (0, 0, 5), (0, 0, -1), (1, 1, 2), 3.0, (0, 0, 1)),      # cap
    (ELLIPSOID, (-5, 0, 0), (1, 0, 0), (2, 1, 1), 3.0, (-1, 0, 0)),
    (ELLIPSOID, (0, -5, 0), (0, 1, 0), (2, 1, 1), 4.0, (0, -1, 0)),
])
def test_intersections_analytic(ptype, o, d, half, t, n):
    got = _hit(ptype, o, d, half)
    assert got[0] == pytest.approx(t, abs=1e-9)
    assert np.allclose(got[1:], n, atol=1e-9)


@pytest.mark.parametrize('ptype,o,d,half', [
    (BOX, (-5, 2, 0), (1, 0, 0), (1, 1, 1)),            # passes beside
    (BOX, (5, 0, 0), (1, 0, 0), (1, 1, 1)),             # box behind the ray
    (BOX, (0, 0, 0), (1, 0, 0), (1, 1, 1)),             # origin inside
    (CYLINDER, (-5, 0, 3), (1, 0, 0), (1, 1, 2)),       # above the top cap
    (ELLIPSOID, (-5, 1.01, 0), (1, 0, 0), (2, 1, 1)),
])
def test_intersections_miss(ptype, o, d, half):
    assert np.isinf(_hit(ptype, o, d, half)[0])


def test_angular_culling_matches_brute_force():
    """The per-primitive ray windows must never drop a hit, including objects across the
    azimuth wrap (-pi/pi), straight above the sensor and very close to it."""
    rng = np.random.default_rng(3)
    pr = shapes.Primitives()
    for _ in range(40):
        c = rng.uniform(-25, 25, size=3) * (1, 1, 0.2)
        if np.linalg.norm(c[:2]) < 4:
            c[:2] += 6
        kind = rng.integers(0, 3)
        if kind == 0:
            pr.box(c - rng.uniform(0.2, 2, 3), c + rng.uniform(0.2, 2, 3), (0.5, 0), yaw=float(rng.uniform(0, 3)))
        elif kind == 1:
            pr.cylinder(c, c + rng.normal(size=3), float(rng.uniform(0.1, 1)), (0.5, 0))
        else:
            pr.ellipsoid(c, rng.uniform(0.2, 1.5, 3), (0.5, 0), yaw=float(rng.uniform(0, 3)), pitch=0.4)
    pr.box((-12, -0.5, -1), (-10, 0.5, 1), (0.5, 0))       # behind: straddles azimuth +-pi
    pr.ellipsoid((0.3, 0.2, -1.2), (3.0, 3.0, 0.3), (0.5, 0))  # a disc under the sensor: all azimuths
    pr.box((1.0, -0.3, -0.3), (1.5, 0.3, 0.3), (0.5, 0))   # 1 m away: a huge angular window
    arr = pr.arrays()
    lidar = LidarModel(num_columns=720)
    dirs = lidar.directions(0.0012)
    elev = np.radians(lidar.elevations_deg)
    group = np.arange(len(pr), dtype=np.int32)
    col0, ncol, b0, b1 = angular_windows(arr['center'], pr.bounding_radius(), elev, 720, 0.0012)
    assert ncol[-2] == 720 and (ncol > 0).sum() > 20
    fast = cast_primitives(dirs, arr['ptype'], arr['center'], arr['rot'], arr['half'], group, col0, ncol, b0, b1,
                           120.0, len(pr))
    P = len(pr)
    full = cast_primitives(dirs, arr['ptype'], arr['center'], arr['rot'], arr['half'], group,
                           np.zeros(P, np.int64), np.full(P, 720, np.int64), np.zeros(P, np.int64),
                           np.full(P, 63, np.int64), 120.0, len(pr))
    assert np.isfinite(full[0]).sum() > 1000
    np.testing.assert_array_equal(fast[0], full[0])
    np.testing.assert_array_equal(fast[1], full[1])
    np.testing.assert_array_equal(fast[3], full[3])
    assert full[3][-3] > 0 and full[3][-2] > 0   # the box behind and the disc below are hit


def _scan(objects, seed=0, **lidar_kw):
    """Scan a flat-ground scene; objects = [(name, builder, (x, y), yaw, (l, w, h))]."""
    rng = np.random.default_rng(seed)
    scene = Scene(ground=flat_ground(H))
    for name, builder, xy, yaw, size in objects:
        # each object's shape draws from its own stream so adding an occluder leaves it unchanged
        local = builder(*size, np.random.default_rng([seed, int(xy[0] * 100) + 10 ** 6, int(xy[1] * 100) + 10 ** 6]))
        scene.add(name, local, xy, yaw, size)
    return scene, LidarModel(**lidar_kw).scan(scene, rng, az_offset=0.0)


def test_ground_height_and_density():
    _, res = _scan([])
    p = res.points
    assert (res.group == -1).all()
    r = np.hypot(p[:, 0], p[:, 1])
    near = r < 10
    assert abs(np.median(p[near, 2]) + H) < 0.005
    assert np.abs(p[near, 2] + H).max() < 0.05
    # points per square metre fall with range (fixed angular resolution)
    dens = []
    for lo, hi in ((4, 8), (8, 16), (16, 32)):
        m = (r >= lo) & (r < hi)
        dens.append(m.sum() / (np.pi * (hi ** 2 - lo ** 2)))
    assert dens[0] > 2 * dens[1] > 4 * dens[2] > 0
    # reflectance stays in [0, 1] and is quantised to 0.01 like KITTI
    assert p[:, 3].min() >= 0 and p[:, 3].max() <= 1
    assert np.allclose(p[:, 3] * 100, np.round(p[:, 3] * 100), atol=1e-3)


def test_ground_near_sensor_in_random_scenes():
    for i in range(3):
        fr = generate_frame(11, i)
        p = fr.scan.points[fr.scan.group == -1]
        # the ego lane around the sensor is road (a narrow street's raised sidewalks begin 2-3 m to the side)
        near = (np.abs(p[:, 0]) < 6) & (np.abs(p[:, 1]) < 1.5)
        assert near.sum() > 200
        assert abs(np.median(p[near, 2]) + H) < 0.08


def test_points_fall_with_range():
    size = (3.9, 1.6, 1.5)
    counts = [(_scan([('Car', shapes.make_car, (x, 0.0), 0.0, size)])[1].group == 0).sum() for x in (10, 25, 50)]
    assert counts[0] > 2 * counts[1] > 4 * counts[2] > 0


def test_occluded_object_gets_fewer_points():
    size = (3.9, 1.6, 1.5)
    behind = ('Car', shapes.make_car, (25.0, 0.0), 0.0, size)
    _, alone = _scan([behind])
    _, both = _scan([('Car', shapes.make_car, (12.0, 0.0), 0.0, size), behind])
    n_alone = (alone.group == 0).sum()
    n_occl = (both.group == 1).sum()
    assert n_alone > 100
    assert n_occl < 0.4 * n_alone
    # the 'alone' ray count ignores the occluder; the visible count does not
    assert both.alone[1] == alone.alone[0]
    assert both.visible[1] < 0.4 * both.alone[1]
    assert both.visible[0] == both.alone[0]


def test_object_points_inside_their_box():
    """>= 95 % of each object's points lie in its box grown by 10 cm per side (5 sigma of the 2 cm
    range noise), and without range noise all of them lie in the exact box (2 mm float32 slack):
    every primitive of a labelled object stays inside its label."""
    for noise, grow, need in ((0.02, 0.2, 0.95), (0.0, 0.004, 1.0)):
        for i in range(4):
            fr = generate_frame(5, i, lidar=LidarModel(range_noise=noise))
            p, g = fr.scan.points, fr.scan.group
            for k, o in enumerate(fr.scene.objects):
                if o.name is None or (g == k).sum() < 10:
                    continue
                inside = points_in_boxes_mask(p[g == k, :3], enlarge_box3d(o.box[None], (grow,) * 3))[0]
                assert inside.mean() >= need, (noise, i, o.name, inside.mean())
