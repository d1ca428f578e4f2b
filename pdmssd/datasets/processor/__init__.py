"""Data processors (registered in ``pdmssd.registry.PROCESSORS`` at import)."""
from . import point_processors  # noqa: F401  (registration)
from .data_processor import DataProcessor
from .point_processors import (EMPTY_FRAME_POLICIES, MaskPointsAndBoxesOutsideRange, SamplePoints, ShufflePoints,
                               handle_empty_points, sample_point_indices)

__all__ = ['DataProcessor', 'EMPTY_FRAME_POLICIES', 'MaskPointsAndBoxesOutsideRange', 'SamplePoints',
           'ShufflePoints', 'handle_empty_points', 'sample_point_indices']
