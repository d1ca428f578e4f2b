"""One truth per concept: one DataLoader constructor and one data-loader worker initialiser, tools/test.py without tools/train.py on sys.path,
heatmap targets next to the heatmap branch, and no comments citing documents the repository does not hold."""
import os
import re

import pdmssd.datasets
import pdmssd.datasets.dataloader
import pdmssd.utils.common_utils
from conftest import REPO_ROOT


def test_one_worker_init_fn():
    assert pdmssd.datasets.dataloader.worker_init_fn is pdmssd.datasets.worker_init_fn
    assert not hasattr(pdmssd.utils.common_utils, 'worker_init_fn')


def test_one_dataloader_constructor():
    """Every loader of the package, tools and benchmarks is built by ``build_loader``."""
    hits = []
    for top in ('pdmssd', 'tools', 'benchmarks'):
        for d, _, files in os.walk(os.path.join(REPO_ROOT, top)):
            for f in files:
                if f.endswith('.py'):
                    path = os.path.join(d, f)
                    n = len(re.findall(r'\bDataLoader\(', open(path).read()))
                    hits += [os.path.relpath(path, REPO_ROOT)] * n
    assert hits == [os.path.join('pdmssd', 'datasets', 'dataloader.py')]


def test_test_tool_does_not_import_the_train_tool():
    text = open(os.path.join(REPO_ROOT, 'tools', 'test.py')).read()
    assert 'sys.path.insert' not in text and not re.search(r'^\s*import train\b', text, re.M)
    assert 'from pdmssd.train import runs' in text


def test_heatmap_targets_live_with_the_heatmap_branch():
    from pdmssd.models.necks import heatmap_branch
    for name in ('draw_heatmap_targets', 'centernet_focal_loss', 'gaussian_radius', 'heatmap_peaks'):
        assert getattr(heatmap_branch, name).__module__ == 'pdmssd.models.necks.heatmap_branch'
    assert not os.path.exists(os.path.join(REPO_ROOT, 'pdmssd', 'models', 'model_utils', 'centernet_utils.py'))


def test_no_citations_of_documents_outside_the_repository():
    needle = re.compile(r'(iassd|kitti)' + '_facts')
    hits = []
    for top in ('pdmssd', 'tools', 'tests', 'benchmarks', 'docs', 'csrc'):
        for folder, _, files in os.walk(os.path.join(REPO_ROOT, top)):
            for f in files:
                if f.endswith(('.py', '.md', '.cpp', '.cu', '.h', '.yaml', '.sh')):
                    path = os.path.join(folder, f)
                    hits += [f'{path}:{i}' for i, line in enumerate(open(path, errors='replace'), 1)
                             if needle.search(line)]
    assert hits == []


def _package_import_graph():
    """{module: modules of pdmssd it names in an import statement, at any depth of the file (function-level imports
    count)}. ``from P import x`` points at ``P.x`` when that is a module, else at ``P``; a package's ``__init__`` is
    only an edge when it is named itself, so the implicit import of a parent package is not one."""
    import ast
    files = {}
    for folder, _, names in os.walk(os.path.join(REPO_ROOT, 'pdmssd')):
        for f in names:
            if f.endswith('.py'):
                parts = os.path.relpath(os.path.join(folder, f), REPO_ROOT)[:-3].split(os.sep)
                files['.'.join(parts[:-1] if parts[-1] == '__init__' else parts)] = os.path.join(folder, f)

    def known(name):
        while name and name not in files:
            name = name.rpartition('.')[0]
        return name

    graph = {}
    for mod, path in files.items():
        package = mod if path.endswith('__init__.py') else mod.rpartition('.')[0]
        targets = set()
        for node in ast.walk(ast.parse(open(path).read(), path)):
            if isinstance(node, ast.Import):
                targets.update(known(a.name) for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = package.split('.')[:len(package.split('.')) - node.level + 1] if node.level else []
                full = '.'.join(base + ([node.module] if node.module else []))
                targets.update(f'{full}.{a.name}' if f'{full}.{a.name}' in files else known(full)
                               for a in node.names)
        graph[mod] = targets - {mod, ''}
    return graph


def _cycles(graph):
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
                on_stack.discard(comp[-1])
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_sees_a_circle_through_a_function_level_import():
    assert _cycles({'a': {'b'}, 'b': {'c'}, 'c': {'a'}, 'd': {'a'}}) == [['a', 'b', 'c']]
    assert _cycles({'a': {'b'}, 'b': set()}) == []
    graph = _package_import_graph()
    assert 'pdmssd.registry' in graph['pdmssd.config']          # a module-level import
    assert 'pdmssd.errors' in graph['pdmssd.registry']
    assert 'pdmssd.utils.common_utils' in graph['pdmssd.train.checkpoint']   # a function-level one


def test_package_modules_import_each_other_without_a_circle():
    """Each layer imports only downward (config -> registry / config_compat -> errors, kitti_eval -> breakdown ->
    matching, kitti_infos -> gt_database -> kitti_readers, train_loop -> checkpoint -> common_utils)."""
    assert _cycles(_package_import_graph()) == []
