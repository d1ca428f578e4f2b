"""The config error type and its "did you mean" hint, below :mod:`pdmssd.config`, :mod:`pdmssd.registry` and
:mod:`pdmssd.config_compat` so that each of them imports it without importing the others."""
import difflib


class ConfigError(ValueError):
    """A config file, key or value is wrong; the message names it."""


def did_you_mean(name, options):
    """``" (did you mean 'A' or 'B'?)"`` for the close matches of ``name`` among ``options``, else ``''``."""
    close = difflib.get_close_matches(str(name), [str(o) for o in options], n=2, cutoff=0.5)
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ''
