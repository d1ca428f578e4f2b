"""One small registry class and the project's registries.

A registry maps a config ``NAME`` to a class (or factory). Modules register themselves at import time
with a decorator. The subpackages that hold registered modules (``pdmssd.models.backbones``, ``necks``, ``heads``,
``detectors``, ``pdmssd.datasets.augmentor``, ``processor``) import every module they contain with
:func:`import_submodules`, so a new file there registers itself without an ``__init__.py`` edit, and all names exist
as soon as ``pdmssd.models`` / ``pdmssd.datasets`` are imported. Modules outside the package are imported through
the root config key ``CUSTOM_IMPORTS`` (docs/extending.md).

Contract of every registry: ``REG.build(cfg, *args, **kwargs)`` calls ``cls(cfg, *args, **kwargs)``
where ``cls = REG.get(cfg[REG.name_key])``; the class validates ``cfg`` against its ``CONFIG_KEYS``.
"""
import difflib
import importlib
import keyword
import logging
import os
import pkgutil
import sys

from pdmssd.errors import ConfigError


class Registry:
    """Name -> class mapping with a "did you mean" error on a miss.

    Args:
        name: what the registry holds, used in messages (e.g. ``'NECKS'``).
        name_key: config key that selects the entry (``'NAME'``; ``'DATASET'`` for datasets).
    """

    def __init__(self, name, name_key='NAME'):
        self.name = name
        self.name_key = name_key
        self._entries = {}

    def register(self, name=None):
        """Decorator registering a class under ``name`` (default: its ``__name__``)."""
        def deco(obj):
            key = name or obj.__name__
            if key in self._entries and self._entries[key] is not obj and not _same_definition(self._entries[key], obj):
                raise KeyError(f"{key!r} is already registered in {self.name} "
                               f"(by {self._entries[key].__module__})")
            self._entries[key] = obj
            return obj
        return deco

    def get(self, name):
        """Return the entry registered as ``name``; KeyError naming close matches and all entries."""
        if name in self._entries:
            return self._entries[name]
        close = difflib.get_close_matches(str(name), list(self._entries), n=3, cutoff=0.5)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise KeyError(f"{name!r} is not in {self.name}{hint} available: {sorted(self._entries)}")

    def build(self, cfg, *args, **kwargs):
        """Instantiate ``get(cfg[name_key])(cfg, *args, **kwargs)``."""
        if cfg is None or self.name_key not in cfg:
            raise KeyError(f"{self.name}: config has no {self.name_key!r} key (got {cfg!r})")
        return self.get(cfg[self.name_key])(cfg, *args, **kwargs)

    def __contains__(self, name):
        return name in self._entries

    def keys(self):
        return sorted(self._entries)

    def __repr__(self):
        return f"Registry({self.name}: {self.keys()})"


def _same_definition(old, new):
    """True when ``new`` is the same class statement run again: its module was executed once more (a retry after an
    import that failed half-way, or ``importlib.reload``), so the new class replaces the old one."""
    where = [(getattr(old, a, None), getattr(new, a, None)) for a in ('__module__', '__qualname__')]
    return all(o is not None and o == n for o, n in where)


def import_submodules(package_name, package_path):
    """Import every module of a package (not its subpackages), in name order, so their decorators register.

    Call it from the package's ``__init__``: ``import_submodules(__name__, __path__)``. Returns the module names.
    """
    names = sorted(m.name for m in pkgutil.iter_modules(package_path) if not m.ispkg)
    for name in names:
        importlib.import_module(f'{package_name}.{name}')
    return names


# a file name given where a module name is wanted (``my_neck.py`` would import ``my_neck``, then look for ``py`` in it)
_FILE_SUFFIXES = ('.py', '.pyc', '.pyw', '.pyd', '.so', '.yaml', '.yml')


def check_module_names(names, source='config'):
    """The ``CUSTOM_IMPORTS`` value, checked before anything is imported: a list of absolute module names as written
    after ``import`` (``my_neck``, ``my_pkg.my_neck``). A file name, a path, a relative name (``.x``) or anything
    that is not dotted identifiers is a ConfigError naming ``source`` (the YAML file or checkpoint) and the key.
    Returns the names as a list (None -> [])."""
    where = f'{source}: CUSTOM_IMPORTS'
    if names is None:
        return []
    if not isinstance(names, (list, tuple)):
        raise ConfigError(f'{where} must be a list of module names such as [my_neck], got {names!r}')
    for name in names:
        if isinstance(name, str) and (name.endswith(_FILE_SUFFIXES) or '/' in name or '\\' in name):
            stem = os.path.splitext(os.path.basename(name.replace('\\', '/')))[0]
            raise ConfigError(f'{where}: {name!r} is a file name; the key takes module names as written after '
                              f'`import` (for my_neck.py in the working directory or on PYTHONPATH: {stem!r})')
        parts = name.split('.') if isinstance(name, str) else [None]
        if not all(isinstance(p, str) and p.isidentifier() and not keyword.iskeyword(p) for p in parts):
            raise ConfigError(f'{where}: {name!r} is not a module name; the key takes absolute module names as '
                              f'written after `import` (my_neck, my_pkg.my_neck): dotted identifiers, no leading '
                              f'dot')
    return list(names)


def import_custom_modules(names, source='config', allow=True):
    """Import the ``CUSTOM_IMPORTS`` modules, so the classes they register are known. Returns their names.

    They are looked for on ``sys.path`` (``PYTHONPATH`` included) with the working directory added: a tool run
    as a script has its own folder there, not the working directory. ``source`` (the YAML file or checkpoint)
    and the key are named in every error. ``allow=False`` (a config stored in a checkpoint): importing runs the
    module's code, so a module not imported yet is a ConfigError naming the modules and how to opt in, and nothing
    is imported. A module that fails to import leaves the registries as they were (so it can be fixed and imported
    again in the same process).
    """
    names = check_module_names(names, source)
    pending = [n for n in names if n not in sys.modules]
    if pending and not allow:
        raise ConfigError(f'{source}: its stored config names CUSTOM_IMPORTS {pending}; importing a module runs its '
                          f'code, and reading a checkpoint runs none unless you ask. If you trust {source}, pass '
                          f'--allow_ckpt_imports (tools/demo.py, tools/export.py) or Detector(..., '
                          f'allow_imports=True); or import the modules yourself first, or give your own config file '
                          f'(--cfg_file)')
    cwd = os.getcwd()
    if pending and '' not in sys.path and cwd not in sys.path:
        sys.path.append(cwd)      # last: the working directory must not shadow installed packages
    importlib.invalidate_caches()     # a module written since the process started is found
    for name in pending:
        entries = {reg: dict(reg._entries) for reg in REGISTRIES.values()}
        try:
            importlib.import_module(name)
        except (Exception, SystemExit) as err:
            for reg, before in entries.items():
                reg._entries = before
            if (isinstance(err, ModuleNotFoundError) and err.name is not None
                    and (name == err.name or name.startswith(err.name + '.'))):
                raise ConfigError(f'{source}: CUSTOM_IMPORTS module {name!r} not found (looked in the working '
                                  f'directory {cwd} and on PYTHONPATH / sys.path)') from None
            raise ConfigError(f'{source}: CUSTOM_IMPORTS module {name!r} failed to import: '
                              f'{type(err).__name__}: {err}') from err
    return names


_LOGGED_DEFAULTS = set()


def log_overridden_defaults(cls, cfg, resolved, where):
    """Warn (once per class, key and value) where a subclass changed the default of an inherited key but the
    config sets that key: the subclass default then never applies. The shipped YAMLs spell out every default,
    so a variant configured on one of them as ``_BASE_CONFIG_`` gets the base's value."""
    parent_keys = next((vars(b)['CONFIG_KEYS'] for b in cls.__mro__[1:] if 'CONFIG_KEYS' in vars(b)), None)
    if 'CONFIG_KEYS' not in vars(cls) or not parent_keys:
        return
    for name, key in cls.CONFIG_KEYS.items():
        base = parent_keys.get(name)
        if name not in cfg or base is None or key.default == base.default or resolved[name] == key.default:
            continue
        tag = (cls, name, repr(resolved[name]))
        if tag not in _LOGGED_DEFAULTS:
            _LOGGED_DEFAULTS.add(tag)
            logging.getLogger(__name__).warning(
                f'{where}.{name}: the config sets {resolved[name]!r}, so the default {key.default!r} of '
                f'{cls.__name__} (changed from {base.default!r}) does not apply; a _BASE_CONFIG_ that spells out '
                f'every default sets it too. Set the key in your YAML to choose.')


DETECTORS = Registry('DETECTORS')
BACKBONES = Registry('BACKBONES')
NECKS = Registry('NECKS')
HEADS = Registry('HEADS')
DATASETS = Registry('DATASETS', name_key='DATASET')
AUGMENTORS = Registry('AUGMENTORS')
PROCESSORS = Registry('PROCESSORS')

REGISTRIES = {r.name: r for r in (DETECTORS, BACKBONES, NECKS, HEADS, DATASETS, AUGMENTORS, PROCESSORS)}
