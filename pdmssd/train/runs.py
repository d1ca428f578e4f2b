"""What tools/train.py and tools/test.py share: the run folder, the device / process group, and the dataset and
model of a config (the data loader is :func:`pdmssd.datasets.dataloader.build_loader`). Imports are lazy so that the
tools' ``--help`` stays fast."""
import datetime
import json
import os
import socket
import time

__all__ = ['run_dir', 'check_run_tag', 'new_log_file', 'RunLock', 'RunLockError', 'init_device', 'build_dataset',
           'build_model', 'get_to_device']


def check_run_tag(tag):
    """``tag`` if it names a folder inside ``<output_dir>/<cfg name>/`` (sub-folders allowed), else a ValueError:
    an absolute path, a ``..`` that climbs out, or an empty / ``.`` tag (the run would share the folder of every
    other tag)."""
    norm = os.path.normpath(str(tag)) if tag else ''
    if os.path.isabs(str(tag)) or norm in ('', '.') or norm == '..' or norm.startswith('..' + os.sep):
        raise ValueError(f'--extra_tag {tag!r}: must be a relative folder name that stays inside '
                         f'<output_dir>/<cfg name>/ (no absolute path, no "..")')
    return tag


def run_dir(args, cfg_file=None):
    """``<output_dir>/<cfg name>/<extra_tag>`` of the tool arguments (OpenPCDet's layout)."""
    name = os.path.splitext(os.path.basename(cfg_file or args.cfg_file))[0]
    return os.path.join(os.path.abspath(args.output_dir), name, os.path.normpath(check_run_tag(args.extra_tag)))


def new_log_file(folder, prefix):
    """Create and return ``<folder>/<prefix>_<YYYYmmdd-HHMMSS>.txt``; when that name exists (another run started
    in the same second) ``..._2.txt``, ``_3`` ...: created exclusively, so two processes never share a log."""
    os.makedirs(folder, exist_ok=True)
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    for n in range(1, 10000):
        path = os.path.join(folder, f'{prefix}_{stamp}{"" if n == 1 else f"_{n}"}.txt')
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return path
        except FileExistsError:
            continue
    raise OSError(f'{folder}: no free name for a {prefix} log')


class RunLockError(RuntimeError):
    """The run folder is in use by another training (the message names its pid and host)."""


class RunLock:
    """Exclusive lock of a run folder: ``<run>/train.lock``, held with ``flock`` by one training at a time.

    The file holds the holder's pid, host and start time (JSON) so that a refused run can name it. The kernel drops
    a ``flock`` when its process dies (also on SIGKILL), so a lock file that nobody holds is stale: it is taken
    over; ``took_over`` is then the warning to log, naming the dead holder. :meth:`release` (also on exceptions,
    via ``with``) removes the file. On a file system without ``flock`` the content decides instead: a live pid on
    this host (or any pid on another host) refuses, a dead pid of this host is taken over.
    """

    NAME = 'train.lock'

    def __init__(self, folder):
        self.folder, self.path, self.took_over, self._fd = folder, os.path.join(folder, self.NAME), None, None

    @property
    def held(self):
        return self._fd is not None

    @staticmethod
    def _read(fd):
        os.lseek(fd, 0, os.SEEK_SET)
        try:
            info = json.loads(os.read(fd, 65536).decode() or '{}')
            return info if isinstance(info, dict) else {}
        except ValueError:
            return {}

    def _refuse(self, info):
        raise RunLockError(f'{self.folder} is in use by another training: pid {info.get("pid", "?")} on host '
                           f'{info.get("host", "?")} (started {info.get("started", "?")}; lock file {self.path}). '
                           f'Wait for it to end, or train into another --extra_tag / --output_dir.')

    def acquire(self):
        import fcntl
        os.makedirs(self.folder, exist_ok=True)
        me = {'pid': os.getpid(), 'host': socket.gethostname(),
              'started': datetime.datetime.now().isoformat(timespec='seconds')}
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                locked = True
            except BlockingIOError:
                info = self._read(fd) or (time.sleep(0.5) or self._read(fd))   # the holder may be writing it
                os.close(fd)
                self._refuse(info)
            except OSError:                    # no flock here (some network file systems): judge by the content
                locked = False
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)                       # the holder removed the file as we opened it: start again
        old = self._read(fd)
        if old.get('pid') is not None:
            if not locked and (old.get('host') != me['host'] or _pid_alive(old['pid'])):
                os.close(fd)
                self._refuse(old)
            self.took_over = (f'{self.path}: took over the stale lock of pid {old.get("pid")} on host '
                              f'{old.get("host")} (started {old.get("started")}), which no longer runs')
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(me).encode())
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self):
        """Remove the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        try:
            os.remove(self.path)               # while still holding it: a waiting opener sees the inode change
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def _pid_alive(pid):
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, OverflowError):
        return True                            # exists but belongs to someone else (or unreadable: be careful)
    return True


def init_device(args):
    """(rank, world size, device): torchrun's process group with --launcher pytorch, else one process."""
    import torch
    from pdmssd.train import dist as dist_utils
    if args.launcher == 'pytorch':
        rank, world, _, device = dist_utils.init_dist_pytorch(args.dist_backend, args.dist_timeout)
        return rank, world, device
    return 0, 1, torch.device(args.device or ('cuda' if torch.cuda.is_available() else 'cpu'))


def build_dataset(cfg, training, logger, root_path=None):
    """The dataset of ``cfg.DATA_CONFIG`` (logged with its frame count); the class names of a training set built on
    ``DatasetTemplate`` are checked against its labels (``check_class_names``): one that matches none stops the
    run before its first step."""
    from pdmssd.datasets import build_dataset as build
    from pdmssd.datasets.dataset_template import DatasetTemplate
    dataset = build(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=training, root_path=root_path, logger=logger)
    if training and isinstance(dataset, DatasetTemplate):
        dataset.check_class_names()
    logger.info(f'{"training" if training else "evaluation"} set: {type(dataset).__name__}, {len(dataset)} frames')
    return dataset


def build_model(cfg, dataset):
    from pdmssd.models import build_detector
    return build_detector(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)


def get_to_device():
    from pdmssd.models import load_data_to_device
    return load_data_to_device
