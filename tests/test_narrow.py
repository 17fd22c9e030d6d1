"""The narrow phase (difik.narrow): coal on the convex hulls of the collision elements, checked
against analytic distances and against coal on the URDF's meshes (the benchmark's reference)."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import difik
from difik import narrow
from difik.errors import InputTypeError, InvalidArgumentError

pytestmark = pytest.mark.skipif(not narrow.available(), reason="coal is not installed")


def _benchmark():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import collision

    return collision


@pytest.fixture(scope="module")
def panda():
    return difik.load("panda")


def test_boxes_against_a_half_space_are_exact(panda):
    """A finger is four boxes: its distance to the plane z = h is the lowest of their corners
    minus h, whatever the configuration."""
    model = panda.collision
    hulls = narrow.hulls(model)
    h = 0.3
    floor = narrow.obstacle_shape(difik.World().add_halfspace("f", (0, 0, 1), h)["f"])
    q = panda.sample(20, torch.Generator().manual_seed(0))
    link = "panda_leftfinger"
    T_anchor = panda.fk(q, frame=model.anchor[link]).numpy()
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    for Ta in T_anchor:
        lowest = np.inf
        for s in model.shapes[link]:
            assert s.kind == "box"
            T = Ta @ model.placement[link].T_anchor_link @ s.origin
            corners = (signs * np.asarray(s.params) / 2) @ T[:3, :3].T + T[:3, 3]
            lowest = min(lowest, corners[:, 2].min())
        d = hulls.link_obstacle(link, floor, Ta)
        assert abs(d - (lowest - h)) < 1e-9


def test_hulls_lower_bound_the_meshes_and_raise_the_spheres(panda):
    """min_distance(hulls_below=) never exceeds coal's distance on the meshes where they are
    apart, never falls below the spheres', and is within millimetres of the meshes."""
    B = _benchmark()
    world = B.table_world()
    ref = B.Coal(panda, world)
    q = panda.sample(60, torch.Generator().manual_seed(3))
    spheres = difik.collision.min_distance(panda, q, world=world, self_collision=False)
    hull = difik.collision.min_distance(panda, q, world=world, self_collision=False,
                                        hulls_below=1.0)
    mesh = torch.as_tensor(ref.world_distance(q.numpy()))
    apart = mesh > 0
    assert bool((hull >= spheres - 1e-12).all())
    assert bool((hull[apart] <= mesh[apart] + 1e-9).all())
    assert bool((hull[~apart] <= 1e-9).all())  # a contact of the meshes is one of the hulls
    gap_spheres = float((mesh - spheres)[apart].median())
    gap_hulls = float((mesh - hull)[apart].median())
    assert gap_hulls < 0.003 < gap_spheres
    # self pairs: the SRDF's pairs that coal checks include difik's
    s_hull = difik.collision.min_distance(panda, q, world=None, self_collision=True,
                                          hulls_below=1.0)
    s_mesh = torch.as_tensor(ref.self_distance(q.numpy()))
    apart = s_mesh > 0
    assert bool((s_hull[apart] <= s_mesh[apart] + 1e-9).all())


def test_hulls_below_only_raises_the_pairs_below_it(panda):
    world = _benchmark().table_world()
    q = panda.sample(40, torch.Generator().manual_seed(5))
    spheres = difik.collision.min_distance(panda, q, world=world, self_collision=True)
    d0 = difik.collision.min_distance(panda, q, world=world, self_collision=True,
                                      hulls_below=0.0)
    # where the spheres are clear of 0, nothing changes; elsewhere it can only rise
    # (numpy beside torch: the last bit may differ)
    torch.testing.assert_close(d0[spheres >= 0], spheres[spheres >= 0], rtol=0, atol=1e-12)
    assert bool((d0 >= spheres - 1e-12).all())
    assert bool((d0[spheres < 0] > spheres[spheres < 0] + 1e-6).any())  # some rise
    assert d0.shape == (40,) and d0.dtype == torch.float64


def test_hulls_below_bad_input(panda):
    q = panda.sample(2, torch.Generator().manual_seed(0))
    with pytest.raises(InvalidArgumentError, match="finite"):
        difik.collision.min_distance(panda, q, hulls_below=float("nan"))
    with pytest.raises(InvalidArgumentError, match="not differentiable"):
        difik.collision.min_distance(panda, q.clone().requires_grad_(), hulls_below=0.0)
    with pytest.raises(InvalidArgumentError, match="model=None"):
        difik.collision.min_distance(panda, q, hulls_below=0.0, include_fixed_links=True)
    with pytest.raises(InputTypeError, match="difik.World"):
        difik.collision.min_distance(panda, q, world="table", hulls_below=0.0)


def test_the_ik_judges_on_the_hulls_and_can_do_without(panda, monkeypatch):
    """solve's min_distance is min_distance(hulls_below=margin) of its answer; with
    DIFIK_NARROW=0 it is the spheres' own (and success requires it)."""
    world = _benchmark().table_world()
    q = panda.sample(300, torch.Generator().manual_seed(7))
    T = panda.fk(q)
    res = difik.ik.solve(panda, T, world=world, self_collision=True,
                         generator=torch.Generator().manual_seed(8))
    d = difik.collision.min_distance(panda, res.q, world=world, self_collision=True,
                                     hulls_below=0.0)
    torch.testing.assert_close(res.min_distance, d, rtol=0, atol=1e-12)
    spheres = difik.collision.min_distance(panda, res.q, world=world, self_collision=True)
    assert bool((res.success & (spheres < 0)).any())  # successes the spheres alone refuse
    monkeypatch.setenv("DIFIK_NARROW", "0")
    res0 = difik.ik.solve(panda, T[:40], world=world, self_collision=True,
                          generator=torch.Generator().manual_seed(8))
    d0 = difik.collision.min_distance(panda, res0.q, world=world, self_collision=True)
    torch.testing.assert_close(res0.min_distance, d0, rtol=0, atol=1e-12)
    assert bool((res0.success <= (d0 >= 0)).all())


def test_hull_distance_gradients_match_finite_differences(panda):
    """The penalty loop's gradient of a hull distance (the nearest points as points of their
    links, clearance.point_pull) against central differences of coal's distance."""
    from difik.collision.cpu import point_pull

    model = panda.collision
    hulls = narrow.hulls(model)
    ball = narrow.obstacle_shape(difik.World().add_sphere("b", (0.45, 0.1, 0.35), 0.05)["b"])
    q0 = torch.tensor([0.1, 0.3, -0.2, -2.0, 0.1, 2.2, 0.6], dtype=torch.float64)
    checked = 0
    for link in ("panda_hand", "panda_link5", "panda_leftfinger"):
        a = model.anchor[link]

        def dist(q):
            return hulls.link_obstacle(link, ball, panda.fk(q, frame=a).numpy())

        d, pa, _ = hulls.link_obstacle(link, ball, panda.fk(q0, frame=a).numpy(), points=True)
        assert d > 0.01
        _, pb = hulls.link_obstacle(link, ball, panda.fk(q0, frame=a).numpy(), points=True)[1:]
        u = (pa - pb) / d
        J = panda.jacobian(q0, frame=a).numpy()
        g = point_pull(u[None], pa[None], panda.fk(q0, frame=a).numpy()[None, :3, 3],
                       J[None])[0]
        h = 1e-6
        fd = np.array([(dist(q0 + h * e) - dist(q0 - h * e)) / (2 * h)
                       for e in torch.eye(7, dtype=torch.float64)])
        np.testing.assert_allclose(g, fd, atol=1e-6)
        checked += 1
    assert checked == 3


def test_the_narrow_measure_with_the_broad_phase_equals_every_pair(panda):
    """Narrow.min (two broad-phase passes) against Narrow.min_full (every sphere pair), at
    several thresholds, over configurations near and far from the obstacles."""
    from difik.ik import clearance

    world = _benchmark().table_world()
    kin = clearance._kinematics(panda)
    pairs = clearance._pair_set(panda, world, True)
    nar = clearance._narrow(panda, kin, pairs)
    q = panda.sample(200, torch.Generator().manual_seed(11)).numpy()
    top, X = kin.poses(q)
    for below in (-0.01, 0.0, 0.02, 0.1):
        np.testing.assert_array_equal(nar.min(top, X, below), nar.min_full(top, X, below))
