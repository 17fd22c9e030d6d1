"""difik.ik.Tracker: bounded steps, no drift on closed paths, posture in the null space, trees,
best effort, the reported errors, bad inputs."""

import math

import numpy as np
import pytest
import torch

import difik
from difik import ik
from difik.errors import (InputTypeError, InvalidArgumentError, InvalidTargetError, ShapeError,
                          UnknownLinkError)
from difik.geometry import rotation_error

Q_PANDA = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)


def circle(T0, radius, ticks, laps, sign=1.0):
    a = 2 * math.pi * torch.arange(ticks * laps, dtype=torch.float64) / ticks
    T = T0.expand(len(a), 4, 4).clone()
    T[:, 0, 3] = T0[0, 3] + radius * (torch.cos(a) - 1)
    T[:, 1, 3] = T0[1, 3] + sign * radius * torch.sin(a)
    return T


def run(tr, targets):
    return [tr.step(t) for t in targets]


def test_velocity_limits_from_the_urdf(robots):
    panda = robots("panda")
    assert torch.allclose(panda.velocity_limits,
                          torch.tensor([2.175] * 4 + [2.61] * 3, dtype=torch.float64))
    assert panda.velocity_limits.dtype == panda.dtype


def test_velocity_limits_unset_or_zero_are_inf():
    urdf = """<robot name="two"><link name="a"/><link name="b"/><link name="c"/>
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" velocity="0" effort="1"/></joint>
      <joint name="j2" type="continuous"><parent link="b"/><child link="c"/><axis xyz="0 1 0"/>
        <origin xyz="0.3 0 0"/></joint>
      </robot>"""
    r = difik.load(urdf)
    assert torch.isinf(r.velocity_limits).all()
    # no velocity bound: the tracker's box is the position limits alone
    res = ik.Tracker(r, q0=torch.zeros(2, dtype=torch.float64)).step(
        r.fk(torch.tensor([0.5, 2.0], dtype=torch.float64))[:3, 3])
    assert bool(res.success)


def test_closed_path_gives_closed_joint_path(robots):
    robot = robots("panda")
    T = circle(robot.fk(Q_PANDA), 0.1, 200, 3)
    tr = ik.Tracker(robot, q0=Q_PANDA, dt=0.01)
    res = run(tr, T)
    assert all(bool(r.success) for r in res)
    Q = torch.stack([r.q for r in res])
    # after a transient (time constant 0.5 s), every lap ends where the one before did
    assert float((Q[399] - Q[599]).abs().max()) < 1e-3
    # minimum-norm steps (no posture) are exact at every tick too, but drift between laps more
    tr0 = ik.Tracker(robot, q0=Q_PANDA, dt=0.01, posture_gain=0.0, limit_margin=0.0)
    Q0 = torch.stack([r.q for r in run(tr0, T)])
    assert float((Q0[399] - Q0[599]).abs().max()) > 10 * float((Q[399] - Q[599]).abs().max())


def test_steps_respect_velocity_limits_then_converge(robots):
    robot = robots("panda")
    dt = 0.01
    T = robot.fk(Q_PANDA).clone()
    T[:3, 3] += torch.tensor([0.15, -0.1, 0.1], dtype=torch.float64)
    tr = ik.Tracker(robot, q0=Q_PANDA, dt=dt)
    q_prev, vmax = Q_PANDA, robot.velocity_limits
    first = tr.step(T)
    assert not bool(first.success) and first.extra["saturated"]
    assert float(first.pos_err) > 1e-3
    # the reported error is that of the returned q
    assert float(first.pos_err) == pytest.approx(
        float((robot.fk(first.q)[:3, 3] - T[:3, 3]).norm()), abs=1e-12)
    assert bool(((first.q - q_prev).abs() <= vmax * dt).all())
    q_prev = first.q
    errs = [float(first.pos_err)]
    for _ in range(200):
        res = tr.step(T)
        assert bool(((res.q - q_prev).abs() <= vmax * dt).all())
        assert bool(robot.within_limits(res.q))
        q_prev = res.q
        errs.append(float(res.pos_err))
        if bool(res.success):
            break
    assert bool(res.success)
    assert float(res.pos_err) <= 1e-5 and float(res.rot_err) <= 1e-4
    assert errs[10] < errs[0]


def test_a_target_one_step_reaches_is_solved(robots):
    """A target that a step inside the velocity box reaches (the FK of such a step) is solved,
    whatever the posture pulls towards: the tick's projected steps can stop short of it (a
    joint pushed onto a face of the box by the posture iteration); the exact box step does not."""
    robot = robots("panda")
    dt = 0.01
    g = torch.Generator().manual_seed(0)
    vmax = robot.velocity_limits
    mid = (robot.lower + robot.upper) / 2
    for _ in range(60):
        q0 = mid + 0.8 * (robot.sample(1, g)[0] - mid)
        dq = (2 * torch.rand(7, generator=g, dtype=torch.float64) - 1) * 0.95 * vmax * dt
        tr = ik.Tracker(robot, q0=q0, dt=dt, q_ref=robot.sample(1, g)[0], posture_gain=20.0)
        res = tr.step(robot.fk(q0 + dq))
        assert bool(res.success), (float(res.pos_err), float(res.rot_err))
        assert bool(((res.q - q0).abs() <= vmax * dt).all())
        assert bool(robot.within_limits(res.q))


def test_a_target_held_out_of_reach_does_not_run_the_box_step_every_tick(robots, monkeypatch):
    """Just out of reach (the error after the ticks ~3 cm): the box step is tried, fails, and
    waits BOX_RETRY ticks before it is tried again; the answers are those of the SX ticks."""
    from difik.ik import tracker as trm

    robot = robots("panda")
    q0 = torch.tensor([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], dtype=torch.float64)
    T = robot.fk(q0).clone()
    T[:3, 3] += 0.45 * torch.tensor([0.8, 0.3, 0.2], dtype=torch.float64)
    calls = []
    box = trm.Tracker._box_step

    def counted(self, prog, out):
        calls.append(1)
        return box(self, prog, out)

    monkeypatch.setattr(trm.Tracker, "_box_step", counted)
    tr = ik.Tracker(robot, q0=q0, dt=0.01)
    res = [tr.step(T) for _ in range(300)]
    assert not bool(res[-1].success) and 0.01 < float(res[-1].pos_err) < trm.BOX_ERROR
    last = [tr.step(T) for _ in range(90)]
    assert trm.BOX_RETRY >= 4 and 0 < len(calls) <= (300 + 90) // (trm.BOX_RETRY + 1) + 2
    assert abs(float(last[-1].pos_err) - float(res[-1].pos_err)) < 1e-6


def test_bounded_least_squares_meets_its_optimality_conditions():
    """``_bvls`` against the KKT conditions of ``min |A x - b|^2`` on a box (a convex problem:
    they certify the minimum), with many bounds active and none."""
    from difik.ik.tracker import _bvls

    g = torch.Generator().manual_seed(1)
    for trial in range(200):
        m, n = [(6, 7), (12, 17), (9, 5), (3, 7)][trial % 4]
        A = torch.randn(m + n, n, generator=g, dtype=torch.float64).numpy()
        A[m:] = 0.1 * __import__("numpy").eye(n)  # the damping rows: full column rank
        b = torch.randn(m + n, generator=g, dtype=torch.float64).numpy()
        b[m:] = 0.0
        scale = 10.0 ** float(torch.empty(1).uniform_(-2, 1, generator=g))
        lo = -scale * torch.rand(n, generator=g, dtype=torch.float64).numpy()
        hi = scale * torch.rand(n, generator=g, dtype=torch.float64).numpy()
        x = _bvls(A.T @ A, A.T @ b, lo, hi)
        assert ((x >= lo) & (x <= hi)).all()
        grad = A.T @ (A @ x - b)
        tol = 1e-9 * (1 + abs(grad).max())
        inside = (x > lo) & (x < hi)
        assert abs(grad[inside]).max(initial=0.0) <= tol
        assert (grad[x <= lo] >= -tol).all() and (grad[x >= hi] <= tol).all()


def test_velocity_limits_override(robots):
    robot = robots("panda")
    T = robot.fk(Q_PANDA).clone()
    T[0, 3] += 0.1
    slow = torch.full((7,), 0.1, dtype=torch.float64)
    tr = ik.Tracker(robot, q0=Q_PANDA, dt=0.01, velocity_limits=slow)
    res = tr.step(T)
    assert float((res.q - Q_PANDA).abs().max()) <= 0.1 * 0.01
    assert float((res.q - Q_PANDA).abs().max()) > 0.9 * 0.1 * 0.01


def test_posture_is_reached_in_the_null_space(robots):
    """At a fixed target, the joints settle where (posture - q) has no null-space part: the
    first-order condition of min |q - posture| over the target's solutions (checked with
    torch's pseudo-inverse)."""
    robot = robots("panda")
    T = robot.fk(Q_PANDA)
    posture = Q_PANDA + torch.tensor([0.3, 0.0, -0.3, 0.0, 0.2, 0.0, 0.0], dtype=torch.float64)
    tr = ik.Tracker(robot, q0=Q_PANDA, dt=0.01, q_ref=posture, posture_gain=20.0,
                    limit_margin=0.0)
    for _ in range(600):
        res = tr.step(T)
    assert bool(res.success)
    J = robot.jacobian(res.q)
    d = posture - res.q
    null = d - torch.linalg.pinv(J) @ (J @ d)
    assert float(null.norm()) < 1e-6
    assert float((res.q - Q_PANDA).norm()) > 0.05  # it did move through the null space


def test_limit_margin_keeps_joints_off_their_limits(robots):
    robot = robots("panda")
    q0 = Q_PANDA.clone()
    q0[0] = float(robot.upper[0]) - 0.01  # joint 1 nearly on its upper limit
    T = robot.fk(q0)
    tr = ik.Tracker(robot, q0=q0, dt=0.01, q_ref=q0, limit_margin=0.05)
    for _ in range(400):
        res = tr.step(T)
    assert bool(res.success)
    margin = 0.05 * float(robot.upper[0] - robot.lower[0])
    assert float(robot.upper[0] - res.q[0]) > 0.9 * margin


def test_gentle_replay_is_continuous(robots):
    """A smooth joint trajectory's hand poses: every tick solved, steps like the original's."""
    robot = robots("panda")
    t = torch.linspace(0, 1, 80, dtype=torch.float64)[:, None]
    half = (robot.upper - robot.lower) / 2
    q_traj = robot.clamp(Q_PANDA + 0.15 * half * torch.sin(2 * math.pi * t + torch.arange(7)))
    T = robot.fk(q_traj)
    tr = ik.Tracker(robot, q0=q_traj[0], dt=0.05)
    Q = torch.stack([r.q for r in run(tr, T) if bool(r.success)])
    assert len(Q) == len(T)
    jump = float((Q[1:] - Q[:-1]).abs().max())
    assert jump <= 1.5 * float((q_traj[1:] - q_traj[:-1]).abs().max())


def test_position_target_and_float32(robots):
    robot = difik.load("panda", dtype=torch.float32)
    q0 = Q_PANDA.float()
    p = robot.fk(q0)[:3, 3] + torch.tensor([0.02, 0.0, 0.0])
    tr = ik.Tracker(robot, q0=q0, dt=0.01)
    for _ in range(10):
        res = tr.step(p)
    assert bool(res.success) and res.q.dtype == torch.float32
    assert float(res.rot_err) == 0.0
    assert float((robot.to(torch.float64).fk(res.q.double())[:3, 3] - p.double()).norm()) < 2e-5


def test_tree_with_a_dict_target():
    robot = difik.load("baxter")
    q0 = torch.zeros(robot.dof, dtype=torch.float64)
    for side in ("left", "right"):
        q0[robot.joint_names.index(f"{side}_e1")] = 1.4
        q0[robot.joint_names.index(f"{side}_w1")] = 0.6
    frames = ["left_gripper", "right_gripper"]
    T0 = robot.fk(q0, frame=frames)
    L, R = circle(T0[0], 0.08, 100, 1), circle(T0[1], 0.08, 100, 1, -1.0)
    tr = ik.Tracker(robot, q0=q0, dt=0.01)
    q_prev = q0
    for k in range(100):
        res = tr.step({"left_gripper": L[k], "right_gripper": R[k]})
        assert bool(res.success), k
        assert res.pos_err.shape == (2,) and res.rot_err.shape == (2,)
        assert bool(((res.q - q_prev).abs() <= robot.velocity_limits * 0.01).all())
        q_prev = res.q
    P = robot.fk(res.q, frame=frames)
    assert float((P[0, :3, 3] - L[-1, :3, 3]).norm()) < 1e-5
    assert float(rotation_error(R[-1, :3, :3], P[1, :3, :3])) < 1e-4


def test_best_effort_rotation_reaches_the_position(robots):
    robot = robots("so101")
    q0 = robot.clamp(torch.tensor([0.0, -0.6, 0.6, 0.8, 0.0], dtype=torch.float64))
    T = circle(robot.fk(q0), 0.03, 150, 1)
    tilt = torch.tensor([[1.0, 0, 0], [0, math.cos(0.3), -math.sin(0.3)],
                         [0, math.sin(0.3), math.cos(0.3)]], dtype=torch.float64)
    T[:, :3, :3] = T[:, :3, :3] @ tilt  # a rotation the 5 joints cannot hold everywhere
    tr = ik.Tracker(robot, q0=q0, dt=0.01, rotation="best_effort")
    full = ik.Tracker(robot, q0=q0, dt=0.01)
    for k in range(len(T)):
        res = tr.step(T[k])
        assert bool(res.success) and float(res.pos_err) <= 1e-5, k
        r2 = full.step(T[k])
    assert not bool(r2.success)  # the full pose is out of reach ...
    assert float(r2.pos_err) > 1e-5  # ... and trading position for rotation misses the point


def test_reset_and_state(robots):
    robot = robots("panda")
    tr = ik.Tracker(robot, q0=Q_PANDA, dt=0.01)
    assert torch.equal(tr.q, Q_PANDA)
    q1 = Q_PANDA + 0.1
    tr.reset(q1)
    assert torch.allclose(tr.q, q1)
    res = tr.step(robot.fk(q1))
    assert bool(res.success) and float((res.q - q1).abs().max()) < 0.01


def test_bad_inputs(robots):
    robot = robots("panda")
    with pytest.raises(InvalidArgumentError, match="dt"):
        ik.Tracker(robot, q0=Q_PANDA, dt=0.0)
    with pytest.raises(ShapeError, match=r"\(7,\)"):
        ik.Tracker(robot, q0=torch.zeros(3))
    with pytest.raises(InvalidArgumentError, match="velocity_limits"):
        ik.Tracker(robot, q0=Q_PANDA, velocity_limits=[-1.0] * 7)
    with pytest.raises(InvalidArgumentError, match="posture_gain"):
        ik.Tracker(robot, q0=Q_PANDA, posture_gain=-1.0)
    with pytest.raises(InvalidArgumentError, match="unknown Tracker option"):
        ik.Tracker(robot, q0=Q_PANDA, tolerance=1.0)
    with pytest.raises(InputTypeError):
        ik.Tracker("panda", q0=Q_PANDA)
    with pytest.raises(InvalidArgumentError, match="NaN"):
        ik.Tracker(robot, q0=torch.full((7,), float("nan")))
    tr = ik.Tracker(robot, q0=Q_PANDA)
    with pytest.raises(InvalidTargetError, match="NaN"):
        tr.step(torch.full((4, 4), float("nan")))
    with pytest.raises(InvalidTargetError, match="orthonormal"):
        tr.step(torch.zeros(4, 4))
    with pytest.raises(UnknownLinkError):
        tr.step({"no_such_frame": torch.eye(4, dtype=torch.float64)})
    with pytest.raises(ShapeError, match="one target per step"):
        tr.step(robot.fk(torch.stack([Q_PANDA, Q_PANDA])))
    # the tracker's state is untouched by refused targets
    assert torch.equal(tr.q, Q_PANDA)


def test_posture_is_the_deprecated_name_of_q_ref(robots):
    """Tracker(posture=) and set_posture() still work for one release, with a warning, and give
    the same ticks as q_ref= / set_q_ref()."""
    robot = robots("panda")
    q0 = Q_PANDA.clone()
    home = robot.clamp(q0 + 0.2)
    T = robot.fk(q0)
    new = ik.Tracker(robot, q0=q0, dt=0.01, q_ref=home)
    with pytest.warns(DeprecationWarning, match="q_ref"):
        old = ik.Tracker(robot, q0=q0, dt=0.01, posture=home)
    for _ in range(5):
        assert torch.equal(new.step(T).q, old.step(T).q)
    with pytest.warns(DeprecationWarning, match="set_q_ref"):
        old.set_posture(q0)
    new.set_q_ref(q0)
    assert torch.equal(new.step(T).q, old.step(T).q)
    with pytest.warns(DeprecationWarning):
        assert np.array_equal(old.posture, new.q_ref)
    with pytest.raises(difik.InvalidArgumentError, match="q_ref"):
        ik.Tracker(robot, q0=q0, dt=0.01, q_ref=home, posture=home)
