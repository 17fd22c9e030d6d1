"""The step rule's backends pinned to each other: the task error in torch (``ik.lm``) and in
CasADi SX (``ik.sx_math``), the damped least-squares step in torch, in numpy's normal equations
and in SX, the one packed target layout, and the one judgement of a returned ``q``."""

import math
import types

import numpy as np
import pytest
import torch

from difik.geometry import pose_errors
from difik.ik import lm, sx_math
from difik.ik.problem import judge, pack_targets


def gen(seed):
    return torch.Generator().manual_seed(seed)


def _targets(robot, n, seed):
    """Poses near the robot's (some rotations near pi away) and their configurations."""
    q = robot.sample(n, gen(seed))
    T = robot.fk(robot.sample(n, gen(seed + 1)))
    return q, T


def test_task_error_torch_and_sx_agree(robots):
    ca = pytest.importorskip("casadi")
    robot = robots("panda")
    q, T_t = _targets(robot, 64, 1)
    T = robot.fk(q)
    e_torch = lm.pose_error(T, T_t[:, :3, 3], T_t[:, :3, :3])
    tgt = pack_targets([T_t.numpy()])
    p, R, t = ca.SX.sym("p", 3), ca.SX.sym("R", 3, 3), ca.SX.sym("t", 12)
    ep, er = sx_math.task_error(ca, p, R, t, True)
    pe, re = sx_math.frame_errors(ca, p, R, t, True)
    f = ca.Function("e", [p, R, t], [ca.vertcat(ep, er, pe, re)])
    for i in range(len(q)):
        out = np.asarray(f(T[i, :3, 3].numpy(), T[i, :3, :3].numpy(), tgt[i])).ravel()
        np.testing.assert_allclose(out[:6], e_torch[i].numpy(), atol=1e-12, rtol=0)
        p_err, r_err = pose_errors(T_t[i], T[i])
        np.testing.assert_allclose(out[6:], [float(p_err), float(r_err)], atol=1e-12, rtol=0)
    # positions: the first three rows, no rotation
    e_pos = lm.pose_error(T, T_t[:, :3, 3])
    torch.testing.assert_close(e_pos, e_torch[:, :3], atol=0, rtol=0)


def test_pack_targets_one_layout():
    T = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1).numpy()
    T[:, :3, 3] = [[1, 2, 3], [4, 5, 6], [7, 8, 9]]
    T[1, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    p = np.array([[0.1, 0.2, 0.3]] * 3)
    out = pack_targets([T, p])
    assert out.shape == (3, 24)
    np.testing.assert_array_equal(out[:, :3], T[:, :3, 3])
    np.testing.assert_array_equal(out[1, 3:12], T[1, :3, :3].ravel())
    np.testing.assert_array_equal(out[:, 12:15], p)
    np.testing.assert_array_equal(out[:, 15:], 0.0)
    buf = np.zeros(24)
    pack_targets([T[1], p[0]], buf)  # one row in place (the Tracker's buffer)
    np.testing.assert_array_equal(buf, out[1])


@pytest.mark.parametrize("m", [6, 3, 9])
def test_step_torch_numpy_and_sx_agree(robots, m):
    ca = pytest.importorskip("casadi")
    robot = robots("panda")
    R, n = 40, robot.dof
    q = robot.clamp(robot.sample(R, gen(3)) * 1.2)  # some joints on their bounds
    A = torch.randn(R, m, n, generator=gen(4), dtype=torch.float64)
    r = 0.1 * torch.randn(R, m, generator=gen(5), dtype=torch.float64)
    lam = 10 ** (-4 * torch.rand(R, generator=gen(6), dtype=torch.float64))
    lo, hi = robot.lower, robot.upper
    dq = lm.step(A, r, lam, q, lo, hi, math.inf)
    held = lm.held(q, (A.transpose(-1, -2) @ r[..., None])[..., 0], lo, hi)
    assert bool(held.any()) and bool((dq[held] == 0).all())
    # numpy, from the normal equations
    An, rn = A.numpy(), r.numpy()
    H = An.transpose(0, 2, 1) @ An
    b = (An.transpose(0, 2, 1) @ rn[..., None])[..., 0]
    dq_np = lm.step_normal(H, b, lam.numpy(), q.numpy(), lo.numpy(), hi.numpy(), math.inf)
    np.testing.assert_allclose(dq_np, dq.numpy(), atol=1e-9, rtol=1e-7)
    # SX (the CPU loops' damped least squares), on the free joints
    Js, rs, ls = ca.SX.sym("J", m, n), ca.SX.sym("r", m), ca.SX.sym("lam")
    J_rows = [[Js[i, c] for c in range(n)] for i in range(m)]
    f = ca.Function("dls", [Js, rs, ls],
                    [ca.vertcat(*sx_math._dls(ca, J_rows, [rs[i] for i in range(m)], ls, m, n))])
    for i in range(R):
        Ai = An[i] * (~held[i].numpy())[None, :]
        out = np.asarray(f(Ai, rn[i], float(lam[i]))).ravel()
        np.testing.assert_allclose(out, dq[i].numpy(), atol=1e-9, rtol=1e-7)
    # the cap keeps the direction and bounds the largest entry
    capped = lm.step(A, r, lam, q, lo, hi, 0.01)
    assert float(capped.abs().max()) <= 0.01 + 1e-15
    big = dq.abs().amax(-1) > 0.01
    torch.testing.assert_close(capped[big] * (dq[big].abs().amax(-1) / 0.01)[:, None], dq[big])


def test_damping_update_torch_and_numpy():
    mu = np.array([1e-13, 1.0, 999.0, 5.0])
    acc = np.array([True, True, False, False])
    out = lm.damping_update(acc, mu)
    np.testing.assert_allclose(out, [lm.MU_MIN, 1 / 3, lm.MU_MAX, 20.0])
    out_t = lm.damping_update(torch.from_numpy(acc), torch.from_numpy(mu))
    np.testing.assert_array_equal(out_t.numpy(), out)


def test_judge_matches_the_result_verdict(robots):
    from difik.ik.result import evaluate

    robot = robots("panda")
    q = robot.sample(50, gen(8))
    q[5, 0] = robot.upper[0] + 1e-9  # past its limit
    T = robot.fk(q)
    noise = torch.zeros(50, 4, 4, dtype=torch.float64)
    noise[::3, 0, 3] = 2e-5  # every third target off by more than the tolerance
    pos, rot, success = evaluate(robot, T + noise, "pose", q, 1e-5, 1e-4)
    lo, hi = robot.lower.numpy(), robot.upper.numpy()
    ok = judge(q.numpy(), pos.numpy(), rot.numpy(), lo, hi, [True], 1e-5, 1e-4)
    np.testing.assert_array_equal(ok, success.numpy())
    assert not ok[::3].any() and not ok[5] and ok.sum() == 50 - 18
    sol = types.SimpleNamespace(q=q, pos_err=pos, rot_err=rot, pos_tol=1e-5, rot_tol=1e-4)
    # one row: plain Python, the same answer; NaN and a joint past its limit fail
    assert bool(judge(sol.q[1].numpy(), sol.pos_err[1].numpy(), sol.rot_err[1].numpy(), lo, hi,
                      [True], sol.pos_tol, sol.rot_tol))
    q_bad = sol.q[1].numpy().copy()
    q_bad[0] = np.nan
    assert not judge(q_bad, 0.0, 0.0, lo, hi, [True], 1e-5, 1e-4)
    q_bad[0] = hi[0] + 1e-9
    assert not judge(q_bad, 0.0, 0.0, lo, hi, [True], 1e-5, 1e-4)
    # several frames: a best-effort rotation is not judged
    pos, rot = np.zeros((2, 2)), np.array([[0.0, 0.5], [0.5, 0.0]])
    qq = np.stack([sol.q[1].numpy()] * 2)
    np.testing.assert_array_equal(judge(qq, pos, rot, lo, hi, [True, False], 1e-5, 1e-4),
                                  [True, False])
