"""Batched numerical IK (difik.ik.solve): round trips, limits, honesty, bad input, shapes.

Every success flag is checked against an independent forward kinematics (Pinocchio), in float64.
"""

import math

import numpy as np
import pytest
import torch

import difik
import difik.ik as ik
from difik import errors
from difik.geometry import rotation_angle
from difik.ik import lm

POS_TOL, ROT_TOL = 1e-5, 1e-4

PRISMATIC_URDF = """<?xml version="1.0"?>
<robot name="slider_arm">
  <link name="base"/><link name="carriage"/><link name="l1"/><link name="l2"/><link name="l3"/>
  <link name="tool"/>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="carriage"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.4" upper="0.4" effort="1" velocity="1"/></joint>
  <joint name="j1" type="revolute"><parent link="carriage"/><child link="l1"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="lift" type="prismatic"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.3" effort="1" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="l3"/><child link="tool"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
</robot>
"""


def gen(seed):
    return torch.Generator().manual_seed(seed)


def reference_errors(robot, target, kind, q):
    """Position/rotation errors of ``q`` for ``target`` from Pinocchio's forward kinematics."""
    T = torch.as_tensor(difik.reference.fk(robot, q.double()))
    target = target.double()
    if kind == "pose":
        pos = (T[..., :3, 3] - target[..., :3, 3]).norm(dim=-1)
        rot = rotation_angle(target[..., :3, :3].transpose(-1, -2) @ T[..., :3, :3])
    else:
        pos = (T[..., :3, 3] - target).norm(dim=-1)
        rot = torch.zeros_like(pos)
    return pos, rot


def check_result(robot, target, kind, res, batch):
    """Shapes, limits, finiteness, and success flags that agree with Pinocchio."""
    assert res.q.shape == (*batch, robot.dof)
    for t in (res.success, res.pos_err, res.rot_err, res.iterations):
        assert t.shape == batch
    assert res.success.dtype == torch.bool
    assert bool(torch.isfinite(res.q).all())
    assert bool(robot.within_limits(res.q).all())
    pos, rot = reference_errors(robot, target, kind, res.q)
    # The reported errors are the ones of the returned q (difik's FK agrees with Pinocchio to
    # ~1e-15 in float64).
    torch.testing.assert_close(res.pos_err, pos, atol=1e-12, rtol=0)
    torch.testing.assert_close(res.rot_err, rot, atol=1e-9, rtol=0)
    truth = (pos <= res.pos_tol) & (rot <= res.rot_tol)
    assert bool((res.success == truth).all())


# ------------------------------------------------------------------------------------------------
# Round trips FK(IK(FK(q)))
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["panda", "ur5", "tiago", "kinova"])
def test_pose_round_trip(robots, name):
    robot = robots(name)
    q_true = robot.sample(64, gen(0))
    T = robot.fk(q_true)
    res = ik.solve(robot, T, generator=gen(1))
    check_result(robot, T, "pose", res, (64,))
    assert bool(res.success.all()), f"{int((~res.success).sum())} of 64 targets failed"
    assert float(res.pos_err.max()) <= POS_TOL and float(res.rot_err.max()) <= ROT_TOL


def test_pose_round_trip_prismatic_urdf():
    robot = difik.load(PRISMATIC_URDF)
    assert robot.joint_types.count("prismatic") == 2
    q_true = robot.sample(48, gen(2))
    T = robot.fk(q_true)
    res = ik.solve(robot, T, generator=gen(3))
    check_result(robot, T, "pose", res, (48,))
    # 5 joints for a 6-D pose: reachable targets (from FK) are still solved.
    assert bool(res.success.all())


@pytest.mark.parametrize("name", ["planar_3r", "spatial_5r", "planar_3link", "planar_2r"])
def test_position_round_trip(robots, name):
    robot = robots(name)
    q_true = robot.sample(64, gen(4))
    p = robot.fk(q_true)[:, :3, 3]
    res = ik.solve(robot, p, generator=gen(5))
    check_result(robot, p, "position", res, (64,))
    assert bool(res.success.all())
    assert bool((res.rot_err == 0).all())


def test_position_round_trip_on_a_pose_robot(robots):
    robot = robots("panda")
    p = robot.fk(robot.sample(32, gen(6)))[:, :3, 3]
    res = ik.solve(robot, p, generator=gen(7))
    check_result(robot, p, "position", res, (32,))
    assert bool(res.success.all())


def test_continuous_joints_are_wrapped_not_clamped(robots):
    robot = robots("planar_3link")
    q_true = robot.sample(32, gen(8))
    p = robot.fk(q_true)[:, :3, 3]
    # Seeds far outside [-pi, pi]: they are wrapped, and every returned joint is in [-pi, pi).
    q0 = q_true + 2 * math.pi * torch.tensor([3.0, -5.0, 7.0], dtype=torch.float64)
    res = ik.solve(robot, p, q0=q0, num_seeds=0, restarts=False)
    assert bool(res.success.all())
    assert bool(((res.q >= -math.pi) & (res.q < math.pi)).all())
    # Wrapping keeps the seed's configuration, so the solve starts at the solution.
    assert bool((res.iterations == 0).all())


def test_float32_robot(robots):
    robot = robots("panda", torch.float32)
    T = robot.fk(robot.sample(64, gen(9)))
    res = ik.solve(robot, T, generator=gen(10))
    assert res.q.dtype == torch.float32
    assert bool(robot.within_limits(res.q).all())
    assert res.success_rate >= 0.95


# ------------------------------------------------------------------------------------------------
# Convergence, limits, honesty
# ------------------------------------------------------------------------------------------------


def test_error_decreases_monotonically(robots):
    robot = robots("panda")
    q_true = robot.sample(8, gen(11))
    T = robot.fk(q_true)
    q0 = robot.clamp(q_true + 0.3 * torch.randn(8, 7, generator=gen(12), dtype=torch.float64))
    costs = []
    for k in (1, 2, 3, 4, 6, 10, 20):
        res = ik.solve(robot, T, q0=q0, num_seeds=0, restarts=False, max_iterations=k,
                       pos_tol=1e-13, rot_tol=1e-13)
        costs.append(res.pos_err ** 2 + res.rot_err ** 2)
    costs = torch.stack(costs)
    assert bool((costs[1:] <= costs[:-1] * (1 + 1e-9) + 1e-28).all())  # never increases
    assert float(costs[-1].max()) < 1e-18  # and converges (to ~1e-10 m)
    assert float(costs[-1].max()) < 1e-8 * float(costs[0].min())


def test_solution_at_a_joint_limit(robots):
    """Targets whose only nearby solutions sit on a bound: the projected step reaches it."""
    robot = robots("panda")
    q_true = robot.sample(48, gen(13))
    side = torch.rand(48, 7, generator=gen(14)) < 0.5
    pick = torch.rand(48, 7, generator=gen(15)) < 0.3
    q_true = torch.where(pick, torch.where(side, robot.lower, robot.upper), q_true)
    T = robot.fk(q_true)
    q0 = robot.clamp(q_true + 0.2 * torch.randn(48, 7, generator=gen(16), dtype=torch.float64))
    res = ik.solve(robot, T, q0=q0, generator=gen(17))
    check_result(robot, T, "pose", res, (48,))
    assert bool(res.success.all())


def test_limits_hold_for_every_returned_q(robots):
    # A mixed batch: reachable, unreachable, and targets in awkward places; seeds outside limits.
    robot = robots("ur5")
    T = robot.fk(robot.sample(16, gen(18)))
    T[::3, :3, 3] = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)  # out of reach (0.85 m)
    q0 = robot.sample(16, gen(19)) * 3.0  # outside the limits: projected in
    res = ik.solve(robot, T, q0=q0, generator=gen(20), max_iterations=40)
    check_result(robot, T, "pose", res, (16,))
    assert not bool(res.success[::3].any())


def test_unreachable_targets_fail_honestly(robots):
    robot = robots("planar_3link")  # three 1 m links: reach 3 m
    p = torch.tensor([[5.0, 0.0, 0.0], [0.0, -4.0, 0.0], [1.0, 1.0, 0.5], [1.0, 1.0, 0.0]],
                     dtype=torch.float64)
    res = ik.solve(robot, p, generator=gen(21), max_iterations=60)
    check_result(robot, p, "position", res, (4,))
    assert res.success.tolist() == [False, False, False, True]
    # The best q found is the closest reach: 2 m, 1 m, and 0.5 m (out of the plane) away. (At the
    # stretched arm the position Jacobian loses a rank under a 2 m residual, where the LM model
    # is poor: seeds approach q = 0 slowly, to ~1e-3 rad, so ~5e-6 m, in 60 iterations.)
    torch.testing.assert_close(res.pos_err[:3], torch.tensor([2.0, 1.0, 0.5],
                                                             dtype=torch.float64), atol=2e-5,
                               rtol=0)


def test_unreachable_pose_returns_best_finite_q(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(6, gen(22)))
    T[2, :3, 3] = torch.tensor([3.0, 0.0, 0.5], dtype=torch.float64)
    res = ik.solve(robot, T, generator=gen(23), max_iterations=40)
    check_result(robot, T, "pose", res, (6,))
    assert res.success.tolist() == [True, True, False, True, True, True]
    assert 2.0 < float(res.pos_err[2]) < 3.0


def test_q0_at_the_solution_returns_it(robots):
    robot = robots("panda")
    q_true = robot.sample(5, gen(24))
    res = ik.solve(robot, robot.fk(q_true), q0=q_true, generator=gen(25))
    assert bool(res.success.all())
    assert bool((res.iterations == 0).all())
    torch.testing.assert_close(res.q, q_true, atol=0, rtol=0)


def test_success_flags_follow_the_tolerances(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(32, gen(26)))
    loose = ik.solve(robot, T, generator=gen(27), pos_tol=1e-3, rot_tol=1e-2)
    check_result(robot, T, "pose", loose, (32,))
    assert loose.pos_tol == 1e-3 and loose.rot_tol == 1e-2
    assert bool(loose.success.all())
    # Judged at the tight tolerances instead, the loose answers' flags must follow the errors.
    pos, rot, ok = ik.evaluate(robot, T, "pose", loose.q, POS_TOL, ROT_TOL)
    assert bool((ok == ((loose.pos_err <= POS_TOL) & (loose.rot_err <= ROT_TOL))).all())


def test_reproducible_with_a_generator(robots):
    robot = robots("ur5")
    T = robot.fk(robot.sample(16, gen(28)))
    a = ik.solve(robot, T, generator=gen(29))
    b = ik.solve(robot, T, generator=gen(29))
    assert torch.equal(a.q, b.q) and torch.equal(a.iterations, b.iterations)


def test_rot_weight_and_step_cap_options(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(16, gen(30)))
    res = ik.solve(robot, T, generator=gen(31), rot_weight=0.3, max_step=0.5)
    check_result(robot, T, "pose", res, (16,))
    assert bool(res.success.all())
    res = ik.solve(robot, T, options=ik.IKOptions(max_step=math.inf, num_seeds=8))
    assert bool(res.success.all())


# ------------------------------------------------------------------------------------------------
# Shapes
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (1,), (5,), (2, 3)])
def test_batch_shapes_pose(robots, batch):
    robot = robots("panda")
    n = math.prod(batch)
    T = robot.fk(robot.sample(n, gen(32))).reshape(*batch, 4, 4)
    res = ik.solve(robot, T, generator=gen(33))
    check_result(robot, T, "pose", res, batch)
    assert bool(res.success.all())
    assert res.extra["seeds_used"].shape == batch


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_batch_shapes_position(robots, batch):
    robot = robots("spatial_5r")
    n = math.prod(batch)
    p = robot.fk(robot.sample(n, gen(34)))[:, :3, 3].reshape(*batch, 3)
    # (2, 3, 3) could be rotations: the kind is stated (test_ambiguous_target_needs_kind).
    res = ik.solve(robot, p, generator=gen(35), kind="position")
    check_result(robot, p, "position", res, batch)
    assert bool(res.success.all())


@pytest.mark.parametrize("q0_shape", ["per_target", "seeds", "broadcast", "one"])
def test_q0_shapes(robots, q0_shape):
    robot = robots("panda")
    q_true = robot.sample(6, gen(36)).reshape(2, 3, 7)
    T = robot.fk(q_true)
    near = robot.clamp(q_true + 0.05)
    q0 = {"per_target": near,  # (2, 3, dof)
          "seeds": torch.stack([robot.sample(6, gen(37)).reshape(2, 3, 7), near], -2),  # (2,3,2,7)
          "broadcast": near[0],  # (3, dof) broadcast over the first axis
          "one": near[0, 0]}[q0_shape]  # (dof,) for every target
    res = ik.solve(robot, T, q0=q0, generator=gen(38))
    check_result(robot, T, "pose", res, (2, 3))
    assert bool(res.success.all())


def test_unbatched_target_with_several_seeds(robots):
    robot = robots("ur5")
    q_true = robot.sample(1, gen(39))[0]
    T = robot.fk(q_true)
    res = ik.solve(robot, T, q0=robot.sample(3, gen(40)), num_seeds=0)
    assert res.q.shape == (6,) and res.success.shape == ()
    assert bool(res.success)


def test_empty_batch(robots):
    robot = robots("panda")
    res = ik.solve(robot, torch.zeros(0, 4, 4, dtype=torch.float64))
    assert res.q.shape == (0, 7) and res.success.shape == (0,)


def test_numpy_target_and_list_q0(robots):
    robot = robots("planar_3r")
    q_true = robot.sample(1, gen(41))[0]
    p = robot.fk(q_true)[:3, 3].numpy()
    res = ik.solve(robot, p, q0=q_true.tolist())
    assert bool(res.success) and res.q.shape == (3,)


# ------------------------------------------------------------------------------------------------
# Bad input: each a difik error
# ------------------------------------------------------------------------------------------------


def test_wrong_target_shape(robots):
    robot = robots("panda")
    for bad in (torch.zeros(3, 4), torch.zeros(5, 2), torch.zeros(()), torch.zeros(2, 3, 4),
                torch.zeros(6), torch.zeros(4, 4, 5)):
        with pytest.raises(errors.ShapeError):
            ik.solve(robot, bad)


def test_non_orthonormal_rotation(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(3, gen(42)))
    T[1, :3, :3] *= 1.01
    with pytest.raises(errors.InvalidTargetError, match="orthonormal"):
        ik.solve(robot, T)
    T = robot.fk(robot.sample(1, gen(43)))[0]
    T[:3, 0] *= -1  # a reflection
    with pytest.raises(errors.InvalidTargetError):
        ik.solve(robot, T)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_target(robots, value):
    robot = robots("panda")
    T = robot.fk(robot.sample(2, gen(44)))
    T[0, 0, 3] = value
    with pytest.raises(errors.InvalidTargetError, match="NaN or inf"):
        ik.solve(robot, T)
    p = T[:, :3, 3].clone()
    with pytest.raises(errors.InvalidTargetError):
        ik.solve(robot, p)


def test_non_numeric_target(robots):
    with pytest.raises(errors.InputTypeError):
        ik.solve(robots("panda"), "the shelf")


def test_q0_of_the_wrong_width_or_batch(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(4, gen(45)))
    with pytest.raises(errors.ShapeError, match="q0"):
        ik.solve(robot, T, q0=torch.zeros(4, 6))
    with pytest.raises(errors.ShapeError, match="q0"):
        ik.solve(robot, T, q0=torch.zeros(3, 7))  # batch 3 vs 4
    with pytest.raises(errors.ShapeError, match="q0"):
        ik.solve(robot, T, q0=torch.zeros(2, 4, 2, 7))  # too many axes
    with pytest.raises(errors.InvalidArgumentError, match="q0"):
        ik.solve(robot, T, q0=torch.full((4, 7), math.nan))
    with pytest.raises(errors.InputTypeError):
        ik.solve(robot, T, q0=np.array(["a"] * 7))


def test_bad_options():
    for kw in (dict(pos_tol=0), dict(rot_tol=-1.0), dict(pos_tol=math.nan), dict(num_seeds=-1),
               dict(max_iterations=0), dict(seed_iterations=2.5), dict(restarts=1),
               dict(damping=math.inf), dict(max_seeds=0), dict(rot_weight="1")):
        with pytest.raises(errors.InvalidArgumentError):
            ik.IKOptions(**kw)


def test_bad_solve_arguments(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(1, gen(46)))[0]
    with pytest.raises(errors.InvalidArgumentError, match="unknown IK option"):
        ik.solve(robot, T, tolerance=1e-3)
    with pytest.raises(errors.InvalidArgumentError):
        ik.solve(robot, T, pos_tol=-1.0)
    with pytest.raises(errors.InvalidArgumentError, match="num_seeds"):
        ik.solve(robot, T, num_seeds=0)  # and no q0
    with pytest.raises(errors.InputTypeError):
        ik.solve(robot, T, options={"pos_tol": 1e-3})
    with pytest.raises(errors.InputTypeError):
        ik.solve("panda", T)
    with pytest.raises(errors.InputTypeError):
        ik.solve(robot, T, generator=0)


def test_options_are_frozen():
    opt = ik.IKOptions()
    assert (opt.pos_tol, opt.rot_tol) == (1e-5, 1e-4)
    with pytest.raises(Exception):
        opt.pos_tol = 1.0


# ------------------------------------------------------------------------------------------------
# The two linear-solve paths agree
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("m, name", [(6, "panda"), (3, "panda"), (6, "spatial_5r"),
                                     (3, "planar_2r")])
def test_structure_of_arrays_step_matches_lapack(robots, m, name, monkeypatch):
    robot = robots(name)
    q = robot.clamp(robot.sample(300, gen(47)) * 1.2)  # some joints on their bounds
    _, J = robot.fk_and_jacobian(q)
    J = J[:, :m]
    e = 0.05 * torch.randn(300, m, generator=gen(48), dtype=torch.float64)
    lam = 10 ** (-6 * torch.rand(300, generator=gen(49), dtype=torch.float64))
    lo = torch.where(robot.continuous, -math.inf, robot.lower)
    hi = torch.where(robot.continuous, math.inf, robot.upper)
    monkeypatch.setattr(lm, "SOA_MIN_ROWS", 10 ** 9)
    lapack = lm.step(J, e, lam, q, lo, hi, math.inf)
    monkeypatch.setattr(lm, "SOA_MIN_ROWS", 1)
    soa = lm.step(J, e, lam, q, lo, hi, math.inf)
    torch.testing.assert_close(soa, lapack, atol=1e-9, rtol=1e-7)
    # The held joints (on a bound, pushed outward) do not move.
    g = (J.transpose(-1, -2) @ e.unsqueeze(-1)).squeeze(-1)
    held = ((q <= robot.lower) & (g < 0)) | ((q >= robot.upper) & (g > 0))
    if name == "panda":
        assert bool(held.any())
    assert bool((soa[held] == 0).all())
