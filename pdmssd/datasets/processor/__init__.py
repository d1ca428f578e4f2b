"""Data processors (registered in ``pdmssd.registry.PROCESSORS`` at import)."""
from pdmssd.registry import import_submodules

import_submodules(__name__, __path__)   # every module registers itself: a new file needs no edit here
from .data_processor import DataProcessor  # noqa: E402
from .point_processors import (EMPTY_FRAME_POLICIES, MaskPointsAndBoxesOutsideRange, SamplePoints,  # noqa: E402
                               ShufflePoints, handle_empty_points, sample_point_indices)

__all__ = ['DataProcessor', 'EMPTY_FRAME_POLICIES', 'MaskPointsAndBoxesOutsideRange', 'SamplePoints',
           'ShufflePoints', 'handle_empty_points', 'sample_point_indices']
