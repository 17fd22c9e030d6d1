"""difik.ik.solve_path: exact waypoints, the velocity bound, a path that greedy solvers jump
on, the implicit gradient against central differences, honest failures."""

import math

import pytest
import torch

import difik
from difik import ik
from difik.errors import InvalidArgumentError, ShapeError

pytest.importorskip("casadi")


def gen(seed):
    return torch.Generator().manual_seed(seed)


def joint_sines(robot, steps, seed, amplitude=0.6):
    """Every joint a sine of ``amplitude`` times its half range about the middle, random phase
    and frequency (benchmarks/tracking.py's replays)."""
    g = gen(seed)
    mid, half = (robot.lower + robot.upper) / 2, (robot.upper - robot.lower) / 2
    f = 0.5 + 1.5 * torch.rand(robot.dof, generator=g, dtype=torch.float64)
    ph = 2 * math.pi * torch.rand(robot.dof, generator=g, dtype=torch.float64)
    t = torch.linspace(0, 1, steps, dtype=torch.float64)[:, None]
    return robot.clamp(mid + amplitude * half * torch.sin(2 * math.pi * f * t + ph))


def start(robot):
    return robot.clamp(torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
                                    dtype=torch.float64))


def check_path(robot, res, T, q0, dt, kind="pose"):
    """What the verdict claims, recomputed here: FK errors, limits, steps."""
    P = robot.fk(res.q)
    if kind == "pose":
        p_err, r_err = difik.geometry.pose_errors(T, P)
    else:
        p_err, r_err = (P[:, :3, 3] - T).norm(dim=-1), torch.zeros(len(T), dtype=T.dtype)
    ok = (p_err <= res.pos_tol) & (r_err <= res.rot_tol) & robot.within_limits(res.q)
    prev = torch.cat([q0[None], res.q[:-1]]) if q0 is not None else torch.cat(
        [res.q[:1], res.q[:-1]])
    step_ok = ((res.q - prev).abs() <= robot.velocity_limits * dt).all(-1)
    return ok, step_ok


@pytest.fixture(scope="module")
def panda():
    return difik.load("panda")


def test_waypoints_exact_inside_velocity_limits_and_no_jump_where_greedy_jumps(panda):
    # A replay of a smooth joint path through its hand poses: greedy solve(q_ref=q_prev)
    # jumps (the null-space choice that dooms it is made many waypoints before the limit);
    # solve_path is exact at every waypoint, inside the velocity limits, and its largest step
    # is close to the original path's.
    N, dt = 150, 0.08
    q_traj = joint_sines(panda, N, 1)
    T = panda.fk(q_traj)
    jump0 = float((q_traj[1:] - q_traj[:-1]).abs().max())
    assert float(((q_traj[1:] - q_traj[:-1]).abs() / (panda.velocity_limits * dt)).max()) < 1
    res = ik.solve_path(panda, T, q0=q_traj[0], dt=dt)
    assert res.fraction == 1.0 and res.first_failure is None and bool(res.success.all())
    ok, step_ok = check_path(panda, res, T, q_traj[0], dt)
    assert bool(ok.all()) and bool(step_ok.all())
    assert float(res.step_ratio.max()) <= 1.0
    jump = float((res.q - torch.cat([q_traj[:1], res.q[:-1]])).abs().max())
    assert jump <= 1.5 * jump0
    greedy, q_prev = [], q_traj[0]
    for k in range(N):
        q_prev = ik.solve(panda, T[k], q0=q_prev, q_ref=q_prev, generator=gen(k)).q
        greedy.append(q_prev)
    greedy = torch.stack(greedy)
    g_jump = float((greedy - torch.cat([q_traj[:1], greedy[:-1]])).abs().max())
    assert g_jump > 3 * jump0  # the jump solve_path avoids


def test_positions_best_effort_free_start_and_q_ref(panda):
    q0 = start(panda)
    T = panda.fk(q0).repeat(30, 1, 1)
    T[:, 1, 3] += torch.linspace(0.0, 0.2, 30, dtype=torch.float64)
    T[:, 2, 3] -= torch.linspace(0.0, 0.1, 30, dtype=torch.float64)
    dt = 0.05
    pos = ik.solve_path(panda, T[:, :3, 3], q0=q0, dt=dt)
    ok, step_ok = check_path(panda, pos, T[:, :3, 3], q0, dt, kind="position")
    assert bool(pos.success.all() and ok.all() and step_ok.all())
    best = ik.solve_path(panda, T, q0=q0, dt=dt, rotation="best_effort")
    assert bool(best.success.all()) and float(best.rot_err.max()) < 1e-3
    free = ik.solve_path(panda, T, dt=dt, generator=gen(1))  # the start is free
    ok, _ = check_path(panda, free, T, None, dt)
    assert bool(free.success.all() and ok.all()) and float(free.step_ratio[0]) == 0.0
    steps = (free.q[1:] - free.q[:-1]).abs()
    assert bool((steps <= panda.velocity_limits * dt).all())
    q_ref = q0.clone()
    q_ref[2] = 0.5
    ref = ik.solve_path(panda, T, q0=q0, dt=dt, q_ref=q_ref, ref_weight=1.0)
    assert bool(ref.success.all())
    # q_ref pulls the redundant joint towards it along the path
    assert float((ref.q[-1, 2] - 0.5).abs()) < float((pos.q[-1, 2] - 0.5).abs())


def test_several_frames(robots):
    baxter = robots("baxter")
    frames = ["left_gripper", "right_gripper"]
    q = baxter.sample(1, gen(3))[0]
    q0 = q.clone()
    N, dt = 20, 0.1
    T = {f: baxter.fk(q0, frame=f).repeat(N, 1, 1) for f in frames}
    T["left_gripper"][:, 2, 3] += torch.linspace(0, 0.1, N, dtype=torch.float64)
    T["right_gripper"][:, 1, 3] -= torch.linspace(0, 0.1, N, dtype=torch.float64)
    res = ik.solve_path(baxter, T, q0=q0, dt=dt)
    assert res.pos_err.shape == (N, 2) and bool(res.success.all())
    assert float(res.pos_err.max()) <= 1e-5 and float(res.step_ratio.max()) <= 1.0


@pytest.mark.parametrize("newton", [True, False])
def test_implicit_gradient_matches_central_differences(panda, newton):
    # the same KKT point from Newton's method on the block structure and from IPOPT: each's
    # multipliers give the implicit gradient
    q0 = start(panda)
    N = 10
    base = panda.fk(q0).repeat(N, 1, 1)
    base[:, 1, 3] += torch.linspace(0.0, 0.15, N, dtype=torch.float64)
    base[:, 2, 3] += 0.05 * torch.sin(torch.linspace(0, 3, N, dtype=torch.float64))
    w = torch.randn(N, panda.dof, dtype=torch.float64, generator=gen(0))

    def loss(T, q0v):
        with torch.no_grad():
            return float((ik.solve_path(panda, T, q0=q0v, dt=0.1, tol=1e-13,
                                        newton=newton).q * w).sum())

    T = base.clone().requires_grad_(True)
    q0g = q0.clone().requires_grad_(True)
    res = ik.solve_path(panda, T, q0=q0g, dt=0.1, tol=1e-13, newton=newton)
    assert res.q.requires_grad and bool(res.success.all())
    assert (res.extra["status"] == "Newton_Converged") == newton
    (res.q * w).sum().backward()
    eps = 1e-6

    def moved(e, k, twist):
        X = base.clone()
        v, om = twist[:3], twist[3:]
        Rm = torch.linalg.matrix_exp(torch.tensor(
            [[0.0, -om[2], om[1]], [om[2], 0.0, -om[0]], [-om[1], om[0], 0.0]],
            dtype=torch.float64) * e)
        X[k, :3, :3] = Rm @ X[k, :3, :3]
        X[k, :3, 3] += e * torch.tensor(v, dtype=torch.float64)
        return X

    for k, twist in ((4, [0.0, 1.0, 0.3, 0.0, 0.0, 0.0]), (6, [0.0, 0.0, 0.0, 0.2, -0.5, 1.0])):
        fd = (loss(moved(eps, k, twist), q0) - loss(moved(-eps, k, twist), q0)) / (2 * eps)
        dT = (moved(eps, k, twist) - moved(-eps, k, twist)) / (2 * eps)
        ad = float((T.grad * dT).sum())
        assert ad == pytest.approx(fd, rel=1e-5, abs=1e-7)
    e1 = torch.zeros(panda.dof, dtype=torch.float64)
    e1[1] = 1.0
    fd = (loss(base, q0 + eps * e1) - loss(base, q0 - eps * e1)) / (2 * eps)
    assert float(q0g.grad[1]) == pytest.approx(fd, rel=1e-5, abs=1e-7)


def test_collision_aware_path_is_clear_where_the_plain_one_is_not(panda):
    # A ball where the plain answer's elbow passes, clear of the path the poses came from by
    # 3.7 cm (so a clear path inside the velocity limits exists): the collision-aware path is
    # exact at every waypoint and clear, judged by the same verdict as solve.
    N, dt = 60, 0.2
    q_traj = joint_sines(panda, N, 3, amplitude=0.4)
    T = panda.fk(q_traj)
    world = difik.World().add_sphere("ball", center=(-0.2298, 0.1533, 0.4865), radius=0.03)
    assert float(difik.collision.min_distance(panda, q_traj, world=world,
                                              self_collision=False).min()) > 0.03
    plain = ik.solve_path(panda, T, q0=q_traj[0], dt=dt)
    assert plain.min_distance is None
    assert float(difik.collision.min_distance(panda, plain.q, world=world,
                                              self_collision=False).min()) < 0
    res = ik.solve_path(panda, T, q0=q_traj[0], dt=dt, world=world)
    assert bool(res.success.all()) and float(res.min_distance.min()) >= 0.0
    ok, step_ok = check_path(panda, res, T, q_traj[0], dt)
    assert bool(ok.all() and step_ok.all())
    d = difik.collision.min_distance(panda, res.q, world=world, self_collision=False,
                                     hulls_below=0.0)
    torch.testing.assert_close(res.min_distance, d)


def test_honest_when_the_path_cannot_be_followed(panda):
    q0 = start(panda)
    T0 = panda.fk(q0)
    # a line that leaves the reach: solved as far as it can be, the rest flagged
    N = 40
    T = T0.repeat(N, 1, 1)
    T[:, 0, 3] += torch.linspace(0, 1.2, N, dtype=torch.float64)
    res = ik.solve_path(panda, T, q0=q0, dt=0.1)
    assert 0 < res.fraction < 1 and res.first_failure is not None
    assert res.reason in ("out of reach", "velocity limit", "joint limit")
    assert bool(res.success[:res.first_failure].all()) and not bool(
        res.success[res.first_failure:].any())
    assert "out of reach" in res.reasons
    ok, step_ok = check_path(panda, res, T, q0, 0.1)
    assert bool(ok[:res.first_failure].all())
    assert bool(step_ok.all())  # no jump, even where the path is not followed
    # too fast for the velocity limits: nothing flagged success, no jump returned
    T = T0.repeat(5, 1, 1)
    T[:, 1, 3] += torch.linspace(0.05, 0.5, 5, dtype=torch.float64)
    res = ik.solve_path(panda, T, q0=q0, dt=0.01)
    assert res.fraction == 0.0 and res.first_failure == 0 and res.reason == "velocity limit"
    assert not bool(res.success.any())
    assert float(res.step_ratio.max()) <= 1.0


def test_bad_input_is_refused(panda):
    q0 = start(panda)
    T = panda.fk(q0).repeat(3, 1, 1)
    with pytest.raises(InvalidArgumentError, match="dt"):
        ik.solve_path(panda, T, q0=q0, dt=0.0)
    with pytest.raises(ShapeError, match="dt"):
        ik.solve_path(panda, T, q0=q0, dt=torch.ones(4))
    with pytest.raises(ShapeError, match="q0"):
        ik.solve_path(panda, T, q0=q0[:3], dt=0.1)
    with pytest.raises(ShapeError, match="targets"):
        ik.solve_path(panda, T[0], q0=q0, dt=0.1)
    with pytest.raises(InvalidArgumentError, match="tracks"):
        ik.solve_path(panda, T, q0=q0, dt=0.1, tracks=0)
    with pytest.raises(InvalidArgumentError, match="unknown path option"):
        ik.solve_path(panda, T, q0=q0, dt=0.1, step=3)


def test_newton_and_ipopt_reach_the_same_path(panda):
    # A smooth replay whose optimum leaves every inequality inactive: Newton's method on the
    # block structure (the default) and IPOPT give the same joint path (IPOPT's tolerance);
    # a path whose optimum meets a joint limit goes to IPOPT.
    q0 = start(panda)
    t = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]
    Q = q0 + 0.3 * torch.sin(2 * math.pi * t * torch.tensor([0.5, 0.7, 0.3, 0.6, 0.9, 0.4, 0.8],
                                                             dtype=torch.float64))
    Q = panda.clamp(Q)
    T = panda.fk(Q)
    a = ik.solve_path(panda, T, q0=Q[0], dt=0.05)
    b = ik.solve_path(panda, T, q0=Q[0], dt=0.05, newton=False)
    assert a.extra["status"] == "Newton_Converged" and b.extra["status"] == "Solve_Succeeded"
    assert bool(a.success.all()) and bool(b.success.all())
    assert float((a.q - b.q).abs().max()) < 1e-7
    with pytest.raises(difik.InvalidArgumentError, match="newton"):
        ik.solve_path(panda, T, q0=Q[0], dt=0.05, newton=1)
    # a path whose optimum holds a joint on its limit (the wrist pushed against its upper
    # limit for a stretch): Newton's active set holds it there, as IPOPT does, and the
    # implicit gradient through the held limit matches central differences
    Q[:, 5] = q0[5] + 2.0 * torch.sin(math.pi * t[:, 0])
    Q = panda.clamp(Q)
    T = panda.fk(Q)
    a = ik.solve_path(panda, T, q0=Q[0], dt=0.05)
    b = ik.solve_path(panda, T, q0=Q[0], dt=0.05, newton=False)
    assert a.extra["status"] == "Newton_Converged" and bool(a.success.all())
    assert int((a.q[:, 5] == panda.upper[5]).sum()) >= 1  # held on the limit exactly
    assert float((a.q - b.q).abs().max()) < 1e-6  # (IPOPT nears a bound to its tolerance)
    w = torch.randn(len(T), panda.dof, dtype=torch.float64, generator=gen(1))
    Tg = T.clone().requires_grad_(True)
    res = ik.solve_path(panda, Tg, q0=Q[0], dt=0.05, tol=1e-13)
    (res.q * w).sum().backward()
    eps, k = 1e-6, 30
    dT = torch.zeros_like(T)
    dT[k, 2, 3] = 1.0

    def loss(X):
        with torch.no_grad():
            return float((ik.solve_path(panda, X, q0=Q[0], dt=0.05, tol=1e-13).q * w).sum())

    fd = (loss(T + eps * dT) - loss(T - eps * dT)) / (2 * eps)
    assert float(Tg.grad[k, 2, 3]) == pytest.approx(fd, rel=1e-5, abs=1e-7)


def test_a_floating_robot_follows_a_path_with_its_feet_held():
    # The G1 on its free flyer: both feet held, the CoM's projection held, the left hand along
    # a short arc; the path is the lifted robot's in one chart, the answers on the free flyer
    # (unit quaternions), every waypoint exact by FK of the returned configurations.
    g1 = difik.load("g1", floating=True)
    q0 = g1.neutral()
    feet = ["left_ankle_roll_link", "right_ankle_roll_link"]
    hand = "left_rubber_hand"
    P = g1.fk(q0, frame=feet + [hand])
    N = 8
    s = torch.linspace(0, 1, N, dtype=torch.float64)[:, None]
    hp = P[2, :3, 3] + s * torch.tensor([0.1, 0.03, 0.08], dtype=torch.float64)
    c = g1.com(q0)[:2]
    tg = {feet[0]: P[0].expand(N, 4, 4), feet[1]: P[1].expand(N, 4, 4), hand: hp,
          "com_xy": c.expand(N, 2)}
    res = ik.solve_path(g1, tg, q0=q0, dt=0.05)
    assert res.q.shape == (N, g1.nq) and bool(res.success.all()) and res.fraction == 1.0
    assert float((g1.fk(res.q, frame=hand)[:, :3, 3] - hp).norm(dim=-1).max()) <= 1e-5
    for i, f in enumerate(feet):
        pe, re = difik.geometry.pose_errors(P[i].expand(N, 4, 4), g1.fk(res.q, frame=f))
        assert float(pe.max()) <= 1e-5 and float(re.max()) <= 1e-4
    assert float((g1.com(res.q)[:, :2] - c).norm(dim=-1).max()) <= 1e-5
    assert float((res.q[:, 3:7].norm(dim=-1) - 1).abs().max()) < 1e-12
    vj = (res.q[:, 7:] - torch.cat([q0[None, 7:], res.q[:-1, 7:]])).abs() / 0.05
    assert bool((vj <= g1.velocity_limits[6:] * (1 + 1e-9)).all())


def test_newton_holds_a_velocity_row_where_the_optimum_needs_it(panda):
    # A fast joint-space replay (every joint a sine of 0.6 of its half range, 300 waypoints at
    # dt = 0.04 s): its optimum moves one joint at its velocity limit for a step. Newton's
    # active set holds that row on its bound; IPOPT gives the same path, and both keep every
    # step inside the limits.
    g = torch.Generator().manual_seed(3)
    mid, half = (panda.lower + panda.upper) / 2, (panda.upper - panda.lower) / 2
    f = 0.5 + 1.5 * torch.rand(panda.dof, generator=g, dtype=torch.float64)
    ph = 2 * math.pi * torch.rand(panda.dof, generator=g, dtype=torch.float64)
    t = torch.linspace(0, 1, 300, dtype=torch.float64)[:, None]
    Q = panda.clamp(mid + 0.6 * half * torch.sin(2 * math.pi * f * t + ph))
    T = panda.fk(Q)
    a = ik.solve_path(panda, T, q0=Q[0], dt=0.04)
    b = ik.solve_path(panda, T, q0=Q[0], dt=0.04, newton=False)
    assert a.extra["status"] == "Newton_Converged" and bool(a.success.all())
    assert float(a.step_ratio.max()) > 1 - 1e-5  # a velocity row on its bound
    assert float(a.step_ratio.max()) <= 1.0
    assert float((a.q - b.q).abs().max()) < 1e-6
