"""The repository's command-line scripts (``tools/``, ``benchmarks/``) as modules.

A script is loaded from its file under a private module name (``pdmssd_tool_<name>`` for ``tools/``,
``pdmssd_bench_<name>`` for ``benchmarks/``), so that it never shadows a module of the same name (``test``,
``train``, ``export``) and its folder need not be on ``sys.path``.
"""
import importlib.util
import os

__all__ = ['load_script']

PREFIXES = {'tools': 'pdmssd_tool_', 'benchmarks': 'pdmssd_bench_'}


def load_script(path):
    """The script at ``path`` (``.../tools/<name>.py`` or ``.../benchmarks/<name>.py``) as a fresh module;
    FileNotFoundError naming the path when it is missing."""
    path = os.path.abspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'no script {path}')
    folder, name = os.path.basename(os.path.dirname(path)), os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(PREFIXES.get(folder, 'pdmssd_script_') + name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
