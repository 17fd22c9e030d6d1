"""The SX loop (difik.ik.sx): its arithmetic against independent references, the single-target
front end against the general path, and its inputs."""

import threading

import numpy as np
import pytest
import torch

from difik import ik, reference
from difik.errors import InvalidArgumentError, InvalidTargetError, ShapeError
from difik.geometry import log_so3
from difik.ik import sx
from difik.ik.numerical import IKOptions

pytest.importorskip("casadi")


def gen(seed):
    return torch.Generator().manual_seed(seed)


def fresh_rows(kern, q, opt):
    L = kern.L
    X = np.zeros((len(q), L.width))
    X[:, L.q] = q
    X[:, L.cost] = np.inf
    X[:, L.mu], X[:, L.nu], X[:, L.fresh] = opt.damping, 2.0, 1.0
    return X


@pytest.mark.parametrize("name, pose", [("panda", True), ("ur5", True), ("so101", False),
                                        ("so101", True), ("planar_3link", False)])
def test_evaluated_rows_hold_the_error_and_jacobian_of_pinocchio(robots, name, pose):
    # A fresh row's first iteration evaluates its seed: its stored error and Jacobian must be
    # the task error and the geometric Jacobian (rows [v; w], base-aligned) at that q. (SO-101's
    # pose rows are 6 > 5 joints: the (J^T J + lam I) form.)
    robot = robots(name)
    opt = IKOptions(rot_weight=0.7)
    kern = sx.kernel(robot, pose, opt, ref=False)
    q = robot.sample(5, gen(1))
    T_t = robot.fk(robot.sample(5, gen(2)))
    tgt = np.concatenate([T_t[:, :3, 3].numpy(), T_t[:, :3, :3].reshape(5, 9).numpy()], 1)
    ws = kern.rows(5)
    ws.state[:] = fresh_rows(kern, q.numpy(), opt)
    ws.tgt[:] = tgt
    X = ws.run(1)
    L, m, n = kern.L, kern.m, kern.n
    J_ref = torch.as_tensor(reference.jacobian(robot, q))
    T = robot.fk(q)
    e_ref = T_t[:, :3, 3] - T[:, :3, 3]
    J_w = J_ref.clone()
    if pose:
        e_ref = torch.cat([e_ref, 0.7 * log_so3(T_t[:, :3, :3] @ T[:, :3, :3].transpose(-1, -2))],
                          -1)
        J_w[:, 3:] *= 0.7
    np.testing.assert_allclose(X[:, L.e], e_ref.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(X[:, L.J].reshape(5, m, n), J_w[:, :m].numpy(), rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(X[:, L.cost], (e_ref ** 2).sum(-1).numpy(), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(X[:, L.q], q.numpy())  # an evaluation moves nothing


def test_full_pose_on_five_joints_takes_the_normal_equations(robots):
    # 6 rows > 5 joints: dq = (J^T J + lam I)^-1 J^T e; reachable poses are solved.
    robot = robots("so101")
    T = robot.fk(robot.sample(8, gen(11)))
    res = ik.solve(robot, T, generator=gen(12))
    assert bool(res.success.all())
    one = ik.solve(robot, T[0], generator=gen(13))
    assert bool(one.success)


def test_one_step_is_the_projected_damped_least_squares_step(robots):
    # The second iteration's candidate, recomputed in numpy: dq = J^T (J J^T + lam I)^-1 e with
    # lam = mu |e|^2 + floor, capped at max_step, clamped to the limits; accepted if it lowers
    # the cost.
    from difik.ik import sx as small

    robot = robots("panda")
    opt = IKOptions()
    kern = sx.kernel(robot, True, opt, ref=False)
    q = robot.sample(4, gen(3))
    T_t = robot.fk(q + 0.05)  # near: every step is accepted
    tgt = np.concatenate([T_t[:, :3, 3].numpy(), T_t[:, :3, :3].reshape(4, 9).numpy()], 1)
    ws = kern.rows(4)
    ws.state[:] = fresh_rows(kern, q.numpy(), opt)
    ws.tgt[:] = tgt
    X1 = ws.run(1).copy()
    X2 = ws.run(1)
    L = kern.L
    J, e = X1[:, L.J].reshape(4, 6, 7), X1[:, L.e]
    lam = X1[:, L.mu] * X1[:, L.cost] + small._FLOOR
    y = np.linalg.solve(J @ J.transpose(0, 2, 1) + lam[:, None, None] * np.eye(6), e[..., None])
    dq = np.einsum("rji,rj->ri", J, y[..., 0])
    dq *= (opt.max_step / np.maximum(np.abs(dq).max(-1), opt.max_step))[:, None]
    q_c = np.clip(X1[:, L.q] + dq, kern.lower, kern.upper)
    np.testing.assert_allclose(X2[:, L.q], q_c, rtol=0, atol=1e-12)
    assert (X2[:, L.cost] < X1[:, L.cost]).all()


def test_rotation_log_near_pi_matches_geometry(robots):
    ca = pytest.importorskip("casadi")
    M = ca.SX.sym("M", 3, 3)
    f = ca.Function("log3", [M], [sx._log3(ca, M)])
    g = gen(4)
    axes = torch.randn(6, 3, generator=g, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    angles = torch.tensor([0.0, 1e-9, 0.3, 3.0, np.pi - 1e-7, np.pi], dtype=torch.float64)
    from difik.geometry import skew

    R = torch.linalg.matrix_exp(skew(axes * angles[:, None]))
    want = log_so3(R)
    for i in range(6):
        got = np.asarray(f(R[i].numpy())).ravel()
        np.testing.assert_allclose(got, want[i].numpy(), rtol=0, atol=1e-9)


def test_single_call_matches_the_general_path(robots):
    # The single-target front end (no batch machinery) returns what the general path returns for
    # the same target and the same random stream: q, errors, flags, shapes and dtypes.
    robot = robots("panda")
    T = robot.fk(robot.sample(6, gen(5)))
    for i in range(6):
        one = ik.solve(robot, T[i], generator=gen(10 + i))
        batch = ik.solve(robot, T[i:i + 1], generator=gen(10 + i))
        assert one.q.shape == (7,) and one.success.shape == () and one.pos_err.shape == ()
        assert one.success.dtype == torch.bool and one.iterations.dtype == torch.int64
        assert one.q.dtype == torch.float64 and one.pos_err.dtype == torch.float64
        torch.testing.assert_close(one.q, batch.q[0], rtol=0, atol=0)
        assert bool(one.success) == bool(batch.success[0])
        # and the errors are the independent recomputation's
        pe, re, ok = ik.result.evaluate(robot, T[i], "pose", one.q, 1e-5, 1e-4)
        torch.testing.assert_close(one.pos_err, pe, rtol=0, atol=1e-15)
        torch.testing.assert_close(one.rot_err, re, rtol=0, atol=1e-14)
        assert bool(ok) == bool(one.success)


def test_single_call_tracking_matches_the_general_path(robots):
    robot = robots("so101")
    q = robot.sample(3, gen(6))
    p = robot.fk(q)[:, :3, 3]
    q0 = robot.clamp(q + 0.05)
    for i in range(3):
        one = ik.solve(robot, p[i], q0=q0[i], q_ref=q0[i])
        batch = ik.solve(robot, p[i:i + 1], q0=q0[i:i + 1], q_ref=q0[i:i + 1])
        torch.testing.assert_close(one.q, batch.q[0], rtol=0, atol=0)
        assert bool(one.success) and float(one.rot_err) == 0.0


def test_single_call_inputs_are_refused_as_in_batches(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(1, gen(7)))[0]
    with pytest.raises(ShapeError, match="kind='position'"):
        ik.solve(robot, T[:3, :3])
    bad = T.clone()
    bad[0, 3] = float("nan")
    with pytest.raises(InvalidTargetError, match="NaN"):
        ik.solve(robot, bad)
    bad = T.clone()
    bad[:3, :3] *= 1.01
    with pytest.raises(InvalidTargetError, match="orthonormal"):
        ik.solve(robot, bad)
    bad = T.clone()
    bad[:3, 0] *= -1.0
    with pytest.raises(InvalidTargetError, match="reflection"):
        ik.solve(robot, bad)
    with pytest.raises(ShapeError, match="dof = 7"):
        ik.solve(robot, T, q0=torch.zeros(6, dtype=torch.float64))
    with pytest.raises(InvalidArgumentError, match="NaN"):
        ik.solve(robot, T, q_ref=torch.full((7,), float("nan"), dtype=torch.float64))
    with pytest.raises(InvalidArgumentError, match="num_seeds"):
        ik.solve(robot, T, num_seeds=0)
    with pytest.raises(ShapeError, match=r"\(\*batch, 4, 4\) poses"):
        ik.solve(robot, T[:3, 3], kind="pose")


def test_single_calls_in_float32_and_from_numpy(robots):
    robot = robots("panda", torch.float32)
    T = robot.fk(robot.sample(1, gen(8)))[0]
    res = ik.solve(robot, T, generator=gen(9))  # the general path (float32 result)
    assert res.q.dtype == torch.float32 and bool(res.success)
    robot64 = robots("panda")
    T64 = robot64.fk(robot64.sample(1, gen(8)))[0]
    res = ik.solve(robot64, T64.numpy(), generator=gen(9))
    assert res.q.dtype == torch.float64 and bool(res.success)


def test_threads_share_a_kernel(robots):
    # Each thread has its own row workspaces: concurrent solves on one robot do not mix.
    robot = robots("panda")
    T = robot.fk(robot.sample(24, gen(10)))
    ik.solve(robot, T[0])  # build the kernel and the table once
    out = [None] * 24

    def work(lo):
        g = gen(lo)
        for i in range(lo, lo + 12):
            out[i] = ik.solve(robot, T[i], generator=g)

    ts = [threading.Thread(target=work, args=(lo,)) for lo in (0, 12)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for i, r in enumerate(out):
        assert bool(r.success)
        pe, re, _ = ik.result.evaluate(robot, T[i], "pose", r.q, 1e-5, 1e-4)
        assert float(pe) <= 1e-5 and float(re) <= 1e-4


@pytest.mark.parametrize("ref", [False, True])
def test_first_blocks_equal_their_iterations(robots, ref):
    # The first block of a solve starts with the seeds' evaluation alone (the step folded away
    # for rows known to be fresh): the same state as that many generic iterations.
    robot = robots("panda")
    opt = IKOptions()
    kern = sx.kernel(robot, True, opt, ref=ref)
    q = robot.sample(6, gen(14))
    T_t = robot.fk(robot.clamp(q + 0.1))
    tgt = np.concatenate([T_t[:, :3, 3].numpy(), T_t[:, :3, :3].reshape(6, 9).numpy()], 1)
    out = []
    for blocks in ([("first", sx.FIRST_WARM)], [1] * sx.FIRST_WARM):
        ws = kern.rows(6)
        ws.state[:] = kern.fresh_row
        ws.state[:, kern.L.q] = q.numpy()
        ws.tgt[:] = tgt
        if ref:
            ws.q_ref[:] = q.numpy()
        for b in blocks:
            X = ws.run(b)
        out.append(X.copy())
    np.testing.assert_array_equal(out[0], out[1])


def test_single_calls_wrap_continuous_joints_and_solve_prismatic_ones(robots):
    import math

    from test_ik_numerical import PRISMATIC_URDF

    import difik

    robot = robots("planar_3link")  # continuous joints
    q_true = robot.sample(4, gen(15))
    p = robot.fk(q_true)[:, :3, 3]
    for i in range(4):
        q0 = q_true[i] + 2 * math.pi * torch.tensor([3.0, -5.0, 7.0], dtype=torch.float64)
        res = ik.solve(robot, p[i], q0=q0, num_seeds=0, restarts=False)
        assert bool(res.success) and int(res.iterations) == 0  # wrapped: at the solution
        assert bool(((res.q >= -math.pi) & (res.q < math.pi)).all())
    robot = difik.load(PRISMATIC_URDF)
    T = robot.fk(robot.sample(4, gen(16)))
    for i in range(4):
        assert bool(ik.solve(robot, T[i], generator=gen(17 + i)).success)


def test_the_two_loops_take_the_same_steps(robots):
    """The PyTorch loop (large batches) and the SX loop (everything else) are one step rule
    written twice: from the same warm seeds, without random seeds or restarts, they return the
    same answers after the same number of iterations."""
    from difik.ik import numerical

    robot = robots("panda")
    g = gen(40)
    q_true = robot.sample(16, g)
    T = robot.fk(q_true)
    q0 = robot.clamp(q_true + 0.15 * torch.randn(16, 7, generator=g, dtype=torch.float64))
    opt = IKOptions(num_seeds=0, restarts=False)
    problem = numerical.build_problem(robot, T, q0)
    q_torch, it_torch, _ = numerical._solve_problem(problem, opt, None)
    res = ik.solve(robot, T, q0=q0, options=opt)
    assert res.extra["path"] == "lean" and bool(res.success.all())
    torch.testing.assert_close(res.q, q_torch, rtol=0, atol=1e-10)
    torch.testing.assert_close(res.iterations, it_torch, rtol=0, atol=0)
