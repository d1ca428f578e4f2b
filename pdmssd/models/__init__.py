"""Models: backbones, necks, heads, detectors. Importing this package registers every module name.

``build_detector(model_cfg, num_class, dataset=None, **info)`` builds ``MODEL`` through ``DETECTORS``;
``load_data_to_device(batch_dict, device)`` turns numpy entries of a collated batch into tensors on ``device``.
"""
import numpy as np
import torch

from pdmssd.models import backbones, necks, heads, detectors, model_utils  # noqa: F401  (registration)
from pdmssd.models.model_utils.host import point_layout
from pdmssd.registry import DETECTORS

# Keys that stay numpy / python objects (strings, calibration objects, metadata).
_KEEP_ON_HOST = ('frame_id', 'metadata', 'calib', 'image_shape', 'db_flag', 'batch_size', 'use_lead_xyz',
                 'point_layout')


def build_detector(model_cfg, num_class, dataset=None, **info):
    """Instantiate the detector named by ``model_cfg.NAME``.

    Args:
        model_cfg: the MODEL config section.
        num_class: number of foreground classes (len(CLASS_NAMES)).
        dataset: optional dataset (class_names, num_point_features, point_cloud_range).
        **info: ``num_point_features``, ``point_cloud_range``, ``class_names`` when no dataset is given.
    """
    return DETECTORS.build(model_cfg, num_class=num_class, dataset=dataset, **info)


def load_data_to_device(batch_dict, device='cpu'):
    """In place: numpy arrays (except the host-side keys) -> tensors on ``device`` (float arrays as float32, integer
    arrays as int64); tensors are moved. Returns the batch_dict.

    ``points`` still on the host (numpy or a CPU tensor) are read here, where reading them costs nothing: frame
    indices in [0, batch_size) (else a ValueError naming the range) and NaN/Inf rows, recorded for the model (the
    IA-SSD backbone refuses them naming the frame; a detector may instead leave them to the NaN guard). Their
    layout (points per frame) goes to ``batch_dict['point_layout']``
    (:class:`pdmssd.models.model_utils.host.PointLayout`), so the model never reads it back from the device."""
    device = torch.device(device)
    pts = batch_dict.get('points', None)
    on_host = isinstance(pts, np.ndarray) or (isinstance(pts, torch.Tensor) and pts.device.type == 'cpu')
    if on_host and pts.ndim == 2 and pts.shape[1] >= 4 and 'batch_size' in batch_dict:  # (else the model says why)
        batch_dict['point_layout'] = point_layout(pts, batch_dict['batch_size'], batch_dict.get('frame_id', None),
                                                  finite=False)
    for key, val in batch_dict.items():
        if key in _KEEP_ON_HOST:
            continue
        if isinstance(val, np.ndarray):
            if val.dtype.kind == 'f':
                batch_dict[key] = torch.from_numpy(np.ascontiguousarray(val, dtype=np.float32)).to(device)
            elif val.dtype.kind in 'iub':
                t = torch.from_numpy(np.ascontiguousarray(val))
                batch_dict[key] = (t if val.dtype.kind == 'b' else t.long()).to(device)
        elif isinstance(val, torch.Tensor):
            batch_dict[key] = val.to(device)
    return batch_dict
