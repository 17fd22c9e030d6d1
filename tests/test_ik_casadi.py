"""CasADi/IPOPT IK: the symbolic kinematics against Pinocchio and the torch kernel (float64, 1e-12),
round trips, position-only targets, the q_ref mode, truthful success, limits, bad input."""

import math

import numpy as np
import pytest
import torch

import difik
from difik import casadi_kinematics as ck
from difik.errors import InputTypeError, InvalidArgumentError, InvalidTargetError, ShapeError
from difik.ik import CasadiOptions, build_casadi_ik, solve_casadi
from difik.ik.casadi import joint_distance
from difik.ik.result import evaluate
from difik.reference import Reference

TOL64 = 1e-12
SYMBOLIC_ROBOTS = ["panda", "ur5", "kinova", "tiago", "planar_3link", "spatial_5r"]


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _targets(robot, n, seed):
    q = robot.sample(n, generator=_gen(seed))
    return q, robot.fk(q)


# ------------------------------------------------------------------------------------------------
# Symbolic kinematics
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SYMBOLIC_ROBOTS)
def test_symbolic_kinematics_match_pinocchio_and_robot(robots, name):
    robot = robots(name)
    sk = ck.symbolic_kinematics(robot)
    q = robot.sample(8, generator=_gen(1))
    # also outside the limits: the kinematics hold everywhere
    q = torch.cat([q, q + 0.7 * torch.randn(q.shape, generator=_gen(2), dtype=q.dtype)])
    T_ref, J_ref = Reference(robot).fk_and_jacobian(q)
    T, J = robot.fk_and_jacobian(q)
    T_sym = ck.evaluate_numeric(sk.fk, q.numpy())
    J_geo = ck.evaluate_numeric(sk.jacobian, q.numpy())
    J_ad = ck.evaluate_numeric(sk.jacobian_autodiff, q.numpy())
    assert T_sym.shape == (16, 4, 4) and J_geo.shape == (16, 6, robot.dof)
    for got in (T_sym,):
        np.testing.assert_allclose(got, T_ref, atol=TOL64, rtol=0)
        np.testing.assert_allclose(got, T.numpy(), atol=TOL64, rtol=0)
    for got in (J_geo, J_ad):
        np.testing.assert_allclose(got, J_ref, atol=TOL64, rtol=0)
        np.testing.assert_allclose(got, J.numpy(), atol=TOL64, rtol=0)


def test_symbolic_kinematics_cover_every_joint_type(robots):
    types = set()
    for name in SYMBOLIC_ROBOTS:
        types |= set(robots(name).joint_types)
    assert types == {"revolute", "continuous", "prismatic"}


def test_symbolic_kinematics_from_spec_and_expressions(robots):
    casadi = pytest.importorskip("casadi")
    robot = robots("tiago")
    sk = ck.symbolic_kinematics(robot.spec)
    assert sk.dof == robot.dof
    # dp/dq of the symbolic position is the linear part of the geometric Jacobian, symbolically.
    diff = casadi.Function("d", [sk.q], [casadi.jacobian(sk.p, sk.q) - sk.J[:3, :]])
    q = robot.sample(3, generator=_gen(4)).numpy()
    assert np.abs(ck.evaluate_numeric(diff, q)).max() < TOL64
    with pytest.raises(TypeError, match="Robot or a difik.urdf.ChainSpec"):
        ck.symbolic_kinematics("panda")


# ------------------------------------------------------------------------------------------------
# Solving
# ------------------------------------------------------------------------------------------------


def _check_result(robot, res, target, kind, batch):
    assert res.q.shape == (*batch, robot.dof)
    assert res.q.dtype == robot.dtype
    assert bool(robot.within_limits(res.q).all())  # exactly, tol = 0
    assert bool(torch.isfinite(res.q).all())
    t, _ = difik.geometry.as_target(target, robot.dtype, robot.device)
    pos, rot, ok = evaluate(robot, t, kind, res.q, res.pos_tol, res.rot_tol)
    torch.testing.assert_close(res.pos_err, pos, atol=0, rtol=0)
    torch.testing.assert_close(res.rot_err, rot, atol=0, rtol=0)
    assert torch.equal(res.success, ok)
    assert len(res.status) == math.prod(batch)
    assert all(isinstance(s, str) for s in res.status)


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_round_trip_pose(robots, name):
    robot = robots(name)
    _, T = _targets(robot, 6, seed=10)
    res = solve_casadi(robot, T)
    _check_result(robot, res, T, "pose", (6,))
    assert bool(res.success.all()), res
    assert res.pos_tol == 1e-6 and res.rot_tol == 1e-5
    assert float(res.pos_err.max()) <= 1e-6 and float(res.rot_err.max()) <= 1e-5
    assert res.time_s > 0


def test_round_trip_continuous_joints_are_wrapped(robots):
    robot = robots("kinova")
    _, T = _targets(robot, 3, seed=11)
    res = solve_casadi(robot, T)
    _check_result(robot, res, T, "pose", (3,))
    assert bool(res.success.all()), res
    qc = res.q[:, robot.continuous]
    assert bool(((qc >= -math.pi) & (qc < math.pi)).all())


def test_position_only_spatial_5r(robots):
    robot = robots("spatial_5r")
    q, T = _targets(robot, 5, seed=12)
    p = T[:, :3, 3]
    res = solve_casadi(robot, p)
    _check_result(robot, res, p, "position", (5,))
    assert bool(res.success.all()), res
    assert bool((res.rot_err == 0).all())
    # position-only with q_ref: reaches, and no farther than the plain answer
    q_ref = torch.zeros(robot.dof, dtype=torch.float64)
    res_ref = solve_casadi(robot, p, q_ref=q_ref)
    assert bool(res_ref.success.all()), res_ref
    assert bool((res_ref.extra["q_ref_distance"]
                 <= joint_distance(robot, res.q, q_ref) + 1e-9).all())


def test_q_ref_mode_is_closest_and_reaches(robots):
    robot = robots("panda")
    _, T = _targets(robot, 3, seed=13)
    q_ref = robot.sample(1, generator=_gen(14))[0]
    plain = solve_casadi(robot, T)
    res = solve_casadi(robot, T, q_ref=q_ref)
    _check_result(robot, res, T, "pose", (3,))
    assert bool(res.success.all()), res
    d = res.extra["q_ref_distance"]
    torch.testing.assert_close(d, joint_distance(robot, res.q, q_ref))
    d_plain = joint_distance(robot, plain.q, q_ref)
    assert bool((d <= d_plain + 1e-9).all()), (d, d_plain)
    assert float(d.mean()) < float(d_plain.mean())  # and in fact closer on average


def test_random_starts_do_not_depend_on_q0(robots):
    # Regression: the random starts were drawn as (n, n_starts - [q0 given], dof), so in a batch
    # the q0-seeded pose-error run and the q_ref run gave target b >= 1 different starts, and the
    # q_ref answer could be farther from q_ref than the pose-error answer seeded with q_ref.
    robot = robots("panda")
    _, T = _targets(robot, 4, seed=38)  # a batch where the old draw gave a farther answer
    q_ref = robot.sample(4, generator=_gen(138))
    seeded = solve_casadi(robot, T, q0=q_ref)
    res = solve_casadi(robot, T, q_ref=q_ref)
    assert bool(res.success.all())
    d_seeded = joint_distance(robot, seeded.q, q_ref)
    assert bool((res.extra["q_ref_distance"] <= d_seeded + 1e-9).all())


def test_q0_that_meets_the_tolerances_is_kept(robots):
    robot = robots("panda")
    q, T = _targets(robot, 2, seed=28)
    res = solve_casadi(robot, T, q0=q)
    assert res.status == ["Start_Meets_Tolerances"] * 2
    torch.testing.assert_close(res.q, q, atol=1e-12, rtol=0)
    assert bool(res.success.all()) and bool((res.extra["solves"] == 0).all())


def test_q_ref_mode_uses_the_2pi_copies_of_revolute_joints(robots):
    robot = robots("ur5")  # joints span +-2 pi: every answer has copies 2 pi apart
    q = robot.sample(1, generator=_gen(29))[0]
    q[0] = -2.0  # so q[0] + 2 pi is inside the limits too
    T = robot.fk(q)
    q_ref = q.clone()
    q_ref[0] += 2 * math.pi
    q_ref[1] += 0.05  # not itself a solution; the copy q + 2 pi e_0 is 0.05 away
    # one candidate (q0) and a stiff penalty step, so only the 2 pi shift can find the copy
    opts = CasadiOptions(q_ref_candidates=1, penalty=1e6)
    res = solve_casadi(robot, T, q0=q, q_ref=q_ref, options=opts)
    assert bool(res.success) and int(res.extra["starts"]) == 1
    assert float(res.extra["q_ref_distance"]) <= 0.05 + 1e-9


def test_q_ref_outside_limits_and_per_target(robots):
    robot = robots("panda")
    _, T = _targets(robot, 2, seed=15)
    q_ref = torch.zeros(2, robot.dof, dtype=torch.float64)  # joint 4's zero is outside its limits
    q_ref[1] = robot.sample(1, generator=_gen(16))[0]
    res = solve_casadi(robot, T, q_ref=q_ref)
    _check_result(robot, res, T, "pose", (2,))
    assert bool(res.success.all()), res


def test_success_is_truthful_for_unreachable_targets(robots):
    robot = robots("panda")
    far = torch.tensor([[3.0, 0.0, 0.5], [0.0, -2.5, 1.0]], dtype=torch.float64)  # beyond reach
    res = solve_casadi(robot, far, options=CasadiOptions(num_seeds=2))
    _check_result(robot, res, far, "position", (2,))
    assert not bool(res.success.any())
    assert float(res.pos_err.min()) > 1.0
    res_ref = solve_casadi(robot, far, q_ref=torch.zeros(robot.dof),
                           options=CasadiOptions(num_seeds=2))
    _check_result(robot, res_ref, far, "position", (2,))
    assert not bool(res_ref.success.any())


def test_tight_tolerance_is_judged_on_the_returned_q(robots):
    robot = robots("ur5")
    _, T = _targets(robot, 2, seed=17)
    res = solve_casadi(robot, T, options=CasadiOptions(pos_tol=1e-3, rot_tol=1e-3))
    assert res.pos_tol == 1e-3
    _check_result(robot, res, T, "pose", (2,))


def test_target_at_a_joint_limit_stays_inside(robots):
    robot = robots("panda")
    q = robot.sample(2, generator=_gen(18))
    q[0, 3] = robot.upper[3]  # exactly on bounds
    q[1, 5] = robot.lower[5]
    T = robot.fk(q)
    res = solve_casadi(robot, T, q0=q)
    _check_result(robot, res, T, "pose", (2,))
    assert bool(res.success.all()), res
    res_ref = solve_casadi(robot, T, q_ref=q + 0.3)
    _check_result(robot, res_ref, T, "pose", (2,))
    assert bool(res_ref.success.all()), res_ref


def test_q0_is_the_first_start(robots):
    robot = robots("panda")
    q, T = _targets(robot, 3, seed=19)
    res = solve_casadi(robot, T, q0=q)
    assert bool(res.success.all())
    assert bool((res.extra["starts"] == 1).all())


def test_batch_shapes_and_unbatched(robots):
    robot = robots("ur5")
    q, T = _targets(robot, 2, seed=20)
    one = solve_casadi(robot, T[0], q0=q[0])
    assert one.q.shape == (robot.dof,) and one.success.shape == () and len(one.status) == 1
    assert bool(one.success)
    res = solve_casadi(robot, T.reshape(2, 1, 4, 4), q0=q.reshape(2, 1, robot.dof))
    _check_result(robot, res, T.reshape(2, 1, 4, 4), "pose", (2, 1))
    empty = solve_casadi(robot, torch.empty(0, 4, 4, dtype=torch.float64))
    assert empty.q.shape == (0, robot.dof) and empty.status == []


def test_reproducible_and_nlp_cached(robots):
    robot = robots("ur5")
    _, T = _targets(robot, 2, seed=21)
    prob = build_casadi_ik(robot, "pose")
    assert build_casadi_ik(robot, "pose") is prob
    assert build_casadi_ik(robot.to(torch.float32), "pose") is prob  # same chain
    assert build_casadi_ik(robot, "position") is not prob
    a = solve_casadi(robot, T)
    assert build_casadi_ik(robot, "pose") is prob
    b = solve_casadi(robot, T)
    assert torch.equal(a.q, b.q)


def test_float32_robot_returns_its_dtype(robots):
    robot = robots("ur5", torch.float32)
    _, T = _targets(robots("ur5"), 2, seed=22)
    res = solve_casadi(robot, T)
    assert res.q.dtype == torch.float32
    _check_result(robot, res, T, "pose", (2,))


def test_ipopt_is_silent_by_default(robots, capfd):
    robot = robots("planar_3link")
    target = robot.fk(robot.sample(1, generator=_gen(23)))[:, :3, 3]
    solve_casadi(robot, target)
    out = capfd.readouterr()
    assert "Ipopt" not in out.out + out.err and "EXIT" not in out.out + out.err
    solve_casadi(robot, target, options=CasadiOptions(verbose=True, num_seeds=1))
    out = capfd.readouterr()
    assert "EXIT" in out.out + out.err


# ------------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------------


def test_bad_targets(robots):
    robot = robots("ur5")
    T = robot.fk(robot.sample(1, generator=_gen(24)))[0]
    with pytest.raises(ShapeError, match=r"\(3, 4\)"):
        solve_casadi(robot, torch.zeros(3, 4))
    with pytest.raises(ShapeError):
        solve_casadi(robot, torch.zeros(2, 5))
    bad = T.clone()
    bad[0, 3] = float("nan")
    with pytest.raises(InvalidTargetError, match="NaN or inf"):
        solve_casadi(robot, bad)
    with pytest.raises(InvalidTargetError, match="NaN or inf"):
        solve_casadi(robot, torch.tensor([float("inf"), 0.0, 0.0]))
    skewed = T.clone()
    skewed[:3, :3] *= 1.01
    with pytest.raises(InvalidTargetError, match="orthonormal"):
        solve_casadi(robot, skewed)
    mirrored = T.clone()
    mirrored[:3, 0] *= -1
    with pytest.raises(InvalidTargetError, match="reflection"):
        solve_casadi(robot, mirrored)
    with pytest.raises(InputTypeError):
        solve_casadi(robot, "pose")
    with pytest.raises(InputTypeError, match="difik.Robot"):
        solve_casadi("ur5", T)


def test_bad_q0_q_ref_and_options(robots):
    robot = robots("ur5")
    T = robot.fk(robot.sample(2, generator=_gen(25)))
    with pytest.raises(ShapeError, match="q0") as err:
        solve_casadi(robot, T, q0=torch.zeros(2, robot.dof + 1))
    assert err.value.got == (2, robot.dof + 1)
    with pytest.raises(ShapeError, match="q_ref"):
        solve_casadi(robot, T, q_ref=torch.zeros(robot.dof - 1))
    with pytest.raises(ShapeError, match="q0"):
        solve_casadi(robot, T, q0=torch.zeros(3, robot.dof))  # batch 3 vs 2
    with pytest.raises(InvalidArgumentError, match="q_ref contains NaN"):
        solve_casadi(robot, T, q_ref=torch.full((robot.dof,), float("nan")))
    with pytest.raises(InvalidArgumentError, match="q0 contains NaN"):
        solve_casadi(robot, T, q0=torch.full((robot.dof,), float("inf")))
    with pytest.raises(InputTypeError, match="CasadiOptions"):
        solve_casadi(robot, T, options={"num_seeds": 3})
    for bad in (dict(num_seeds=0), dict(pos_tol=-1.0), dict(tol=float("nan")),
                dict(q_ref_candidates=1.5), dict(ipopt=3)):
        with pytest.raises(InvalidArgumentError):
            CasadiOptions(**bad)
    assert CasadiOptions(ipopt={"max_cpu_time": 1.0}).ipopt == (("max_cpu_time", 1.0),)


def test_n_starts_is_the_deprecated_name_of_num_seeds():
    """CasadiOptions(n_starts=) still works for one release, with a warning (the solvers share
    the name num_seeds now); bad values are refused under either name."""
    with pytest.warns(DeprecationWarning, match="num_seeds"):
        old = CasadiOptions(n_starts=3)
    assert old == CasadiOptions(num_seeds=3) and old.num_seeds == 3
    with pytest.warns(DeprecationWarning), pytest.raises(InvalidArgumentError, match="num_seeds"):
        CasadiOptions(n_starts=0)


def test_generator_seeds_the_random_starts_as_in_solve(robots):
    """solve_casadi(generator=) takes the solvers' shared name for randomness: the same
    generator state gives the same answers, and a non-generator is refused."""
    robot = robots("panda")
    T = robot.fk(robot.sample(3, torch.Generator().manual_seed(5)))
    opt = CasadiOptions(num_seeds=3)
    a = solve_casadi(robot, T, options=opt, generator=torch.Generator().manual_seed(1))
    b = solve_casadi(robot, T, options=opt, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a.q, b.q) and bool(a.success.all())
    with pytest.raises(InputTypeError, match="generator"):
        solve_casadi(robot, T, generator=1)
