"""The implicit gradient of IK answers (difik.ik.implicit) against independent references:
gradcheck of re-solves, Pinocchio's Jacobian, closed forms, and finite differences of CasADi
re-solves."""

import inspect
import math

import numpy as np
import pytest
import torch

import difik
from difik import reference
from difik.errors import InvalidArgumentError, ShapeError
from difik.geometry import skew
from difik.ik import implicit

torch.set_num_threads(1)

#: Re-solves for finite differences: warm-started at the answer, tolerances near rounding.
TIGHT = dict(num_seeds=0, pos_tol=1e-13, rot_tol=1e-13, restarts=False)


def exp_so3(w):
    """Rotation matrices ``(*batch, 3, 3)`` of rotation vectors ``(*batch, 3)`` (differentiable)."""
    th2 = (w * w).sum(-1)[..., None, None]
    th = th2.clamp_min(torch.finfo(w.dtype).tiny).sqrt()  # no inf in sqrt's backward at 0
    small = th2 < 1e-12
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / torch.where(small, 1.0, th))
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / torch.where(small, 1.0, th2))
    K = skew(w)
    return torch.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def moved(T0, xi):
    """``T0 (*batch, 4, 4)`` moved by a base-frame twist ``xi = (dp, dw) (*batch, 6)``:
    ``p = p0 + dp``, ``R = exp([dw]_x) R0`` (so ``dR = [dw]_x R0`` at xi = 0)."""
    R = exp_so3(xi[..., 3:]) @ T0[..., :3, :3]
    p = T0[..., :3, 3] + xi[..., :3]
    top = torch.cat([R, p[..., None]], -1)
    bottom = torch.zeros(*T0.shape[:-2], 1, 4, dtype=T0.dtype)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def jacobian_rows(q, x):
    """``dq/dx`` per target, ``(B, dof, k)``, for ``q (*batch, dof)`` made from ``x (*batch, k)``
    target by target (B = prod(batch))."""
    qf = q.reshape(-1, q.shape[-1])
    rows = [torch.autograd.grad(qf[:, i].sum(), x, retain_graph=True)[0].reshape(qf.shape[0], -1)
            for i in range(qf.shape[1])]
    return torch.stack(rows, 1)


def reached_targets(robot, n, seed, interior=True):
    """``n`` reachable targets and the solver's answers (with ``interior``: none on a bound)."""
    g = torch.Generator().manual_seed(seed)
    T0 = robot.fk(robot.sample(n, g))
    sol = difik.ik.solve(robot, T0, generator=g)
    assert bool(sol.success.all())
    margin = torch.minimum(sol.q - robot.lower, robot.upper - sol.q).min()
    assert not interior or float(margin) > 1e-3, "pick another seed: an answer is on a bound"
    return T0, sol.q


def pinv_free(J, q, robot, tol=1e-8):
    """``pinv`` of ``J (B, m, dof)`` over the joints off their bounds (held columns zero)."""
    free = robot.continuous | ((q > robot.lower + tol) & (q < robot.upper - tol))
    return torch.linalg.pinv(J * free[:, None, :].to(J.dtype))


# ------------------------------------------------------------------------------------------------
# gradcheck of the composed function: twist -> target -> IK answer (re-solved by gradcheck)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_gradcheck_pose(robots, name):
    robot = robots(name)
    T0, q_star = reached_targets(robot, 1, seed=4)
    T0 = T0[0]
    # an exact solution (see test_gradcheck_position_planar): the warm starts begin at the answer
    q_star = difik.ik.solve(robot, T0, q0=q_star[0], pos_tol=1e-12, rot_tol=1e-12).q

    def f(xi):
        return difik.ik.solve(robot, moved(T0, xi), q0=q_star, **TIGHT).q

    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (xi,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_position_planar(robots):
    robot = robots("planar_3r")
    g = torch.Generator().manual_seed(0)
    p0 = robot.fk(robot.sample(1, g))[0, :3, 3]
    # an exact solution: solves warm-started from a point 1e-5 m off would differ from the
    # rule at the answer by O(1e-5) (the first step's Jacobian is the start's)
    q_star = difik.ik.solve(robot, p0, generator=g, pos_tol=1e-12).q

    def f(dxy):
        return difik.ik.solve(robot, p0 + torch.cat([dxy, dxy.new_zeros(1)]), q0=q_star,
                              **TIGHT).q

    dxy = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (dxy,), eps=1e-6, atol=1e-6, rtol=1e-5)


# ------------------------------------------------------------------------------------------------
# The rule: pinv of Pinocchio's Jacobian at the answer
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_matches_pinv_of_pinocchio_jacobian(robots, name):
    robot = robots(name)
    T0, _ = reached_targets(robot, 4, seed=5, interior=False)
    xi = torch.zeros(4, 6, dtype=torch.float64, requires_grad=True)
    sol = difik.ik.solve(robot, moved(T0, xi), generator=torch.Generator().manual_seed(1))
    D = jacobian_rows(sol.q, xi)
    q = sol.q.detach()
    P = pinv_free(torch.as_tensor(reference.jacobian(robot, q)), q, robot)
    rel = (D - P).flatten(1).norm(dim=1) / P.flatten(1).norm(dim=1)
    assert float(rel.max()) <= 1e-6, rel


def test_position_matches_pinv_of_pinocchio_jacobian(robots):
    robot = robots("planar_3r")
    g = torch.Generator().manual_seed(2)
    p = robot.fk(robot.sample(4, g))[:, :3, 3].clone().requires_grad_(True)
    sol = difik.ik.solve(robot, p, generator=g)
    assert bool(sol.success.all())
    D = jacobian_rows(sol.q, p)
    Jv = torch.as_tensor(reference.jacobian(robot, sol.q.detach()))[:, :3]
    P = torch.linalg.pinv(Jv)  # the z row of a planar arm is zero: its gradient is zero
    rel = (D - P).flatten(1).norm(dim=1) / P.flatten(1).norm(dim=1)
    assert float(rel.max()) <= 1e-6, rel
    assert float(D[:, :, 2].abs().max()) == 0.0


def test_entries_of_the_matrix_chain_like_the_twist(robots):
    """Gradients w.r.t. the 4x4 entries, chained by hand through dT/dxi, equal the twist's."""
    robot = robots("panda")
    T0, _ = reached_targets(robot, 1, seed=7)
    T = T0.clone().requires_grad_(True)
    q = difik.ik.solve(robot, T, generator=torch.Generator().manual_seed(0)).q
    w = torch.randn(7, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    gT, = torch.autograd.grad((q * w).sum(), T)
    xi = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    dTdxi = torch.autograd.functional.jacobian(lambda x: moved(T0, x), xi)  # (1,4,4,1,6)
    via_entries = (gT[..., None] * dTdxi[:, :, :, 0]).sum((1, 2))
    P = pinv_free(torch.as_tensor(reference.jacobian(robot, q.detach())), q.detach(), robot)
    expected = w @ P[0]
    assert torch.allclose(via_entries[0], expected, rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# Active set, unreached targets, dtype, shapes, no-grad paths
# ------------------------------------------------------------------------------------------------


def test_joint_on_its_bound_has_zero_gradient(robots):
    robot = robots("panda")
    g = torch.Generator().manual_seed(2)
    q_true = robot.sample(1, g)[0]
    q_true[1] = robot.upper[1]  # joint 2 on its upper bound (a well-conditioned case)
    T0 = robot.fk(q_true)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    sol = difik.ik.solve(robot, moved(T0, xi), q0=q_true, num_seeds=0)
    assert bool(sol.success) and float(sol.q[1].detach()) == float(robot.upper[1])
    D = jacobian_rows(sol.q, xi)[0]
    assert float(D[1].abs().max()) == 0.0
    free = [0, 2, 3, 4, 5, 6]
    J = torch.as_tensor(reference.jacobian(robot, sol.q.detach()))
    P = torch.linalg.pinv(J[:, free])
    assert float((D[free] - P).norm() / P.norm()) <= 1e-9


def test_unreached_target_is_the_least_squares_derivative(robots):
    """planar_2r (links 0.1 m) and a target out of reach at radius r: the least-squares answer
    points the stretched arm at it, q = (atan2(y, x), 0), so dq1 = (-y dx + x dy) / r^2, dq2 = 0
    (the curvature term of the Hessian is what makes it well defined: J has rank 1 there)."""
    robot = robots("planar_2r")
    x, y = 0.3, 0.1
    expected = torch.tensor([[-y, x, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64) / (x * x + y * y)
    # The rule itself, at the exact least-squares answer.
    p = torch.tensor([x, y, 0.0], dtype=torch.float64, requires_grad=True)
    q_ls = torch.tensor([math.atan2(y, x), 0.0], dtype=torch.float64)
    q = implicit.attach(robot, q_ls, [(None, "position", p, 1.0)], torch.tensor(False))
    assert torch.allclose(jacobian_rows(q, p)[0], expected, rtol=0, atol=1e-12)
    # Through the solver, which stops within ~1e-6 of that answer.
    sol = difik.ik.solve(robot, p, generator=torch.Generator().manual_seed(0))
    assert not bool(sol.success)
    assert float((sol.q.detach() - q_ls).abs().max()) < 1e-5
    assert torch.allclose(jacobian_rows(sol.q, p)[0], expected, rtol=0, atol=1e-4)


def test_float32_at_its_tolerance(robots):
    r64, r32 = robots("panda"), robots("panda", torch.float32)
    T0, _ = reached_targets(r64, 3, seed=7)
    xi = torch.zeros(3, 6, dtype=torch.float32, requires_grad=True)
    sol = difik.ik.solve(r32, moved(T0.float(), xi), generator=torch.Generator().manual_seed(0))
    assert bool(sol.success.all()) and sol.q.dtype == torch.float32
    D = jacobian_rows(sol.q, xi)
    assert D.dtype == torch.float32
    q64 = sol.q.detach().double()
    P = pinv_free(r64.jacobian(q64), q64, r64, tol=1e-5)
    rel = (D.double() - P).flatten(1).norm(dim=1) / P.flatten(1).norm(dim=1)
    assert float(rel.max()) <= 1e-4, rel


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batch_shapes(robots, batch):
    robot = robots("panda")
    n = math.prod(batch)
    T0, _ = reached_targets(robot, n, seed=8, interior=False)
    T = T0.reshape(*batch, 4, 4).clone().requires_grad_(True)
    sol = difik.ik.solve(robot, T, generator=torch.Generator().manual_seed(0))
    assert sol.q.shape == (*batch, 7) and sol.q.grad_fn is not None
    w = torch.arange(1.0, 8.0, dtype=torch.float64)
    (sol.q * w).sum().backward()
    assert T.grad.shape == (*batch, 4, 4)
    # Every target's gradient is its own: the same as one target at a time.
    qf, Tf, gf = sol.q.detach().reshape(n, 7), T0, T.grad.reshape(n, 4, 4)
    for k in range(n):
        Tk = Tf[k].clone().requires_grad_(True)
        qk = implicit.attach(robot, qf[k], [(None, "pose", Tk, 1.0)], torch.tensor(True))
        (qk * w).sum().backward()
        assert torch.allclose(Tk.grad, gf[k], rtol=1e-12, atol=1e-14)


def test_no_graph_when_nothing_requires_grad(robots):
    robot = robots("ur5")
    T0, _ = reached_targets(robot, 2, seed=9, interior=False)
    assert difik.ik.solve(robot, T0).q.grad_fn is None
    T = T0.clone().requires_grad_(True)
    with torch.no_grad():
        assert difik.ik.solve(robot, T).q.grad_fn is None
    sol = difik.ik.solve(robot, T)
    assert sol.q.grad_fn is not None and bool(sol.success.all())


def test_attach_rejects_bad_input(robots):
    robot = robots("panda")
    q = torch.zeros(2, 7, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).expand(3, 4, 4)
    ok = torch.ones(2, dtype=torch.bool)
    with pytest.raises(ShapeError, match=r"\(2, 4, 4\)"):
        implicit.attach(robot, q, [(None, "pose", T, 1.0)], ok)
    with pytest.raises(InvalidArgumentError, match="kind"):
        implicit.attach(robot, q, [(None, "orientation", T[:2], 1.0)], ok)
    with pytest.raises(InvalidArgumentError, match="residual"):
        implicit.attach(robot, q, [(None, "pose", T[:2], 1.0)], ok, residual="quat")
    with pytest.raises(InvalidArgumentError, match="weight"):
        implicit.attach(robot, q, [(None, "pose", T[:2], -1.0)], ok)
    with pytest.raises(ShapeError, match="reached"):
        implicit.attach(robot, q, [(None, "pose", T[:2], 1.0)], ok[:1])


# ------------------------------------------------------------------------------------------------
# q_ref: the KKT sensitivity (CasADi now; the numerical solve once it takes q_ref)
# ------------------------------------------------------------------------------------------------


def _central_differences(fun, x, h):
    cols = []
    for i in range(x.numel()):
        e = torch.zeros_like(x)
        e[i] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return torch.stack(cols, -1)


def _q_ref_case(robot, seed):
    g = torch.Generator().manual_seed(seed)
    q_true = robot.sample(1, g)[0]
    # q_ref off the solution set, so the multiplier and the curvature terms matter.
    q_ref = q_true + 0.3 * torch.randn(robot.dof, generator=g, dtype=torch.float64)
    return q_true, robot.fk(q_true), q_ref


def test_casadi_q_ref_matches_finite_differences(robots):
    pytest.importorskip("casadi")
    robot = robots("panda")
    q_true, T0, q_ref = _q_ref_case(robot, seed=1)
    opt = difik.ik.CasadiOptions(num_seeds=4, q_ref_candidates=1)
    q_star = difik.ik.solve_casadi(robot, T0, q0=q_true, q_ref=q_ref, options=opt).q

    def f(xi, qr):
        return difik.ik.solve_casadi(robot, moved(T0, xi), q0=q_star, q_ref=qr, options=opt).q

    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    qr = q_ref.clone().requires_grad_(True)
    sol_q = f(xi, qr)
    Dx = jacobian_rows(sol_q, xi)[0]
    Dr = jacobian_rows(sol_q, qr)[0]
    with torch.no_grad():
        Fx = _central_differences(lambda x: f(x, q_ref), torch.zeros(6, dtype=torch.float64), 1e-4)
        Fr = _central_differences(lambda y: f(torch.zeros(6, dtype=torch.float64), y), q_ref, 1e-4)
    assert float((Dx - Fx).norm() / Fx.norm()) <= 1e-4
    assert float((Dr - Fr).norm() / Fr.norm()) <= 1e-4
    # Not the minimum-norm rule: the curvature of the solution set enters.
    P = torch.linalg.pinv(torch.as_tensor(reference.jacobian(robot, sol_q.detach())))
    assert float((Dx - P).norm() / P.norm()) > 1e-2


def test_casadi_without_q_ref_is_differentiable(robots):
    pytest.importorskip("casadi")
    robot = robots("ur5")
    T0, _ = reached_targets(robot, 1, seed=2)
    xi = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    sol = difik.ik.solve_casadi(robot, moved(T0, xi), options=difik.ik.CasadiOptions(num_seeds=8))
    assert bool(sol.success.all())
    D = jacobian_rows(sol.q, xi)
    q = sol.q.detach()
    P = pinv_free(torch.as_tensor(reference.jacobian(robot, q)), q, robot)
    assert float((D - P).norm() / P.norm()) <= 1e-6


@pytest.mark.skipif("q_ref" not in inspect.signature(difik.ik.solve).parameters,
                    reason="difik.ik.solve has no q_ref parameter yet")
def test_numerical_q_ref_matches_finite_differences(robots):
    robot = robots("panda")
    q_true, T0, q_ref = _q_ref_case(robot, seed=1)
    q_star = difik.ik.solve(robot, T0, q0=q_true, q_ref=q_ref, num_seeds=0).q

    def f(xi, qr):
        return difik.ik.solve(robot, moved(T0, xi), q0=q_star, q_ref=qr, num_seeds=0,
                              pos_tol=1e-12, rot_tol=1e-12, restarts=False).q

    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    qr = q_ref.clone().requires_grad_(True)
    sol_q = f(xi, qr)
    assert sol_q.grad_fn is not None
    Dx = jacobian_rows(sol_q, xi)[0]
    Dr = jacobian_rows(sol_q, qr)[0]
    with torch.no_grad():
        Fx = _central_differences(lambda x: f(x, q_ref), torch.zeros(6, dtype=torch.float64), 1e-5)
        Fr = _central_differences(lambda y: f(torch.zeros(6, dtype=torch.float64), y), q_ref, 1e-5)
    assert float((Dx - Fx).norm() / Fx.norm()) <= 1e-4
    assert float((Dr - Fr).norm() / Fr.norm()) <= 1e-4


# ------------------------------------------------------------------------------------------------
# The example that needs it
# ------------------------------------------------------------------------------------------------


def test_placement_example_quick(tmp_path):
    import json
    import os

    from conftest import load_example, numbers

    path = os.path.join(os.path.dirname(__file__), "..", "examples", "placement.py")
    module = load_example(path, "placement_example")
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert all(math.isfinite(v) for v in numbers(summary))
    # Every accepted step raised the objective: the gradient through the IK points uphill.
    assert summary["after"]["f"] > summary["before"]["f"]
    assert (tmp_path / "placement.png").stat().st_size > 10_000
    assert (tmp_path / "objective.png").stat().st_size > 5_000


def test_several_frames_stack_into_one_rule(robots):
    """Baxter (a tree, 17 joints), both grippers' targets as two terms: the derivative is the
    pseudo-inverse of the two frames' stacked Pinocchio Jacobians."""
    robot = robots("baxter")
    frames = ["left_gripper", "right_gripper"]
    q = robot.sample(1, torch.Generator().manual_seed(0))[0]
    q = 0.5 * (robot.lower + robot.upper) + 0.5 * (q - 0.5 * (robot.lower + robot.upper))
    T0 = robot.fk(q, frame=frames)  # (2, 4, 4)
    xi = torch.zeros(2, 6, dtype=torch.float64, requires_grad=True)
    T = moved(T0, xi)
    terms = [(f, "pose", T[k], 1.0) for k, f in enumerate(frames)]
    q_out = implicit.attach(robot, q, terms, torch.tensor(True))
    D = jacobian_rows(q_out, xi)[0]  # (17, 12): columns (left dp, dw, right dp, dw)
    ref = reference.Reference(robot)
    J = torch.as_tensor(np.concatenate([ref.frame_jacobian(q.numpy(), f) for f in frames], 0))
    P = torch.linalg.pinv(J)
    assert float((D - P).norm() / P.norm()) <= 1e-9
