"""Shared fixtures for the numerical-core tests (plain numpy/scipy; never imports bpy).

Blender-side fixtures live in ``tests/blender_fixtures.py``.
"""

import os
import sys

import numpy as np
import pytest

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA_DIR = os.path.join(REPO_ROOT, "data")
TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
for _p in (REPO_ROOT, TESTS_DIR):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from reference import read_obj  # noqa: E402


def data_path(name):
    return os.path.join(DATA_DIR, name)


@pytest.fixture(scope="session")
def bunny():
    """``(V (n,3) float64, polygons)`` of data/bunny.obj."""
    return read_obj(data_path("bunny.obj"))


@pytest.fixture(scope="session")
def hemisphere():
    return read_obj(data_path("hemisphere.obj"))


@pytest.fixture(scope="session")
def fandisk():
    return read_obj(data_path("fandisk_quads.obj"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def bunny_case(bunny):
    """``(V, polygons, MeshTopology, Reference)`` of the bunny, built once."""
    from addon.core import MeshTopology
    from reference import Reference

    V, P = bunny
    return V, P, MeshTopology.from_polygons(len(V), P), Reference(V, P)

