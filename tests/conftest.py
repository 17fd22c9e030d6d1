import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))

import difik  # noqa: E402

#: The example-robot-data arms difik.load names, and the bundled robots.
ERD_ROBOTS = ["panda", "ur3", "ur5", "ur10", "kinova", "xarm7", "z1", "so100", "so101",
              "talos_left_arm", "tiago", "baxter_left"]
BUNDLED = ["planar_2r", "planar_3r", "planar_3link", "spatial_5r"]
ALL_ROBOTS = ERD_ROBOTS + BUNDLED


@pytest.fixture(scope="session")
def robots():
    cache = {}

    def get(name, dtype=torch.float64):
        key = (name, dtype)
        if key not in cache:
            cache[key] = difik.load(name, dtype=dtype)
        return cache[key]

    return get


@pytest.fixture
def one_thread():
    """Run the test on one torch thread (training is faster so on 2 shared cores)."""
    from difik.threads import torch_threads

    with torch_threads(1):
        yield


def load_example(path, name: str):
    """Import an example script (examples/ is not a package) as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def numbers(obj):
    """Every number inside nested dicts/lists (for checking a summary.json is finite)."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from numbers(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from numbers(v)
