"""Checkpoints written elsewhere: OpenPCDet's file layout, and state-dict names of older pdmssd versions.

OpenPCDet writes ``{'epoch', 'it', 'model_state', 'optimizer_state', 'version': 'pcdet+<version>'}``; pdmssd's own
training checkpoints use the same five keys plus its own (``cfg``, ``scheduler_state``, ``rng_state``, ...), and
the IA-SSD part of the state dict has OpenPCDet's names (``backbone_3d.SA_modules.{k}.mlps.{j}...``), so an
OpenPCDet IA-SSD checkpoint loads as it is (``model_state_of`` / ``load_model_state`` in ``checkpoint.py``).

Checkpoints of pdmssd before the backbone took OpenPCDet's names need :func:`rename_legacy_keys`
(``tools/convert_checkpoint.py``).
"""
import re

# Older pdmssd backbone names -> OpenPCDet's (applied in order to every key).
LEGACY_KEY_RULES = [
    (r'^backbone_3d\.layers\.', 'backbone_3d.SA_modules.'),
    (r'^(backbone_3d\.SA_modules\.\d+\.)groupers\.', r'\1mlps.'),
    (r'^(backbone_3d\.SA_modules\.\d+\.)aggregation\.', r'\1aggregation_layer.'),
    (r'^(backbone_3d\.SA_modules\.\d+\.)confidence\.', r'\1confidence_layers.'),
    (r'^(backbone_3d\.SA_modules\.\d+\.)mlp\.', r'\1mlp_modules.'),
    (r'^(backbone_3d\.SA_modules\.\d+\.)offset\.', r'\1ctr_reg.'),
]


def checkpoint_origin(ckpt):
    """``'openpcdet'``, ``'pdmssd'`` (a training checkpoint of ours), ``'weights'`` (another dict with
    ``model_state``) or ``'state_dict'`` (a bare state dict)."""
    if not isinstance(ckpt, dict) or 'model_state' not in ckpt:
        return 'state_dict'
    version = str(ckpt.get('version') or '')
    if version.startswith('pcdet'):
        return 'openpcdet'
    if 'cfg_hash' in ckpt or 'torch_version' in ckpt:
        return 'pdmssd'
    return 'weights'


def describe_checkpoint(ckpt):
    """One line for the log: who wrote it and how far it was trained."""
    origin = checkpoint_origin(ckpt)
    if origin == 'state_dict':
        return 'bare state dict'
    parts = {'openpcdet': 'OpenPCDet checkpoint', 'pdmssd': 'pdmssd checkpoint', 'weights': 'checkpoint'}[origin]
    extra = [f'{k} {ckpt[k]}' for k in ('version', 'epoch', 'it') if ckpt.get(k) is not None]
    return parts + (f' ({", ".join(extra)})' if extra else '')


def strip_module_prefix(state):
    """Drop the ``module.`` prefix of a state dict saved from a (Distributed)DataParallel wrapper."""
    if state and all(k.startswith('module.') for k in state):
        return {k[len('module.'):]: v for k, v in state.items()}
    return dict(state)


def legacy_name(key):
    """The current name of a state-dict key written by an older pdmssd (the key itself if it is current)."""
    for pattern, repl in LEGACY_KEY_RULES:
        key = re.sub(pattern, repl, key)
    return key


def rename_legacy_keys(state):
    """``(renamed state dict, [(old, new), ...])`` with :data:`LEGACY_KEY_RULES` applied, order kept."""
    out, mapped = {}, []
    for k, v in strip_module_prefix(state).items():
        new = legacy_name(k)
        if new != k:
            mapped.append((k, new))
        if new in out:
            raise ValueError(f'checkpoint has both {k!r} and a key named {new!r} after renaming')
        out[new] = v
    return out, mapped


def has_legacy_keys(keys):
    """True when some key has an older pdmssd name."""
    return any(legacy_name(k) != k for k in keys)


def compare_state(state, reference):
    """Keys of ``state`` against a model's ``reference`` state dict: ``{'missing', 'unexpected', 'mismatched'}``
    (mismatched: ``(key, shape in state, shape in reference)``)."""
    missing = [k for k in reference if k not in state]
    unexpected = [k for k in state if k not in reference]
    mismatched = [(k, tuple(state[k].shape), tuple(reference[k].shape)) for k in reference
                  if k in state and hasattr(state[k], 'shape') and tuple(state[k].shape) != tuple(reference[k].shape)]
    return {'missing': missing, 'unexpected': unexpected, 'mismatched': mismatched}
