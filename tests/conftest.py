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
