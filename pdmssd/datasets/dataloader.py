"""Dataset construction (``build_dataset``), the OpenPCDet-signature ``build_dataloader``, and the one per-worker RNG
initialisation of the package (``worker_init_fn``, also used by ``pdmssd.train.data_order.build_loader``, the
loader of training and evaluation)."""
import math

import numpy as np
import torch
from torch.utils.data import DataLoader, DistributedSampler, Sampler, get_worker_info

from pdmssd.registry import DATASETS
from pdmssd.utils.common_utils import derive_seed, set_random_seed

__all__ = ['build_dataset', 'build_dataloader', 'worker_init_fn', 'OrderedDistributedSampler']


def worker_init_fn(worker_id, base_seed=None, rank=0, epoch=0):
    """Seed a dataloader worker (``functools.partial`` it to pass ``base_seed`` / ``rank``).

    With ``base_seed``: Python, numpy and torch of the worker are seeded from (base seed, rank, epoch, worker id).
    Without: numpy's global RNG gets torch's per-worker seed (for third-party code that uses it). Either way a
    dataset with ``reseed`` (DatasetTemplate) gets its own stream from (seed, rank, worker id, epoch).
    """
    if base_seed is not None:
        set_random_seed(derive_seed(base_seed, rank, epoch, worker_id) % (2 ** 32))
    else:
        np.random.seed(int(torch.initial_seed()) % (2 ** 32))
    info = get_worker_info()
    if info is not None and hasattr(info.dataset, 'reseed'):
        info.dataset.reseed(worker_id)


def build_dataset(dataset_cfg, class_names, training=True, root_path=None, logger=None, seed=None):
    """The dataset ``DATASETS.get(dataset_cfg.DATASET)`` of a ``DATA_CONFIG``."""
    if 'DATASET' not in dataset_cfg:
        raise KeyError(f"DATA_CONFIG has no 'DATASET' key; available datasets: {DATASETS.keys()}")
    return DATASETS.get(dataset_cfg['DATASET'])(dataset_cfg, class_names=class_names, training=training,
                                                root_path=root_path, logger=logger, seed=seed)


class OrderedDistributedSampler(Sampler):
    """Evaluation sharding without padding: rank r gets indices r, r+W, r+2W, ... (no duplicates,
    unlike torch's DistributedSampler, which would count padded frames twice in the metric)."""

    def __init__(self, dataset, num_replicas=None, rank=None):
        import torch.distributed as dist
        self.num_replicas = num_replicas if num_replicas is not None else dist.get_world_size()
        self.rank = rank if rank is not None else dist.get_rank()
        self.total = len(dataset)

    def __iter__(self):
        return iter(range(self.rank, self.total, self.num_replicas))

    def __len__(self):
        return max(0, math.ceil((self.total - self.rank) / self.num_replicas))

    def set_epoch(self, epoch):
        pass


def build_dataloader(dataset_cfg, class_names, batch_size, dist=False, root_path=None, workers=4, training=True,
                     seed=None, total_epochs=0, logger=None, drop_last=False):
    """Build ``(dataset, dataloader, sampler)`` (OpenPCDet signature).

    The dataset class is ``DATASETS.get(dataset_cfg.DATASET)``. Training shuffles (DistributedSampler
    when ``dist``); evaluation keeps the infos order (OrderedDistributedSampler when ``dist``).
    ``seed`` seeds both the shuffling and the augmentation streams; call ``dataset.set_epoch(e)`` and
    ``sampler.set_epoch(e)`` before each epoch. ``total_epochs`` is accepted for OpenPCDet
    compatibility and unused.
    """
    dataset = build_dataset(dataset_cfg, class_names, training, root_path, logger, seed)
    if dist:
        sampler = (DistributedSampler(dataset, shuffle=True, seed=0 if seed is None else int(seed))
                   if training else OrderedDistributedSampler(dataset))
    else:
        sampler = None
    generator = None
    if seed is not None:
        generator = torch.Generator()
        generator.manual_seed(int(seed))
    loader = DataLoader(dataset, batch_size=batch_size, pin_memory=False, num_workers=workers,
                        shuffle=(sampler is None) and training, collate_fn=dataset.collate_batch,
                        drop_last=drop_last and training, sampler=sampler, timeout=0,
                        worker_init_fn=worker_init_fn, generator=generator)
    return dataset, loader, sampler
