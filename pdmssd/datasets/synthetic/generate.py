"""Generate a synthetic KITTI-format dataset (scene sampling -> ray casting -> labels -> files).

Version: ``GENERATOR_VERSION`` names the generator's physics and scene rules (3: the data sheet's ranges read as
90 % detection points, so the detection floor lies below the intensity floor and weak echoes are kept as points
that read 0, and the beam table, emitter heights and azimuth column count measured on KITTI's 000008; 2: the
reflectance model with weak-return zeros, curbs, KITTI per-frame class counts, street-long clutter; 1: before
issue 19; see docs/synthetic.md). Every dataset folder gets a stamp ``synthetic_generator.json`` with it;
:func:`check_generator_version` refuses a folder made by another version (no stamp = version 1) and names the
command that regenerates it.

Determinism: frame ``i`` of split ``training`` / ``testing`` draws all its randomness from
``numpy.random.default_rng(SeedSequence([seed, split_code, i]))`` (split_code 0 / 1), so a frame
does not depend on the other frames, on the worker count or on the order of generation.
"""
import json
import os
import time
from dataclasses import dataclass
from multiprocessing import get_all_start_methods, get_context

import numpy as np

from .camera import rect_plane, render_image, sample_camera
from .labels import compute_labels
from .scene import sample_scene
from .sensor import NUM_COLUMNS, LidarModel
from .writer import frame_id, write_frame, write_image_sets

SPLIT_CODES = {'training': 0, 'testing': 1}
GENERATOR_VERSION = 5
STAMP_FILE = 'synthetic_generator.json'


def dataset_generator_version(root):
    """The generator version stamped in dataset folder ``root``: the stamp's ``generator_version``, 1 for a
    folder without a stamp (the generator before version 2 wrote none)."""
    path = os.path.join(root, STAMP_FILE)
    if not os.path.isfile(path):
        return 1
    try:
        with open(path) as f:
            return int(json.load(f)['generator_version'])
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f'{path}: unreadable generator stamp ({type(err).__name__}: {err}); regenerate the '
                         f'folder with python tools/make_synthetic_kitti.py --out {root} ...') from None


def stale_reason(root):
    """None when ``root`` was made by this generator version, else a one-line reason naming the folder."""
    v = dataset_generator_version(root)
    if v == GENERATOR_VERSION:
        return None
    return (f'{root} holds synthetic data of generator version {v} (this generator is version '
            f'{GENERATOR_VERSION})')


def check_generator_version(root):
    """ValueError naming ``root`` and the regeneration command unless it was made by this generator version."""
    why = stale_reason(root)
    if why:
        raise ValueError(f'{why}; its frames follow the old scene and sensor rules. Regenerate it: '
                         f'python tools/make_synthetic_kitti.py --out {root} --num-train N --num-val M '
                         f'(or delete it and let the tool that made it rebuild it)')


@dataclass
class Frame:
    """One generated frame: ``scene``, ``scan`` (:class:`.sensor.ScanResult`), ``calib``,
    ``image_shape`` (H, W), ``annos`` (label dict), ``boxes_lidar`` (K, 7) and ``obj_index`` (K,)
    of the labelled (non-DontCare) rows, ``plane`` (4,) rect road plane."""
    scene: object
    scan: object
    calib: object
    image_shape: tuple
    annos: dict
    boxes_lidar: np.ndarray
    obj_index: np.ndarray
    plane: np.ndarray


def frame_rng(seed, split, index):
    """The numpy Generator of one frame (see module docstring)."""
    if split not in SPLIT_CODES:
        raise ValueError(f'split must be one of {sorted(SPLIT_CODES)}, got {split!r}')
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_CODES[split], int(index)]))


def generate_frame(seed, index, split='training', lidar=None, scene=None, calib=None, image_shape=None):
    """Build one frame in memory.

    ``scene`` / ``calib`` / ``image_shape`` override the random draws (controlled test scenes).
    """
    rng = frame_rng(seed, split, index)
    lidar = lidar or LidarModel()
    if calib is None:
        calib, shape = sample_camera(rng)
        image_shape = image_shape or shape
    elif image_shape is None:
        image_shape = (375, 1242)
    if scene is None:
        scene = sample_scene(rng, mount_height=lidar.mount_height)
    scan = lidar.scan(scene, rng)
    annos, boxes, idx = compute_labels(scene, scan, calib, image_shape)
    return Frame(scene, scan, calib, tuple(image_shape), annos, boxes, idx, rect_plane(scene.ground, calib))


def _work(job):
    root, split, index, seed, num_columns = job
    try:
        return _write_one(root, split, index, seed, num_columns)
    except Exception as err:  # name the frame: worker tracebacks do not say which job failed
        raise RuntimeError(f'synthetic frame {split}/{frame_id(index)} (seed {seed}): '
                           f'{type(err).__name__}: {err}') from err


def _write_one(root, split, index, seed, num_columns):
    t0 = time.perf_counter()
    fr = generate_frame(seed, index, split, lidar=LidarModel(num_columns=num_columns))
    img = render_image(fr.scan.points, fr.calib, fr.image_shape)
    write_frame(os.path.join(root, split), frame_id(index), fr.scan.points, fr.calib, img, fr.plane,
                fr.annos if split == 'training' else None)
    n_fov = int(fr.calib.fov_flag(fr.scan.points, fr.image_shape).sum())
    return split, index, len(fr.scan.points), n_fov, len(fr.annos['name']), time.perf_counter() - t0


def generate_dataset(out, num_train, num_val, seed=0, num_test=0, workers=1, num_columns=NUM_COLUMNS, log=None):
    """Write a synthetic KITTI dataset to ``out``.

    training/ holds frames 0 .. num_train + num_val - 1 (ImageSets/train.txt = the first num_train,
    val.txt = the rest); testing/ holds frames 0 .. num_test - 1 (test.txt). Returns a dict of
    statistics (frames, seconds, mean points per frame and in the camera FOV, labelled rows). The folder gets
    the version stamp ``STAMP_FILE`` first (see the module docstring).
    """
    for name, v in (('num_train', num_train), ('num_val', num_val), ('num_test', num_test)):
        if int(v) < 0:
            raise ValueError(f'{name} must be >= 0, got {v}')
    if int(workers) < 1:
        raise ValueError(f'workers must be >= 1, got {workers}')
    n_training = int(num_train) + int(num_val)
    jobs = [(out, 'training', i, seed, num_columns) for i in range(n_training)]
    jobs += [(out, 'testing', i, seed, num_columns) for i in range(int(num_test))]
    os.makedirs(out, exist_ok=True)
    write_image_sets(out, [frame_id(i) for i in range(num_train)],
                     [frame_id(i) for i in range(num_train, n_training)],
                     [frame_id(i) for i in range(int(num_test))])
    with open(os.path.join(out, STAMP_FILE), 'w') as f:  # before the frames: a partial folder is still stamped
        json.dump({'generator_version': GENERATOR_VERSION, 'seed': int(seed), 'num_train': int(num_train),
                   'num_val': int(num_val), 'num_test': int(num_test), 'num_columns': int(num_columns)}, f)
    t0 = time.perf_counter()
    results = []
    if workers == 1 or len(jobs) <= 1:
        for j in jobs:
            results.append(_work(j))
            if log:
                log(results[-1])
    else:
        # fork (Linux) starts workers without re-importing the package (torch comes with it, ~3 s
        # per worker); the workers run only numpy/numba code, never torch, so forking is safe
        method = 'fork' if 'fork' in get_all_start_methods() else 'spawn'
        with get_context(method).Pool(int(workers)) as pool:
            for r in pool.imap_unordered(_work, jobs, chunksize=max(1, len(jobs) // (8 * workers))):
                results.append(r)
                if log:
                    log(r)
    elapsed = time.perf_counter() - t0
    pts = np.array([r[2] for r in results]) if results else np.zeros(1)
    fov = np.array([r[3] for r in results]) if results else np.zeros(1)
    return {'frames': len(results), 'seconds': elapsed, 'mean_points': float(pts.mean()),
            'mean_points_fov': float(fov.mean()), 'labels': int(sum(r[4] for r in results))}
