"""The centre of mass inside a support region ("com_support"): the region's geometry against
a brute-force grid, and solve, the Tracker and solve_casadi on the standing G1 (inside: nothing
changes; pushed out: stopped at the edge; on the edge; infeasible: flagged)."""

import math

import numpy as np
import pytest
import torch

import difik
from difik.errors import InvalidArgumentError, ShapeError
from difik.ik import Support

FEET = ["left_ankle_roll_link", "right_ankle_roll_link"]
HAND = "left_rubber_hand"
TOL = 1e-5


def _edge_distance(vertices, c):
    """Signed distance of ``c (N, 2)`` inside the convex polygon ``vertices`` (ccw), written
    from the corners (not from Support's half-planes)."""
    a, b = vertices, np.roll(vertices, -1, 0)
    e = b - a
    inward = np.stack([-e[:, 1], e[:, 0]], -1) / np.linalg.norm(e, axis=-1)[:, None]
    return ((c[:, None, :] - a[None]) * inward[None]).sum(-1).min(-1)


# ------------------------------------------------------------------------------------------
# the region
# ------------------------------------------------------------------------------------------


def test_hull_half_planes_and_the_nearest_point_against_a_grid():
    g = np.random.default_rng(0)
    pts = g.uniform(-1, 1, (12, 3))  # a height, dropped; interior points dropped by the hull
    s = Support(pts, margin=0.15)
    v = s.vertices[0]
    assert len(v) >= 3
    # every input point inside the hull (on its edges at most)
    assert (_edge_distance(v, pts[:, :2]) >= -1e-12).all()
    c = g.uniform(-2, 2, (200, 2))
    np.testing.assert_allclose(s.inside(c), _edge_distance(v, c), atol=1e-12)
    y, found = s.nearest(c)
    assert found.all()
    assert (_edge_distance(v, y) >= 0.15 - 1e-9).all()  # in the shrunk region
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 401), np.linspace(-1, 1, 401)), -1)
    grid = grid.reshape(-1, 2)
    grid = grid[_edge_distance(v, grid) >= 0.15]
    best = np.sqrt(((c[:, None, :] - grid[None]) ** 2).sum(-1)).min(-1)
    d = s.distance(c)
    assert (d <= best + 1e-12).all() and (d >= best - 2 * 2 / 400).all()
    inside = _edge_distance(v, c) >= 0.15
    assert (d[inside] == 0).all() and (y[inside] == c[inside]).all()


def test_the_margin_can_leave_no_region_and_bad_input_is_refused():
    square = [[0, 0], [1, 0], [1, 1], [0, 1]]
    s = Support(square, margin=0.5)  # exactly the centre is left
    y, found = s.nearest(np.array([[2.0, 3.0]]))
    assert found.all() and np.allclose(y, 0.5)
    s = Support(square, margin=0.6)
    assert not s.nearest(np.array([[0.5, 0.5]]))[1].any()
    assert np.isinf(s.distance(np.array([[0.5, 0.5]]))).all()
    with pytest.raises(InvalidArgumentError, match="three contact points not on one line"):
        Support([[0, 0], [1, 1], [2, 2]])
    with pytest.raises(InvalidArgumentError, match="NaN"):
        Support([[0, 0], [1, 0], [0, math.nan]])
    with pytest.raises(InvalidArgumentError, match="margin"):
        Support(square, margin=-0.1)
    with pytest.raises(ShapeError):
        Support(np.zeros((4, 4, 4, 2)))


def test_a_moved_region_is_the_same_region_in_the_new_frame():
    s = Support([[0, 0], [1, 0], [1.2, 0.8], [0, 1]], margin=0.1)
    yaw = 0.7
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                  [0, 0, 1]])
    p = np.array([0.3, -0.2, 0.5])
    m = s.in_frame(p, R)
    c = np.random.default_rng(1).uniform(-1, 2, (50, 2))
    c_chart = (c - p[:2]) @ R[:2, :2]
    np.testing.assert_allclose(m.inside(c_chart), s.inside(c), atol=1e-12)
    np.testing.assert_allclose(m.distance(c_chart), s.distance(c), atol=1e-12)


# ------------------------------------------------------------------------------------------
# the solvers on the standing G1
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def g1():
    return difik.load("g1", floating=True)


@pytest.fixture(scope="module")
def stance(g1):
    q0 = g1.neutral()
    feet = {f: g1.fk(q0, frame=f) for f in FEET}
    return q0, feet, g1.fk(q0, frame=HAND)[:3, 3]


def _inside(g1, sup, q):
    return _edge_distance(sup.vertices[0], g1.com(q).reshape(-1, 3)[:, :2].numpy())


def test_support_feet_takes_the_soles_spheres(g1, stance):
    q0, _, _ = stance
    sup = Support.feet(g1, q0, FEET, margin=0.02)
    assert len(sup.vertices[0]) >= 4
    assert _inside(g1, sup, q0)[0] > 0.05  # the neutral stance stands well inside
    with pytest.raises(InvalidArgumentError, match="no collision geometry"):
        Support.feet(g1, q0, ["imu_in_torso"])


def test_solve_inside_changes_nothing(g1, stance):
    q0, feet, p_hand = stance
    sup = Support.feet(g1, q0, FEET, margin=0.02)
    tgt = {**feet, HAND: p_hand + torch.tensor([0.02, 0.0, 0.03], dtype=torch.float64)}
    plain = difik.ik.solve(g1, tgt, q0=q0, q_ref=q0)
    res = difik.ik.solve(g1, {**tgt, "com_support": sup}, q0=q0, q_ref=q0)
    assert bool(res.success) and torch.equal(res.q, plain.q)
    assert res.pos_err.shape == (4,) and float(res.pos_err[3]) == 0.0
    assert "support_resolved" not in res.extra
    np.testing.assert_allclose(float(res.extra["com_margin"]), _inside(g1, sup, res.q)[0],
                               atol=1e-12)


def test_solve_stops_the_com_at_the_edge(g1, stance):
    q0, feet, p_hand = stance
    sup = Support.feet(g1, q0, FEET, margin=0.02)
    reach = {**feet, HAND: p_hand + torch.tensor([0.3, 0.1, 0.1], dtype=torch.float64)}
    plain = difik.ik.solve(g1, reach, q0=q0, q_ref=q0)
    assert bool(plain.success) and _inside(g1, sup, plain.q)[0] < 0.0  # it leaves the feet
    # the support first in the dict: its error entry comes first
    res = difik.ik.solve(g1, {"com_support": sup, **reach}, q0=q0, q_ref=q0)
    assert bool(res.success) and res.extra["support_resolved"] == 1
    assert float(res.pos_err[0]) == 0.0 and (res.pos_err[1:] <= TOL).all()
    margin = _inside(g1, sup, res.q)[0]
    assert 0.02 - TOL <= margin <= 0.02 + TOL  # stopped at the edge, not pushed far inside
    # the feet and the hand by FK of the returned q, the base quaternion unit
    for f in FEET:
        assert torch.dist(g1.fk(res.q, frame=f), feet[f]) < 1e-4
    assert abs(float(res.q[3:7].norm()) - 1) < 1e-12
    # a batch: rows that stay inside are the plain batch's rows, bit for bit
    share = torch.tensor([[0.05], [0.1], [0.4], [0.6], [0.8], [1.0]], dtype=torch.float64)
    hands = p_hand + torch.tensor([0.3, 0.1, 0.1], dtype=torch.float64) * share
    batch = {**feet, HAND: hands}
    plain = difik.ik.solve(g1, batch, q0=q0, q_ref=q0)
    res = difik.ik.solve(g1, {**batch, "com_support": sup}, q0=q0, q_ref=q0)
    out = _inside(g1, sup, plain.q) < 0.02
    assert out.any() and (~out).any()
    assert res.success.all() and res.pos_err.shape == (6, 4)
    assert torch.equal(res.q[torch.as_tensor(~out)], plain.q[torch.as_tensor(~out)])
    assert (_inside(g1, sup, res.q) >= 0.02 - TOL).all()


def test_on_the_edge_and_infeasible(g1, stance):
    q0, feet, p_hand = stance
    c = g1.com(q0)[:2].numpy()
    # a square whose shrunk region's left edge passes through the CoM: on the edge is inside
    sq = c + np.array([[-0.1, -0.2], [0.3, -0.2], [0.3, 0.2], [-0.1, 0.2]])
    res = difik.ik.solve(g1, {**feet, HAND: p_hand, "com_support": Support(sq, margin=0.1)},
                         q0=q0)
    assert bool(res.success) and float(res.pos_err[-1]) == 0.0
    assert abs(float(res.extra["com_margin"]) - 0.1) < 1e-12
    # a margin that leaves no region: flagged, the distance inf
    res = difik.ik.solve(g1, {**feet, HAND: p_hand, "com_support": Support(sq, margin=0.25)},
                         q0=q0)
    assert not bool(res.success) and math.isinf(float(res.pos_err[-1]))
    # a region the CoM cannot reach with the feet held: flagged (the region is the constraint,
    # so the answer moves the CoM towards it and the feet give way)
    far = c + np.array([[2.0, 2.0], [2.2, 2.0], [2.2, 2.2], [2.0, 2.2]])
    res = difik.ik.solve(g1, {**feet, HAND: p_hand, "com_support": far}, q0=q0, max_iterations=20)
    assert not bool(res.success) and float(res.pos_err.max()) > 0.5
    dist = float(res.pos_err[-1])
    assert dist == pytest.approx(Support(far).distance(g1.com(res.q)[None, :2].numpy())[0],
                                 abs=1e-12)
    with pytest.raises(InvalidArgumentError, match="at least one other target"):
        difik.ik.solve(g1, {"com_support": far}, q0=q0)
    with pytest.raises(InvalidArgumentError, match="solve_path does not take"):
        difik.ik.solve_path(g1.fixed, {"com_support": far, "left_rubber_hand": p_hand[None]})


def test_tracker_keeps_the_com_inside_while_the_hand_reaches(g1, stance):
    q0, feet, p_hand = stance
    sup = Support.feet(g1, q0, FEET, margin=0.02)
    dt = 0.01
    tr = difik.ik.Tracker(g1, q0=q0, dt=dt)
    plain = difik.ik.Tracker(g1, q0=q0, dt=dt)
    Q, ok, prev = [], [], q0
    for k in range(80):
        a = k / 80
        ph = p_hand + torch.tensor([0.45 * a, 0.2 * a, 0.05 * math.sin(6 * a)],
                                   dtype=torch.float64)
        r = tr.step({**feet, HAND: ph, "com_support": sup})
        last = plain.step({**feet, HAND: ph})
        assert r.pos_err.shape == (4,)
        ok.append(bool(r.success))
        v = g1.difference(prev, r.q) / dt
        assert (v[6:].abs() <= torch.as_tensor(tr.velocity_limits[6:]) * (1 + 1e-9)).all()
        prev = r.q
        Q.append(r.q)
    assert all(ok)
    assert (_inside(g1, sup, torch.stack(Q)) >= 0.02 - TOL).all()
    assert _inside(g1, sup, last.q)[0] < 0.0  # without the region the CoM leaves the feet


def test_solve_casadi_holds_the_region_as_a_hard_constraint(g1, stance):
    q0, feet, p_hand = stance
    sup = Support.feet(g1, q0, FEET, margin=0.02)
    reach = {**feet, HAND: p_hand + torch.tensor([0.3, 0.1, 0.1], dtype=torch.float64)}
    free = difik.ik.solve_casadi(g1, reach, q0=q0)
    assert bool(free.success) and _inside(g1, sup, free.q)[0] < 0.02
    res = difik.ik.solve_casadi(g1, {**reach, "com_support": sup}, q0=q0)
    assert bool(res.success) and (res.pos_err[:3] <= 1e-6).all()
    assert _inside(g1, sup, res.q)[0] >= 0.02 - 1e-6
    # the centre of mass as a point target, too
    c = g1.com(q0)[:2]
    res = difik.ik.solve_casadi(g1, {**feet, HAND: p_hand, "com_xy": c}, q0=q0)
    assert bool(res.success) and torch.dist(g1.com(res.q)[:2], c) < 1e-6


def test_where_targets_and_region_conflict_the_region_wins():
    # A Panda hand sent 25 cm forward with its CoM bounded close to the base: solve, the Tracker
    # and solve_casadi all keep the CoM in the region (to ~pos_tol) and leave the hand short,
    # flagged; the plain answer reaches the hand with the CoM outside.
    pa = difik.load("panda")
    q0 = pa.clamp(torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64))
    T = pa.fk(q0)
    T[0, 3] += 0.25
    sup = Support([[-0.2, -0.2], [0.16, -0.2], [0.16, 0.2], [-0.2, 0.2]], margin=0.01)
    plain = difik.ik.solve(pa, T, q0=q0, q_ref=q0)
    assert bool(plain.success) and sup.distance(pa.com(plain.q)[None, :2].numpy())[0] > 0.05
    for res in (difik.ik.solve(pa, {"panda_hand": T, "com_support": sup}, q0=q0, q_ref=q0),
                difik.ik.solve_casadi(pa, {"panda_hand": T, "com_support": sup}, q0=q0)):
        assert not bool(res.success)
        assert float(res.pos_err[1]) < 1e-4 and float(res.pos_err[0]) > 0.05
    tr = difik.ik.Tracker(pa, q0=q0, dt=0.01)
    for k in range(40):
        Tk = pa.fk(q0)
        Tk[0, 3] += 0.25 * min(1.0, k / 25)
        res = tr.step({"panda_hand": Tk, "com_support": sup})
        assert float(res.pos_err[1]) < 1e-4, k
    assert not bool(res.success) and float(res.pos_err[0]) > 0.05
