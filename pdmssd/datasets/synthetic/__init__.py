"""Synthetic, ray-cast KITTI-format data (see docs/synthetic.md).

* :mod:`.sensor` - 64-beam spinning LiDAR model (noise, dropout, reflectance);
* :mod:`.raycast` - numba ray-primitive intersection kernels (boxes, cylinders, ellipsoids, ground);
* :mod:`.shapes` - object templates (cars, vans, trucks, pedestrians, cyclists, misc, distractors);
* :mod:`.scene` - random street scenes (ground, road, BEV-collision-free placement);
* :mod:`.camera` - per-frame calibration and image_2 rendering;
* :mod:`.labels` - KITTI label rows (truncation, occlusion, 2D box, camera box);
* :mod:`.writer`, :mod:`.generate` - the KITTI on-disk layout and the dataset driver.
"""
from .generate import (GENERATOR_VERSION, Frame, check_generator_version, dataset_generator_version, frame_rng,
                       generate_dataset, generate_frame, stale_reason)
from .scene import Scene, SceneObject, flat_ground, sample_scene
from .sensor import LidarModel, ScanResult

__all__ = ['GENERATOR_VERSION', 'check_generator_version', 'dataset_generator_version', 'stale_reason', 'Frame',
           'frame_rng', 'generate_dataset', 'generate_frame', 'Scene', 'SceneObject', 'flat_ground', 'sample_scene',
           'LidarModel', 'ScanResult']
