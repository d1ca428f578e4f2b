"""Shared test fixtures: paths to the bundled data and deterministic seeding."""
import os
import random

import numpy as np
import pytest
import torch

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
REPO_ROOT = os.path.dirname(TESTS_DIR)
TEST_DATA = os.path.join(TESTS_DIR, 'data')


@pytest.fixture(autouse=True)
def _seed_everything():
    """Every test starts from the same RNG state, whatever ran before it."""
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
    yield


@pytest.fixture
def repo_root():
    return REPO_ROOT


@pytest.fixture
def test_data_dir():
    return TEST_DATA


def load_tool(name):
    """Import ``tools/<name>.py`` as a module (the tools are scripts, not package modules)."""
    from pdmssd.utils.scripts import load_script
    return load_script(os.path.join(REPO_ROOT, 'tools', f'{name}.py'))


@pytest.fixture(scope='session')
def kitti_frame_root(tmp_path_factory):
    """A writable copy of the bundled KITTI frame 000008 with infos and the GT database created."""
    import shutil
    root = tmp_path_factory.mktemp('kitti_frame') / 'kitti'
    shutil.copytree(os.path.join(TEST_DATA, 'kitti'), root)
    assert load_tool('create_kitti_infos').main(['--data-path', str(root), '--workers', '1']) == 0
    assert (root / 'kitti_infos_train.pkl').is_file() and (root / 'kitti_dbinfos_train.pkl').is_file()
    return str(root)
