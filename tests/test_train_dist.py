"""DistributedDataParallel smoke test: 2 CPU processes on gloo, a few steps, identical weights on both ranks.

Frame 3 is NaN: whichever rank draws it, both ranks must skip that step together (else the weights diverge or
the gradient all-reduce hangs, which the join timeout turns into a failure).
"""
import logging
import os
import socket
import time

import torch
import torch.multiprocessing as mp

LOG = logging.getLogger('test_train_dist')


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _worker(rank, world, port, out_dir):
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR='127.0.0.1', MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    from test_train_standins import TOY_CLASSES, ToyDetector, ToyTrainDataset, toy_cfg, toy_to_device
    from pdmssd.train import dist as dist_utils
    from pdmssd.train.data_order import build_loader
    from pdmssd.train.nan_guard import NanGuard
    from pdmssd.train.optimization import build_optimizer, build_scheduler
    from pdmssd.train.train_loop import Trainer, TrainState

    r, w, _, device = dist_utils.init_dist_pytorch(backend='gloo', timeout_min=1)
    assert (r, w) == (rank, world)
    cfg = toy_cfg(NAN_FRAMES=[3])
    cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU = 2
    torch.manual_seed(100 + rank)   # different init per rank: DDP must broadcast rank 0's weights
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    loader, sampler = build_loader(ds, 2, shuffle=True, seed=4, rank=rank, world_size=world)
    model = ToyDetector(cfg.MODEL, 2)
    try:
        dist_utils.wrap_ddp(model, device, sync_bn=True)
        raise AssertionError('SyncBN on CPU must be refused')
    except ValueError as err:
        assert 'needs CUDA' in str(err)
    model = dist_utils.wrap_ddp(model, device)
    opt = build_optimizer(model, cfg.OPTIMIZATION, world)
    tr = Trainer(model, opt, None, loader, sampler, cfg.OPTIMIZATION, toy_to_device,
                 NanGuard('skip', 5, LOG), cfg, out_dir, LOG, progress=False)
    tr.scheduler = build_scheduler(opt, cfg.OPTIMIZATION, tr.steps_per_epoch, world)
    state, reason = tr.train(TrainState(), 2, max_iters=5)
    shard = [i for e in range(2) for i in sampler.shard(e)]
    torch.save({'state': dict(model.module.named_parameters()), 'history': tr.history, 'shard': shard,
                'steps_per_epoch': tr.steps_per_epoch, 'it': state.it},
               os.path.join(out_dir, f'rank{rank}.pt'))
    dist_utils.destroy()


def test_ddp_two_cpu_processes_gloo(tmp_path):
    world = 2
    ctx = mp.spawn(_worker, args=(world, _free_port(), str(tmp_path)), nprocs=world, join=False)
    deadline = time.time() + 90
    while not ctx.join(timeout=5):
        if time.time() > deadline:
            for p in ctx.processes:
                p.kill()
            raise AssertionError('DDP workers did not finish in 90 s (hang)')
    r0 = torch.load(tmp_path / 'rank0.pt', weights_only=False)
    r1 = torch.load(tmp_path / 'rank1.pt', weights_only=False)
    assert r0['steps_per_epoch'] == 3 and r0['it'] == 5      # 10 frames / 2 ranks / batch 2 -> 3 steps
    for k, v in r0['state'].items():
        assert torch.equal(v, r1['state'][k]), k            # identical weights on both ranks
    # the shards of an epoch are disjoint and cover the set
    assert sorted(r0['shard'][:5] + r1['shard'][:5]) == list(range(10))
    # the NaN frame made both ranks skip the same step(s)
    assert [h[3] for h in r0['history']] == [h[3] for h in r1['history']] and not all(h[3] for h in r0['history'])
    # rank 0 alone wrote the checkpoint, holding every rank's RNG state
    names = sorted(os.listdir(tmp_path))
    assert 'checkpoint_iter_5.pth' in names and 'checkpoint_epoch_1.pth' in names
    ck = torch.load(tmp_path / 'checkpoint_iter_5.pth', weights_only=True)
    assert ck['world_size'] == 2 and len(ck['rng_state']['per_rank']) == 2
