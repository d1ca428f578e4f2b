"""Checkpoints: atomic writes, exact resume, retention, and the separate "load pretrained weights" path.

A training checkpoint (``checkpoint_epoch_<E>.pth`` / ``checkpoint_iter_<I>.pth``) holds:
``model_state`` (incl. BN statistics and ``global_step``), ``optimizer_state``, ``scheduler_state`` (with the
schedule signature), ``scaler_state`` (AMP), ``epoch`` (epochs completed), ``it`` (global optimizer steps),
``batch_in_epoch`` (batches of the current epoch already consumed), ``rng_state`` (python / numpy / torch /
cuda), ``data_state`` (sampler seed and position), ``nan_guard`` counters, ``cfg`` (resolved config as plain
dicts), ``cfg_hash``, ``version`` (pdmssd version + git commit), ``torch_version`` and ``world_size``.
All of it is tensors / ints / strings, so ``torch.load(weights_only=True)`` reads it.

Writes go to a temporary file in the same folder, are fsync'ed and then ``os.replace``d over the target: a crash
during a write leaves the previous checkpoint intact.
"""
import collections
import functools
import glob
import hashlib
import json
import os
import pickle
import re
import tempfile
import warnings

import torch

import pdmssd
from pdmssd.config import to_plain
from pdmssd.train.checkpoint_compat import describe_checkpoint, has_legacy_keys
from pdmssd.utils.provenance import git_head


class ResumeError(ValueError):
    """A checkpoint cannot be resumed with the current settings (the message says what differs)."""


def config_hash(cfg):
    """sha1 of the resolved config's canonical JSON (first 12 hex digits)."""
    text = json.dumps(to_plain(cfg), sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


@functools.lru_cache(maxsize=1)
def code_version():
    """``'<pdmssd version>+<git commit>[-dirty]'`` (commit part omitted outside a git checkout): the checkout of the
    first call in this process, i.e. the code the process started with (tools/train.py asks before training)."""
    head = git_head(digits=10)
    if head is None:
        return pdmssd.__version__
    return f'{pdmssd.__version__}+{head[0]}' + ('-dirty' if head[1] else '')


def unwrap_model(model):
    """The module inside DistributedDataParallel / DataParallel and ``torch.compile`` (``_orig_mod``) wrappers,
    in either nesting, so that state dicts never carry the wrappers' ``module.`` / ``_orig_mod.`` prefixes."""
    model = getattr(model, '_orig_mod', model)
    if hasattr(model, 'module') and isinstance(model.module, torch.nn.Module):
        model = model.module
    return getattr(model, '_orig_mod', model)


def _fsync_dir(path):
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path, write):
    """Write a file atomically: ``write(f)`` into a temp file of the same folder (binary), fsync, ``os.replace``
    over ``path``. On any exception the temp file is removed and an existing ``path`` is left untouched.
    Returns the absolute path."""
    path = os.path.abspath(path)
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix='.' + os.path.basename(path) + '.', suffix='.tmp')
    try:
        with os.fdopen(fd, 'wb') as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    _fsync_dir(folder)
    return path


def atomic_torch_save(obj, path):
    """``torch.save`` to ``path`` atomically (:func:`atomic_write`)."""
    return atomic_write(path, lambda f: torch.save(obj, f))


UNSAFE_CKPT_ENV = 'PDMSSD_ALLOW_UNSAFE_CKPT'
UNSAFE_CKPT_FLAG = '--allow_unsafe_checkpoint'


class CheckpointError(RuntimeError):
    """A file cannot be read as a checkpoint (corrupt, not a checkpoint, or refused as unsafe); names the file."""


class UnsafeCheckpointError(CheckpointError):
    """The file is a pickle that only a full (code-running) unpickle can rebuild, and that was not allowed."""


class NonFiniteWeightsError(CheckpointError):
    """The weights hold nan / inf values (names the tensors): a model loaded from them predicts nothing useful."""


class PartialPretrainedError(CheckpointError):
    """``--pretrained_model`` matches fewer than half of the model's tensors (probably another model's file)."""


def unsafe_checkpoints_allowed(allow_unsafe=None):
    """``allow_unsafe`` if given, else whether the environment sets ``PDMSSD_ALLOW_UNSAFE_CKPT=1``."""
    return bool(allow_unsafe) if allow_unsafe is not None else os.environ.get(UNSAFE_CKPT_ENV, '') == '1'


@functools.lru_cache(maxsize=1)
def checkpoint_safe_globals():
    """Non-torch types the safe (``weights_only``) loader may rebuild: numpy scalars, dtypes and arrays (OpenPCDet
    stores e.g. the one-cycle learning rate as ``numpy.float64``) and ``EasyDict`` configs (read as dicts). Each
    is rebuilt from plain data; none of them calls anything named in the file. Old numpy pickles name
    ``numpy.core``, new ones ``numpy._core``: both names are listed."""
    import numpy as np
    core = np._core.multiarray if hasattr(np, '_core') else np.core.multiarray
    out = [np.dtype, np.ndarray]
    for name in ('scalar', '_reconstruct'):
        fn = getattr(core, name)
        out += [(fn, f'numpy.core.multiarray.{name}'), (fn, f'numpy._core.multiarray.{name}')]
    out += [type(np.dtype(t)) for t in (np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16,
                                        np.uint32, np.uint64, np.float16, np.float32, np.float64)]
    # the safe loader fills only exact dicts, so an EasyDict is read back as an OrderedDict holding the same items
    out.append((collections.OrderedDict, 'easydict.EasyDict'))
    return out


def _safe_load_refusal(err):
    """Why the safe loader stopped: ``'it holds <module.name>'`` for an object type it may not rebuild, another
    reason line of torch's message, or None when the file is no pickle at all (an unknown opcode)."""
    text = str(err)
    match = re.search(r'GLOBAL ([\w.]+)', text)
    if match:
        return f'it holds {match.group(1)}'
    if 'Unsupported operand' in text:
        return None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and 'weights_only' not in ln
             and not ln.startswith(('Weights only load failed', 'Please file an issue', '(1)', '(2)'))]
    return lines[0].replace('WeightsUnpickler error: ', '')[:200] if lines else 'it holds objects of other types'


def load_checkpoint_file(path, logger=None, allow_unsafe=None):
    """Read a checkpoint on CPU with ``torch.load(weights_only=True)``.

    A file that holds other objects than tensors, containers, numbers, strings and :func:`checkpoint_safe_globals`
    is refused: rebuilding them means a full unpickle, and a crafted file then runs any code it names. Give
    ``allow_unsafe=True`` (tools: ``--allow_unsafe_checkpoint``; or ``PDMSSD_ALLOW_UNSAFE_CKPT=1``) for trusted
    legacy files. Missing, truncated, corrupt and non-checkpoint files raise one :class:`CheckpointError` (a
    ``FileNotFoundError`` for a missing file) naming the file.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f'checkpoint not found: {path}')
    if os.path.getsize(path) == 0:
        raise CheckpointError(f'{path}: not a readable checkpoint (empty file)')
    try:
        with torch.serialization.safe_globals(checkpoint_safe_globals()):
            return torch.load(path, map_location='cpu', weights_only=True)
    except pickle.UnpicklingError as err:
        reason = _safe_load_refusal(err)
        if reason is None:
            raise CheckpointError(f'{path}: not a readable checkpoint (no pickle data torch.save writes)') from None
    except (EOFError, RuntimeError, OSError, KeyError, ValueError, IndexError, TypeError, AttributeError) as err:
        # what torch.load raises on truncated zips, random bytes and text files (e.g. KeyError: 101)
        detail = str(err).splitlines()[0][:200] if str(err) else ''
        raise CheckpointError(f'{path}: not a readable checkpoint (truncated or corrupt file, or not written by '
                              f'torch.save): {type(err).__name__}: {detail}') from None
    if not unsafe_checkpoints_allowed(allow_unsafe):
        raise UnsafeCheckpointError(f'{path}: refused to load: {reason}, which only a full unpickle can rebuild, '
                                    f'and unpickling can run code stored in the file. If you trust this file, pass '
                                    f'{UNSAFE_CKPT_FLAG} (or set {UNSAFE_CKPT_ENV}=1).')
    msg = f'{path}: {reason}; unpickling the whole file ({UNSAFE_CKPT_FLAG} / {UNSAFE_CKPT_ENV}=1 given)'
    if logger is not None:
        logger.warning(msg)
    else:
        warnings.warn(msg)
    try:
        return torch.load(path, map_location='cpu', weights_only=False)
    except Exception as err:  # noqa: BLE001 - any failure of a full unpickle is a bad file
        raise CheckpointError(f'{path}: not a readable checkpoint: {type(err).__name__}: {err}') from None


def build_checkpoint(model, optimizer=None, scheduler=None, scaler=None, *, epoch, it, batch_in_epoch=0,
                     rng_state=None, data_state=None, nan_guard=None, cfg=None, world_size=1):
    """The dict described in the module docstring (model states on CPU are not copied: torch.save handles it)."""
    ckpt = {
        'model_state': unwrap_model(model).state_dict(),
        'optimizer_state': optimizer.state_dict() if optimizer is not None else None,
        'scheduler_state': scheduler.state_dict() if scheduler is not None else None,
        'scaler_state': scaler.state_dict() if scaler is not None else None,
        'epoch': int(epoch), 'it': int(it), 'batch_in_epoch': int(batch_in_epoch),
        'rng_state': rng_state, 'data_state': data_state, 'nan_guard': nan_guard,
        'cfg': to_plain(cfg) if cfg is not None else None,
        'cfg_hash': config_hash(cfg) if cfg is not None else None,
        'version': code_version(), 'torch_version': str(torch.__version__), 'world_size': int(world_size),
    }
    return ckpt


_CKPT_RE = re.compile(r'checkpoint_(epoch|iter)_(\d+)\.pth$')


def list_checkpoints(ckpt_dir):
    """Training checkpoints in ``ckpt_dir`` sorted oldest -> newest by (modification time, name)."""
    files = [f for f in glob.glob(os.path.join(ckpt_dir, 'checkpoint_*.pth')) if _CKPT_RE.search(f)]
    return sorted(files, key=lambda f: (os.path.getmtime(f), f))


def load_newest_checkpoint(ckpt_dir, logger=None, allow_unsafe=None):
    """Auto-resume: ``(path, ckpt)`` of the newest training checkpoint in ``ckpt_dir`` that reads, or
    ``(None, None)`` when there is none. Newer files that do not read (truncated or corrupt, e.g. a copy cut short)
    are skipped with a warning naming them; a file refused as unsafe is an error (no silent fallback past it)."""
    for path in reversed(list_checkpoints(ckpt_dir)):
        try:
            return path, load_checkpoint_file(path, logger, allow_unsafe)
        except UnsafeCheckpointError:
            raise
        except CheckpointError as err:
            msg = f'auto-resume: skipping unreadable checkpoint ({err}); trying the previous one'
            if logger is not None:
                logger.warning(msg)
            else:
                warnings.warn(msg)
    return None, None


def remove_stale_temp_files(ckpt_dir, lock):
    """Delete the temporary files that writes killed mid-way left in ``ckpt_dir`` (:func:`atomic_torch_save`
    names them ``.<target>.<random>.tmp``). Call it before training starts writing, holding the run folder's
    :class:`pdmssd.train.runs.RunLock` ``lock`` (without it a temp file may be another run's write in progress: a
    RuntimeError). Returns the removed paths."""
    inside = os.path.commonpath([os.path.abspath(ckpt_dir), os.path.abspath(lock.folder)]) == \
        os.path.abspath(lock.folder)
    if not (lock.held and inside):
        raise RuntimeError(f'{ckpt_dir}: temp files may only be removed while holding the run folder lock')
    stale = glob.glob(os.path.join(glob.escape(ckpt_dir), '.*.pth.*.tmp'))
    for path in stale:
        os.remove(path)
    return sorted(stale)


def enforce_retention(ckpt_dir, max_keep, keep=()):
    """Delete the oldest training checkpoints beyond ``max_keep`` (never those in ``keep``). Returns removed."""
    if max_keep is None or max_keep <= 0:
        return []
    files = list_checkpoints(ckpt_dir)
    removed = []
    keep = {os.path.abspath(k) for k in keep}
    excess = len(files) - max_keep
    for f in files:
        if excess <= 0:
            break
        if os.path.abspath(f) in keep:
            continue
        os.remove(f)
        removed.append(f)
        excess -= 1
    return removed


def load_model_state(model, state, strict_shapes=True, logger=None, source='checkpoint', min_fraction=0.0):
    """Load ``state`` into ``model``.

    ``strict_shapes=True`` (resume, evaluation, the predict API): every key must exist with the same shape, else a
    ValueError listing the problems. ``strict_shapes=False`` (``--pretrained_model``): tensors whose name is missing
    or whose shape differs (e.g. a head for another class count) are skipped (a warning with the count and the
    first names, then one line per tensor); fewer than ``min_fraction`` of the model's tensors matching is a
    :class:`PartialPretrainedError`. Either way tensors holding nan / inf are a :class:`NonFiniteWeightsError`
    (:func:`check_finite`), and on any error the model is left untouched. Returns (loaded, skipped) name lists.
    """
    model = unwrap_model(model)
    own = model.state_dict()
    # OpenPCDet checkpoints saved from DDP may carry a 'module.' prefix.
    if state and all(k.startswith('module.') for k in state):
        state = {k[len('module.'):]: v for k, v in state.items()}
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    mismatched = [(k, tuple(state[k].shape), tuple(own[k].shape)) for k in own
                  if k in state and hasattr(state[k], 'shape') and tuple(state[k].shape) != tuple(own[k].shape)]
    if strict_shapes and (missing or unexpected or mismatched):
        lines = [f'{source} does not match the model (use --pretrained_model to load weights with a '
                 f'different head / class count):']
        lines += [f'  missing in checkpoint: {k}' for k in missing[:20]]
        lines += [f'  not in model: {k}' for k in unexpected[:20]]
        lines += [f'  shape {k}: checkpoint {a} vs model {b}' for k, a, b in mismatched[:20]]
        if has_legacy_keys(unexpected):
            lines.append('  the checkpoint has the backbone names of an older pdmssd; convert it with '
                         'python tools/convert_checkpoint.py OLD.pth NEW.pth')
        raise ValueError('\n'.join(lines))
    bad = {k for k, _, _ in mismatched}
    use = {k: v for k, v in state.items() if k in own and k not in bad}
    skipped = sorted(bad | set(missing))
    summary = (f'{source}: loaded {len(use)} of the model\'s {len(own)} tensors; {len(skipped)} keep their '
               f'initialisation (missing in the file or of another shape): ' + ', '.join(skipped[:8])
               + (', ...' if len(skipped) > 8 else ''))
    if len(use) < min_fraction * len(own):
        raise PartialPretrainedError(f'{summary}. Fewer than {min_fraction:.0%} match: is it a checkpoint of '
                                     f'another model? Pass --allow_partial_pretrained to train from it anyway.')
    check_finite(use, source)
    own.update(use)
    model.load_state_dict(own)
    if skipped:
        if logger is not None:
            logger.warning(summary)
        else:
            warnings.warn(summary)
    if logger is not None:
        logger.info(f'loaded {len(use)}/{len(own)} tensors from {source}')
        for k, a, b in mismatched:
            logger.info(f'  skipped (shape) {k}: checkpoint {a} vs model {b}')
        for k in missing:
            logger.info(f'  kept initialisation (not in checkpoint): {k}')
        for k in unexpected:
            logger.info(f'  ignored (not in model): {k}')
    return sorted(use), skipped


def check_finite(state, source='checkpoint'):
    """Raise :class:`NonFiniteWeightsError` naming every floating tensor of ``state`` (name -> tensor) that holds
    nan / inf (parameters and buffers alike: a nan BatchNorm statistic zeroes every detection just as well)."""
    bad = [f'{k} ({int((~torch.isfinite(v)).sum())} of {v.numel()} values)' for k, v in state.items()
           if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise NonFiniteWeightsError(f'{source}: {len(bad)} tensor(s) hold nan / inf values, so the model would '
                                    f'not predict anything meaningful: ' + ', '.join(bad[:10])
                                    + (f', ... ({len(bad) - 10} more)' if len(bad) > 10 else ''))


def model_state_of(ckpt):
    """The model weights of a loaded checkpoint: its ``model_state``, or the file itself when it is a bare
    state dict."""
    return ckpt.get('model_state', ckpt) if isinstance(ckpt, dict) else ckpt


PRETRAINED_MIN_FRACTION = 0.5   # below this share of matching tensors a --pretrained_model is most likely wrong


def load_pretrained(model, path, logger=None, allow_unsafe=None, allow_partial=False):
    """``--pretrained_model``: load weights only, skipping tensors whose name/shape don't fit (a warning lists
    them). Matching fewer than ``PRETRAINED_MIN_FRACTION`` of the model's tensors is an error unless
    ``allow_partial`` (``--allow_partial_pretrained``). Returns (loaded, skipped) name lists."""
    ckpt = load_checkpoint_file(path, logger, allow_unsafe)
    if logger is not None:
        logger.info(f'{path}: {describe_checkpoint(ckpt)}')
    return load_model_state(model, model_state_of(ckpt), strict_shapes=False, logger=logger, source=path,
                            min_fraction=0.0 if allow_partial else PRETRAINED_MIN_FRACTION)


def _flatten(d, prefix=''):
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f'{prefix}{k}.'))
    else:
        out[prefix[:-1]] = d
    return out


def config_differences(saved_cfg, cfg):
    """``['A.B: old -> new', ...]`` between a checkpoint's config and the current one."""
    a, b = _flatten(saved_cfg or {}), _flatten(to_plain(cfg) if cfg is not None else {})
    return [f'{k}: {a.get(k)!r} -> {b.get(k)!r}' for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def restore_training_state(ckpt, model, optimizer, scheduler, *, sampler=None, batch_size=None, scaler=None,
                           nan_guard=None, cfg=None, allow_schedule_change=False, rank=0, world_size=1,
                           logger=None, source='checkpoint'):
    """Resume exactly from a training checkpoint dict; returns ``(epoch, it, batch_in_epoch)``.

    Restores model (strict), optimizer, schedule (refusing a changed schedule unless
    ``allow_schedule_change``), AMP scaler, NaN-guard counters, the sampler seed and every RNG. Call it last,
    right before training starts, so nothing consumes the restored RNG streams first.
    """
    from pdmssd.train.optimization import schedule_differences
    from pdmssd.utils.common_utils import pick_rng_state, set_rng_state

    needed = [k for k in ('model_state', 'optimizer_state', 'epoch', 'it') if ckpt.get(k) is None]
    if needed:
        raise ResumeError(f'{source} is not a training checkpoint (missing {needed}); to start a new training '
                         f'from its weights use --pretrained_model instead of --ckpt')
    epoch, it, batch_in_epoch = int(ckpt['epoch']), int(ckpt['it']), int(ckpt.get('batch_in_epoch', 0))
    saved_sig = (ckpt.get('scheduler_state') or {}).get('signature')
    if saved_sig is not None:
        diffs = schedule_differences(saved_sig, scheduler.signature())
        if diffs:
            msg = (f'{source}: the learning-rate schedule changed since this checkpoint was written '
                   f'({"; ".join(diffs)}). Resuming would jump to a different point of a different schedule '
                   f'(the cause of OpenPCDet#1317-style accuracy drops).')
            if not allow_schedule_change:
                raise ResumeError(msg + ' Restore NUM_EPOCHS / batch size / LR settings, or pass '
                                       '--allow_schedule_change to continue with the new schedule.')
            if logger is not None:
                logger.warning(msg + ' Continuing with the new schedule (--allow_schedule_change).')
    if batch_in_epoch > 0:
        saved_bs, saved_ws = ckpt.get('batch_size_per_gpu'), ckpt.get('world_size', 1)
        if (saved_bs is not None and saved_bs != batch_size) or saved_ws != world_size:
            raise ResumeError(f'{source} was written in the middle of epoch {epoch + 1} with batch/gpu={saved_bs}, '
                             f'world_size={saved_ws}; now batch/gpu={batch_size}, world_size={world_size}. '
                             f'A mid-epoch position cannot be mapped to another batch layout: resume with the '
                             f'same settings or from an epoch checkpoint.')
    load_model_state(model, ckpt['model_state'], strict_shapes=True, logger=None, source=source)
    optimizer.load_state_dict(ckpt['optimizer_state'])
    if ckpt.get('scheduler_state') is not None:
        scheduler.load_state_dict(ckpt['scheduler_state'])
    if scaler is not None and ckpt.get('scaler_state'):
        scaler.load_state_dict(ckpt['scaler_state'])
    if nan_guard is not None:
        nan_guard.load_state_dict(ckpt.get('nan_guard'))
    if sampler is not None and ckpt.get('data_state'):
        saved_seed = int(ckpt['data_state']['seed'])
        if saved_seed != sampler.seed and logger is not None:
            logger.warning(f'{source}: data seed {saved_seed} of the checkpoint is used (not {sampler.seed})')
        sampler.seed = saved_seed
    if cfg is not None and ckpt.get('cfg') is not None and logger is not None:
        diffs = config_differences(ckpt['cfg'], cfg)
        if diffs:
            logger.warning(f'{source}: config differs from the checkpoint\'s (hash {ckpt.get("cfg_hash")} -> '
                           f'{config_hash(cfg)}): ' + '; '.join(diffs[:20]))
    if ckpt.get('rng_state') is not None:
        set_rng_state(pick_rng_state(ckpt['rng_state'], rank))
    if logger is not None:
        logger.info(f'resumed from {source}: epoch {epoch} done, step {it}, batch {batch_in_epoch} of the next '
                    f'epoch (written by pdmssd {ckpt.get("version")}, torch {ckpt.get("torch_version")})')
    return epoch, it, batch_in_epoch
