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
  checking against the resolved values, and validates again; :func:`save_config` writes the result.
"""
import copy
import logging
import math
import os
import re
import sys
import tempfile

import yaml
from easydict import EasyDict

from pdmssd import config_compat
from pdmssd.errors import ConfigError, did_you_mean
from pdmssd.registry import REGISTRIES, check_module_names, import_custom_modules, log_overridden_defaults

BASE_KEY = '_BASE_CONFIG_'
IMPORTS_KEY = 'CUSTOM_IMPORTS'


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


# ----------------------------------------------------------------------------------------- YAML files
def _deep_merge(base, over):
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _deep_merge(base[k], v) if k in base else v
        return out
    return over


def _merge_level(base, over):
    """``over`` merged onto the ``_BASE_CONFIG_`` content ``base``; ``CUSTOM_IMPORTS`` of both are kept (union, in
    order): a variant built on a YAML that imports modules still needs them."""
    out = _deep_merge(base, over)
    if isinstance(base.get(IMPORTS_KEY), list) and isinstance(over.get(IMPORTS_KEY), list):
        out[IMPORTS_KEY] = list(dict.fromkeys(base[IMPORTS_KEY] + over[IMPORTS_KEY]))
    return out


def _base_candidates(rel, base_dir):
    """Where a relative ``_BASE_CONFIG_`` is looked for, in order: the including file's folder, the working
    directory (OpenPCDet's rule: its paths are relative to ``tools/``), then the folders above the including file
    (so an OpenPCDet-layout ``cfgs/...`` path also works from any working directory)."""
    dirs = [base_dir, os.getcwd()]
    d = os.path.dirname(base_dir)
    while True:
        dirs.append(d)
        parent = os.path.dirname(d)
        if parent == d:
            break
        d = parent
    out = []
    for folder in dirs:
        cand = os.path.normpath(os.path.join(folder, rel))
        if cand not in out:
            out.append(cand)
    return out


def _find_base(rel, base_dir):
    if os.path.isabs(rel):
        return rel if os.path.isfile(rel) else None, [rel]
    tried = []
    for cand in _base_candidates(rel, base_dir):
        tried.append(cand)
        if os.path.isfile(cand):
            return cand, tried
    return None, tried


def _expand_bases(node, path, chain):
    if isinstance(node, list):
        return [_expand_bases(v, path, chain) for v in node]
    if not isinstance(node, dict):
        return node
    node = {k: _expand_bases(v, path, chain) for k, v in node.items()}
    if BASE_KEY not in node:
        return node
    bases = node.pop(BASE_KEY)
    merged = {}
    for rel in (bases if isinstance(bases, list) else [bases]):
        found, tried = _find_base(str(rel), os.path.dirname(path))
        if found is None:
            raise ConfigError(f'{path}: {BASE_KEY} {rel!r} not found; tried {tried}')
        if found in chain:
            raise ConfigError(f'{path}: {BASE_KEY} cycle: {" -> ".join(chain + (found,))}')
        logging.getLogger(__name__).info(f'{path}: {BASE_KEY} {rel!r} -> {found}')
        merged = _merge_level(merged, load_yaml(found, chain + (found,)))
    return _merge_level(merged, node)


# YAML aliases (``*name``) share one parsed node, but every copy made later (bases merged, defaults filled, the
# config saved) expands them: nine nested levels of nine aliases are 387 M values from a 20-line file. A shipped
# config has a few hundred values.
MAX_YAML_VALUES = 100_000


def _count_values(node, sizes, source):
    """Values under a composed YAML node with aliases followed (scalars, sequences and mappings, keys included),
    memoised per node in ``sizes`` so that an aliased node costs once: linear in the size of the file."""
    key = id(node)
    if key in sizes:
        if sizes[key] is None:                # still being counted: the node contains itself
            raise ConfigError(f'{source}: recursive YAML alias at line {node.start_mark.line + 1}')
        return sizes[key]
    sizes[key] = None
    kids = ([c for kv in node.value for c in kv] if isinstance(node, yaml.MappingNode) else
            node.value if isinstance(node, yaml.SequenceNode) else ())
    sizes[key] = 1 + sum(_count_values(c, sizes, source) for c in kids)
    return sizes[key]


def _safe_load(stream, source):
    """``yaml.safe_load`` that builds nothing before counting the values the document expands to: above
    MAX_YAML_VALUES (or for a recursive alias) it raises ConfigError naming ``source`` and the top-level key that
    holds most of them."""
    loader = yaml.SafeLoader(stream)
    try:
        try:
            root = loader.get_single_node()
            sizes = {}
            if root is not None and _count_values(root, sizes, source) > MAX_YAML_VALUES:
                where = ''
                if isinstance(root, yaml.MappingNode) and root.value:
                    k, v = max(root.value, key=lambda kv: sizes[id(kv[1])])
                    known = set(root_sections()) | {'_BASE_CONFIG_'}
                    if k.value not in known:     # a misspelled / foreign key is the first thing to report
                        raise ConfigError(f'{source}: unknown key {k.value!r} at line {k.start_mark.line + 1}'
                                          f'{did_you_mean(k.value, known)}; root keys: {sorted(known)} (its '
                                          f'aliases also expand to {sizes[id(v)]} values)')
                    where = f' (most under {k.value!r}, line {v.start_mark.line + 1})'
                raise ConfigError(f'{source}: the YAML expands to {sizes[id(root)]} values with its aliases followed'
                                  f'{where}, more than {MAX_YAML_VALUES}; a config has a few hundred (nested aliases?)')
        except RecursionError:
            raise ConfigError(f'{source}: YAML nested too deeply') from None
        return None if root is None else loader.construct_document(root)
    finally:
        loader.dispose()


def load_yaml(path, _chain=None):
    """Read one YAML file and expand its ``_BASE_CONFIG_`` entries. Returns plain dicts.

    Raises ConfigError naming the file for invalid YAML, a non-mapping top level, or aliases that expand to
    more than MAX_YAML_VALUES values."""
    path = os.path.abspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f'config file not found: {path}')
    with open(path) as f:
        try:
            data = _safe_load(f, path)
        except yaml.YAMLError as err:
            raise ConfigError(f'{path}: invalid YAML: {err}') from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f'{path}: the top level must be a mapping, got {_type_name(data)}')
    if IMPORTS_KEY in data:          # checked here, so that the error names the file of the chain that lists it
        check_module_names(data[IMPORTS_KEY], path)
    return _expand_bases(data, path, _chain or (path,))


# ----------------------------------------------------------------------------------------- --set
def _parse_text(text):
    if not isinstance(text, str):
        return text
    try:
        value = _safe_load(text, f'--set value {text[:40]!r}')
    except yaml.YAMLError:
        return text
    if isinstance(value, str):       # YAML 1.1 reads '1e-3' as a string
        try:
            return float(text)
        except ValueError:
            return value
    return value


def _coerce(new, old, path, raw):
    def bad(expect):
        return ConfigError(f'--set {path}: expected {expect} (current value {old!r}), got {raw!r}')
    if old is None:
        return new
    if isinstance(old, bool):
        if not isinstance(new, bool):
            raise bad('true/false')
        return new
    if isinstance(old, int):
        if isinstance(new, bool) or not isinstance(new, (int, float)) or int(new) != new:
            raise bad('an integer')
        return int(new)
    if isinstance(old, float):
        if isinstance(new, bool) or not isinstance(new, (int, float)):
            raise bad('a number')
        return float(new)
    if isinstance(old, str):
        return raw if isinstance(raw, str) else str(new)
    if isinstance(old, (list, tuple)):
        if not isinstance(new, list):
            raise bad('a list such as [1, 2]')
        nums = old and all(isinstance(o, (int, float)) and not isinstance(o, bool) for o in old)
        if nums and not all(isinstance(n, (int, float)) and not isinstance(n, bool) for n in new):
            raise bad('a list of numbers')
        return new
    if isinstance(old, dict):
        if not isinstance(new, dict):
            raise bad('a mapping such as {A: 1}')
        return new
    return new


def _pairs(set_list):
    items = list(set_list or [])
    pairs = []
    i = 0
    while i < len(items):
        if '=' in items[i] and not items[i].startswith('='):
            path, _, value = items[i].partition('=')
            pairs.append((path, value))
            i += 1
        elif i + 1 < len(items):
            pairs.append((items[i], items[i + 1]))
            i += 2
        else:
            raise ConfigError(f'--set {items[i]}: missing value (use --set A.B.C VALUE)')
    return pairs


def apply_set_list(cfg, set_list):
    """Apply ``['A.B.C', 'value', ...]`` (or ``'A.B.C=value'``) to ``cfg`` in place, type-checked."""
    for path, raw in _pairs(set_list):
        keys = path.split('.')
        node, seen = cfg, []
        for k in keys:
            if isinstance(node, list):
                if not k.lstrip('-').isdigit() or not -len(node) <= int(k) < len(node):
                    raise ConfigError(f'--set {path}: {".".join(seen)} is a list of {len(node)}; '
                                      f'{k!r} is not a valid index')
                k = int(k)
            elif not isinstance(node, dict) or k not in node:
                where = '.'.join(seen) or 'the root'
                options = list(node) if isinstance(node, dict) else []
                raise ConfigError(f'--set {path}: unknown key {k!r} under {where}'
                                  f'{did_you_mean(k, options)}; keys there: {sorted(map(str, options))}')
            parent, last = node, k
            node = node[k]
            seen.append(str(k))
        parent[last] = _coerce(_parse_text(raw), node, path, raw)
    return cfg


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


def to_plain(obj):
    """EasyDict/tuple tree -> plain dict/list tree (for YAML/JSON dumps and checkpoints)."""
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if hasattr(obj, 'item') and callable(obj.item) and getattr(obj, 'ndim', 1) == 0:
        return obj.item()
    return obj


def save_config(cfg, path):
    """Write the resolved config as YAML, atomically (a crash leaves no half-written file)."""
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix='.tmp')
    with os.fdopen(fd, 'w') as f:
        yaml.safe_dump(to_plain(cfg), f, sort_keys=False, default_flow_style=None)
    os.replace(tmp, path)
    return path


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
