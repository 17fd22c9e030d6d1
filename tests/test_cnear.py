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
