#!/usr/bin/env python
"""Write the project's small real validation split (eleven KITTI training frames, 000000-000010) from the
shared copies of the KITTI frames.

    python tools/make_real_split.py [--real /work/shared/data/kitti_real] [--sample /work/shared/data/kitti_sample] \
        [--out tests/data/kitti_real]

* ``velodyne/<id>.bin``: the points inside the camera field of view only (``get_fov_flag``, the rule of the
  ``FOV_POINTS_ONLY`` data config), in their original order. The FOV test is per point, so the KITTI loader
  yields the same points from the cropped file as from the full scan.
* ``image_2/<id>.png``: same width and height (the pipeline reads the image shape from the PNG header and the
  FOV rule depends on it), colours reduced to a 256-entry palette to keep the folder small; they are only drawn.
* ``label_2``, ``calib``: byte copies. ``ImageSets/val.txt`` lists the eleven frames (no train split: these
  frames measure, they never train or tune).
* ``README.md`` and ``PROVENANCE.tsv``: where every frame comes from and the licence.
"""
import argparse
import csv
import io
import os
import shutil
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from pdmssd.utils import cli  # noqa: E402

FRAMES = [f'{i:06d}' for i in range(11)]
SAMPLE_FRAME = '000008'          # the one frame of kitti_sample; the others come from kitti_real
PALETTE_COLOURS = 256
DEFAULT_OUT = os.path.join(REPO, 'tests', 'data', 'kitti_real')
SHARED = '/work/shared/data'
LICENCE = ('KITTI Vision Benchmark Suite, (c) Andreas Geiger, Philip Lenz, Christoph Stiller and Raquel Urtasun, '
           'licensed under Creative Commons Attribution-NonCommercial-ShareAlike 3.0 (CC BY-NC-SA 3.0), '
           'https://creativecommons.org/licenses/by-nc-sa/3.0/')
CITATION = ('A. Geiger, P. Lenz and R. Urtasun, "Are we ready for Autonomous Driving? The KITTI Vision '
            'Benchmark Suite", CVPR 2012.')


def crop_to_fov(points, calib, image_shape):
    """(M, 4) the rows of ``points`` (N, 4) inside the image_2 field of view, order kept."""
    from pdmssd.datasets.kitti.calibration import get_fov_flag
    return points[get_fov_flag(points, image_shape, calib)]


def palette_png(src, dst):
    """Re-encode the PNG ``src`` with a ``PALETTE_COLOURS`` palette (same size) into ``dst``."""
    from PIL import Image
    with Image.open(src) as im:
        q = im.convert('RGB').quantize(PALETTE_COLOURS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        q.save(dst, optimize=True)


def source_root(frame, real, sample):
    return sample if frame == SAMPLE_FRAME else real


def write_frame(frame, src_root, out):
    """Copy one frame into ``out/training``; returns ``(points in the source file, points kept)``."""
    from pdmssd.datasets.kitti.calibration import Calibration
    from pdmssd.datasets.kitti.kitti_readers import read_image_shape
    from pdmssd.utils.point_io import read_points
    src = os.path.join(src_root, 'training')
    dst = os.path.join(out, 'training')
    for sub in ('velodyne', 'label_2', 'calib', 'image_2'):
        os.makedirs(os.path.join(dst, sub), exist_ok=True)
    for sub in ('label_2', 'calib'):
        shutil.copyfile(os.path.join(src, sub, f'{frame}.txt'), os.path.join(dst, sub, f'{frame}.txt'))
    image = os.path.join(src, 'image_2', f'{frame}.png')
    shape = read_image_shape(image)
    calib = Calibration.from_file(os.path.join(src, 'calib', f'{frame}.txt'))
    points = read_points(os.path.join(src, 'velodyne', f'{frame}.bin'), num_features=4)
    kept = crop_to_fov(points, calib, shape)
    kept.astype(np.float32).tofile(os.path.join(dst, 'velodyne', f'{frame}.bin'))
    palette_png(image, os.path.join(dst, 'image_2', f'{frame}.png'))
    if not np.array_equal(read_image_shape(os.path.join(dst, 'image_2', f'{frame}.png')), shape):
        raise RuntimeError(f'{frame}: the re-encoded image changed its shape')
    return len(points), len(kept)


def read_provenance(real):
    path = os.path.join(real, 'PROVENANCE.tsv')
    with open(path, newline='') as f:
        return {r['new_id']: r for r in csv.DictReader(f, delimiter='\t')}


def label_counts(path):
    """{class: rows} of a KITTI label file."""
    counts = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                name = line.split()[0]
                counts[name] = counts.get(name, 0) + 1
    return counts


def write_provenance(out, rows):
    cols = ['id', 'source', 'original_path_of_bin', 'commit', 'points_in_source', 'points_kept_fov',
            'label_rows', 'classes_present']
    buf = io.StringIO()
    w = csv.writer(buf, delimiter='\t', lineterminator='\n')
    w.writerow(cols)
    for r in rows:
        w.writerow([r[c] for c in cols])
    with open(os.path.join(out, 'PROVENANCE.tsv'), 'w') as f:
        f.write(buf.getvalue())


def folder_bytes(root):
    return sum(os.path.getsize(os.path.join(d, n)) for d, _, names in os.walk(root) for n in names)


def write_readme(out, rows):
    objs = {}
    for r in rows:
        for name, n in r['counts'].items():
            objs[name] = objs.get(name, 0) + n
    obj_text = ', '.join(f'{k} {v}' for k, v in sorted(objs.items(), key=lambda kv: -kv[1]))
    table = ['| id | source | points in source file | points kept (FOV) | label rows |', '|---|---|---|---|---|']
    table += [f"| {r['id']} | {r['source']} | {r['points_in_source']} | {r['points_kept_fov']} | "
              f"{r['label_rows']} |" for r in rows]
    text = f"""# tests/data/kitti_real: the real KITTI validation split (11 frames)

Written by `tools/make_real_split.py` (do not edit by hand). Frames 000000–000010 of the KITTI 3D object
**training** set in the standard layout, with `ImageSets/val.txt` listing all eleven, so that
`tools/create_kitti_infos.py --splits val`, `KittiDataset` in test mode and the KITTI metric run on them.

**Use:** a real validation set that measures the synthetic-trained models and the synthetic world
(`benchmarks/realism.py`, `benchmarks/sim_to_real.py`). These frames are never used to train or to choose
hyper-parameters, so there is no `train.txt`.

```
training/velodyne/<id>.bin   float32 (N, 4) x y z reflectance: the points inside the image_2 field of view only
training/label_2/<id>.txt    the original 15-column labels (byte copies)
training/calib/<id>.txt      the original calibration (byte copies)
training/image_2/<id>.png    the original image size, colours reduced to a {PALETTE_COLOURS}-colour palette
ImageSets/val.txt            the eleven ids
PROVENANCE.tsv               per frame: source repository, path and commit, point counts, label rows
```

Labelled objects (all eleven frames): {obj_text}.

## What was changed

* **Point clouds cropped to the camera field of view** with `pdmssd.datasets.kitti.calibration.get_fov_flag`
  (0 ≤ u < W, 0 ≤ v < H, rect depth ≥ 0), the rule of the `FOV_POINTS_ONLY` data config, points kept in their
  order. The KITTI loader therefore yields the same points as from the full scans (tested in
  `tests/test_realism.py`). The GT database would differ for boxes that reach outside the image, but this
  split has no train set. The full scans hold 110k–127k points; about 16 % of them are kept.
* **Images**: same width and height (the pipeline reads the image shape from the PNG header), re-encoded with
  a {PALETTE_COLOURS}-colour palette (no dithering) to save space. They are only used for pictures.
* Labels and calibration are unchanged.

## Provenance

Frames 000000–000007, 000009 and 000010 come from public repositories that ship them as samples; their files
are byte-identical to the KITTI release (label and calib text with LF line endings). Frame 000008 is the frame
that mmdetection3d ships as its demo, already reduced to the camera field of view (17 238 points; the FOV rule
keeps 17 221 of them). The ids are the original KITTI training ids.

{chr(10).join(table)}

Total size of this folder: {folder_bytes(out) / 1e6:.1f} MB.

## Licence and citation

{LICENCE}. The frames are redistributed here under the same licence, for non-commercial research use only.
Cite: {CITATION}
"""
    with open(os.path.join(out, 'README.md'), 'w') as f:
        f.write(text)


def make_split(out=DEFAULT_OUT, real=os.path.join(SHARED, 'kitti_real'), sample=os.path.join(SHARED, 'kitti_sample'),
               log=print):
    """Write the split into ``out`` (replaced when it exists). Returns the per-frame provenance rows."""
    if os.path.isdir(out) and os.listdir(out) and not os.path.isfile(os.path.join(out, 'PROVENANCE.tsv')):
        raise ValueError(f'{out} is a non-empty folder that is not a split written by this script; not replacing it')
    for root in (real, sample):
        if not os.path.isdir(os.path.join(root, 'training')):
            raise FileNotFoundError(f'{root}: no training/ folder (a KITTI-format source of the real frames)')
    prov = read_provenance(real)
    missing = [f for f in FRAMES if f != SAMPLE_FRAME and f not in prov]
    if missing:
        raise ValueError(f'{real}/PROVENANCE.tsv has no row for frames {missing}')
    if os.path.isdir(out):
        shutil.rmtree(out)
    os.makedirs(os.path.join(out, 'ImageSets'))
    rows = []
    for frame in FRAMES:
        n_src, n_kept = write_frame(frame, source_root(frame, real, sample), out)
        counts = label_counts(os.path.join(out, 'training', 'label_2', f'{frame}.txt'))
        p = prov.get(frame)
        rows.append({'id': frame, 'counts': counts,
                     'source': p['original_repo'] if p else 'open-mmlab/mmdetection3d (demo)',
                     'original_path_of_bin': p['original_path_of_bin'] if p else '-',
                     'commit': p['commit'] if p else '-', 'points_in_source': n_src, 'points_kept_fov': n_kept,
                     'label_rows': sum(counts.values()),
                     'classes_present': ','.join(f'{k}:{v}' for k, v in sorted(counts.items()))})
        log(f'{frame}: {n_src} -> {n_kept} points')
    with open(os.path.join(out, 'ImageSets', 'val.txt'), 'w') as f:
        f.write('\n'.join(FRAMES) + '\n')
    write_provenance(out, rows)
    write_readme(out, rows)
    log(f'wrote {out} ({folder_bytes(out) / 1e6:.1f} MB)')
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--real', default=os.path.join(SHARED, 'kitti_real'), help='kitti_real (frames and PROVENANCE.tsv)')
    p.add_argument('--sample', default=os.path.join(SHARED, 'kitti_sample'), help='kitti_sample (frame 000008)')
    p.add_argument('--out', default=DEFAULT_OUT, help='output folder (replaced)')
    cli.add_debug_flag(p)
    args = p.parse_args(argv)
    make_split(args.out, args.real, args.sample)
    return 0


if __name__ == '__main__':
    cli.run_main(main)
