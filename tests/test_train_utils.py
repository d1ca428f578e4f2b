"""Seeding / RNG capture / logger (pdmssd.utils.common_utils) and the per-frame seeded data order."""
import logging
import os
import platform
import random
import subprocess
import sys

import numpy as np
import pytest
import torch

from test_train_standins import TOY_CLASSES, ToyTrainDataset, toy_cfg

from pdmssd.datasets.dataloader import ResumableSampler, SeededDataset, build_loader, reseed_dataset
from pdmssd.utils import common_utils as U


def test_rng_state_round_trip_covers_python_numpy_torch():
    U.set_random_seed(3)
    state = U.get_rng_state()
    a = (random.random(), np.random.rand(), torch.rand(1).item(), np.random.randn())
    U.set_random_seed(99)
    U.set_rng_state(state)
    assert (random.random(), np.random.rand(), torch.rand(1).item(), np.random.randn()) == a


def test_derive_seed_distinct_and_stable():
    seeds = {U.derive_seed(0, e, i) for e in range(5) for i in range(50)}
    assert len(seeds) == 250 and U.derive_seed(1, 2) == U.derive_seed(1, 2) and U.derive_seed(1, 2) < 2 ** 63


def test_logger_writes_file_once_and_is_quiet_off_rank0(tmp_path):
    log = U.create_logger(str(tmp_path / 'a.txt'), name='t_utils')
    log = U.create_logger(str(tmp_path / 'a.txt'), name='t_utils')   # again: no duplicated handlers
    log.info('hello')
    for h in log.handlers:
        h.flush()
    assert (tmp_path / 'a.txt').read_text().count('hello') == 1
    other = U.create_logger(str(tmp_path / 'b.txt'), rank=1, name='t_utils_r1')
    other.info('rank1')
    assert not (tmp_path / 'b.txt').exists() and other.level == logging.ERROR


def test_seeded_frames_are_pure_functions_and_leave_caller_rng_alone():
    cfg = toy_cfg()
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    wrapped = SeededDataset(ds)
    U.set_random_seed(5)
    before = U.get_rng_state()
    x1 = wrapped[(4, 1234)]['points']
    wrapped[(2, 77)]
    x2 = wrapped[(4, 1234)]['points']
    after = U.get_rng_state()
    assert np.array_equal(x1, x2)                                   # same (frame, seed) -> same augmentation
    assert not np.array_equal(x1, wrapped[(4, 1235)]['points'])      # another seed -> another augmentation
    assert torch.equal(before['torch'], after['torch'])                         # caller's streams untouched
    assert torch.equal(before['python']['internal'], after['python']['internal'])
    assert torch.equal(before['numpy']['keys'], after['numpy']['keys'])
    assert before['numpy']['pos'] == after['numpy']['pos']


def test_reseed_replaces_dataset_generators_or_calls_hook():
    cfg = toy_cfg()
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    reseed_dataset(ds, 11)
    a = ds.rng.random()
    reseed_dataset(ds, 11)
    assert ds.rng.random() == a

    class Hooked:
        def set_sample_seed(self, seed):
            self.seen = seed
    h = Hooked()
    reseed_dataset(h, 42)
    assert h.seen == 42


def test_sampler_resume_position_and_epoch_permutations():
    s = ResumableSampler(10, shuffle=True, seed=1)
    s.set_epoch(2)
    full = list(s)
    s.set_start(4)
    assert list(s) == full[4:] and len(s) == 6
    s.set_epoch(3)
    assert [i for i, _ in s] != [i for i, _ in full] and len(s) == 10
    seq = ResumableSampler(5, shuffle=False, seed=1)
    assert [i for i, _ in seq] == [0, 1, 2, 3, 4]
    seq.set_epoch(7)
    assert list(seq) == list(ResumableSampler(5, shuffle=False, seed=1))   # eval seeds do not change per epoch


def test_loader_does_not_consume_global_torch_rng():
    cfg = toy_cfg()
    ds = ToyTrainDataset(cfg.DATA_CONFIG, TOY_CLASSES, training=True)
    loader, _ = build_loader(ds, 3, shuffle=True, seed=0)
    torch.manual_seed(8)
    ref = torch.get_rng_state()
    for _ in loader:
        pass
    assert torch.equal(torch.get_rng_state(), ref)


_FAULTS = '''
import resource, sys
import numpy as np
if sys.argv[1] == 'keep':
    from pdmssd.utils import common_utils as U
    assert U.keep_freed_memory() and not U.keep_freed_memory()   # once: the second call changes nothing
a = np.ones(1 << 23)   # 64 MiB, above glibc's largest adaptive mmap threshold
del a
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
b = np.ones(1 << 23)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
'''


@pytest.mark.subprocess
@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='keep_freed_memory sets glibc malloc parameters')
def test_keep_freed_memory_reuses_freed_pages():
    """The default allocator hands a large freed block back and faults its pages in again on the next allocation;
    with keep_freed_memory the heap keeps it (no new page faults). The opt-outs leave malloc alone."""
    env = {k: v for k, v in os.environ.items() if k not in U.MALLOC_ENV and k != 'PDMSSD_KEEP_FREED_MEMORY'}

    def faults(mode):
        out = subprocess.run([sys.executable, '-c', _FAULTS, mode], env=env, capture_output=True, text=True,
                             check=True)
        return int(out.stdout.strip())
    default, kept = faults('default'), faults('keep')
    assert default >= 16 and kept <= default // 8, (default, kept)
    code = 'from pdmssd.utils import common_utils as U; print(U.keep_freed_memory())'
    for extra in ({'PDMSSD_KEEP_FREED_MEMORY': '0'}, {'MALLOC_MMAP_THRESHOLD_': '65536'}):
        out = subprocess.run([sys.executable, '-c', code], env={**env, **extra}, capture_output=True, text=True,
                             check=True)
        assert out.stdout.strip() == 'False', extra
