"""Training augmentors (registered in ``pdmssd.registry.AUGMENTORS`` at import)."""
from . import world_transforms, gt_sampling  # noqa: F401  (registration)
from .data_augmentor import DATA_AUGMENTOR_KEYS, DataAugmentor
from .gt_sampling import DataBaseSampler
from .world_transforms import RandomWorldFlip, RandomWorldRotation, RandomWorldScaling

__all__ = ['DATA_AUGMENTOR_KEYS', 'DataAugmentor', 'DataBaseSampler', 'RandomWorldFlip', 'RandomWorldRotation',
           'RandomWorldScaling']
