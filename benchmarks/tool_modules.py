"""The command-line scripts of ``tools/`` as modules, for benchmarks that run them in their own process
(``pdmssd.utils.scripts.load_script``: a private module name, ``tools/`` never on ``sys.path``)."""
import os

from pdmssd.utils.scripts import load_script

TOOLS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'tools')


def load_tool(name):
    """``tools/<name>.py`` as a fresh module."""
    return load_script(os.path.join(TOOLS, f'{name}.py'))
