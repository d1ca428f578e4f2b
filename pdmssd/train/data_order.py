"""Reproducible, resumable data order: which frame comes when, and with which augmentation seed.

The training loader does not depend on any hidden RNG state:
* :class:`ResumableSampler` draws the epoch's permutation from ``(seed, epoch)`` only, shards it across ranks
  like ``DistributedSampler`` (padding by repetition so every rank gets ``ceil(N / world)`` frames), and can
  start in the middle of an epoch (``set_start``). It yields ``(index, sample_seed)`` pairs with
  ``sample_seed = f(seed, epoch, index)``.
* :class:`SeededDataset` seeds Python, numpy and torch's CPU RNG (and the dataset's own generators, see
  :func:`reseed_dataset`) from ``sample_seed`` just before loading that frame, restoring the caller's RNG state
  afterwards. A frame's augmentation is therefore a pure function of (seed, epoch, frame): the same with 0 or 8
  workers, on 1 or 4 GPUs, and after a resume in the middle of an epoch.
"""
import functools
import math
import random

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from pdmssd.datasets.dataloader import worker_init_fn
from pdmssd.utils.common_utils import derive_seed

_EVAL_EPOCH = -1   # epoch tag of evaluation seeds (fixed across epochs: eval is deterministic)


class ResumableSampler(Sampler):
    """Shuffled (or sequential) shard of ``range(num_samples)`` for ``rank`` of ``world_size``.

    Yields ``(index, sample_seed)``. ``set_epoch(e)`` selects the permutation, ``set_start(k)`` skips the
    first ``k`` samples of this rank's shard (resume mid-epoch).
    """

    def __init__(self, num_samples, shuffle=True, seed=0, rank=0, world_size=1):
        if num_samples <= 0:
            raise ValueError('the dataset is empty: nothing to sample (check the split / info files)')
        self.num_samples = int(num_samples)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.per_rank = math.ceil(self.num_samples / self.world_size)
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch):
        self.epoch = int(epoch)
        self.start = 0

    def set_start(self, start):
        if not 0 <= start <= self.per_rank:
            raise ValueError(f'sampler start {start} outside [0, {self.per_rank}]')
        self.start = int(start)

    def shard(self, epoch):
        """This rank's full index list for ``epoch``."""
        if self.shuffle:
            g = torch.Generator().manual_seed(derive_seed(self.seed, epoch))
            order = torch.randperm(self.num_samples, generator=g).tolist()
        else:
            order = list(range(self.num_samples))
        total = self.per_rank * self.world_size
        order = (order * math.ceil(total / len(order)))[:total]
        return order[self.rank:total:self.world_size]

    def __iter__(self):
        tag = self.epoch if self.shuffle else _EVAL_EPOCH
        for idx in self.shard(self.epoch)[self.start:]:
            yield idx, derive_seed(self.seed, tag, idx)

    def __len__(self):
        return self.per_rank - self.start

    def state_dict(self):
        return {'seed': self.seed, 'epoch': self.epoch, 'start': self.start, 'shuffle': self.shuffle,
                'num_samples': self.num_samples, 'world_size': self.world_size}


def reseed_dataset(dataset, seed):
    """Give the dataset's own RNGs a per-frame seed.

    A dataset (or its augmentor) may define ``set_sample_seed(seed)``; otherwise every attribute of the dataset
    and of its ``data_augmentor`` / ``data_processor`` (and their augmentor lists) that holds a
    ``np.random.Generator`` is replaced by a fresh one seeded from ``seed``.
    """
    if hasattr(dataset, 'set_sample_seed'):
        dataset.set_sample_seed(seed)
        return
    objs = [dataset]
    for name in ('data_augmentor', 'data_processor', 'point_feature_encoder'):
        sub = getattr(dataset, name, None)
        if sub is not None:
            objs.append(sub)
            for lst_name in ('data_augmentor_queue', 'data_processor_queue', 'augmentors', 'processors'):
                objs.extend(o for o in (getattr(sub, lst_name, None) or []) if hasattr(o, '__dict__'))
    k = 0
    for obj in objs:
        for attr, val in list(vars(obj).items()):
            if isinstance(val, np.random.Generator):
                setattr(obj, attr, np.random.default_rng(derive_seed(seed, k)))
                k += 1


class SeededDataset(Dataset):
    """Wraps a dataset so that ``self[(index, seed)]`` loads frame ``index`` with all RNGs seeded by ``seed``."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, key):
        idx, seed = key
        py, npy, th = random.getstate(), np.random.get_state(), torch.get_rng_state()
        try:
            random.seed(seed)
            np.random.seed(seed % (2 ** 32))
            torch.default_generator.manual_seed(seed)   # CPU only: leave CUDA RNG streams alone
            reseed_dataset(self.dataset, seed)
            return self.dataset[idx]
        finally:
            random.setstate(py)
            np.random.set_state(npy)
            torch.set_rng_state(th)


def build_loader(dataset, batch_size, shuffle, seed=0, rank=0, world_size=1, workers=0, pin_memory=False,
                 epoch=0):
    """DataLoader over ``SeededDataset(dataset)`` with a :class:`ResumableSampler`; returns (loader, sampler).

    drop_last is False (OpenPCDet): the last batch of an epoch may be smaller.
    """
    sampler = ResumableSampler(len(dataset), shuffle=shuffle, seed=seed, rank=rank, world_size=world_size)
    sampler.set_epoch(epoch)
    collate = getattr(dataset, 'collate_batch', None)
    # A private generator so that creating loader iterators never consumes the global torch RNG.
    gen = torch.Generator().manual_seed(derive_seed(seed, rank, 7))
    loader = DataLoader(SeededDataset(dataset), batch_size=batch_size, sampler=sampler, num_workers=workers,
                        collate_fn=collate, pin_memory=pin_memory, drop_last=False, generator=gen,
                        worker_init_fn=functools.partial(worker_init_fn, base_seed=seed, rank=rank),
                        # persistent: no worker start-up per epoch; the order still comes from the sampler
                        # (main process) and the augmentation from the per-frame seeds, so nothing goes stale.
                        persistent_workers=workers > 0, timeout=0)
    return loader, sampler
