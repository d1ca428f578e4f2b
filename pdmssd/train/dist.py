"""Distributed helpers: torchrun (``env://``) initialisation with an explicit timeout, rank queries, DDP wrapping.

Launch: ``torchrun --nproc_per_node=4 tools/train.py --launcher pytorch --cfg_file ...``. torchrun sets
``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` and ``MASTER_PORT``; the backend is NCCL when CUDA is
available and gloo otherwise (also forced with ``--dist_backend gloo``). Every collective fails after
``timeout_min`` minutes instead of hanging forever.
"""
import datetime
import os

import torch
import torch.distributed as dist


def is_dist():
    return dist.is_available() and dist.is_initialized()


def get_dist_info():
    """(rank, world_size); (0, 1) without a process group."""
    if is_dist():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main_process():
    return get_dist_info()[0] == 0


def init_dist_pytorch(backend=None, timeout_min=30):
    """Initialise the default process group from torchrun's environment.

    Returns (rank, world_size, local_rank, device). Raises a clear error when not launched by torchrun.
    """
    missing = [k for k in ('RANK', 'WORLD_SIZE', 'MASTER_ADDR', 'MASTER_PORT') if k not in os.environ]
    if missing:
        raise RuntimeError(f'--launcher pytorch needs the torchrun environment; missing {missing}. '
                           f'Start with: torchrun --nproc_per_node=N tools/train.py --launcher pytorch ...')
    local_rank = int(os.environ.get('LOCAL_RANK', 0))
    if backend is None:
        backend = 'nccl' if torch.cuda.is_available() else 'gloo'
    if backend == 'nccl':
        torch.cuda.set_device(local_rank)
        device = torch.device('cuda', local_rank)
    else:
        device = torch.device('cuda', local_rank) if torch.cuda.is_available() else torch.device('cpu')
    # torch.distributed.nn binds the default group of the moment to its functions' default arguments when first
    # imported (DDP imports it): imported while the group exists, it would keep that group, and gloo's threads,
    # alive until the process exits, where they can abort it. Imported first, it binds None.
    import torch.distributed.nn as _distributed_nn  # noqa: F401
    dist.init_process_group(backend=backend, init_method='env://',
                            timeout=datetime.timedelta(minutes=float(timeout_min)))
    return dist.get_rank(), dist.get_world_size(), local_rank, device


def collective_device():
    """Where tensors for a collective must live: CUDA under NCCL, CPU under gloo."""
    return 'cuda' if dist.get_backend() == 'nccl' else 'cpu'


def barrier():
    if is_dist():
        dist.barrier()


def destroy(wait_for_all=False):
    """End the process group (a no-op without one). ``wait_for_all``: first a barrier, so that no rank tears its
    connections down while another still uses them (only when every rank is known to get here: after an error
    on one rank the others would wait for the collective timeout). Drop the DDP wrapper before: it holds the group,
    whose threads would outlive ``destroy_process_group``; garbage is collected first in case a reference cycle
    still holds one."""
    if not is_dist():
        return
    import gc
    gc.collect()
    if wait_for_all:
        dist.barrier()
    dist.destroy_process_group()


def broadcast_object(obj, src=0):
    """``obj`` of rank ``src`` on every rank (pickled through the process group)."""
    if not is_dist():
        return obj
    box = [obj if dist.get_rank() == src else None]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def all_reduce_mean(values):
    """Mean over ranks of a dict name -> float (for logging); identity without a process group."""
    if not is_dist() or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=collective_device())
    dist.all_reduce(t)
    t /= dist.get_world_size()
    return dict(zip(keys, t.tolist()))


def wrap_ddp(model, device, sync_bn=False, find_unused_parameters=False):
    """Optionally convert BatchNorm to SyncBatchNorm, then wrap in DistributedDataParallel.

    ``find_unused_parameters`` costs an extra graph traversal per step; turn it on only for models with
    branches that do not contribute to the loss every step (the error message from DDP says so).
    """
    if sync_bn:
        if device.type != 'cuda':
            raise ValueError('--sync_bn needs CUDA devices (torch SyncBatchNorm has no CPU implementation); '
                             'on CPU each process keeps its own BN statistics (rank 0\'s are saved)')
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    ids = [device.index] if device.type == 'cuda' else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids,
                                                     find_unused_parameters=find_unused_parameters)
