"""Write synthetic frames in the exact KITTI on-disk layout.

``<root>/training|testing/{velodyne/ID.bin, calib/ID.txt, image_2/ID.png, planes/ID.txt}``,
``training/label_2/ID.txt`` and ``<root>/ImageSets/{train,val,test}.txt``.
"""
import os

import numpy as np
from PIL import Image

from pdmssd.datasets.kitti.kitti_label import write_label

SUBDIRS = ('velodyne', 'calib', 'image_2', 'planes')


def frame_id(index):
    """6-digit zero-padded KITTI frame id."""
    if not 0 <= int(index) <= 999999:
        raise ValueError(f'frame index {index} does not fit a 6-digit KITTI id')
    return '%06d' % int(index)


def write_plane(path, plane):
    """KITTI planes/ file: a 3-line header then ``a b c d`` (rect camera frame, normal up)."""
    with open(path, 'w') as f:
        f.write('# Plane\nWidth 4\nHeight 1\n')
        f.write(' '.join('%e' % v for v in plane) + '\n')


def write_frame(split_dir, fid, points, calib, image, plane, annos=None):
    """Write one frame below ``split_dir`` (``<root>/training`` or ``<root>/testing``).

    Args:
        points: (N, 4) float32 x y z reflectance; calib: Calibration; image: (H, W, 3) uint8;
        plane: (4,) rect road plane; annos: label dict (training) or None (testing).
    """
    pts = np.ascontiguousarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f'frame {fid}: points must be (N, 4) float32, got {pts.shape}')
    for sub in SUBDIRS + (('label_2',) if annos is not None else ()):
        os.makedirs(os.path.join(split_dir, sub), exist_ok=True)
    pts.astype('<f4').tofile(os.path.join(split_dir, 'velodyne', fid + '.bin'))
    calib.to_file(os.path.join(split_dir, 'calib', fid + '.txt'))
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f'frame {fid}: image must be (H, W, 3) uint8, got {img.shape}')
    # compress_level=1: ~25 % faster than the default (6) for ~50 % larger files (~75 kB)
    Image.fromarray(img).save(os.path.join(split_dir, 'image_2', fid + '.png'), compress_level=1)
    write_plane(os.path.join(split_dir, 'planes', fid + '.txt'), plane)
    if annos is not None:
        write_label(os.path.join(split_dir, 'label_2', fid + '.txt'), annos)


def write_image_sets(root, train_ids, val_ids, test_ids):
    """ImageSets/train.txt, val.txt, test.txt (one id per line; an empty list -> empty file)."""
    d = os.path.join(root, 'ImageSets')
    os.makedirs(d, exist_ok=True)
    for name, ids in (('train', train_ids), ('val', val_ids), ('test', test_ids)):
        with open(os.path.join(d, name + '.txt'), 'w') as f:
            f.write(''.join(i + '\n' for i in ids))
