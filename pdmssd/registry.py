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
            if key in self._entries and self._entries[key] is not obj:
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


def import_submodules(package_name, package_path):
    """Import every module of a package (not its subpackages), in name order, so their decorators register.

    Call it from the package's ``__init__``: ``import_submodules(__name__, __path__)``. Returns the module names.
    """
    names = sorted(m.name for m in pkgutil.iter_modules(package_path) if not m.ispkg)
    for name in names:
        importlib.import_module(f'{package_name}.{name}')
    return names


def import_custom_modules(names, source='config'):
    """Import the ``CUSTOM_IMPORTS`` modules, so the classes they register are known. Returns their names.

    They are looked for on ``sys.path`` (``PYTHONPATH`` included) with the working directory added: a tool run
    as a script has its own folder there, not the working directory. ``source`` (the YAML file or checkpoint)
    is named in errors.
    """
    if names is None:
        return []
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) and n for n in names):
        raise ConfigError(f'{source}: CUSTOM_IMPORTS must be a list of module names, got {names!r}')
    cwd = os.getcwd()
    if '' not in sys.path and cwd not in sys.path:
        sys.path.append(cwd)      # last: the working directory must not shadow installed packages
    for name in names:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name is not None and (name == err.name or name.startswith(err.name + '.')):
                raise ConfigError(f'{source}: CUSTOM_IMPORTS module {name!r} not found (looked in the working '
                                  f'directory {cwd} and on PYTHONPATH / sys.path)') from None
            raise ConfigError(f'{source}: CUSTOM_IMPORTS module {name!r} failed to import: {err}') from err
    return list(names)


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
