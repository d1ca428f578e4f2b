"""Clean stops of a benchmark invocation: SIGTERM or SIGINT (a scheduler, ``kill``, Ctrl-C to the process group)
ends it at the next safe point with everything done so far recorded, and its worker processes are signalled and
waited for, never left behind.

* :class:`StopOnSignal`, one per process (:func:`install`): the first signal is recorded and raised at once as
  :class:`Stopped` (a ``SystemExit`` with the shell's status, 128 + the signal number), or, inside ``with stop:``,
  when the outermost such block ends. tools/train.py's trainer takes it in place of its own handlers
  (``main(argv, stop_signals=stop)``): a signal then ends training at the next step boundary with a checkpoint, and
  the caller records the segment before the stop is raised.
* :func:`run_processes`: one spawned process per task, ``jobs`` at a time. After a signal no further process
  starts, the running ones get the signal, and every one is waited for.
"""
import multiprocessing
import multiprocessing.connection
import os
import signal

SIGNALS = (signal.SIGTERM, signal.SIGINT)
_ACTIVE = []   # the StopOnSignal installed in this process, if any


class Stopped(SystemExit):
    """The invocation was stopped by the signal ``signal_name`` (``'SIGTERM'``, ``'SIGINT'``); the exit status is
    the shell's for a process killed by it (143, 130)."""

    def __init__(self, signal_name):
        super().__init__(128 + int(signal.Signals[signal_name]))
        self.signal_name = signal_name


class StopOnSignal:
    """SIGTERM / SIGINT handling of one process (see the module docstring). ``received``: the first signal's name;
    ``ignored``: how many came after it (they change nothing); ``children``: pids the first signal is forwarded to.
    """

    def __init__(self):
        self.received, self.ignored, self.children = None, 0, set()
        self._depth, self._raised, self._previous = 0, False, {}

    def install(self):
        """Take over SIGTERM and SIGINT (main thread only); :meth:`uninstall` gives the previous handlers back."""
        self._previous = {sig: signal.signal(sig, self._handle) for sig in SIGNALS}
        _ACTIVE[:] = [self]
        return self

    def uninstall(self):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}
        _ACTIVE[:] = []

    def _handle(self, signum, frame):
        if self.received is not None:
            self.ignored += 1
            return
        self.received = signal.Signals(signum).name
        for pid in sorted(self.children):
            forward(pid, signum)
        self.check()

    def check(self):
        """Raise :class:`Stopped` if a signal arrived, none was raised yet and no ``with`` block defers it."""
        if self.received is not None and not self._raised and self._depth == 0:
            self._raised = True
            raise Stopped(self.received)

    def __enter__(self):
        self._depth += 1
        return self

    def __exit__(self, exc_type, exc, tb):
        self._depth -= 1
        if exc_type is None:
            self.check()
        return False


def install():
    """A :class:`StopOnSignal` installed for this process."""
    return StopOnSignal().install()


def active():
    """The :class:`StopOnSignal` installed in this process, or None."""
    return _ACTIVE[0] if _ACTIVE else None


def forward(pid, signum):
    try:
        os.kill(pid, signum)
    except ProcessLookupError:   # it has just exited
        pass


def _child(target, payload):
    """Body of a worker process: handlers first, then the signals that the parent blocked while starting it (one
    that arrived meanwhile is delivered now, to the handler), then ``target(payload)``'s value as exit status; an
    error is one ``error:`` line (exit status 1), a stop the signal's status."""
    stop = install()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)
    from pdmssd.utils import cli

    def body(argv):
        stop.check()
        return target(payload)
    cli.run_main(body, [])


def run_processes(target, payloads, jobs, stop, ok=(0,), on_exit=None):
    """Run ``target(payload)`` (a module-level function: it is pickled by name) in a new spawned process for every
    payload, in order, at most ``jobs`` at a time. Returns the exit status of each (None: never started).

    No further process starts after a signal (``stop`` defers it: the first one is forwarded to the running
    processes, and it is raised when the last one has exited) or after an exit status outside ``ok``.
    ``on_exit(index, status)`` is called as each process ends."""
    spawn = multiprocessing.get_context('spawn')
    codes, todo, running = [None] * len(payloads), list(range(len(payloads))), {}
    with stop:
        while todo or running:
            failed = any(c is not None and c not in ok for c in codes)
            while todo and len(running) < jobs and stop.received is None and not failed:
                i = todo.pop(0)
                proc = spawn.Process(target=_child, args=(target, payloads[i]), name=f'task{i}')
                # Blocked while the child starts: it inherits the mask and unblocks once its handlers are in place
                # (so that a signal never kills it half-started), and here a signal is handled only once the new
                # pid is in ``children`` to forward it to.
                signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
                try:
                    proc.start()
                    stop.children.add(proc.pid)
                finally:
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)
                running[proc.sentinel] = (i, proc)
            if not running:
                break
            for sentinel in multiprocessing.connection.wait(list(running)):
                i, proc = running.pop(sentinel)
                proc.join()
                stop.children.discard(proc.pid)
                codes[i] = proc.exitcode
                if on_exit is not None:
                    on_exit(i, codes[i])
    return codes
