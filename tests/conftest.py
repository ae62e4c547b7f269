"""Shared fixtures. One Taichi runtime per test process: Worlds share compiled kernels."""
import numpy as np
import pytest


@pytest.fixture(scope="session")
def world():
    """A default-config World, cleared before each use by the tests that take it."""
    from fluidsim import World

    w = World()
    yield w
    w.clear()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
