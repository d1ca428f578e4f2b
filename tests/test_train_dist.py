"""DistributedDataParallel: tools/train.py under torchrun with 2 CPU processes on gloo (identical weights on both
ranks, NaN-skip agreement, rank-0 checkpoints, resume), plus sharding and SyncBN checks in-process."""
import os
import subprocess
import sys

import pytest
import torch
import yaml

from test_train_standins import toy_cfg_dict


def test_sampler_shards_are_disjoint_and_padded():
    from pdmssd.datasets.dataloader import ResumableSampler
    shards = [ResumableSampler(10, shuffle=True, seed=4, rank=r, world_size=3).shard(1) for r in range(3)]
    assert [len(s) for s in shards] == [4, 4, 4]                       # ceil(10 / 3), padded by repetition
    flat = [i for s in shards for i in s]
    assert sorted(set(flat)) == list(range(10)) and len(flat) == 12
    assert ResumableSampler(10, shuffle=True, seed=4).shard(1) != ResumableSampler(10, shuffle=True, seed=4).shard(2)


def test_sync_bn_on_cpu_is_refused():
    from pdmssd.train.dist import wrap_ddp
    with pytest.raises(ValueError, match='--sync_bn needs CUDA'):
        wrap_ddp(torch.nn.BatchNorm1d(3), torch.device('cpu'), sync_bn=True)


# After main(): the threads of the process (their kernel names; gloo's are pt_gloo_runloop / gloo_tcp_loop) and
# Python's. A thread still running at exit can abort the process ("terminate called without an active exception").
_WRAPPER = '''
import os, sys, importlib.util, threading, torch
sys.path.insert(0, {tests!r})
import test_train_standins  # registers the stand-in dataset / detector names
spec = importlib.util.spec_from_file_location('train_tool', {train!r})
tool = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tool)
res = tool.main(sys.argv[2:])
threads = [open(f'/proc/self/task/{{t}}/comm').read().strip() for t in sorted(os.listdir('/proc/self/task'))]
torch.save({{'params': dict(res['model'].named_parameters()), 'history': res['history'], 'it': res['state'].it,
            'threads': threads, 'py_threads': [t.name for t in threading.enumerate()],
            'initialized': torch.distributed.is_initialized()}},
           os.path.join({out!r}, 'rank%s_%s.pt' % (os.environ['RANK'], sys.argv[1])))
'''
HOG = 'while True: pass'   # a busy core beside the two ranks: the load under which the exit path once aborted


@pytest.mark.slow
@pytest.mark.subprocess
@pytest.mark.skipif(not os.path.isdir('/proc/self/task'), reason='lists the threads of the process from /proc')
def test_torchrun_train_tool_two_processes_and_resume(tmp_path):
    """tools/train.py --launcher pytorch under torchrun (2 CPU processes, gloo), then a resumed second launch, both
    beside a busy process; main() leaves no thread behind on either rank (the process group is torn down: a
    barrier, the DDP wrapper dropped, destroy_process_group), so the ranks exit cleanly."""
    tests = os.path.dirname(os.path.abspath(__file__))
    repo = os.path.dirname(tests)
    wrapper = tmp_path / 'run_train.py'
    wrapper.write_text(_WRAPPER.format(tests=tests, train=os.path.join(repo, 'tools', 'train.py'),
                                       out=str(tmp_path)))
    d = toy_cfg_dict(NAN_FRAMES=[3])
    d['OPTIMIZATION'].update(BATCH_SIZE_PER_GPU=2, NUM_EPOCHS=2)
    cfg = tmp_path / 'toy_ddp.yaml'
    cfg.write_text(yaml.safe_dump(d))
    env = dict(os.environ, OMP_NUM_THREADS='1')

    def launch(tag, *extra):
        # --standalone: torchrun binds a free port itself (no pick-then-bind race between parallel test runs).
        # Rank 1 waits in the first collective while rank 0 alone writes the config, TensorBoard files and the
        # first checkpoint; on two loaded cores that can take minutes, hence the 10-minute collective timeout.
        cmd = [sys.executable, '-m', 'torch.distributed.run', '--standalone', '--nproc_per_node', '2',
               str(wrapper), tag, '--cfg_file', str(cfg), '--launcher', 'pytorch',
               '--output_dir', str(tmp_path / 'out'), '--workers', '0', '--no_progress', '--seed', '1',
               '--skip_eval', '--dist_timeout', '10', '--batch_size', '4', *extra]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        ranks = [torch.load(tmp_path / f'rank{r}_{tag}.pt', weights_only=False) for r in (0, 1)]
        for r, res in enumerate(ranks):
            assert len(res['threads']) == 1 and res['py_threads'] == ['MainThread'], (tag, r, res['threads'])
            assert not res['initialized']
        return ranks

    hog = subprocess.Popen([sys.executable, '-c', HOG])
    try:
        first = launch('a', '--max_iters', '2')        # 10 frames / 2 ranks / 2 per gpu -> 3 steps per epoch
        second = launch('b')                           # auto-resume: rank 0 reads checkpoint_iter_2, broadcasts
    finally:
        hog.kill()
        hog.wait()
    assert first[0]['it'] == first[1]['it'] == 2
    r0, r1 = second
    assert [h[0] for h in r0['history']] == [2, 3, 4, 5] and r0['it'] == 6
    for k, v in r0['params'].items():
        assert torch.equal(v, r1['params'][k]), k
    # frame 3 is NaN: whichever rank draws it, both skip that step together (no divergence, no hang)
    assert [h[3] for h in r0['history']] == [h[3] for h in r1['history']] and not all(h[3] for h in r0['history'])
    run = tmp_path / 'out' / 'toy_ddp' / 'default'
    logs = sorted(run.glob('log_train_*.txt'))
    assert len(logs) >= 1 and 'world size 2' in logs[-1].read_text()
    assert 'total batch 4 (2/gpu x 2 x accumulation 1)' in logs[-1].read_text()
    assert sorted(p.name for p in (run / 'ckpt').iterdir()) == ['checkpoint_epoch_1.pth', 'checkpoint_epoch_2.pth',
                                                                 'checkpoint_iter_2.pth']
    ck = torch.load(run / 'ckpt' / 'checkpoint_iter_2.pth', weights_only=True)
    assert ck['world_size'] == 2 and len(ck['rng_state']['per_rank']) == 2    # every rank's RNG is resumed
