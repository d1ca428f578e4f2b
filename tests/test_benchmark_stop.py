"""benchmarks/accuracy.py stopped by SIGTERM / SIGINT: the signal reaches every worker (forwarded by the parent, or
to the whole process group), each training writes its checkpoint and its segment (steps and minutes) to
train.json, no queued run starts, the parent waits for its workers, records its real wall time and exits with the
signal's status, and nothing of the process group is left; the same command then resumes. Plus the deferral rules
of benchmarks/stopping.py in this process."""
import glob
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, 'benchmarks'))
import stopping  # noqa: E402

SCRIPT = os.path.join(REPO_ROOT, 'benchmarks', 'accuracy.py')
# 2001 steps of the quick scale are minutes of training: a signal always finds the runs training.
ARGS = ['--quick', '--models', 'ia_ssd', '--seeds', '0', '1', '2', '--steps', '2000']


def test_a_signal_is_raised_at_once_or_when_the_outermost_deferring_block_ends():
    stop = stopping.install()
    try:
        with pytest.raises(stopping.Stopped) as err:
            with stop:
                with stop:                                   # the trainer enters it too: still deferred
                    os.kill(os.getpid(), signal.SIGTERM)
                    assert stop.received == 'SIGTERM'
                os.kill(os.getpid(), signal.SIGINT)          # a second one changes nothing
                assert stop.received == 'SIGTERM' and stop.ignored == 1
        assert err.value.code == 143 and err.value.signal_name == 'SIGTERM'
        stop.check()                                         # raised once only: the way out is not interrupted
    finally:
        stop.uninstall()
    stop = stopping.install()
    try:
        with pytest.raises(stopping.Stopped) as err:
            os.kill(os.getpid(), signal.SIGINT)              # not deferred: raised where the program is
            time.sleep(5)
        assert err.value.code == 130
    finally:
        stop.uninstall()
    assert stopping.active() is None


def _group_alive(pgid):
    """Pids of the process group that still run (zombies waiting for their reaper do not)."""
    alive = []
    for stat in glob.glob('/proc/[0-9]*/stat'):
        try:
            fields = open(stat).read().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != 'Z':
            alive.append(int(os.path.basename(os.path.dirname(stat))))
    return alive


def _wait_for(cond, what, proc, log, timeout=300):
    t0 = time.time()
    while not cond():
        if proc.poll() is not None or time.time() - t0 > timeout:
            raise AssertionError(f'{what}: not reached (exit status {proc.poll()}):\n{open(log).read()[-3000:]}')
        time.sleep(0.5)


def _logged(work, seed, needle, after):
    """True once a train log of run ``seed`` written after ``after`` holds ``needle``."""
    logs = glob.glob(os.path.join(work, 'train', 'ia_ssd_cpu', f'ia_ssd_seed{seed}', 'log_train_*.txt'))
    return any(os.path.getmtime(p) > after and needle in open(p).read() for p in logs)


def _stopped_invocation(out, tmp_path, jobs, sig, to_group, seeds_training, needle):
    """Start the benchmark in its own process group, signal it once the train logs of ``seeds_training`` hold
    ``needle``, and check the way out. Returns (its wall seconds, its console text)."""
    log = str(tmp_path / f'console_{jobs}_{sig}.txt')
    work = os.path.join(out, 'quick_6f_2000steps')
    started = time.time()
    with open(log, 'w') as f:
        proc = subprocess.Popen([sys.executable, SCRIPT, *ARGS, '--jobs', str(jobs), '--out', out], stdout=f,
                                stderr=subprocess.STDOUT, env=dict(os.environ, OMP_NUM_THREADS='1'),
                                start_new_session=True)
    try:
        _wait_for(lambda: all(_logged(work, s, needle, started) for s in seeds_training), needle, proc, log)
        os.killpg(proc.pid, sig) if to_group else proc.send_signal(sig)
        code = proc.wait(timeout=180)
        wall = time.time() - started
        deadline = time.time() + 15
        while _group_alive(proc.pid) and time.time() < deadline:
            time.sleep(0.2)
        assert _group_alive(proc.pid) == [], 'processes of the benchmark outlived it'
    finally:
        if _group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = open(log).read()
    assert code == 128 + sig, text[-3000:]
    assert f'stopped by {signal.Signals(sig).name}' in text and 'Traceback' not in text, text[-3000:]
    return wall, text


def _segments(out, seed):
    path = os.path.join(out, 'quick_6f_2000steps', 'results', f'ia_ssd_seed{seed}', 'train.json')
    return json.load(open(path))['segments'] if os.path.isfile(path) else None


def _check_segment(out, seed, seg, sig_name):
    from pdmssd.train.checkpoint import load_checkpoint_file
    ckpt = load_checkpoint_file(os.path.join(out, 'quick_6f_2000steps', 'train', 'ia_ssd_cpu',
                                             f'ia_ssd_seed{seed}', 'ckpt', seg['checkpoint']))
    assert seg['reason'] == sig_name and seg['it'] == ckpt['it'] >= 1      # the steps its checkpoint holds
    assert seg['commit'] == ckpt['version']                                 # written by the training process
    assert 0 < seg['minutes'] < 5


@pytest.mark.slow
@pytest.mark.subprocess
def test_signals_stop_the_benchmark_and_its_workers_cleanly_and_it_resumes(tmp_path):
    out = str(tmp_path / 'acc')
    work = os.path.join(out, 'quick_6f_2000steps')
    # 1) --jobs 2, SIGTERM to the parent alone, once both runs have trained a step: it forwards the signal to
    #    both workers; the third run never starts
    wall, _ = _stopped_invocation(out, tmp_path, 2, signal.SIGTERM, False, (0, 1), ' it 0:')
    for seed in (0, 1):
        seg, = _segments(out, seed)
        _check_segment(out, seed, seg, 'SIGTERM')
    assert _segments(out, 2) is None and not os.path.exists(os.path.join(work, 'train', 'ia_ssd_cpu', 'ia_ssd_seed2'))
    inv, = json.load(open(os.path.join(work, 'invocations.json')))
    assert wall - 15 < inv['minutes'] * 60 <= wall                       # the real wall time (less start-up)

    # 2) the same command with --jobs 1, Ctrl-C to the process group once run 0 trains again: it resumed from
    #    its checkpoint (no lock left by an orphan), stops again, and the earlier records are kept as they were
    first, other = _segments(out, 0), _segments(out, 1)
    wall, text = _stopped_invocation(out, tmp_path, 1, signal.SIGINT, True, (0,), 'training: world_size')
    segs = _segments(out, 0)
    assert segs[:1] == first and len(segs) == 2 and _segments(out, 1) == other
    ckpt = os.path.join(work, 'train', 'ia_ssd_cpu', 'ia_ssd_seed0', 'ckpt', first[0]['checkpoint'])
    assert _logged(work, 0, f'auto-resume from {ckpt}', 0)
    _check_segment(out, 0, segs[1], 'SIGINT')
    assert segs[1]['it'] >= first[0]['it']
    invs = json.load(open(os.path.join(work, 'invocations.json')))
    assert len(invs) == 2 and invs[0] == inv and wall - 15 < invs[1]['minutes'] * 60 <= wall


@pytest.mark.slow
@pytest.mark.subprocess
def test_an_error_in_a_run_is_one_line_in_process_and_in_a_worker(tmp_path):
    """A run folder held by another training (here: this test holds its lock): the benchmark names the holder in
    one ``error:`` line, whether the run trains in the benchmark's process (--jobs 1) or in a worker (--jobs 2)."""
    from pdmssd.train.runs import RunLock
    out = str(tmp_path / 'acc')
    lock = RunLock(os.path.join(out, 'quick_6f_4steps', 'train', 'ia_ssd_cpu', 'ia_ssd_seed0')).acquire()
    try:
        for jobs in (1, 2):
            proc = subprocess.run([sys.executable, SCRIPT, '--quick', '--models', 'ia_ssd', '--seeds', '0', '--jobs',
                                   str(jobs), '--out', out], capture_output=True, text=True, timeout=600,
                                  env=dict(os.environ, OMP_NUM_THREADS='1'))
            errors = [ln for ln in proc.stderr.splitlines() if ln.strip()]
            assert proc.returncode == 1 and 'Traceback' not in proc.stderr + proc.stdout, proc.stderr[-3000:]
            assert errors[0].startswith('error: ') and f'in use by another training: pid {os.getpid()}' in errors[0]
            assert errors[1:] == ([] if jobs == 1 else ['accuracy: run ia_ssd_seed0 failed (worker exit status 1); '
                                                        'its error is printed above'])
    finally:
        lock.release()
