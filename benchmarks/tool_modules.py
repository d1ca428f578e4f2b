"""The command-line scripts of ``tools/`` as modules, for benchmarks that run them in their own process.

Each is loaded from its file under a private module name (``pdmssd_tool_<name>``), so that a script never shadows
a module of the same name (``test``, ``train``, ``export``) and ``tools/`` need not be on ``sys.path``.
"""
import importlib.util
import os

TOOLS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'tools')


def load_tool(name):
    """``tools/<name>.py`` as a fresh module."""
    spec = importlib.util.spec_from_file_location(f'pdmssd_tool_{name}', os.path.join(TOOLS, f'{name}.py'))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
