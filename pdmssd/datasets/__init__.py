"""Datasets, augmentation, processing and data loading.

Importing this package registers every dataset (DATASETS), augmentor (AUGMENTORS) and processor
(PROCESSORS).
"""
from . import augmentor, processor  # noqa: F401  (registration)
from .collate import collate_batch
from .dataset_template import DatasetTemplate
from .kitti import KittiDataset
from .custom import CustomDataset
from .dataloader import build_dataloader, build_dataset, worker_init_fn

__all__ = ['DatasetTemplate', 'KittiDataset', 'CustomDataset', 'build_dataset', 'build_dataloader', 'worker_init_fn',
           'collate_batch']
