"""The broad phase and the hinges in C (difik.collision.cnear) against their numpy versions."""

import numpy as np
import pytest
import torch

import difik
from difik.collision import cnear, cpu
from difik.ik import clearance
from difik.ik.numerical import IKOptions

pytestmark = pytest.mark.skipif(not cnear.available(), reason="no C compiler")


def world_of_every_kind():
    w = difik.World()
    rot = torch.linalg.matrix_exp(difik.geometry.skew(
        torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64))).numpy()
    w.add_box("table", center=(0.55, 0.0, 0.1), size=(0.6, 1.0, 0.04))
    w.add_box("tilted", center=(0.3, 0.3, 0.5), size=(0.1, 0.2, 0.3), rotation=rot)
    w.add_sphere("ball", center=(0.35, -0.35, 0.55), radius=0.08)
    w.add_capsule("bar", p0=(0.3, 0.2, 0.3), p1=(0.5, 0.3, 0.6), radius=0.03)
    w.add_halfspace("floor", normal=(0, 0, 1.0), offset=0.02)
    pts = np.random.default_rng(0).uniform(-0.6, 0.8, (150, 3))
    w.add_points("cloud", pts, 0.01)
    return w


@pytest.fixture(scope="module")
def panda():
    return difik.load("panda")


@pytest.mark.parametrize("scene", ["every kind", "no world", "world only", "empty world"])
def test_near_in_c_finds_the_pairs_and_distances_of_numpy(panda, scene):
    world = {"every kind": world_of_every_kind(), "no world": None,
             "world only": world_of_every_kind(), "empty world": difik.World()}[scene]
    pairs = cpu._pair_set(panda, world, scene != "world only")
    kin = cpu._kinematics(panda)
    X = kin.positions(panda.sample(200, torch.Generator().manual_seed(1)).numpy())
    c = cnear.make(pairs)
    assert c is not None
    for thr, exact in ((-np.inf, True), (0.0, True), (0.05, False), (0.02, False), (0.1, True)):
        a, b = c.near(X, thr, exact), pairs.near_numpy(X, thr, exact)
        np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-12)
        assert np.all(np.diff(a[1]) >= 0)  # sorted by row
        got = dict(zip(zip(a[1].tolist(), a[2].tolist()), a[3].tolist()))
        want = dict(zip(zip(b[1].tolist(), b[2].tolist()), b[3].tolist()))
        assert got.keys() == want.keys() and (len(got) > 0) == (thr > -np.inf)
        assert max([abs(got[key] - want[key]) for key in got] + [0.0]) < 1e-12
    # the exact least distance is every sphere pair's least value
    np.testing.assert_allclose(c.near(X, -np.inf, True)[0], pairs.values(X).min(1), rtol=0,
                               atol=1e-12)


def test_hinges_in_c_equal_the_numpy_gradients(panda):
    world = world_of_every_kind()
    pairs = cpu._pair_set(panda, world, True)
    kin = cpu._kinematics(panda)
    q = panda.sample(60, torch.Generator().manual_seed(2)).numpy()
    T = panda.fk(torch.from_numpy(q)).numpy()
    tgt = np.zeros((60, 12))
    tgt[:, :3], tgt[:, 3:] = T[:, :3, 3], T[:, :3, :3].reshape(60, 9)
    task = clearance.task_rows(kin, [None], ["pose"], [1.0], 1.0)
    loop = clearance._Repair(task, pairs, IKOptions(), 0.0, 0.05, 10.0, panda.lower.numpy(),
                             panda.upper.numpy())
    assert pairs.compiled() is not None
    a = loop.evaluate(q, tgt)
    c, pairs._c = pairs._c, None
    try:
        b = loop.evaluate(q, tgt)
    finally:
        pairs._c = c
    assert float(b[1].max()) > 0  # hinges active
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13)


def test_the_numpy_search_without_c(panda, monkeypatch):
    monkeypatch.setenv("DIFIK_CNEAR", "0")
    monkeypatch.setattr(cnear, "_lib", None)
    pairs = cpu.PairSet(cpu._kinematics(panda).robot.collision, None,
                              tuple(difik.collision.self_pairs(panda).pairs))
    assert cnear.make(pairs) is None
    X = cpu._kinematics(panda).positions(panda.sample(5).numpy())
    np.testing.assert_array_equal(pairs.near(X)[0], pairs.near_numpy(X)[0])
    monkeypatch.setattr(cnear, "_lib", None)  # (the next test builds it again)


def test_the_cache_key_names_the_platform():
    """A cache shared between machines never hands a library built for another one: the key of
    the SX libraries and of the broad phase includes the OS and the architecture."""
    import platform
    import sys

    from difik import jit

    assert jit.platform_tag() == f"{sys.platform}-{platform.machine()}"


def test_an_unwritable_cache_falls_back_to_numpy(panda, tmp_path, monkeypatch):
    """No place to put the library (a file where the cache folder should be, which stops root
    too): the broad phase is numpy, with the same distances, and the solve still works."""
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("DIFIK_CACHE_DIR", str(tmp_path / "file" / "sx"))
    monkeypatch.setattr(cnear, "_lib", None)
    world = difik.World().add_box("table", center=(0.55, 0.0, 0.1), size=(0.6, 1.0, 0.04))
    pairs = cpu._pair_set(panda, world, True)
    assert cnear.make(pairs) is None
    X = cpu._kinematics(panda).positions(panda.sample(8, torch.Generator().manual_seed(3)).numpy())
    d = pairs.min(X)
    assert np.isfinite(d).all()
    T = panda.fk(panda.sample(2, torch.Generator().manual_seed(4)))
    res = difik.ik.solve(panda, T, world=world, self_collision=True)
    assert res.min_distance.shape == (2,)
    monkeypatch.setattr(cnear, "_lib", None)  # (the next test builds it again)


CONCURRENT = """
import sys, numpy as np, torch, difik
from difik.collision import cnear, cpu
panda = difik.load("panda")
pairs = cpu._pair_set(panda, None, True)
c = cnear.make(pairs)
X = cpu._kinematics(panda).positions(panda.sample(16, torch.Generator().manual_seed(5)).numpy())
dmin = pairs.near(X, 0.05)[0]  # (in C where it was built)
np.save(sys.argv[1], np.stack([dmin, pairs.near_numpy(X, 0.05)[0]]))
print("built" if c is not None else "numpy")
"""


def test_processes_building_one_cache_at_once(tmp_path):
    """Two processes that compile the broad phase into the same empty cache at the same time both
    load a whole library (built under a temporary name, renamed into place) and agree."""
    import os
    import subprocess
    import sys

    script = tmp_path / "build.py"
    script.write_text(CONCURRENT)
    env = dict(os.environ, DIFIK_CACHE_DIR=str(tmp_path / "cache"), DIFIK_SX_JIT="1")
    procs = [subprocess.Popen([sys.executable, str(script), str(tmp_path / f"d{i}.npy")], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert [o[0].strip() for o in outs] == ["built", "built"], outs
    a, b = np.load(tmp_path / "d0.npy"), np.load(tmp_path / "d1.npy")
    assert np.array_equal(a, b) and np.allclose(a[0], a[1], rtol=0, atol=1e-12)
    assert len(list((tmp_path / "cache").glob("near-*.so"))) == 1
