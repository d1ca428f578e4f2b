"""YAML configs with OpenPCDet's look (UPPER_CASE keys, ``_BASE_CONFIG_``, ``--set``), without its traps.

* ``_BASE_CONFIG_`` may appear in any mapping. A relative path is tried relative to the file that contains it,
  then to the working directory (OpenPCDet's rule), then to that file's ancestor folders; the resolved path is
  logged. The including mapping overrides the base: mappings merge recursively, lists replace, except the root
  ``CUSTOM_IMPORTS``, which keeps the modules of every level (the union, bases' first).
* OpenPCDet / IA-SSD keys that pdmssd does not use as written are ignored or mapped, with one warning each, from
  the table in :mod:`pdmssd.config_compat`.
* Every configurable class declares the keys it accepts once, with default and meaning, in ``CONFIG_KEYS``
  (a dict of :class:`Key`, :mod:`pdmssd.config_keys`). :func:`resolve_keys` fills defaults and rejects unknown or
  misspelled keys, naming the key, a close match and the allowed keys.
* The root key ``CUSTOM_IMPORTS`` lists module names (from the working directory or ``PYTHONPATH``) imported
  before the tree is resolved, so classes they register (a new neck, head, ...) and their ``CONFIG_KEYS`` are
  known; it is saved with the resolved config, so ``cfg.yaml`` and checkpoints rebuild the same model. A YAML file
  the user names is imported from; a config read from a checkpoint imports nothing unless asked
  (``allow_imports``), as importing runs code (docs/extending.md).
* :func:`load_config` resolves the whole tree through the registries, applies ``--set`` pairs with type
  checking against the resolved values, and validates again; :func:`save_config` writes the result.
"""
import logging
import os
import sys
import tempfile

import yaml

# the key declarations, re-exported: configurable classes import Key, REQUIRED and resolve_keys from here
from pdmssd.config_keys import REQUIRED, Key, _type_name, keys_reference, resolve_keys, resolve_module  # noqa: F401
from pdmssd.errors import ConfigError, did_you_mean
from pdmssd.registry import check_module_names, import_custom_modules

BASE_KEY = '_BASE_CONFIG_'
IMPORTS_KEY = 'CUSTOM_IMPORTS'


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
