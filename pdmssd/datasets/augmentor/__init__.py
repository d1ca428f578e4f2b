"""Training augmentors (registered in ``pdmssd.registry.AUGMENTORS`` at import)."""
from pdmssd.registry import import_submodules

import_submodules(__name__, __path__)   # every module registers itself: a new file needs no edit here
from .data_augmentor import DATA_AUGMENTOR_KEYS, DataAugmentor  # noqa: E402
from .gt_sampling import DataBaseSampler  # noqa: E402
from .feature_transforms import RandomIntensityDrop  # noqa: E402
from .object_transforms import ObjectSizeNormalization, RandomObjectScaling  # noqa: E402
from .world_transforms import (RandomWorldFlip, RandomWorldRotation, RandomWorldScaling,  # noqa: E402
                               RandomWorldTranslation)

__all__ = ['DATA_AUGMENTOR_KEYS', 'DataAugmentor', 'DataBaseSampler', 'ObjectSizeNormalization',
           'RandomIntensityDrop', 'RandomObjectScaling', 'RandomWorldFlip', 'RandomWorldRotation',
           'RandomWorldScaling', 'RandomWorldTranslation']
