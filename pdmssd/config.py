"""YAML configs with OpenPCDet's look (UPPER_CASE keys, ``_BASE_CONFIG_``, ``--set``), without its traps.

* ``_BASE_CONFIG_`` may appear in any mapping. A relative path is tried relative to the file that contains it,
  then to the working directory (OpenPCDet's rule), then to that file's ancestor folders; the resolved path is
  logged. The including mapping overrides the base: mappings merge recursively, lists replace, except the root
  ``CUSTOM_IMPORTS``, which keeps the modules of every level (the union, bases' first).
* OpenPCDet / IA-SSD keys that pdmssd does not use as written are ignored or mapped, with one warning each, from
  the table in :mod:`pdmssd.config_compat`.
* Every configurable class declares the keys it accepts once, with default and meaning, in ``CONFIG_KEYS``
  (a dict of :class:`Key`). :func:`resolve_keys` fills defaults and rejects unknown or misspelled keys,
  naming the key, a close match and the allowed keys.
* The root key ``CUSTOM_IMPORTS`` lists module names (from the working directory or ``PYTHONPATH``) imported
  before the tree is resolved, so classes they register (a new neck, head, ...) and their ``CONFIG_KEYS`` are
  known; it is saved with the resolved config, so ``cfg.yaml`` and checkpoints rebuild the same model. A YAML file
  the user names is imported from; a config read from a checkpoint imports nothing unless asked
  (``allow_imports``), as importing runs code (docs/extending.md).
* :func:`load_config` resolves the whole tree through the registries, applies ``--set`` pairs with type
  checking against the resolved values, and validates again; :func:`save_config` writes the result. Reading the
  files (bases, the bounded YAML load) and the ``--set`` pairs are :mod:`pdmssd.config_yaml`'s.
"""
import copy
import math
import re
import sys

from easydict import EasyDict

from pdmssd import config_compat
from pdmssd.errors import ConfigError, did_you_mean
from pdmssd.registry import REGISTRIES, import_custom_modules, log_overridden_defaults
from pdmssd.config_yaml import BASE_KEY, IMPORTS_KEY, apply_set_list, load_yaml, save_config, to_plain  # noqa: F401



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


# ----------------------------------------------------------------------------------------- root sections
_SECTIONS = {
    IMPORTS_KEY: Key([], 'module names (as after `import`, not file names) imported before the config is '
                          'resolved, from the working directory or PYTHONPATH, e.g. [my_neck]: the classes they '
                          'register can be named in the config; a _BASE_CONFIG_ chain keeps those of every level '
                          '(docs/extending.md)', types=(list,)),
    'CLASS_NAMES': Key(REQUIRED, 'names of the detected classes; class id = position in this list + 1',
                       types=(list,)),
    'DATA_CONFIG': Key(REQUIRED, 'dataset, augmentation and data processing', module='DATASETS'),
    'MODEL': Key(REQUIRED, 'the detector', module='DETECTORS'),
}


_SECTION_MODULES = {name: __name__ for name in _SECTIONS}


def register_section(name, keys, doc=''):
    """Declare a root section (e.g. ``OPTIMIZATION``) with its keys."""
    _SECTIONS[name] = Key(schema=keys, doc=doc)
    _SECTION_MODULES[name] = sys._getframe(1).f_globals.get('__name__', '')   # who declared it


def root_sections(shipped_only=False):
    """The declared root sections (imports the packages that declare modules and sections). ``shipped_only``:
    only those the pdmssd package declares (not user code or tests)."""
    _import_declaring_packages()
    return {k: v for k, v in _SECTIONS.items()
            if not shipped_only or _SECTION_MODULES[k].split('.')[0] == 'pdmssd'}


def _import_declaring_packages():
    import importlib
    for mod in ('pdmssd.models', 'pdmssd.datasets', 'pdmssd.train'):
        importlib.import_module(mod)


def resolve_config(cfg, source='config', allow_imports=False):
    """Resolve a whole config tree: import its ``CUSTOM_IMPORTS``, then fill every section, module and default.
    ``source`` (file or checkpoint it came from) is named in import errors. ``allow_imports=False`` (a config that
    is not the user's own file, e.g. stored in a checkpoint): a module not imported yet is refused, naming it
    (:func:`pdmssd.registry.import_custom_modules`). Returns an EasyDict."""
    if isinstance(cfg, dict):
        import_custom_modules(cfg.get(IMPORTS_KEY), source, allow=allow_imports)
    return resolve_keys(cfg, root_sections(), where='cfg', allow=())


def load_config(path, set_list=None):
    """Load ``path`` (bases merged), import its ``CUSTOM_IMPORTS`` (the user named the file), fill every declared
    default, apply ``--set`` pairs, validate.

    Returns an EasyDict. ``--set`` is applied to the resolved tree (so declared defaults can be overridden),
    then the result is validated again.
    """
    cfg = resolve_config(load_yaml(path), source=path, allow_imports=True)
    if set_list:
        cfg = resolve_config(apply_set_list(cfg, set_list), source=path, allow_imports=True)
    return cfg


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
