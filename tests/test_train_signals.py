"""Preemption: SIGTERM / SIGINT during tools/train.py finish the step in progress, write a checkpoint of the step
reached (atomically; a repeated signal is ignored meanwhile), exit 143 / 130, and resuming gives bitwise the weights
and optimizer state of an uninterrupted run (the graceful counterpart of the SIGKILL-safe atomic writes)."""
import os
import re
import signal
import subprocess

import pytest
import torch

from test_train_lock import start, train_command, write_toy_cfg

from pdmssd.datasets.dataloader import build_loader
from pdmssd.train.checkpoint import load_checkpoint_file

# 10 frames, batch 2: 5 steps per epoch; 20000 epochs are far more than any test waits for, and epoch checkpoints
# come every 10^6 epochs only, so the signal's checkpoint is the one checkpoint of the run.
COMMON = ('--seed', '3', '--log_interval', '1', '--ckpt_save_interval', '1000000')


def stopped_run(tmp_path, out, sig, *extra, to_group=False):
    cfg = write_toy_cfg(tmp_path, epochs=20000, batch=2)
    proc, reader = start(train_command(tmp_path, cfg, out, *COMMON, *extra), start_new_session=to_group)
    try:
        reader.wait_for(lambda ln: ' it 2:' in ln)                      # training, past its first steps
        for _ in range(2):                                              # the second one arrives while it stops
            os.killpg(proc.pid, sig) if to_group else proc.send_signal(sig)
        code = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join()
    run = os.path.join(str(out), 'toy', 'default')
    ckpts = sorted(os.listdir(os.path.join(run, 'ckpt')))
    text = reader.text()
    assert len(ckpts) == 1 and re.fullmatch(r'checkpoint_iter_\d+\.pth', ckpts[0]), (ckpts, text[-3000:])
    ckpt = load_checkpoint_file(os.path.join(run, 'ckpt', ckpts[0]))  # complete and readable
    last_logged = max(int(m) for m in re.findall(r' it (\d+): loss=', text))
    assert ckpt['it'] == last_logged + 1, text[-3000:]                  # the step in progress was finished
    assert f'stopped by {signal.Signals(sig).name}' in text
    assert not os.path.exists(os.path.join(run, 'train.lock'))          # released on the way out
    return code, ckpt, cfg, text


def _same(a, b, where):
    if torch.is_tensor(a):
        assert torch.is_tensor(b) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f'{where}.{k}')
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f'{where}[{i}]')
    else:
        assert a == b, where


@pytest.mark.slow
@pytest.mark.subprocess
def test_sigterm_checkpoints_the_step_reached_and_resumes_bitwise(tmp_path):
    out = tmp_path / 'out'
    code, ckpt, cfg, _ = stopped_run(tmp_path, out, signal.SIGTERM)
    assert code == 143
    k = ckpt['it']
    n = k + 3                                  # resume runs three more steps; the reference runs all n at once
    env = dict(os.environ, OMP_NUM_THREADS='1')
    procs = [subprocess.Popen(train_command(tmp_path, cfg, o, *COMMON, '--max_iters', str(n)), env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT) for o in (out, tmp_path / 'ref')]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs[0][-3000:] + outputs[1][-3000:]
    assert 'auto-resume from' in outputs[0] and f'checkpoint_iter_{k}.pth' in outputs[0]
    name = f'checkpoint_iter_{n}.pth'
    resumed, reference = (load_checkpoint_file(os.path.join(str(o), 'toy', 'default', 'ckpt', name))
                          for o in (out, tmp_path / 'ref'))
    _same(resumed['model_state'], reference['model_state'], 'model_state')
    _same(resumed['optimizer_state'], reference['optimizer_state'], 'optimizer_state')


@pytest.mark.slow
@pytest.mark.subprocess
def test_ctrl_c_to_the_process_group_with_data_workers_checkpoints_and_exits_130(tmp_path):
    """Ctrl-C in a terminal signals every process of the group, data-loader workers included: they ignore it and
    keep feeding the step in progress, which finishes before the checkpoint."""
    code, ckpt, _, text = stopped_run(tmp_path, tmp_path / 'out', signal.SIGINT, '--workers', '1', to_group=True)
    assert code == 130, text[-3000:]
    assert 'Traceback' not in text and 'exited unexpectedly' not in text


class _SigintHandlerOfTheLoadingProcess(torch.utils.data.Dataset):
    def __len__(self):
        return 2

    def __getitem__(self, i):
        return torch.tensor(signal.getsignal(signal.SIGINT) == signal.SIG_IGN)


def test_data_workers_ignore_ctrl_c_and_the_main_process_does_not():
    """A worker that died of Ctrl-C would leave a multi-batch step (GRAD_ACCUMULATION > 1) without its batches;
    the main process must keep its handler (the trainer's stop handler replaces it while training). Python's own
    handler unless pytest was started with Ctrl-C ignored (a background job): then that is what must stay."""
    before = signal.getsignal(signal.SIGINT)
    loader, _ = build_loader(_SigintHandlerOfTheLoadingProcess(), 1, shuffle=False, workers=1)
    assert [bool(b) for b in loader] == [True, True]
    assert signal.getsignal(signal.SIGINT) is before


IN_PROCESS = '''
import os, signal, sys, threading, importlib.util
sys.path.insert(0, {tests!r})
import test_train_standins  # registers the stand-in dataset / detector names
from pdmssd.train import train_loop
spec = importlib.util.spec_from_file_location('train_tool', {train!r})
tool = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tool)
enter = train_loop.StopSignals.__enter__
def armed(self):   # the signal arrives once training has installed its handlers, as a scheduler's would
    out = enter(self)
    threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGTERM)).start()
    return out
train_loop.StopSignals.__enter__ = armed
before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
res = tool.main(sys.argv[1:])
print('signal', res['signal'], 'handlers restored', (signal.getsignal(signal.SIGTERM),
                                                     signal.getsignal(signal.SIGINT)) == before, flush=True)
tool.stop_if_signalled(res)
print('not reached')
'''


@pytest.mark.slow
@pytest.mark.subprocess
def test_in_process_caller_gets_its_handlers_back_and_stops_too(tmp_path):
    """quickstart and the benchmarks call train.main in their own process: after a signalled stop their Ctrl-C
    works again, and ``stop_if_signalled`` ends them with the command line's exit status."""
    from test_train_lock import REPO, TESTS
    script = tmp_path / 'caller.py'
    script.write_text(IN_PROCESS.format(tests=TESTS, train=os.path.join(REPO, 'tools', 'train.py')))
    cfg = write_toy_cfg(tmp_path, epochs=20000, batch=2)
    cmd = train_command(tmp_path, cfg, tmp_path / 'out', *COMMON)
    proc = subprocess.run([cmd[0], str(script)] + cmd[2:], capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, OMP_NUM_THREADS='1'))
    assert proc.returncode == 143, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert 'signal SIGTERM handlers restored True' in proc.stdout and 'not reached' not in proc.stdout
