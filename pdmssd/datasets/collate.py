"""Collate per-frame dicts into the OpenPCDet-style ``batch_dict`` (docs/batch_dict.md)."""
from collections import defaultdict

import numpy as np

__all__ = ['collate_batch']


def collate_batch(batch_list, _unused=False):
    """list of per-frame dicts -> batch_dict.

    * ``points`` (N_i, C) -> (sum N_i, 1 + C) float32, column 0 = batch index.
    * ``gt_boxes`` (M_i, 8) -> (B, M_max, 8) float32 zero padded; M_max >= 1 so the tensor is never
      empty (padding rows have class id 0).
    * ``frame_id`` -> (B,) str array; ``calib`` -> list; ``image_shape`` -> (B, 2) int32;
      ``use_lead_xyz`` -> (B,) bool; other arrays of equal shape are stacked, the rest kept as lists.
    """
    if not batch_list:
        raise ValueError('collate_batch: empty batch')
    data = defaultdict(list)
    for sample in batch_list:
        for key, val in sample.items():
            data[key].append(val)
    batch_size = len(batch_list)
    ret = {}
    for key, val in data.items():
        if len(val) != batch_size:
            raise ValueError(f'collate_batch: key {key!r} is present in only {len(val)} of {batch_size} frames')
        if key == 'points':
            widths = {v.shape[1] for v in val}
            if len(widths) != 1:
                raise ValueError(f'collate_batch: frames have different point widths {sorted(widths)} '
                                 f'(frames {list(data.get("frame_id", []))})')
            ret[key] = np.concatenate([np.pad(np.asarray(v, np.float32), ((0, 0), (1, 0)), constant_values=i)
                                       for i, v in enumerate(val)], axis=0).astype(np.float32)
        elif key == 'gt_boxes':
            width = max(np.asarray(v).reshape(len(v), -1).shape[1] if len(v) else 8 for v in val)
            m_max = max(1, max(len(v) for v in val))
            out = np.zeros((batch_size, m_max, width), dtype=np.float32)
            for i, v in enumerate(val):
                if len(v):
                    out[i, :len(v), :v.shape[1]] = v
            ret[key] = out
        elif key == 'calib':
            ret[key] = list(val)
        elif key == 'frame_id':
            ret[key] = np.array([str(v) for v in val])
        elif key == 'image_shape':
            ret[key] = np.stack([np.asarray(v, dtype=np.int32) for v in val], axis=0)
        else:
            arrs = [np.asarray(v) for v in val]
            if all(a.dtype != object for a in arrs) and len({a.shape for a in arrs}) == 1:
                ret[key] = np.stack(arrs, axis=0)
            else:
                ret[key] = list(val)
    ret['batch_size'] = batch_size
    return ret
