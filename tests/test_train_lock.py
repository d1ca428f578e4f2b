"""One training per run folder: tools/train.py locks ``<run>/train.lock`` (a second run is refused, naming the
holder's pid and host; a stale lock of a dead process is taken over with a warning; the lock goes with the run, also
on errors), removes temp files of killed writes only while holding it, and every run gets its own log file."""
import datetime
import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest
import yaml

from conftest import load_tool
from test_train_standins import toy_cfg_dict  # noqa: F401  (also registers the stand-ins)

from pdmssd.train import checkpoint as C
from pdmssd.train import runs

train_tool = load_tool('train')
TESTS = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(TESTS)

# tools/train.py as a command, with the stand-in dataset / detector registered first
WRAPPER = f'''
import sys, importlib.util
sys.path.insert(0, {TESTS!r})
import test_train_standins  # registers the stand-in dataset / detector names
spec = importlib.util.spec_from_file_location('train_tool', {os.path.join(REPO, 'tools', 'train.py')!r})
tool = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tool)
tool.cli.run_main(tool.cli_main)
'''


def write_toy_cfg(tmp_path, name='toy', epochs=3, batch=3):
    d = toy_cfg_dict()
    d['OPTIMIZATION'].update(BATCH_SIZE_PER_GPU=batch, NUM_EPOCHS=epochs)
    path = tmp_path / f'{name}.yaml'
    path.write_text(yaml.safe_dump(d))
    return str(path)


def train_command(tmp_path, cfg, out, *extra):
    wrapper = tmp_path / 'train_cmd.py'
    wrapper.write_text(WRAPPER)
    return [sys.executable, str(wrapper), '--cfg_file', cfg, '--output_dir', str(out), '--workers', '0',
            '--no_progress', '--skip_eval', *extra]


class LineReader:
    """Reads a child's merged stdout/stderr in a thread (so the pipe never fills) and waits for a line."""

    def __init__(self, proc):
        self.proc, self.lines = proc, []
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    def join(self):
        """After the child ended: wait until its last lines are read."""
        self.thread.join(timeout=60)

    def wait_for(self, predicate, timeout=300):
        end = time.time() + timeout
        while time.time() < end:
            if any(predicate(ln) for ln in list(self.lines)):
                return
            assert self.proc.poll() is None, 'training ended early:\n' + ''.join(self.lines[-40:])
            time.sleep(0.05)
        raise AssertionError('timed out; output so far:\n' + ''.join(self.lines[-40:]))

    def text(self):
        return ''.join(self.lines)


def start(cmd, **popen_kw):
    env = dict(os.environ, OMP_NUM_THREADS='1', PYTHONUNBUFFERED='1')
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, **popen_kw)
    return proc, LineReader(proc)


def _train(cfg, out, *extra):
    return train_tool.main(['--cfg_file', cfg, '--output_dir', str(out), '--workers', '0', '--no_progress',
                            '--seed', '7', '--skip_eval', *extra])


def dead_pid():
    """A pid no process has: above the kernel's largest pid."""
    with open('/proc/sys/kernel/pid_max') as f:
        return int(f.read()) + 1


# ------------------------------------------------------------------------------------------------ the lock itself
def test_a_held_lock_refuses_a_second_holder_naming_pid_and_host(tmp_path):
    run = str(tmp_path / 'run')
    with runs.RunLock(run) as held:
        assert held.held and held.took_over is None
        info = json.loads(open(os.path.join(run, 'train.lock')).read())
        assert info['pid'] == os.getpid() and info['host'] == socket.gethostname()
        with pytest.raises(runs.RunLockError) as err:
            runs.RunLock(run).acquire()
        msg = str(err.value)
        assert f'pid {os.getpid()}' in msg and socket.gethostname() in msg and run in msg
    assert not os.path.exists(os.path.join(run, 'train.lock'))          # released: the file goes
    runs.RunLock(run).acquire().release()                              # and the folder is free again


def test_stale_lock_of_a_dead_process_is_taken_over_with_a_warning(tmp_path):
    cfg = write_toy_cfg(tmp_path)
    out = tmp_path / 'output'
    run = os.path.join(str(out), 'toy', 'default')
    os.makedirs(run)
    pid = dead_pid()
    with open(os.path.join(run, 'train.lock'), 'w') as f:              # left by a training killed with SIGKILL
        json.dump({'pid': pid, 'host': socket.gethostname(), 'started': '2026-01-01T00:00:00'}, f)
    r = _train(cfg, out, '--max_iters', '2')
    assert r['state'].it == 2
    log = open(runs_logs(run)[-1]).read()
    assert f'took over the stale lock of pid {pid}' in log and 'WARNING' in log
    assert not os.path.exists(os.path.join(run, 'train.lock'))


def test_lock_is_released_when_the_run_fails(tmp_path, monkeypatch):
    cfg = write_toy_cfg(tmp_path)
    out = tmp_path / 'output'
    r = _train(cfg, out, '--max_iters', '1')
    lock_file = os.path.join(r['run_dir'], 'train.lock')
    held = []
    refuse = train_tool.refuse_overwrite
    monkeypatch.setattr(train_tool, 'refuse_overwrite',
                        lambda *a: held.append(os.path.exists(lock_file)) or refuse(*a))
    with pytest.raises(C.ResumeError):
        _train(cfg, out, '--no_auto_resume', '--max_iters', '1')
    assert held == [True]                                               # refused while holding the lock ...
    assert not os.path.exists(lock_file)                                # ... which went with the error
    assert _train(cfg, out, '--max_iters', '2')['state'].it == 2      # the folder is usable again


def test_temp_files_are_removed_only_under_the_lock(tmp_path):
    run = str(tmp_path / 'run')
    ckpt_dir = os.path.join(run, 'ckpt')
    os.makedirs(ckpt_dir)
    tmp = os.path.join(ckpt_dir, '.checkpoint_epoch_2.pth.x1y2.tmp')   # maybe another run's write in progress
    open(tmp, 'wb').close()
    with pytest.raises(RuntimeError, match='lock'):
        C.remove_stale_temp_files(ckpt_dir, runs.RunLock(run))         # not acquired
    assert os.path.exists(tmp)
    with runs.RunLock(run) as lock:
        assert C.remove_stale_temp_files(ckpt_dir, lock) == [tmp]
    assert not os.path.exists(tmp)


# ------------------------------------------------------------------------------------------------ log names
def runs_logs(run):
    return sorted(os.path.join(run, p) for p in os.listdir(run) if p.startswith('log_train_'))


class _FrozenClock(datetime.datetime):
    @classmethod
    def now(cls, tz=None):
        return cls(2026, 1, 2, 3, 4, 5)


def test_two_runs_in_the_same_second_get_two_logs(tmp_path, monkeypatch):
    monkeypatch.setattr(runs.datetime, 'datetime', _FrozenClock)
    cfg = write_toy_cfg(tmp_path)
    out = tmp_path / 'output'
    r = _train(cfg, out, '--max_iters', '1')
    _train(cfg, out, '--max_iters', '2')
    logs = runs_logs(r['run_dir'])
    assert [os.path.basename(p) for p in logs] == ['log_train_20260102-030405.txt', 'log_train_20260102-030405_2.txt']
    first, second = (open(p).read() for p in logs)
    assert 'auto-resume from' not in first and 'auto-resume from' in second   # each run wrote its own file


# ------------------------------------------------------------------------------------------------ end to end
@pytest.mark.slow
@pytest.mark.subprocess
def test_second_training_into_the_same_run_folder_is_refused(tmp_path):
    """Two tools/train.py processes, same --output_dir / --extra_tag: the second refuses at once, naming the
    first's pid and host, and leaves the first run's files alone."""
    cfg = write_toy_cfg(tmp_path, epochs=20000, batch=2)                # far more steps than the test waits for
    out = tmp_path / 'output'
    first, reader = start(train_command(tmp_path, cfg, out, '--seed', '1', '--log_interval', '1',
                                        '--ckpt_save_interval', '1000000'))
    try:
        reader.wait_for(lambda ln: ' it 1:' in ln)                     # holds the lock and is training
        second = subprocess.run(train_command(tmp_path, cfg, out, '--seed', '2', '--max_iters', '3'),
                                capture_output=True, text=True, timeout=600,
                                env=dict(os.environ, OMP_NUM_THREADS='1'))
        assert first.poll() is None, reader.text()[-3000:]
    finally:
        first.kill()
        first.wait()
    assert second.returncode == 1, second.stdout[-2000:] + second.stderr[-2000:]
    err = second.stderr.strip().splitlines()
    assert err[-1].startswith('error: ') and 'in use by another training' in err[-1]
    assert f'pid {first.pid}' in err[-1] and socket.gethostname() in err[-1]
    assert 'Traceback' not in second.stderr
    run = os.path.join(str(out), 'toy', 'default')
    assert len(runs_logs(run)) == 1                                     # the refused run wrote no log ...
    assert os.listdir(os.path.join(run, 'ckpt')) == []                 # ... and no checkpoint
