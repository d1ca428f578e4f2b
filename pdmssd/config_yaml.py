"""The YAML side of pdmssd configs: reading a file with its ``_BASE_CONFIG_`` chain (bases found, merged, with
``CUSTOM_IMPORTS`` kept from every level), a bounded safe YAML load, ``--set KEY VALUE`` pairs typed against the
resolved tree, and writing a resolved config back. :mod:`pdmssd.config` declares and validates the keys and
re-exports the public functions here (``load_yaml``, ``apply_set_list``, ``to_plain``, ``save_config``).
"""
import logging
import os
import tempfile

import yaml

from pdmssd.errors import ConfigError, did_you_mean
from pdmssd.registry import check_module_names

BASE_KEY = '_BASE_CONFIG_'
IMPORTS_KEY = 'CUSTOM_IMPORTS'
logger = logging.getLogger('pdmssd.config')   # the config loader's log, whichever module writes it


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
        logger.info(f'{path}: {BASE_KEY} {rel!r} -> {found}')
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
                    from pdmssd.config import root_sections   # (the declared sections; config imports us)
                    known = set(root_sections()) | {BASE_KEY}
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
        raise ConfigError(f'{path}: the top level must be a mapping, got {type(data).__name__}')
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
