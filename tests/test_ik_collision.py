"""Collision-aware IK: difik.ik.solve and difik.ik.Tracker with world= and self_collision=True,
checked by the sphere model and by coal's exact mesh distances."""

import math

import numpy as np
import pytest
import torch

import difik
from difik import ik
from difik.errors import InputTypeError, InvalidArgumentError

POS_TOL, ROT_TOL = 1e-5, 1e-4


def gen(seed):
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def panda():
    return difik.load("panda")


def _benchmark():
    """benchmarks/collision.py: its scene and its coal reference."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import collision

    return collision


@pytest.fixture(scope="module")
def world():
    return _benchmark().table_world()


@pytest.fixture(scope="module")
def cases(panda, world):
    """Targets of configurations the sphere model finds clear by 2 cm (so a clear answer exists)
    whose plain IK answer is in collision by the same model and by the convex hulls."""
    q = panda.sample(2000, gen(1))
    d = difik.collision.min_distance(panda, q, world=world, self_collision=True)
    q = q[d > 0.02][:400]
    T = panda.fk(q)
    plain = ik.solve(panda, T, generator=gen(2))
    dp = difik.collision.min_distance(panda, plain.q, world=world, self_collision=True,
                                      hulls_below=0.0)
    hit = dp < 0  # in collision for the hulls too
    assert int(hit.sum()) >= 8, "the scene should put some plain answers in collision"
    return T[hit][:8], plain


def coal_clearance(robot, world, q):
    """Exact mesh distances (coal) between the moving links and the obstacles of ``world``,
    and of the SRDF's self pairs, for configurations ``q (N, dof)``."""
    ref = _benchmark().Coal(robot, world)
    return ref.world_distance(q), ref.self_distance(q)


def test_answers_keep_clear_and_say_so(panda, world, cases):
    T, _ = cases
    res = ik.solve(panda, T, world=world, self_collision=True, generator=gen(3))
    assert res.min_distance is not None and res.min_distance.shape == T.shape[:1]
    # the flags recomputed from the returned q
    d = difik.collision.min_distance(panda, res.q, world=world, self_collision=True,
                                     hulls_below=0.0)
    torch.testing.assert_close(res.min_distance, d, rtol=0, atol=1e-12)
    Tq = panda.fk(res.q)
    pos = (Tq[:, :3, 3] - T[:, :3, 3]).norm(dim=-1)
    assert bool((res.success == ((pos <= POS_TOL) & (res.rot_err <= ROT_TOL) & (d >= 0)
                                 & panda.within_limits(res.q))).all())
    assert float(res.success.double().mean()) >= 0.75
    # conservative: what the spheres call clear, coal's exact meshes find clear
    cw, cs = coal_clearance(panda, world, res.q[res.success].numpy())
    assert (cw > 0).all() and (cs > 0).all()


def test_margin_is_kept(panda, world, cases):
    T, _ = cases
    res = ik.solve(panda, T[:3], world=world, self_collision=True, margin=0.01,
                   generator=gen(4))
    assert bool((res.min_distance[res.success] >= 0.01).all())
    assert bool(res.success.any())


def test_single_call_and_no_collision_fast_path(panda, world, cases):
    T, _ = cases
    one = ik.solve(panda, T[0], world=world, self_collision=True, generator=gen(5))
    assert one.q.shape == (7,) and one.min_distance.shape == ()
    # a target whose plain answer is clear: the same answer as without collisions
    q = panda.sample(50, gen(6))
    d = difik.collision.min_distance(panda, q, world=world, self_collision=True)
    qf = q[d > 0.1][0]
    plain = ik.solve(panda, panda.fk(qf), q0=qf)
    safe = ik.solve(panda, panda.fk(qf), q0=qf, world=world, self_collision=True)
    if float(difik.collision.min_distance(panda, plain.q, world=world,
                                          self_collision=True)) > 0:
        torch.testing.assert_close(safe.q, plain.q, rtol=0, atol=0)


def test_bad_collision_arguments(panda, world):
    T = panda.fk(panda.sample(1, gen(7)))[0]
    with pytest.raises(InvalidArgumentError, match="margin"):
        ik.solve(panda, T, world=world, margin=-0.01)
    with pytest.raises(InvalidArgumentError, match="margin"):
        ik.solve(panda, T, margin=0.01)
    with pytest.raises(InputTypeError, match="World"):
        ik.solve(panda, T, world=[("box", 1)])
    Tg = T.clone().requires_grad_(True)
    with pytest.raises(InvalidArgumentError, match="gradients"):
        ik.solve(panda, Tg, world=world)


def test_tracker_moves_the_elbow_out_of_an_obstacle_in_the_null_space(panda):
    """A ball where the Panda's self-motion would take the elbow: from a start inside it, the
    tracker holds the hand's pose and moves the elbow out through the null space (the
    clearance push), within the velocity limits, and says success only once clear."""
    q0 = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    J = panda.jacobian(q0)
    n = torch.linalg.svd(J).Vh[-1]  # the self-motion direction
    v = panda.jacobian(q0, frame="panda_link4")[:3] @ n
    c = panda.fk(q0, frame="panda_link4")[:3, 3] - 0.12 * v / v.norm()
    w = difik.World().add_sphere("ball", center=tuple(c.tolist()), radius=0.05)
    assert float(difik.collision.min_distance(panda, q0, world=w, self_collision=False)) < 0
    T = panda.fk(q0)
    tr = ik.Tracker(panda, q0=q0, dt=0.01, world=w)
    q_prev, vmax = q0, panda.velocity_limits * 0.01
    for k in range(80):
        res = tr.step(T)
        assert bool(((res.q - q_prev).abs() <= vmax + 1e-12).all())
        d = float(difik.collision.min_distance(panda, res.q, world=w, self_collision=False,
                                               hulls_below=0.0))  # solve's verdict
        assert float(res.min_distance) == pytest.approx(d, abs=1e-12)
        assert not bool(res.success) or d >= 0
        q_prev = res.q
    assert bool(res.success) and float(res.min_distance) > 0.01
    assert float(res.pos_err) <= POS_TOL and float(res.rot_err) <= ROT_TOL


# --------------------------------------------------------------------------------------------
# The CPU path: the sphere model in CasADi SX and numpy
# --------------------------------------------------------------------------------------------


def _every_kind_world():
    cloud = np.random.default_rng(21).normal(size=(40, 3)) * 0.05 + [0.3, -0.3, 0.4]
    return (difik.World()
            .add_box("table", center=(0.55, 0.0, 0.1), size=(0.6, 1.0, 0.04))
            .add_box("tilted", center=(0.3, 0.3, 0.6), size=(0.1, 0.2, 0.3),
                     rotation=[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
            .add_sphere("ball", center=(0.35, 0.35, 0.55), radius=0.08)
            .add_capsule("rod", p0=(0.4, -0.4, 0.0), p1=(0.4, -0.4, 0.8), radius=0.03)
            .add_halfspace("floor", normal=(0, 0, 1), offset=-0.05)
            .add_points("cloud", cloud, radius=0.01))


def test_cpu_sphere_model_is_the_torch_model(panda):
    """Sphere centres (SX), least distances (numpy, broad phase) and the near pairs against
    difik.collision in float64; pair gradients against finite differences."""
    from difik.collision import cpu
    from difik.ik import clearance as C

    w = _every_kind_world()
    kin, ps = cpu._kinematics(panda), cpu._pair_set(panda, w, True)
    q = panda.sample(400, gen(11))
    X = kin.positions(q.numpy())
    assert np.allclose(X, panda.collision.sphere_positions(q).numpy(), rtol=0, atol=1e-14)
    d = difik.collision.min_distance(panda, q, world=w, self_collision=True).numpy()
    assert np.allclose(ps.min(X), d, rtol=0, atol=1e-12)
    V = ps.values(X)
    assert V.shape == (400, ps.P) and np.allclose(V.min(1), d, rtol=0, atol=1e-12)
    for thr in (0.0, 0.02):
        dm, ri, k, dd = ps.near(X, thr, exact=False)
        rows, pairs = np.nonzero(V < thr)
        assert np.array_equal(np.sort(rows * ps.P + pairs), np.sort(ri * ps.P + k))
        assert np.allclose(dd, V[ri, k], rtol=0, atol=0)
        assert np.allclose(dm, np.minimum(V.min(1), thr), rtol=0, atol=0)
    # gradients of the near pairs (self and world) by central differences
    task = C.task_rows(kin, [None], ["pose"], [1.0], 0.3)
    tgt = np.zeros((20, 12))
    _, _, Xr, P, JA = task(q[:20].numpy(), tgt)
    ri, k = np.nonzero(ps.values(Xr) < 0.05)
    assert (k < ps.Ps).any() and (k >= ps.Ps).any()
    g = ps.gradients(ri, k, Xr, P, JA)
    h, fd = 1e-6, np.zeros_like(g)
    for j in range(panda.dof):
        qp, qm = q[:20].numpy().copy(), q[:20].numpy().copy()
        qp[:, j] += h
        qm[:, j] -= h
        fd[:, j] = (ps.values(kin.positions(qp))[ri, k]
                    - ps.values(kin.positions(qm))[ri, k]) / (2 * h)
    assert np.allclose(g, fd, rtol=0, atol=1e-6)


def test_float32_robot_and_batch_shapes_through_the_cpu_path(panda, world, cases):
    T, _ = cases
    r32 = difik.load("panda", dtype=torch.float32)
    res = ik.solve(r32, T[:4].float().reshape(2, 2, 4, 4), world=world, self_collision=True,
                   generator=gen(12))
    assert res.q.dtype == torch.float32 and res.min_distance.dtype == torch.float32
    assert res.q.shape == (2, 2, 7) and res.min_distance.shape == (2, 2)
    d = difik.collision.min_distance(panda, res.q.double().reshape(4, 7), world=world,
                                     self_collision=True, hulls_below=0.0)
    assert bool((res.success.reshape(4) <= (d >= 0)).all())  # success only where clear
    assert torch.allclose(res.min_distance.reshape(4).double(), d, atol=1e-6)


def test_position_targets_with_collisions(panda, world, cases):
    T, _ = cases
    res = ik.solve(panda, T[:, :3, 3], world=world, self_collision=True, generator=gen(13))
    d = difik.collision.min_distance(panda, res.q, world=world, self_collision=True,
                                     hulls_below=0.0)
    torch.testing.assert_close(res.min_distance, d, rtol=0, atol=1e-12)
    pos = (panda.fk(res.q)[:, :3, 3] - T[:, :3, 3]).norm(dim=-1)
    assert bool((res.success == ((pos <= POS_TOL) & (d >= 0))).all())
    assert float(res.success.double().mean()) >= 0.75


def test_a_hand_pose_inside_an_obstacle_is_proven_out_of_reach(panda):
    """The hand's spheres sit where the target puts them: a target with the hand inside a box
    fails at once, counted in extra["infeasible"], its flags honest."""
    q = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    T = panda.fk(q)
    w = difik.World().add_box("block", center=tuple(T[:3, 3].tolist()), size=(0.03,) * 3)
    res = ik.solve(panda, T, world=w)
    assert not bool(res.success) and res.extra["infeasible"] == 1
    assert float(res.min_distance) < 0
    assert float(res.pos_err) <= POS_TOL  # the plain answer stands, on its target


def test_the_proofs_never_rule_out_a_target_with_a_clear_configuration(panda, world):
    """Soundness of the two proofs (pinned spheres, the last joint's sweep): targets of
    configurations clear on the sphere model, the hand low over the table, are never ruled
    out, whatever the plain answer."""
    from difik.collision import cpu
    from difik.ik import clearance as C
    from difik.ik import numerical

    q = panda.sample(30000, gen(14))
    T = panda.fk(q)
    top = 0.12
    low = (T[:, 2, 3] - top < 0.12) & ((T[:, 0, 3] - 0.55).abs() < 0.28) & \
        (T[:, 1, 3].abs() < 0.48)
    q, T = q[low], T[low]
    d = difik.collision.min_distance(panda, q, world=world, self_collision=True)
    T = T[d >= 0][:60]
    assert len(T) >= 40
    plain = ik.solve(panda, T, generator=gen(15))
    problem = numerical.build_problem(panda, T)
    opt = numerical._DEFAULT_OPTIONS
    kin, ps = cpu._kinematics(panda), cpu._pair_set(panda, world, True)
    qa = plain.q.numpy()
    idx = np.arange(len(qa))
    tgt = C._target_rows(problem, idx)[0]
    on = plain.success.numpy()
    assert not C._pinned_out(panda, problem, opt, qa, tgt, on, kin, ps, 0.0).any()
    assert not C._swept_out(panda, problem, opt, qa[on], tgt[on], kin, ps, 0.0).any()
    # the bounds the sweep rests on: the swung link is panda_link6, about the last joint
    assert C._swing(panda, panda.ee)[0] == 6 and C._swing(panda, panda.ee)[-1] == ["panda_link6"]


# --------------------------------------------------------------------------------------------
# solve_casadi with collisions
# --------------------------------------------------------------------------------------------


def test_solve_casadi_keeps_clear_and_says_so(panda, world, cases):
    """Hard clearance constraints in IPOPT: the answers' clearance recomputed on the sphere
    model, success only where clear and on the target, coal's exact meshes clear where it
    says so."""
    T, _ = cases
    res = ik.solve_casadi(panda, T[:5], world=world, self_collision=True)
    d = difik.collision.min_distance(panda, res.q, world=world, self_collision=True,
                                     hulls_below=0.0)
    torch.testing.assert_close(res.min_distance, d, rtol=0, atol=1e-12)
    Tq = panda.fk(res.q)
    pos = (Tq[:, :3, 3] - T[:5, :3, 3]).norm(dim=-1)
    ok = (pos <= 1e-6) & (res.rot_err <= 1e-5) & (d >= 0) & panda.within_limits(res.q)
    assert bool((res.success == ok).all())
    assert float(res.success.double().mean()) >= 0.8
    assert bool(res.extra["constrained"].any())  # their unconstrained answers collide
    cw, cs = coal_clearance(panda, world, res.q[res.success].numpy())
    assert (cw > 0).all() and (cs > 0).all()


def test_solve_casadi_margin_and_the_constraints_bound_the_distances(panda, world, cases):
    from difik.ik.casadi import CasadiOptions, build_casadi_clearance_ik

    T, _ = cases
    res = ik.solve_casadi(panda, T[:2], world=world, self_collision=True, margin=0.01)
    assert bool((res.min_distance[res.success] >= 0.01).all())
    assert bool(res.success.any())
    # the symbolic constraints: one per link pair and (link, obstacle), a soft minimum that
    # lower-bounds the sphere model's distance by at most soft_min * log(pairs)
    prob = build_casadi_clearance_ik(panda, world, True)
    dist = difik.collision.distances(panda, panda.sample(30, gen(16)), world=world,
                                     self_collision=True)
    names = list(dist.pairs)
    assert sorted(map(tuple, prob.names)) == sorted(map(tuple, names))
    q = panda.sample(30, gen(16))
    g = np.stack([np.asarray(prob.constraints(qi.numpy())).ravel() for qi in q])
    exact = difik.collision.distances(panda, q, world=world, self_collision=True)
    col = [names.index(tuple(n)) for n in prob.names]
    e = exact.values.numpy()[:, col]
    tau = CasadiOptions().soft_min
    assert (g <= e + 1e-12).all() and (g >= e - tau * math.log(256) - 1e-12).all()


def test_solve_casadi_bad_collision_arguments(panda, world):
    T = panda.fk(panda.sample(1, gen(17)))[0]
    with pytest.raises(InvalidArgumentError, match="margin"):
        ik.solve_casadi(panda, T, world=world, margin=-0.01)
    with pytest.raises(InvalidArgumentError, match="margin"):
        ik.solve_casadi(panda, T, margin=0.01)
    with pytest.raises(InputTypeError, match="World"):
        ik.solve_casadi(panda, T, world=[("box", 1)])
    with pytest.raises(InputTypeError, match="self_collision"):
        ik.solve_casadi(panda, T, self_collision="yes")
    with pytest.raises(InvalidArgumentError, match="q_ref"):
        ik.solve_casadi(panda, T, world=world, q_ref=torch.zeros(7, dtype=torch.float64))
    with pytest.raises(InvalidArgumentError, match="frames|q_ref"):
        ik.solve_casadi(panda, {"panda_hand": T}, world=world)
    with pytest.raises(InvalidArgumentError, match="best_effort"):
        ik.solve_casadi(panda, T, world=world, rotation="best_effort")


# --------------------------------------------------------------------------------------------
# Honest verdicts: every pair that can touch, and no geometry is no answer
# --------------------------------------------------------------------------------------------

#: Baxter with its left gripper's right finger tip 18 mm inside the right gripper's base (coal
#: on the meshes), every other pair clear on the spheres. 5000 random configurations never bring
#: that pair into contact, so the old "never in contact" filter left it unchecked and this q
#: passed as clear.
BAXTER_CROSSED = [-0.469, -0.198, 0.98, -2.748, 2.391, -0.5, 1.846, 1.205, 0.02, -0.536, 0.049,
                  -1.971, 2.069, -1.916, -0.661, 2.117, 0.008]
CROSSED_PAIR = frozenset(("right_gripper_base_link", "l_gripper_r_finger_tip"))


def _coal_pair(robot, q, a, b):
    """coal's exact distance between the collision meshes of links ``a`` and ``b``."""
    import pinocchio as pin

    from difik.reference import Reference
    from difik.urdf import example_robot_data_dir, quiet

    ref = Reference(robot)
    with quiet():
        geom = pin.buildGeomFromUrdfString(ref.model, robot.urdf, pin.COLLISION, package_dirs=[
            str(example_robot_data_dir().parent.parent)])
    names = [ref.model.frames[g.parentFrame].name for g in geom.geometryObjects]
    for i, n in enumerate(names):
        for j, m in enumerate(names):
            if n == a and m == b:
                geom.addCollisionPair(pin.CollisionPair(i, j))
    gd = pin.GeometryData(geom)
    out = []
    for qi in np.atleast_2d(np.asarray(q)):
        pin.computeDistances(ref.model, ref.model.createData(), geom, gd, ref.q_pin(qi))
        out.append(min(r.min_distance for r in gd.distanceResults))
    return np.array(out)


def test_baxter_crossed_grippers_are_checked_and_never_pass_as_clear():
    """Regression (issue: 2 of 30 crossed-arm answers flagged success 4-6 mm inside the other
    gripper): the pair stays checked, the crossed q is flagged, and answers to its own targets
    that are flagged success are clear on the meshes."""
    baxter = difik.load("baxter")
    sp = difik.collision.self_pairs(baxter)
    assert CROSSED_PAIR in {frozenset(p) for p in sp.never}  # the sample never saw it touch
    assert CROSSED_PAIR in {frozenset(p) for p in sp.pairs}  # ... and it is checked
    q = torch.tensor(BAXTER_CROSSED, dtype=torch.float64)
    a, b = sorted(CROSSED_PAIR)
    assert _coal_pair(baxter, q.numpy(), a, b)[0] < -0.015
    res = difik.collision.distances(baxter, q, self_collision=True)
    assert float(res.min) < 0 and frozenset(res.closest_pair) == CROSSED_PAIR
    assert float(difik.collision.min_distance(baxter, q, self_collision=True,
                                              hulls_below=0.0)) < 0
    T = {f: baxter.fk(q, frame=f) for f in ("left_gripper", "right_gripper")}
    sol = ik.solve(baxter, T, q0=q, self_collision=True, generator=gen(4))
    d = difik.collision.min_distance(baxter, sol.q, self_collision=True, hulls_below=0.0)
    assert bool(sol.success) == bool(d >= 0 and sol.pos_err.max() <= POS_TOL)
    if bool(sol.success):
        assert _coal_pair(baxter, sol.q.numpy(), a, b)[0] > 0


def test_no_collision_geometry_is_an_error_not_a_success():
    """A URDF without <collision> elements, asked to avoid a box its arm sits inside: every
    entry point says there is nothing to check, naming the links, instead of success=True with
    min_distance=inf."""
    from difik.errors import MissingCollisionGeometryError

    robot = difik.load("planar_2r")
    assert robot.collision.links == []
    box = difik.World().add_box("box", center=(0.0, 0.0, 0.0), size=(4.0, 4.0, 4.0))
    q = robot.sample(3, gen(5))
    T = robot.fk(q)
    calls = [lambda: ik.solve(robot, T, world=box),
             lambda: ik.solve(robot, T[0], world=box),
             lambda: ik.solve(robot, T, self_collision=True),
             lambda: difik.collision.min_distance(robot, q, world=box),
             lambda: difik.collision.min_distance(robot, q, world=box, hulls_below=0.0),
             lambda: difik.collision.distances(robot, q, self_collision=True),
             lambda: ik.Tracker(robot, q[0], dt=0.01, world=box),
             lambda: ik.solve_casadi(robot, T[:1], world=box)]
    for call in calls:
        with pytest.raises(MissingCollisionGeometryError, match="link1") as info:
            call()
        assert "link1" in info.value.links and isinstance(info.value, ValueError)
    # without a collision request nothing changes
    assert bool(ik.solve(robot, T, generator=gen(6)).success.all())


def test_margin_beyond_the_proven_reach_is_refused(panda):
    T = panda.fk(panda.sample(2, gen(7)))
    with pytest.raises(InvalidArgumentError, match="PAIR_REACH"):
        ik.solve(panda, T, self_collision=True, margin=difik.collision.PAIR_REACH)


def test_one_verdict_on_every_path(panda, world, cases):
    """solve on the CPU, the torch path (CUDA's, run here on a CPU robot) and the Tracker judge
    clearance the same way: the spheres, and the convex hulls where the spheres are within the
    margin. An answer clear on the hulls but not on the spheres is clear on every path."""
    from difik.ik import clearance_torch, numerical

    T, _ = cases
    res = ik.solve(panda, T, world=world, self_collision=True, generator=gen(3))
    opt = numerical.solve_options(None, {}, None, None, None)
    res_torch = clearance_torch._solve_torch(panda, T, None, None, opt, gen(3), kind=None,
                                       rotation="full", weights=None, world=world,
                                       self_collision=True, margin=0.0, t_start=0.0)
    for r in (res, res_torch):
        d = difik.collision.min_distance(panda, r.q, world=world, self_collision=True,
                                         hulls_below=0.0)
        torch.testing.assert_close(r.min_distance, d, rtol=0, atol=1e-12)
        assert bool((r.success <= (d >= 0)).all()) and float(r.success.double().mean()) >= 0.75
    # a configuration clear on the hulls but not on the spheres, and its own pose as the target
    q = panda.sample(400, gen(9))
    spheres = difik.collision.min_distance(panda, q, world=world, self_collision=True)
    hulls = difik.collision.min_distance(panda, q, world=world, self_collision=True,
                                         hulls_below=0.0)
    hulls_only = torch.nonzero((spheres < 0) & (hulls > 0.005)).flatten()
    assert len(hulls_only), "some configurations should be clear on the hulls only"
    qh = q[int(hulls_only[0])]
    Th = panda.fk(qh)
    tr = ik.Tracker(panda, qh, dt=0.01, world=world, self_collision=True)
    out = tr.step(Th)  # already on the target: the tick stays, judged as solve judges
    for r in (out, ik.solve(panda, Th, q0=qh, world=world, self_collision=True),
              clearance_torch._solve_torch(panda, Th, qh, None, opt, gen(3), kind=None,
                                     rotation="full", weights=None, world=world,
                                     self_collision=True, margin=0.0, t_start=0.0)):
        d = difik.collision.min_distance(panda, r.q, world=world, self_collision=True,
                                         hulls_below=0.0)
        assert abs(float(r.min_distance) - float(d)) <= 1e-12 and float(d) > 0
        assert bool(r.success)
