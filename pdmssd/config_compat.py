"""OpenPCDet / IA-SSD config keys that pdmssd accepts although it does not use them as written.

:data:`OPENPCDET_KEYS` is the one table of such keys. Each entry names the mapping that holds the key (a dotted path,
list items written ``[]``), the key, and what pdmssd does with it:

* ``ignored``: the value is checked to be the one whose behaviour pdmssd implements (otherwise a ConfigError says
  that the setting is not supported), then the key is dropped;
* ``mapped``: the value is rewritten to pdmssd's key or value form.

:func:`translate` applies the table to one mapping before its keys are checked (``config.resolve_keys`` calls it),
with one :class:`OpenPCDetKeyWarning` per key. Every other unknown key stays an error with "did you mean".
The table is rendered into ``docs/config_reference.md`` by :func:`reference_lines`.
"""
import re
import warnings

from pdmssd.errors import ConfigError, did_you_mean


class OpenPCDetKeyWarning(UserWarning):
    """An OpenPCDet config key was ignored or mapped to pdmssd's form."""


class ForeignKey:
    """One OpenPCDet key pdmssd accepts.

    Args:
        path: dotted path of the mapping holding the key (e.g. ``'MODEL.BACKBONE_3D.SA_CONFIG'``).
        key: the key.
        action: ``'ignored'`` or ``'mapped'``.
        note: what the key means in OpenPCDet and what pdmssd does instead (doc and warning text).
        accept: ignored keys: ``value -> bool``, True when the value asks for what pdmssd does anyway.
        convert: mapped keys: ``(section dict, where) -> section dict`` in pdmssd form (raises ConfigError).
        applies: ``section dict -> bool``: the entry only fires when the key's value is in OpenPCDet's form
            (default: whenever the key is present).
    """

    def __init__(self, path, key, action, note, accept=None, convert=None, applies=None):
        self.path, self.key, self.action, self.note = path, key, action, note
        self.accept, self.convert, self.applies = accept, convert, applies


# ----------------------------------------------------------------------------------------- value helpers
def _is_nested(values):
    return isinstance(values, (list, tuple)) and any(isinstance(v, (list, tuple)) for v in values)


def _all_equal_to(target):
    def check(values):
        return isinstance(values, (list, tuple)) and all(
            (v == target) or (isinstance(v, (list, tuple)) and all(x == target for x in v)) for v in values)
    return check


def _single(entry, where, what, empty):
    """OpenPCDet's per-layer list ``[x]`` -> x; ``[]`` -> ``empty``; several entries are not supported."""
    if not isinstance(entry, (list, tuple)):
        return entry
    if len(entry) == 0:
        return empty
    if len(entry) > 1:
        raise ConfigError(f'{where}: {what} {list(entry)} samples several point ranges / methods in one layer; '
                          f'pdmssd supports one per layer')
    return entry[0]


def _npoint_list(sa, where):
    ctr = list(sa.get('CTR_INDEX', []))
    out = []
    for k, entry in enumerate(sa['NPOINT_LIST']):
        n = _single(entry, f'{where}.NPOINT_LIST[{k}]', 'NPOINT_LIST entry', -1)
        # A layer with CTR_INDEX takes its centres from another entry; OpenPCDet ignores its npoint.
        out.append(-1 if k < len(ctr) and ctr[k] != -1 else n)
    return {**sa, 'NPOINT_LIST': out}


def _sample_method_list(sa, where):
    methods = [_single(m, f'{where}.SAMPLE_METHOD_LIST[{k}]', 'SAMPLE_METHOD_LIST entry', 'none')
               for k, m in enumerate(sa['SAMPLE_METHOD_LIST'])]
    return {**sa, 'SAMPLE_METHOD_LIST': methods}


def _gather_only_aggregation(sa):
    radii = sa.get('RADIUS_LIST', [])
    agg = sa.get('AGGREGATION_MLPS', [])
    if not isinstance(radii, (list, tuple)) or not isinstance(agg, (list, tuple)):
        return False
    return any(k < len(radii) and not radii[k] and m for k, m in enumerate(agg))


def _drop_gather_only_aggregation(sa, where):
    radii = sa['RADIUS_LIST']
    agg = [[] if k < len(radii) and not radii[k] else m for k, m in enumerate(sa['AGGREGATION_MLPS'])]
    return {**sa, 'AGGREGATION_MLPS': agg}


def _assign_method(tc, where):
    am = dict(tc['ASSIGN_METHOD'])
    expect = {'NAME': 'extend_gt', 'ASSIGN_TYPE': 'centers_origin', 'FG_PC_IGNORE': False}
    for k, v in am.items():
        if k == 'EXTRA_WIDTH':
            continue
        if k not in expect:
            known = sorted(list(expect) + ['EXTRA_WIDTH'])
            raise ConfigError(f'{where}.ASSIGN_METHOD: unknown key {k!r}{did_you_mean(k, known)}; known: {known}')
        if v != expect[k]:
            raise ConfigError(f'{where}.ASSIGN_METHOD.{k} = {v!r} is not supported: pdmssd assigns vote targets '
                              f'as {expect}')
    out = {k: v for k, v in tc.items() if k != 'ASSIGN_METHOD'}
    if 'EXTRA_WIDTH' in am:
        out['VOTE_EXTRA_WIDTH'] = am['EXTRA_WIDTH']
    return out


def _rename(old, new):
    def convert(section, where):
        if new in section:
            raise ConfigError(f'{where}: both {old!r} (OpenPCDet spelling) and {new!r} are given; keep one')
        return {(new if k == old else k): v for k, v in section.items()}
    return convert


_VOXEL_PROCESSORS = ('transform_points_to_voxels', 'transform_points_to_voxels_placeholder')


def _has_voxel_processor(procs):
    return isinstance(procs, (list, tuple)) and any(
        isinstance(p, dict) and p.get('NAME') in _VOXEL_PROCESSORS for p in procs)


def _drop_voxel_processors(dc, where):
    return {**dc, 'DATA_PROCESSOR': [p for p in dc['DATA_PROCESSOR']
                                     if not (isinstance(p, dict) and p.get('NAME') in _VOXEL_PROCESSORS)]}


_SA = 'MODEL.BACKBONE_3D.SA_CONFIG'
_HEAD = 'MODEL.POINT_HEAD'
_CODER = 'MODEL.POINT_HEAD.TARGET_CONFIG.BOX_CODER_CONFIG'
_LOSS = 'MODEL.POINT_HEAD.LOSS_CONFIG'

OPENPCDET_KEYS = [
    ForeignKey('DATA_CONFIG', 'DATA_PROCESSOR', 'mapped',
               "entries 'transform_points_to_voxels' (and its placeholder) are dropped: the point-based models "
               'take the points, not voxels', convert=_drop_voxel_processors,
               applies=lambda dc: _has_voxel_processor(dc['DATA_PROCESSOR'])),
    ForeignKey(_SA, 'AGGREGATION_MLPS', 'mapped',
               'in an SA_CONFIG in OpenPCDet form (nested NPOINT_LIST), an entry on a gather-only layer (RADIUS_LIST '
               '[]) becomes []: OpenPCDet builds no aggregation layer there (in pdmssd form it is an error)',
               convert=_drop_gather_only_aggregation,
               applies=lambda sa: _is_nested(sa.get('NPOINT_LIST')) and _gather_only_aggregation(sa)),
    ForeignKey(_SA, 'NPOINT_LIST', 'mapped',
               'per-layer lists [[4096], ..., [-1], [256]] -> plain ints; a layer with CTR_INDEX (its centres are '
               'another entry) gets -1, as OpenPCDet ignores its npoint', convert=_npoint_list,
               applies=lambda sa: _is_nested(sa['NPOINT_LIST'])),
    ForeignKey(_SA, 'SAMPLE_METHOD_LIST', 'mapped',
               "per-layer lists [['D-FPS'], ..., []] -> plain strings, [] -> 'none'",
               convert=_sample_method_list, applies=lambda sa: _is_nested(sa['SAMPLE_METHOD_LIST'])),
    ForeignKey(_SA, 'SAMPLE_RANGE_LIST', 'ignored',
               'per-layer index ranges to sample from; only [-1] (the whole point set) is supported',
               accept=_all_equal_to(-1)),
    ForeignKey(_SA, 'DILATED_GROUP', 'ignored', 'dilated ball query (ring between radii); only False is supported',
               accept=_all_equal_to(False)),
    ForeignKey(_SA, 'SAVE_SAMPLE_LIST', 'ignored', 'debug dump of the sampled points to a fixed path'),
    ForeignKey(_HEAD, 'CLASS_AGNOSTIC', 'ignored', 'one logit for all classes; only False is supported',
               accept=lambda v: v is False),
    ForeignKey(_HEAD, 'USE_POINT_FEATURES_BEFORE_FUSION', 'ignored',
               'head input from a PFE stage before fusion; a point-only detector has none (False only)',
               accept=lambda v: v is False),
    ForeignKey(f'{_HEAD}.TARGET_CONFIG', 'INS_AWARE_ASSIGN', 'ignored',
               'SA-layer instance targets; pdmssd always assigns them (True only)', accept=lambda v: v is True),
    ForeignKey(f'{_HEAD}.TARGET_CONFIG', 'ASSIGN_METHOD', 'mapped',
               "vote-target assignment: EXTRA_WIDTH -> VOTE_EXTRA_WIDTH; NAME must be 'extend_gt', ASSIGN_TYPE "
               "'centers_origin', FG_PC_IGNORE False", convert=_assign_method),
    ForeignKey(_CODER, 'angle_bin_num', 'mapped', '-> ANGLE_BIN_NUM',
               convert=_rename('angle_bin_num', 'ANGLE_BIN_NUM')),
    ForeignKey(_CODER, 'bin_size', 'mapped', '-> ANGLE_BIN_NUM (the key the reference coder actually reads)',
               convert=_rename('bin_size', 'ANGLE_BIN_NUM')),
    ForeignKey(_CODER, 'use_mean_size', 'mapped', '-> USE_MEAN_SIZE',
               convert=_rename('use_mean_size', 'USE_MEAN_SIZE')),
    ForeignKey(_CODER, 'mean_size', 'mapped', '-> MEAN_SIZE', convert=_rename('mean_size', 'MEAN_SIZE')),
    ForeignKey(_LOSS, 'LOSS_CLS', 'ignored', "centre classification loss; 'WeightedCrossEntropy' (per-class sigmoid "
               'BCE) is what pdmssd computes', accept=lambda v: v == 'WeightedCrossEntropy'),
    ForeignKey(_LOSS, 'LOSS_INS', 'ignored', "SA instance loss; 'WeightedCrossEntropy' (per-class sigmoid BCE) is "
               'what pdmssd computes', accept=lambda v: v == 'WeightedCrossEntropy'),
    ForeignKey(_LOSS, 'LOSS_REG', 'ignored', "box residual loss; 'WeightedSmoothL1Loss' is what pdmssd computes",
               accept=lambda v: v == 'WeightedSmoothL1Loss'),
    ForeignKey(_LOSS, 'LOSS_VOTE_TYPE', 'ignored', "'none' selects the default per-class vote loss in the reference, "
               'which pdmssd computes', accept=lambda v: v == 'none'),
    ForeignKey(_LOSS, 'SAMPLE_METHOD_LIST', 'ignored', "a copy of the backbone's list; the head reads the backbone's"),
    ForeignKey(_LOSS, 'IOU3D_REGULARIZATION', 'ignored', 'IoU branch loss; IA-SSD has no IoU branch (False only)',
               accept=lambda v: v is False),
]


# ----------------------------------------------------------------------------------------- application
def _normalise(where):
    """'cfg.DATA_CONFIG.DATA_PROCESSOR[2]' -> 'DATA_CONFIG.DATA_PROCESSOR[]'."""
    where = re.sub(r'\[\d+\]', '[]', str(where))
    return where[len('cfg.'):] if where.startswith('cfg.') else where


def _matches(path, where):
    w = _normalise(where)
    return w == path or w.endswith('.' + path)


def entries_at(where):
    """The table entries for the mapping at ``where``."""
    return [e for e in OPENPCDET_KEYS if _matches(e.path, where)]


def translate(cfg, where):
    """``cfg`` (one mapping at ``where``) with the table's keys ignored or mapped, warning once per key.
    Returns ``cfg`` itself when nothing applies."""
    for entry in entries_at(where):
        if entry.key not in cfg:
            continue
        value = cfg[entry.key]
        if entry.applies is not None and not entry.applies(cfg):
            continue
        if entry.action == 'ignored':
            if entry.accept is not None and not entry.accept(value):
                raise ConfigError(f'{where}.{entry.key} = {value!r}: this OpenPCDet setting is not supported by '
                                  f'pdmssd ({entry.note})')
            cfg = {k: v for k, v in cfg.items() if k != entry.key}
        else:
            cfg = entry.convert(dict(cfg), where)
        warnings.warn(f'{where}.{entry.key}: OpenPCDet key {entry.action} ({entry.note})', OpenPCDetKeyWarning,
                      stacklevel=2)
    return cfg


def reference_lines():
    """Markdown table of :data:`OPENPCDET_KEYS` (for docs/config_reference.md)."""
    lines = ['| where | key | action | what pdmssd does |', '|---|---|---|---|']
    for e in OPENPCDET_KEYS:
        lines.append(f'| `{e.path}` | `{e.key}` | {e.action} | {e.note} |')
    return lines
