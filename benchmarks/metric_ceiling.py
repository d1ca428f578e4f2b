"""The KITTI metric's ceiling on a dataset: its GT boxes evaluated as detections.

The official AP_R40 reaches 100 only with at least 41 valid GT boxes of a class and difficulty (docs/evaluation.md),
so a benchmark on few frames reports the model's AP next to what a perfect detector gets there.
"""
import copy

import numpy as np


def gt_as_detections(dataset, class_names):
    """KITTI metric (dict, ``dataset.evaluation``'s) of the GT boxes of ``dataset.infos`` as detections, with
    scores spread in (0.5, 1] by a fixed seed."""
    rng = np.random.default_rng(0)
    dets = []
    for info in dataset.infos:
        a = info['annos']
        keep = np.isin(a['name'], class_names)
        d = {k: (v[keep] if isinstance(v, np.ndarray) and len(v) == len(keep) else copy.deepcopy(v))
             for k, v in a.items()}
        d['score'] = rng.uniform(0.5, 1.0, int(keep.sum()))
        d['frame_id'] = str(info['point_cloud']['lidar_idx'])
        dets.append(d)
    return dataset.evaluation(dets, class_names)[1]
