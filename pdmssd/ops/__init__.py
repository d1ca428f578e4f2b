"""Point and box ops for point-based detectors, on CPU and GPU.

Every op has a compiled implementation (``pdmssd.ops._ext``: C++ CPU kernels, CUDA kernels when built
with CUDA) and a pure-torch one that returns the same result. ``BACKEND`` tells which one CPU tensors
use ('ext' or 'torch'); ``PDMSSD_OPS_BACKEND=torch`` forces the torch path. Each op is registered with
``torch.library`` as ``torch.ops.pdmssd.<name>`` (a fake kernel for torch.compile / torch.export, autograd for
the gathers); the functions here check their arguments and call it. See docs/ops.md.
"""
from pdmssd.ops._backend import available_backends, set_backend, use_backend
from pdmssd.ops.ball_query import ball_query
from pdmssd.ops.grouping import (gather_operation, group_first_layer, group_mlp_max, group_mlp_max_fast,
                                  grouping_operation)
from pdmssd.ops.iou3d_nms import boxes_iou3d, boxes_iou_bev, nms_bev
from pdmssd.ops.points_in_boxes import points_in_boxes
from pdmssd.ops.sampling import furthest_point_sample, topk_indices

__all__ = ['BACKEND', 'available_backends', 'set_backend', 'use_backend', 'furthest_point_sample',
           'ball_query', 'grouping_operation', 'gather_operation', 'group_first_layer', 'group_mlp_max',
           'group_mlp_max_fast', 'topk_indices',
           'points_in_boxes', 'boxes_iou_bev', 'boxes_iou3d', 'nms_bev']


def __getattr__(name):
    if name == 'BACKEND':  # live value: set_backend() may change it
        from pdmssd.ops._backend import state
        return state.backend
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
