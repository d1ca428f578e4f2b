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
