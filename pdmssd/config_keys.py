"""Config keys: each configurable class declares the keys it accepts once, with default and meaning, in
``CONFIG_KEYS`` (a dict of :class:`Key`); :func:`resolve_keys` checks a config mapping against them (types, choices,
bounds, lengths, nested schemas and registry modules), fills the defaults and rejects unknown or misspelled keys,
naming the key, a close match and the allowed keys; :func:`keys_reference` documents them
(docs/config_reference.md). Loading YAML, ``_BASE_CONFIG_`` and ``--set`` live in :mod:`pdmssd.config`."""
import copy
import math
import re

from easydict import EasyDict

from pdmssd import config_compat
from pdmssd.errors import ConfigError, did_you_mean
from pdmssd.registry import REGISTRIES, log_overridden_defaults

class _Required:
    def __repr__(self):
        return 'REQUIRED'


REQUIRED = _Required()


class Key:
    """Declaration of one config key.

    Args:
        default: value used when the key is absent; ``REQUIRED`` makes it mandatory.
        doc: what the key means (shown in errors and in the generated reference).
        choices: allowed values, if the key is an enumeration.
        schema: dict of ``Key`` for a nested mapping (missing -> filled from the schema's defaults).
        each: dict of ``Key`` that every element of a list of mappings is checked against.
        module: registry name (e.g. ``'BACKBONES'``): the value is a sub-module config checked against the
            ``CONFIG_KEYS`` of the class it names (``None`` allowed when the default is ``None``).
        each_module: registry name for a list of sub-module configs.
        types: explicit allowed Python types; otherwise inferred from ``default``.
        bounds: interval a number (or every number of a list) must lie in, written as in mathematics: ``'[0, 1]'``,
            ``'(0, inf)'``, ``'[1, inf)'``. NaN is refused for every key, with or without bounds.
        length: number of entries a list value must have.
    """

    def __init__(self, default=None, doc='', choices=None, schema=None, each=None, module=None,
                 each_module=None, types=None, bounds=None, length=None):
        self.default = default
        self.doc = doc
        self.choices = list(choices) if choices is not None else None
        self.schema = schema
        self.each = each
        self.module = module
        self.each_module = each_module
        self.types = types
        self.bounds = bounds
        self.interval = _parse_bounds(bounds)
        self.length = length

    def __repr__(self):
        return f'Key({self.default!r}, {self.doc!r})'


def _type_name(v):
    return type(v).__name__


_BOUNDS = re.compile(r'([\[(])\s*([^,\s]+)\s*,\s*([^,\s]+)\s*([\])])')


def _parse_bounds(text):
    """``'[0, 1)'`` -> ``(0.0, 1.0, False, True)``: low, high, low excluded, high excluded. None -> None."""
    if text is None:
        return None
    m = _BOUNDS.fullmatch(text)
    try:
        lo, hi = float(m[2]), float(m[3])
    except (TypeError, ValueError):
        raise ValueError(f"Key bounds {text!r}: write an interval such as '[0, 1]' or '(0, inf)'") from None
    return lo, hi, m[1] == '(', m[4] == ')'


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_numbers(value, key, where):
    """NaN anywhere in a number or a (nested) list of them, a number outside ``key.bounds``, a non-number where
    bounds are declared, a list of another length than ``key.length``: ConfigError naming ``where``."""
    if isinstance(value, (list, tuple)):
        if key.length is not None and len(value) != key.length:
            raise ConfigError(f'{where}: expected {key.length} values, got {len(value)}: {value!r} ({key.doc})')
        for i, v in enumerate(value):
            _check_numbers(v, Key(bounds=key.bounds), f'{where}[{i}]')
        return
    if not _is_number(value):
        if key.interval is not None and value is not None:
            raise ConfigError(f'{where}: expected a number in {key.bounds}, got {_type_name(value)} {value!r}')
        return
    if math.isnan(value):
        raise ConfigError(f'{where}: nan is not a valid value ({key.doc})')
    if key.interval is not None:
        lo, hi, lo_open, hi_open = key.interval
        if value < lo or value > hi or (lo_open and value == lo) or (hi_open and value == hi):
            raise ConfigError(f'{where}: {value!r} is outside {key.bounds} ({key.doc})')


def _allowed_types(key):
    if key.types is not None:
        return tuple(key.types)
    d = key.default
    if d is None or d is REQUIRED:
        return None
    if isinstance(d, bool):
        return (bool,)
    if isinstance(d, int):
        return (int,)
    if isinstance(d, float):
        return (int, float)
    if isinstance(d, str):
        return (str,)
    if isinstance(d, (list, tuple)):
        return (list, tuple)
    if isinstance(d, dict):
        return (dict,)
    return None


def _check_value(value, key, where):
    if value is None and key.default is None and key.schema is None:
        return None
    if key.module is not None:
        return resolve_module(value, key.module, where)
    if key.each_module is not None:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{where}: expected a list of module configs, got {_type_name(value)}')
        return [resolve_module(v, key.each_module, f'{where}[{i}]') for i, v in enumerate(value)]
    if key.schema is not None:
        return resolve_keys({} if value is None else value, key.schema, where)
    if key.each is not None:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{where}: expected a list of mappings, got {_type_name(value)}')
        return [resolve_keys(v, key.each, f'{where}[{i}]') for i, v in enumerate(value)]
    types = _allowed_types(key)
    if types is not None and value is not None:
        bad_bool = isinstance(value, bool) and bool not in types
        if bad_bool or not isinstance(value, types):
            raise ConfigError(f'{where}: expected {"/".join(t.__name__ for t in types)}, got '
                              f'{_type_name(value)} {value!r} ({key.doc})')
    if key.choices is not None and value not in key.choices:
        raise ConfigError(f'{where}: {value!r} is not one of {key.choices}{did_you_mean(value, key.choices)}')
    _check_numbers(value, key, where)
    return value


def resolve_keys(cfg, keys, where='config', allow=('NAME',)):
    """Check ``cfg`` against the declared ``keys`` and return an EasyDict with every default filled in.

    Args:
        cfg: mapping (or None, read as empty).
        keys: dict name -> :class:`Key`.
        where: dotted path of ``cfg`` used in error messages.
        allow: extra keys passed through unchecked (the registry's name key).
    OpenPCDet keys listed in ``pdmssd.config_compat.OPENPCDET_KEYS`` are ignored or mapped first (one warning each).

    Raises:
        ConfigError: unknown key (with a close match and the allowed keys), missing required key,
            wrong type or value outside ``choices``.
    """
    cfg = {} if cfg is None else cfg
    if not isinstance(cfg, dict):
        raise ConfigError(f'{where}: expected a mapping, got {_type_name(cfg)} {cfg!r}')
    cfg = config_compat.translate(cfg, where)
    for k in cfg:
        if k not in keys and k not in allow:
            known = list(keys) + [e.key for e in config_compat.entries_at(where)]
            raise ConfigError(f'{where}: unknown key {k!r}{did_you_mean(k, known)}; '
                              f'allowed keys: {sorted(keys)}')
    out = EasyDict()
    for k in allow:
        if k in cfg:
            out[k] = cfg[k]
    for k, key in keys.items():
        if k in cfg:
            value = cfg[k]
        elif key.default is REQUIRED:
            raise ConfigError(f'{where}.{k} is required: {key.doc}')
        else:
            value = copy.deepcopy(key.default)
        out[k] = _check_value(value, key, f'{where}.{k}')
    return out


def resolve_module(cfg, registry, where):
    """Resolve a sub-module config against the ``CONFIG_KEYS`` of the class its name key selects."""
    reg = REGISTRIES[registry] if isinstance(registry, str) else registry
    if not isinstance(cfg, dict) or reg.name_key not in cfg:
        raise ConfigError(f'{where}: expected a mapping with a {reg.name_key!r} key selecting one of '
                          f'{reg.name} {reg.keys()}, got {cfg!r}')
    try:
        cls = reg.get(cfg[reg.name_key])
    except KeyError as err:
        raise ConfigError(f'{where}.{reg.name_key}: {err.args[0]}') from None
    keys = getattr(cls, 'CONFIG_KEYS', None)
    if keys is None:
        raise ConfigError(f'{where}: {cls.__name__} declares no CONFIG_KEYS')
    out = resolve_keys(cfg, keys, where, allow=(reg.name_key,))
    log_overridden_defaults(cls, cfg, out, where)
    return out


def keys_reference(keys, prefix=''):
    """Markdown lines documenting a ``CONFIG_KEYS`` dict (nested schemas indented by their path)."""
    lines = []
    for name, key in keys.items():
        full = f'{prefix}{name}'
        default = 'REQUIRED' if key.default is REQUIRED else repr(key.default)
        if key.module or key.each_module:
            default = f'config of a {key.module or key.each_module} entry'
        extra = f' Choices: {key.choices}.' if key.choices else ''
        extra += f' Range: {key.bounds}.' if key.bounds else ''
        extra += f' Length: {key.length}.' if key.length else ''
        lines.append(f'| `{full}` | `{default}` | {key.doc}{extra} |')
        for sub in (key.schema, key.each):
            if sub:
                lines += keys_reference(sub, prefix=full + ('[].' if sub is key.each else '.'))
    return lines
