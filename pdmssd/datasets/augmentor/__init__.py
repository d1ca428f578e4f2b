"""Training augmentors (registered in ``pdmssd.registry.AUGMENTORS`` at import)."""
from pdmssd.registry import import_submodules

import_submodules(__name__, __path__)   # every module registers itself: a new file needs no edit here
from .data_augmentor import DATA_AUGMENTOR_KEYS, DataAugmentor  # noqa: E402
from .gt_sampling import DataBaseSampler  # noqa: E402
from .world_transforms import RandomWorldFlip, RandomWorldRotation, RandomWorldScaling  # noqa: E402

__all__ = ['DATA_AUGMENTOR_KEYS', 'DataAugmentor', 'DataBaseSampler', 'RandomWorldFlip', 'RandomWorldRotation',
           'RandomWorldScaling']
