"""Synthetic generator versions 2 and 3: detection and reflectance model, the beam geometry measured on 000008, kerbs,
clutter, KITTI per-frame class counts, version stamp."""
import inspect
import json
import math
import os

import numpy as np
import pytest

from pdmssd.datasets.kitti.calibration import Calibration
from pdmssd.datasets.synthetic import shapes
from pdmssd.datasets.synthetic.generate import (GENERATOR_VERSION, STAMP_FILE, check_generator_version,
                                                dataset_generator_version, generate_dataset, stale_reason)
from pdmssd.datasets.synthetic.scene import (CAMERA_HALF_FOV, KITTI_RATES, MAX_COUNT, Scene, flat_ground,
                                             sample_counts, sample_scene)
from pdmssd.datasets.synthetic.sensor import (NUM_COLUMNS, SPEC_DETECTION, SPEC_ROAD, LidarModel, hdl64_elevations,
                                              hdl64_emitter_heights)
from conftest import TEST_DATA, load_tool

H = 1.73


# ------------------------------------------------------------------------------------------------ reflectance
def _refl(albedo, cosi, r, gloss=0.3, noise=0.0):
    n = np.broadcast(albedo, cosi, r, gloss).shape
    return LidarModel().reflectance(*(np.broadcast_to(np.asarray(v, float), n) for v in (albedo, cosi, r, gloss)),
                                    np.full(n, noise))


def test_reflectance_is_the_diffuse_albedo_less_the_dark_level_for_strong_returns():
    lm = LidarModel()
    got = _refl([0.3, 0.6, 0.9], 1.0, 10.0)
    assert np.allclose(got, np.array([0.3, 0.6, 0.9]) - lm.dark_level, atol=1e-9)
    assert np.allclose(got * 100, np.round(got * 100))          # KITTI's 0.01 steps


@pytest.mark.parametrize('albedo,cosi,r,gloss,why', [
    (0.02, 1.0, 10.0, 0.3, 'dark surface'),
    (0.05, 0.9, 8.0, 4.0, 'glass'),
    (0.6, 0.3, 10.0, 4.0, 'glossy paint seen off-normal'),
    (0.4, 1.0, 80.0, 0.3, 'weak: far'),
    (0.4, 0.05, 60.0, 0.3, 'weak: grazing and far'),
])
def test_reflectance_is_zero_for_dark_specular_and_weak_returns(albedo, cosi, r, gloss, why):
    assert _refl(albedo, cosi, r, gloss)[()] == 0.0, why


def test_reflectance_falls_monotonically_with_range_and_incidence():
    r = np.linspace(2.0, 120.0, 400)
    for gloss in (0.15, 0.3, 3.0):
        along_r = _refl(0.5, 0.8, r, gloss)
        assert (np.diff(along_r) <= 0).all() and along_r[0] > 0 and along_r[-1] == 0
        cosi = np.linspace(1.0, 0.01, 400)      # incidence angle from 0 towards 90 deg
        along_i = _refl(0.5, cosi, 20.0, gloss)
        assert (np.diff(along_i) <= 0).all() and along_i[0] > 0
    # a brighter surface reads at least as much, everywhere
    a = np.linspace(0.0, 1.0, 50)
    assert (np.diff(_refl(a, 0.7, 30.0)) >= 0).all()


def test_weak_return_zeros_in_a_scan_grow_with_range():
    """A flat road alone: the share of exact zeros rises with range (weak, grazing returns) and the near road
    reads its albedo."""
    scene = Scene(ground=flat_ground(H))
    pts = LidarModel().scan(scene, np.random.default_rng(0), az_offset=0.0).points
    r = np.hypot(pts[:, 0], pts[:, 1])
    zero = pts[:, 3] == 0
    shares = [zero[(r >= lo) & (r < hi)].mean() for lo, hi in ((5, 15), (25, 40), (50, 120))]
    assert shares[0] < 0.05 and shares[0] <= shares[1] < shares[2] and shares[2] > 0.5
    assert (r > 45).sum() > 100       # the data sheet's 50 m on pavement: the road does not end at 40 m


# ------------------------------------------------------------------------------------------------ detection
def test_data_sheet_ranges_are_detected_with_90_percent_and_strong_surfaces_always():
    """The data sheet's targets at its ranges (pavement at 50 m seen at its grazing angle, a 0.8-albedo car at
    120 m) are detected with probability >= 0.9; a near-normal, bright, near surface with probability ~1: only the
    base dropout remains (version 2 put the pavement at 50 %)."""
    lm = LidarModel()
    keep = 1 - lm.base_dropout
    albedo, r = SPEC_ROAD
    road = lm.detection_probability(np.array([albedo]), np.array([H / math.hypot(r, H)]), np.array([r]), 0.0)[0]
    assert road / keep == pytest.approx(SPEC_DETECTION, abs=1e-3)
    car = lm.detection_probability(np.array([0.8]), np.array([1.0]), np.array([120.0]), 0.0)[0]
    assert car / keep > 0.99
    strong = lm.detection_probability(np.array([0.3, 0.6]), np.array([0.9, 0.95]), np.array([15.0, 30.0]), 0.0)
    assert np.allclose(strong, keep, atol=1e-9)
    assert lm.detection_probability(np.array([0.3]), np.array([1.0]), np.array([10.0]), 0.6)[0] == \
        pytest.approx(keep * 0.4)                                   # glass keeps its material dropout


def test_weak_echoes_are_detected_and_read_zero():
    """The detection floor lies below the intensity floor: an echo whose signal is half the intensity floor (at
    normal incidence both signals are albedo (R_ref / r)^2) is detected with probability > 0.95 and reads 0."""
    lm = LidarModel()
    r = np.array([25.0, 50.0, 80.0])
    albedo = 0.5 * lm.zero_threshold * (r / lm.ref_range) ** 2
    one = np.ones(3)
    assert (lm.detection_probability(albedo, one, r, 0.0) / (1 - lm.base_dropout) > 0.95).all()
    assert (lm.reflectance(albedo, one, r, 0.3 * one, np.zeros(3)) == 0).all()


def test_far_road_returns_are_kept_as_zero_reflectance_points():
    """A flat road alone: 30-45 m away most rays that reach the road give a point, and 45-60 m away a good share
    still does, nearly all reading 0 (weak echoes; version 2 returned 59 % and 17 %)."""
    lm = LidarModel()
    scene = Scene(ground=flat_ground(H))
    dirs, depth, prim, *_ = lm.cast(scene)
    ground = prim == -2
    ray_r = depth[ground] * np.hypot(dirs[ground][:, 0], dirs[ground][:, 1])
    pts = lm.scan(scene, np.random.default_rng(0), az_offset=0.0).points
    r = np.hypot(pts[:, 0], pts[:, 1])
    band = lambda v, lo, hi: (v >= lo) & (v < hi)      # noqa: E731
    assert band(r, 30, 45).sum() / band(ray_r, 30, 45).sum() > 0.8
    far = band(r, 45, 60)
    assert far.sum() / band(ray_r, 45, 60).sum() > 0.3 and (pts[far, 3] == 0).mean() > 0.9


# ------------------------------------------------------------------------------------------------ beams
REAL_8 = os.path.join(TEST_DATA, 'kitti_real', 'training')


def _points_and_rings_000008():
    """The real frame 000008: points (N, 4) f8, azimuth (N,) rad and laser ring (N,) of each point, top down. The
    file stores the points ring by ring, each ring from azimuth 0 to +40 deg and (past the cropped back) from -40
    to 0 deg, so every change of the azimuth's sign starts a half."""
    p = np.fromfile(os.path.join(REAL_8, 'velodyne', '000008.bin'), np.float32).reshape(-1, 4).astype(np.float64)
    az = np.arctan2(p[:, 1], p[:, 0])
    return p, az, np.r_[0, np.cumsum(np.diff(az >= 0) != 0)] // 2


def _rings_000008():
    """Per laser ring of the real frame 000008, top down: (elevation deg, emitter height m, largest residual m) of
    the least-squares line z = h + rho tan(el)."""
    p, _, ring = _points_and_rings_000008()
    rho = np.hypot(p[:, 0], p[:, 1])
    out = []
    for k in range(ring.max() + 1):
        m = ring == k
        a = np.stack([np.ones(m.sum()), rho[m]], axis=1)
        (h, slope), *_ = np.linalg.lstsq(a, p[m, 2], rcond=None)
        out.append((math.degrees(math.atan(slope)), h, np.abs(p[m, 2] - a @ (h, slope)).max()))
    return np.array(out)


def test_beam_table_is_the_one_measured_on_000008():
    """The 46 rings of 000008 are straight lines from their emitters (residual < 2 mm), and the model's first 46
    beams have their elevations (0.005 deg) and emitter heights (the block means, 8 mm)."""
    rings = _rings_000008()
    assert len(rings) == 46 and rings[:, 2].max() < 0.002
    assert np.abs(rings[:, 0] - hdl64_elevations()[:46]).max() < 0.005
    assert np.abs(rings[:, 1] - hdl64_emitter_heights()[:46]).max() < 0.008
    el = hdl64_elevations()
    assert len(el) == 64 and (np.diff(el) < 0).all() and el[-1] == pytest.approx(-24.8)


def test_column_count_is_the_mean_ring_spacing_measured_on_000008():
    """Along the 46 rings of 000008 the azimuth steps without a missed point (below 0.25 deg: a missed point
    makes a step of at least 0.26 deg), half steps included, average 360 / NUM_COLUMNS to 0.002 deg (2048
    columns would be 0.176 deg), and the model, generate_dataset and the tool default to NUM_COLUMNS."""
    _, az, ring = _points_and_rings_000008()
    steps = np.concatenate([np.diff(np.sort(np.degrees(az[ring == k]))) for k in range(ring.max() + 1)])
    steps = steps[steps < 0.25]
    assert len(steps) > 12000 and ((steps > 0.05) & (steps < 0.12)).mean() > 0.08     # the half steps are there
    assert abs(steps.mean() - 360 / NUM_COLUMNS) < 0.002
    assert LidarModel().num_columns == NUM_COLUMNS
    assert inspect.signature(generate_dataset).parameters['num_columns'].default == NUM_COLUMNS
    args = load_tool('make_synthetic_kitti').parse_args(['--out', 'x', '--num-train', '1', '--num-val', '0'])
    assert args.azimuth_columns == NUM_COLUMNS


def test_emitter_heights_bring_the_46_beams_of_000008_into_its_image():
    """On a flat road seen through 000008's camera, the rays from the emitters reach image_2 on beams 0-45, as the
    real frame's 46 rings do; from a single origin the same table would reach it on 44 beams only."""
    calib = Calibration.from_file(os.path.join(REAL_8, 'calib', '000008.txt'))

    def beams_in_image(lm):
        dirs, depth, prim, *_ = lm.cast(Scene(ground=flat_ground(H)))
        xyz = dirs * np.where(prim == -1, 40.0, depth)[..., None]      # a miss: a point 40 m along the ray
        xyz[..., 2] += lm.emitter_z[:, None]
        return np.flatnonzero(calib.fov_flag(xyz.reshape(-1, 3), (375, 1242)).reshape(depth.shape).any(axis=1))

    lm = LidarModel()
    assert beams_in_image(lm).tolist() == list(range(46))
    lm.emitter_z = np.zeros(64)
    assert beams_in_image(lm).tolist() == list(range(44))


def test_ground_rings_start_at_their_emitter():
    """A flat road: the lowest measured beam (-15.654 deg, emitted 0.124 m above the origin) draws its ring at
    rho = (H + 0.124) / tan(15.654 deg) = 6.62 m on the road surface z = -H."""
    pts = LidarModel().scan(Scene(ground=flat_ground(H)), np.random.default_rng(0), az_offset=0.0).points
    rho = np.hypot(pts[:, 0], pts[:, 1])
    ring = np.abs(rho - (H + 0.124) / math.tan(math.radians(15.654))) < 0.05
    assert ring.sum() > 1500 and np.abs(pts[ring, 2] + H).max() < 0.02


# ------------------------------------------------------------------------------------------------ ground
def _kerb_ground(curb_h=0.13, road_half=4.0, ego_u=-1.5, yaw=0.1):
    g = flat_ground(H)
    g.road_yaw, g.ego_u, g.road_half, g.curb_h = yaw, ego_u, road_half, curb_h
    return g


def test_kerb_raises_the_sidewalk_and_the_ray_cast_agrees_with_the_height_function():
    g = _kerb_ground()
    pts = LidarModel().scan(Scene(ground=g), np.random.default_rng(1), az_offset=0.0).points
    near = np.hypot(pts[:, 0], pts[:, 1]) < 25
    p = pts[near]
    _, u = g.road_coords(p[:, :2])
    road = np.abs(u) < g.road_half - 0.1
    side = np.abs(u) > g.road_half + 0.1
    assert road.sum() > 1000 and side.sum() > 1000
    assert abs(np.median(p[road, 2]) + H) < 0.01
    assert abs(np.median(p[side, 2]) - (-H + g.curb_h)) < 0.01
    # every ground return lies on the surface that Ground.height describes (kerb face points between the two)
    off = p[:, 2] - g.height(p[:, :2])
    face = np.abs(np.abs(u) - g.road_half) < 0.05
    assert np.percentile(np.abs(off[~face]), 99) < 0.08
    assert ((p[face, 2] > -H - 0.08) & (p[face, 2] < -H + g.curb_h + 0.08)).all()


def test_kerb_face_normal_faces_the_road():
    lm = LidarModel(num_columns=512)
    g = _kerb_ground(yaw=0.0, ego_u=0.0)
    dirs, depth, prim, normal, *_ = lm.cast(Scene(ground=g))
    hit = prim == -2
    xyz = dirs[hit] * depth[hit][:, None]
    u = xyz[:, 1]
    face = (np.abs(np.abs(u) - g.road_half) < 1e-6) & (np.abs(normal[hit][:, 2]) < 1e-9)
    assert face.sum() > 10
    assert np.allclose(normal[hit][face, 1], -np.sign(u[face]))    # it looks back at the road


def test_objects_on_the_sidewalk_stand_on_the_kerb():
    g = _kerb_ground()
    scene = Scene(ground=g)
    xy = g.to_xy(10.0, g.road_half + 1.0)
    obj = scene.add('Pedestrian', shapes.make_pedestrian(0.8, 0.6, 1.75, np.random.default_rng(0)), xy, 0.0,
                    (0.8, 0.6, 1.75))
    assert obj.box[2] - 1.75 / 2 == pytest.approx(-H + g.curb_h)


# ------------------------------------------------------------------------------------------------ scenes
def test_class_counts_follow_kitti_per_frame_rates():
    """2000 frames' draws: per-class means within 10 % (Car, Pedestrian) / 20 % of KITTI's training-set rates,
    most frames without a pedestrian or a cyclist, some without a car, a tail of busy frames, the caps kept."""
    rng = np.random.default_rng(0)
    draws = [sample_counts(rng) for _ in range(2000)]
    for name, (mean, _) in KITTI_RATES.items():
        got = np.array([d[name] for d in draws])
        tol = 0.1 if name in ('Car', 'Pedestrian') else 0.2
        assert abs(got.mean() - mean) < tol * mean + 0.01, name
        assert got.max() <= MAX_COUNT.get(name, 10)
    cars = np.array([d['Car'] for d in draws])
    peds = np.array([d['Pedestrian'] for d in draws])
    cycs = np.array([d['Cyclist'] for d in draws])
    assert 0.05 < (cars == 0).mean() < 0.2 and (cars >= 10).mean() > 0.02       # over-dispersed, not Poisson
    assert (peds == 0).mean() > 0.65 and (cycs == 0).mean() > 0.75 and peds.max() >= 5


def test_scenes_put_kitti_like_counts_in_the_camera_view():
    """80 scenes: road users inside the camera's horizontal view average close to KITTI's rates (a few fail to
    fit and are dropped), all three detector classes occur, and there are unlabelled road users out of view. (People
    come in groups, so most frames have no cyclist: 80 frames draw about 17, 40 frames can draw one.)"""
    view = {'Car': 0, 'Pedestrian': 0, 'Cyclist': 0}
    out_of_view = 0
    for i in range(80):
        scene = sample_scene(np.random.default_rng([5, i]))
        for o in scene.objects:
            if o.name is None:
                continue
            x, y = o.box[:2]
            inside = x > 0 and abs(math.atan2(y, x)) <= CAMERA_HALF_FOV and math.hypot(x, y) < 72
            if inside and o.name in view:
                view[o.name] += 1
            out_of_view += not inside
    assert 2.8 < view['Car'] / 80 < 4.4
    assert view['Pedestrian'] > 10 and view['Cyclist'] > 3
    assert out_of_view / 80 > 2


def test_scenes_carry_street_long_clutter():
    """Unlabelled clutter of every kind in 20 scenes: facades reaching far along the street, vegetation, poles,
    hedges or garden walls and street furniture on the sidewalks."""
    far_facade = hedge = furniture = poles = 0
    for i in range(20):
        scene = sample_scene(np.random.default_rng([9, i]))
        g = scene.ground
        for o in scene.objects:
            if o.name is not None:
                continue
            s_c, u = (v[0] for v in g.road_coords(o.box[None, :2]))
            l, w, h = o.box[3:6]
            if l >= 6 and h >= 3 and s_c > 60:
                far_facade += 1
            elif abs(u) > g.road_half and h <= 1.8 and l >= 4 and w <= 1.3:
                hedge += 1
            elif h < 5 and max(l, w) <= 3.0 and abs(u) <= g.road_half + g.sidewalk:
                furniture += 1
            if len(o.prims) <= 2 and o.prims.ptype[0] == shapes.CYLINDER:
                poles += 1
    assert far_facade >= 10 and hedge >= 10 and furniture >= 20 and poles >= 40


# ------------------------------------------------------------------------------------------------ version
def test_generated_folder_is_stamped_and_accepted(tmp_path):
    out = tmp_path / 'synth'
    generate_dataset(str(out), 1, 0, seed=3)
    stamp = json.loads((out / STAMP_FILE).read_text())
    assert stamp['generator_version'] == GENERATOR_VERSION == 5 and stamp['seed'] == 3
    assert dataset_generator_version(str(out)) == 5 and stale_reason(str(out)) is None
    check_generator_version(str(out))


@pytest.mark.parametrize('stamp', [None, {'generator_version': 1}])
def test_old_generator_folder_is_refused_with_the_command_to_regenerate(tmp_path, stamp):
    old = tmp_path / 'old_synth'
    (old / 'training' / 'velodyne').mkdir(parents=True)
    if stamp is not None:
        (old / STAMP_FILE).write_text(json.dumps(stamp))
    assert dataset_generator_version(str(old)) == 1
    with pytest.raises(ValueError) as err:
        check_generator_version(str(old))
    msg = str(err.value)
    assert str(old) in msg and 'version 1' in msg and 'tools/make_synthetic_kitti.py --out' in msg


def test_unreadable_stamp_names_the_file(tmp_path):
    (tmp_path / STAMP_FILE).write_text('{"generator_version": "two"}')
    with pytest.raises(ValueError, match=STAMP_FILE):
        dataset_generator_version(str(tmp_path))


def test_realism_refuses_an_old_synthetic_folder(tmp_path):
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'benchmarks'))
    import realism
    (tmp_path / 'ImageSets').mkdir()
    with pytest.raises(ValueError, match='generator version 1'):
        realism.run(data=str(tmp_path), log=lambda *a: None)


class Regenerated(Exception):
    """Raised by the stand-in generator: the caller decided to regenerate."""


def _refuse_to_generate(*args, **kwargs):
    raise Regenerated


def test_quickstart_regenerates_an_old_generator_dataset(tmp_path, monkeypatch, capsys):
    """quickstart's cache: the same frames and seed but no version stamp -> it says why and regenerates."""
    from pdmssd.datasets.synthetic import generate
    qs = load_tool('quickstart')
    args = qs.parse_args(['--smoke', '--train_frames', '2', '--val_frames', '1'])
    data = tmp_path / 'data'
    data.mkdir()
    stamp = {'train': args.train_frames, 'val': args.val_frames, 'seed': args.seed, 'smoke': args.smoke}
    (data / 'quickstart_stamp.json').write_text(json.dumps(stamp))
    (data / 'kitti_dbinfos_train.pkl').write_bytes(b'')
    monkeypatch.setattr(generate, 'generate_dataset', _refuse_to_generate)
    with pytest.raises(Regenerated):
        qs.make_data(str(data), args)
    out = capsys.readouterr().out
    assert f'{data} holds synthetic data of generator version 1' in out and 'regenerating' in out


def _bench(name):
    import importlib
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'benchmarks'))
    return importlib.import_module(name)


def test_accuracy_benchmark_moves_runs_of_an_old_generator_aside(tmp_path, capsys):
    acc = _bench('accuracy')
    ctx = acc.make_ctx(acc.parse_args(['--quick', '--out', str(tmp_path)]))
    os.makedirs(ctx.data_dir)
    os.makedirs(os.path.join(ctx.work, 'results', 'ia_ssd_seed0'))
    old = acc.retire_old_generator_runs(ctx)
    assert old == ctx.work + '_generator_v1' and os.path.isdir(os.path.join(old, 'results', 'ia_ssd_seed0'))
    assert not os.path.exists(ctx.work)
    assert f'{ctx.data_dir} holds synthetic data of generator version 1' in capsys.readouterr().out
    # a current folder keeps its runs
    os.makedirs(ctx.work)
    with open(os.path.join(ctx.data_dir, STAMP_FILE), 'w') as f:
        json.dump({'generator_version': GENERATOR_VERSION}, f)
    assert acc.retire_old_generator_runs(ctx) is None and os.path.isdir(ctx.work)


def test_overfit_frames_of_an_old_generator_are_regenerated(tmp_path, monkeypatch, capsys):
    from pdmssd.datasets.synthetic import generate
    frames = _bench('synthetic_frames')
    (tmp_path / 'overfit_stamp.json').write_text(json.dumps({'frames': 2, 'seed': 0}))
    monkeypatch.setattr(generate, 'generate_dataset', _refuse_to_generate)
    with pytest.raises(Regenerated):
        frames.make_frames(str(tmp_path), 2, 0)
    assert 'generator version 1' in capsys.readouterr().out


def test_street_types_build_their_streets():
    """Residential streets are narrow, lined with front-garden boundaries at the back of the sidewalk, and their
    parked cars stand in the kerb's stalls (neighbours about one stall pitch apart); city streets have facades at
    the back of the sidewalk; every road rises on average by the calibrated slope; an unknown type is refused."""
    from pdmssd.datasets.synthetic.scene import ROAD_SLOPE, STALL_PITCH, STREETS
    gaps, boundary, facade = [], 0, 0
    for i in range(12):
        sc = sample_scene(np.random.default_rng([11, i]), street='residential')
        g = sc.ground
        assert g.street == 'residential' and STREETS['residential'].road_half[0] <= g.road_half <= 4.0
        kerb = {-1: [], 1: []}
        for o in sc.objects:
            s_c, u = (v[0] for v in g.road_coords(o.box[None, :2]))
            if o.name is None and 1.5 >= o.box[5] >= 0.5 and abs(abs(u) - g.road_half - g.sidewalk) < 0.6:
                boundary += 1
            if o.name == 'Car' and abs(abs(u) - (g.road_half - o.box[4] / 2)) < 0.35:
                kerb[int(np.sign(u))].append(s_c)
        for side in kerb.values():
            gaps += list(np.diff(np.sort(side)))
    assert boundary >= 12
    near = [d for d in gaps if d < 2 * STALL_PITCH[1]]
    assert len(near) >= 5 and min(near) > STALL_PITCH[0] - 1.0          # neighbours: about one stall apart
    for i in range(12):
        sc = sample_scene(np.random.default_rng([12, i]), street='city')
        g = sc.ground
        for o in sc.objects:
            u = g.road_coords(o.box[None, :2])[1][0]
            facade += o.name is None and o.box[5] >= 3 and abs(u) - o.box[4] / 2 - g.road_half - g.sidewalk < 0.6
    assert facade >= 12
    from pdmssd.datasets.synthetic.scene import _sample_ground
    slopes = [_sample_ground(np.random.default_rng([13, i]), 1.73, 'road').plane[0] for i in range(200)]
    assert abs(np.mean(slopes) - ROAD_SLOPE) < 0.001
    with pytest.raises(ValueError, match='street type'):
        sample_scene(np.random.default_rng(0), street='motorway')
