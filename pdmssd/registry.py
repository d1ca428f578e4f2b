"""One small registry class and the project's registries.

A registry maps a config ``NAME`` to a class (or factory). Modules register themselves at import time
with a decorator; ``pdmssd.models`` and ``pdmssd.datasets`` import every submodule explicitly, so all
names exist as soon as those packages are imported.

Contract of every registry: ``REG.build(cfg, *args, **kwargs)`` calls ``cls(cfg, *args, **kwargs)``
where ``cls = REG.get(cfg[REG.name_key])``; the class validates ``cfg`` against its ``CONFIG_KEYS``.
"""
import difflib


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


DETECTORS = Registry('DETECTORS')
BACKBONES = Registry('BACKBONES')
NECKS = Registry('NECKS')
HEADS = Registry('HEADS')
DATASETS = Registry('DATASETS', name_key='DATASET')
AUGMENTORS = Registry('AUGMENTORS')
PROCESSORS = Registry('PROCESSORS')

REGISTRIES = {r.name: r for r in (DETECTORS, BACKBONES, NECKS, HEADS, DATASETS, AUGMENTORS, PROCESSORS)}
