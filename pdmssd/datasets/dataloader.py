"""Data loading: the dataset builder, the one DataLoader of the package (``build_loader``: a reproducible,
resumable data order) with its OpenPCDet-signature front end ``build_dataloader``, and the one per-worker RNG
initialisation (``worker_init_fn``).

The loader does not depend on any hidden RNG state:
* :class:`ResumableSampler` draws the epoch's permutation from ``(seed, epoch)`` only, shards it across ranks
  like ``DistributedSampler`` (for training padding by repetition so every rank gets ``ceil(N / world)`` frames),
  and can start in the middle of an epoch (``set_start``). It yields ``(index, sample_seed)`` pairs with
  ``sample_seed = f(seed, epoch, index)``.
* :class:`SeededDataset` seeds Python, numpy and torch's CPU RNG (and the dataset's own generators, see
  :func:`reseed_dataset`) from ``sample_seed`` just before loading that frame, restoring the caller's RNG state
  afterwards. A frame's augmentation is therefore a pure function of (seed, epoch, frame): the same with 0 or 8
  workers, on 1 or 4 GPUs, and after a resume in the middle of an epoch.
"""
import functools
import math
import random
import signal

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, get_worker_info

from pdmssd.registry import DATASETS
from pdmssd.utils.common_utils import derive_seed, set_random_seed

__all__ = ['build_dataset', 'build_loader', 'build_dataloader', 'worker_init_fn', 'ResumableSampler',
           'SeededDataset', 'reseed_dataset']

_EVAL_EPOCH = -1   # epoch tag of evaluation seeds (fixed across epochs: eval is deterministic)


class ResumableSampler(Sampler):
    """Shuffled (or sequential) shard of ``range(num_samples)`` for ``rank`` of ``world_size``.

    ``pad=True`` repeats frames so that every rank gets ``ceil(N / world)`` (training: equal steps per rank);
    ``pad=False`` gives rank r the frames r, r + W, r + 2W, ... of the order (evaluation: no frame twice).
    Yields ``(index, sample_seed)``. ``set_epoch(e)`` selects the permutation, ``set_start(k)`` skips the
    first ``k`` samples of this rank's shard (resume mid-epoch).
    """

    def __init__(self, num_samples, shuffle=True, seed=0, rank=0, world_size=1, pad=True):
        if num_samples <= 0:
            raise ValueError('the dataset is empty: nothing to sample (check the split / info files)')
        self.num_samples = int(num_samples)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.pad = bool(pad)
        self.per_rank = (math.ceil(self.num_samples / self.world_size) if self.pad
                         else len(range(self.rank, self.num_samples, self.world_size)))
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
        if not self.pad:
            return order[self.rank::self.world_size]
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
                'num_samples': self.num_samples, 'world_size': self.world_size, 'pad': self.pad}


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
    """Wraps a dataset so that ``self[(index, seed)]`` loads frame ``index`` with all RNGs seeded by ``seed``.

    ``self[index]`` and every other attribute (``class_names``, ``evaluation``, ...) are the wrapped dataset's,
    as code written for OpenPCDet's loaders expects of ``loader.dataset``.
    """

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getattr__(self, name):
        if name == 'dataset':          # not set yet (unpickling in a worker): no recursion
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def __getitem__(self, key):
        if not isinstance(key, tuple):
            return self.dataset[key]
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


def worker_init_fn(worker_id, base_seed=None, rank=0, epoch=0):
    """Seed a dataloader worker (``functools.partial`` it to pass ``base_seed`` / ``rank``).

    With ``base_seed``: Python, numpy and torch of the worker are seeded from (base seed, rank, epoch, worker id).
    Without: numpy's global RNG gets torch's per-worker seed (for third-party code that uses it). Either way a
    dataset with ``reseed`` (DatasetTemplate) gets its own stream from (seed, rank, worker id, epoch).
    """
    # Ctrl-C reaches the whole process group: the training process stops gracefully after its step (it needs the
    # workers' batches for that step) and then shuts the workers down itself.
    info = get_worker_info()
    if info is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if base_seed is not None:
        set_random_seed(derive_seed(base_seed, rank, epoch, worker_id) % (2 ** 32))
    else:
        np.random.seed(int(torch.initial_seed()) % (2 ** 32))
    if info is not None and hasattr(info.dataset, 'reseed'):
        info.dataset.reseed(worker_id)


def build_dataset(dataset_cfg, class_names, training=True, root_path=None, logger=None, seed=None):
    """The dataset ``DATASETS.get(dataset_cfg.DATASET)`` of a ``DATA_CONFIG``."""
    if 'DATASET' not in dataset_cfg:
        raise KeyError(f"DATA_CONFIG has no 'DATASET' key; available datasets: {DATASETS.keys()}")
    return DATASETS.get(dataset_cfg['DATASET'])(dataset_cfg, class_names=class_names, training=training,
                                                root_path=root_path, logger=logger, seed=seed)


def build_loader(dataset, batch_size, shuffle, seed=0, rank=0, world_size=1, workers=0, pin_memory=False,
                 epoch=0, pad=True, drop_last=False):
    """The package's one DataLoader: ``SeededDataset(dataset)`` with a :class:`ResumableSampler`; returns
    (loader, sampler). ``pad``: see :class:`ResumableSampler` (the eval loop removes the padding itself when it
    gathers the ranks). ``drop_last`` False (OpenPCDet's default): the last batch of an epoch may be smaller.
    """
    sampler = ResumableSampler(len(dataset), shuffle=shuffle, seed=seed, rank=rank, world_size=world_size, pad=pad)
    sampler.set_epoch(epoch)
    collate = getattr(dataset, 'collate_batch', None)
    # A private generator so that creating loader iterators never consumes the global torch RNG.
    gen = torch.Generator().manual_seed(derive_seed(seed, rank, 7))
    loader = DataLoader(SeededDataset(dataset), batch_size=batch_size, sampler=sampler, num_workers=workers,
                        collate_fn=collate, pin_memory=pin_memory, drop_last=drop_last, generator=gen,
                        worker_init_fn=functools.partial(worker_init_fn, base_seed=seed, rank=rank),
                        # persistent: no worker start-up per epoch; the order still comes from the sampler
                        # (main process) and the augmentation from the per-frame seeds, so nothing goes stale.
                        persistent_workers=workers > 0, timeout=0)
    return loader, sampler


def build_dataloader(dataset_cfg, class_names, batch_size, dist=False, root_path=None, workers=4, training=True,
                     seed=None, total_epochs=0, logger=None, drop_last=False):
    """OpenPCDet's signature over :func:`build_loader`: returns ``(dataset, dataloader, sampler)``.

    The dataset class is ``DATASETS.get(dataset_cfg.DATASET)``. Training shuffles (a new order after
    ``sampler.set_epoch(e)``, which OpenPCDet's training loop calls every epoch); evaluation keeps the infos order.
    With ``dist`` the rank and world size come from ``torch.distributed``; evaluation shards are not padded, so no
    frame is evaluated twice. ``seed`` (None = 0) seeds the order and every frame's augmentation;
    ``total_epochs`` is accepted for OpenPCDet compatibility and unused.
    """
    dataset = build_dataset(dataset_cfg, class_names, training, root_path, logger, seed)
    rank, world = 0, 1
    if dist:
        import torch.distributed as tdist
        rank, world = tdist.get_rank(), tdist.get_world_size()
    loader, sampler = build_loader(dataset, batch_size, shuffle=training, seed=0 if seed is None else int(seed),
                                   rank=rank, world_size=world, workers=workers, pad=training,
                                   drop_last=drop_last and training)
    return dataset, loader, sampler
