"""Tracking benchmark: difik.ik.Tracker beside pink (Pinocchio's differential IK), one run.

    python benchmarks/tracking.py [--sections circle replays so101 baxter humanoid] [--laps 6]
                                  [--no-pink] [--json out.json]

Every section feeds the same targets to difik and to pink (``pin-pink`` with ``daqp``, a
benchmark-only dependency: ``pip install pin-pink daqp``), one control tick at a time:

- ``circle``: the Panda hand on a horizontal circle (r = 0.15 m, 10 s a lap, 100 Hz, orientation
  held) for ``--laps`` laps. Ticks at 1e-5 m / 1e-4 rad, every step within the URDF's velocity
  limits, the joints at the start of the last lap against lap 2's (drift), median time per
  tick, with one ``solve(q0=q_prev, q_ref=q_prev)`` per tick beside them. pink: one QP per tick, ``FrameTask`` (costs 1, 1) + ``PostureTask`` (1e-3) at the
  start configuration, ``ConfigurationLimit`` and ``VelocityLimit``.
- ``replays``: five smooth Panda joint trajectories (300 steps, every joint a sine of amplitude
  0.6 of its half range, random phase and frequency), their hand poses replayed: one
  ``solve(T_k, q0=q_prev, q_ref=q_prev)`` per step, and the Tracker at dt = 0.04 s (the originals keep the velocity limits at that rate). Success
  and the largest joint jump between consecutive answers against the original trajectory's.
- ``so101``: the SO-101 (5 joints) on a circle (r = 4 cm) with ``rotation="best_effort"``:
  position reached at every tick, the rotation error that remains.
- ``baxter``: both Baxter grippers on mirrored circles (a dict target), beside the left gripper
  alone.
- ``humanoid``: the G1 on a free flyer, standing: both feet held as poses, the CoM's horizontal
  projection held, the left hand on a 5 cm circle; the Tracker beside pink (``PinkHumanoid``: a
  free-flyer model, frame tasks, a CoM task on x and y, a posture task, configuration and
  velocity limits); then a whole-body ``solve`` (feet poses, both hands' positions, ``com_xy``,
  ``q0 = q_ref`` = standing) beside a Panda pose call; floating FK against the fixed tree
  (``benchmarks/kinematics.py --section floating``: every frame and four Jacobians, batch 10k,
  float32); and the centre of mass kept in the feet's support region (``com_support``) while
  the left hand reaches 30 cm forward, the Tracker beside the Tracker without a CoM target,
  then ``solve`` and ``solve_casadi`` at the reach's end.

Times are wall-clock medians on this machine (shared: run twice when a figure matters).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np
import torch

import difik
from difik import ik

TOL = (1e-5, 1e-4)


# ------------------------------------------------------------------------------------------------
# Paths
# ------------------------------------------------------------------------------------------------


def circle(T0: torch.Tensor, radius: float, ticks_per_lap: int, laps: int, sign: float = 1.0):
    """Poses ``(laps * ticks_per_lap, 4, 4)``: ``T0``'s position on a horizontal circle through
    it (centre ``radius`` behind it along x), its rotation held; ``sign`` -1 mirrors y."""
    k = torch.arange(laps * ticks_per_lap, dtype=torch.float64)
    a = 2 * math.pi * k / ticks_per_lap
    T = T0.expand(len(k), 4, 4).clone()
    T[:, 0, 3] = T0[0, 3] + radius * (torch.cos(a) - 1)
    T[:, 1, 3] = T0[1, 3] + sign * radius * torch.sin(a)
    return T


def joint_sines(robot, steps: int, seed: int, amplitude: float = 0.6):
    """``(steps, dof)``: every joint a sine of ``amplitude`` times its half range about the
    middle, random phase and frequency (0.5-2 periods over the trajectory)."""
    g = torch.Generator().manual_seed(seed)
    mid, half = (robot.lower + robot.upper) / 2, (robot.upper - robot.lower) / 2
    f = 0.5 + 1.5 * torch.rand(robot.dof, generator=g, dtype=torch.float64)
    ph = 2 * math.pi * torch.rand(robot.dof, generator=g, dtype=torch.float64)
    t = torch.linspace(0, 1, steps, dtype=torch.float64)[:, None]
    return robot.clamp(mid + amplitude * half * torch.sin(2 * math.pi * f * t + ph))


def replay(robot, steps: int, seed: int):
    """A replay: the joint path (:func:`joint_sines`), its end effector's poses and its largest
    joint step [rad]."""
    q_traj = joint_sines(robot, steps, seed)
    return q_traj, robot.fk(q_traj), float((q_traj[1:] - q_traj[:-1]).abs().max())


# ------------------------------------------------------------------------------------------------
# Runs
# ------------------------------------------------------------------------------------------------


def errors(robot, targets: dict, Q: torch.Tensor):
    """Per tick: the largest position and rotation error over the frames (difik's FK)."""
    pos, rot = [], []
    for f, T in targets.items():
        P = robot.fk(Q, frame=f)
        pos.append((P[:, :3, 3] - T[:, :3, 3]).norm(dim=-1))
        rot.append(difik.geometry.rotation_error(T[:, :3, :3], P[:, :3, :3]))
    return torch.stack(pos).amax(0), torch.stack(rot).amax(0)


def summary(robot, targets, Q, q0, dt, times, judge_rotation=True, lap=None):
    pos, rot = errors(robot, targets, Q)
    ok = pos <= TOL[0]
    if judge_rotation:
        ok &= rot <= TOL[1]
    prev = torch.cat([q0[None], Q[:-1]])
    v = (Q - prev).abs() / dt
    out = {"ticks": len(Q), "ok": float(ok.double().mean()),
           "max_pos_err": float(pos.max()), "median_rot_err": float(rot.median()),
           "max_rot_err": float(rot.max()),
           "velocity_ratio": float((v / robot.velocity_limits).max()),
           "inside_limits": bool(robot.within_limits(Q, tol=1e-12).all()),
           "ms_median": 1e3 * float(np.median(times)), "max_jump": float((Q - prev).abs().max())}
    if lap is not None:
        laps = len(Q) // lap
        out["drift_last_vs_lap2"] = float((Q[(laps - 1) * lap - 1] - Q[lap - 1]).abs().max())
        out["lap_drift"] = [float((Q[(k + 1) * lap - 1] - Q[lap - 1]).abs().max())
                            for k in range(laps)]
    return out


def run_difik(robot, targets: dict, q0, dt, rotation="full", single=True):
    tr = ik.Tracker(robot, q0=q0, dt=dt, rotation=rotation)
    frames = list(targets)
    steps = len(targets[frames[0]])
    Q, times = torch.empty(steps, robot.dof, dtype=torch.float64), []
    for k in range(steps):
        tgt = targets[frames[0]][k] if single else {f: targets[f][k] for f in frames}
        t0 = time.perf_counter()
        res = tr.step(tgt)
        times.append(time.perf_counter() - t0)
        Q[k] = res.q
    return Q, times


class Pink:
    """pink on the same robot: a Pinocchio model of its URDF reduced to difik's coordinates."""

    def __init__(self, robot, frames, q0, orientation_cost=1.0, posture_cost=1e-3):
        import pinocchio as pin
        import pink
        from pink.limits import ConfigurationLimit, VelocityLimit
        from pink.tasks import FrameTask, PostureTask

        from difik.urdf import quiet

        self.pin, self.pink = pin, pink
        with quiet():
            full = pin.buildModelFromXML(robot.urdf)
        keep = set(robot.joint_names)
        lock = [full.getJointId(full.names[j]) for j in range(1, full.njoints)
                if full.names[j] not in keep]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        self.idx = [self.model.joints[self.model.getJointId(n)].idx_q for n in robot.joint_names]
        assert all(self.model.joints[self.model.getJointId(n)].nq == 1
                   for n in robot.joint_names), "continuous joints: not mapped here"
        self.data = self.model.createData()
        q = pin.neutral(self.model)
        q[self.idx] = q0.numpy()
        self.conf = pink.Configuration(self.model, self.data, q)
        self.tasks = {f: FrameTask(f, position_cost=1.0, orientation_cost=orientation_cost)
                      for f in frames}
        self.posture = PostureTask(cost=posture_cost)
        self.posture.set_target(q)
        self.limits = [ConfigurationLimit(self.model), VelocityLimit(self.model)]

    def run(self, targets: dict, dt):
        pin = self.pin
        frames = list(targets)
        steps = len(targets[frames[0]])
        tasks = list(self.tasks.values()) + [self.posture]
        arrays = {f: targets[f].numpy() for f in frames}
        Q, times = torch.empty(steps, len(self.idx), dtype=torch.float64), []
        for k in range(steps):
            t0 = time.perf_counter()
            for f in frames:
                T = arrays[f][k]
                self.tasks[f].set_target(pin.SE3(T[:3, :3], T[:3, 3]))
            v = self.pink.solve_ik(self.conf, tasks, dt, solver="daqp", limits=self.limits)
            self.conf.integrate_inplace(v, dt)
            times.append(time.perf_counter() - t0)
            Q[k] = torch.from_numpy(self.conf.q[self.idx])
        return Q, times


# ------------------------------------------------------------------------------------------------
# Sections
# ------------------------------------------------------------------------------------------------


def panda_start(robot):
    q0 = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    return robot.clamp(q0)


def section_circle(laps, use_pink):
    robot = difik.load("panda")
    q0 = panda_start(robot)
    T = circle(robot.fk(q0), 0.15, 1000, laps)
    targets = {robot.ee: T}
    rows = {}
    Q, times = run_difik(robot, targets, q0, 0.01)
    rows["difik Tracker"] = summary(robot, targets, Q, q0, 0.01, times, lap=1000)
    if use_pink:
        Qp, tp = Pink(robot, [robot.ee], q0).run(targets, 0.01)
        rows["pink (daqp)"] = summary(robot, targets, Qp, q0, 0.01, tp, lap=1000)
    # one solve per tick, the minimum-displacement rule: exact, unbounded steps, drifts
    q_prev, Qs, ts = q0, torch.empty_like(Q), []
    for k in range(len(T)):
        t0 = time.perf_counter()
        q_prev = ik.solve(robot, T[k], q0=q_prev, q_ref=q_prev).q
        ts.append(time.perf_counter() - t0)
        Qs[k] = q_prev
    rows["difik solve(q0=q_prev, q_ref=q_prev)"] = summary(robot, targets, Qs, q0, 0.01, ts,
                                                           lap=1000)
    return rows


def section_replays(use_pink, seeds=range(5), steps=300, dt=0.04):
    robot = difik.load("panda")
    rows = {}
    for s in seeds:
        q_traj, T, jump0 = replay(robot, steps, s)
        targets = {robot.ee: T}
        q_prev, Qs, times = q_traj[0], [], []
        ik.solve(robot, T[0], q0=q_prev, q_ref=q_prev)  # warm-up
        for k in range(steps):
            t0 = time.perf_counter()
            res = ik.solve(robot, T[k], q0=q_prev, q_ref=q_prev)
            times.append(time.perf_counter() - t0)
            q_prev = res.q
            Qs.append(res.q)
        Qs = torch.stack(Qs)
        a = summary(robot, targets, Qs, q_traj[0], dt, times)
        a["jump_ratio"] = a["max_jump"] / jump0
        Qt, tt = run_difik(robot, targets, q_traj[0], dt)
        b = summary(robot, targets, Qt, q_traj[0], dt, tt)
        b["jump_ratio"] = b["max_jump"] / jump0
        rows[s] = {"solve": a, "tracker": b, "original_max_jump": jump0,
                   # one tick at the fastest joint's velocity limit, against the original's step
                   "limit_step_ratio": float(robot.velocity_limits.max()) * dt / jump0,
                   "original_velocity_ratio": float(((q_traj[1:] - q_traj[:-1]).abs() / dt
                                                     / robot.velocity_limits).max())}
        if use_pink:
            Qp, tp = Pink(robot, [robot.ee], q_traj[0]).run(targets, dt)
            c = summary(robot, targets, Qp, q_traj[0], dt, tp)
            c["jump_ratio"] = c["max_jump"] / jump0
            rows[s]["pink"] = c
    return rows


def section_so101(use_pink, laps=2):
    robot = difik.load("so101")
    q0 = robot.clamp(torch.tensor([0.0, -0.6, 0.6, 0.8, 0.0], dtype=torch.float64))
    T = circle(robot.fk(q0), 0.04, 1000, laps)
    targets = {robot.ee: T}
    rows = {}
    Q, times = run_difik(robot, targets, q0, 0.01, rotation="best_effort")
    rows["difik Tracker (best effort)"] = summary(robot, targets, Q, q0, 0.01, times,
                                                  judge_rotation=False, lap=1000)
    if use_pink:
        Qp, tp = Pink(robot, [robot.ee], q0, orientation_cost=1e-2).run(targets, 0.01)
        rows["pink (orientation cost 1e-2)"] = summary(robot, targets, Qp, q0, 0.01, tp,
                                                       judge_rotation=False, lap=1000)
    return rows


def baxter_start(robot):
    q0 = torch.zeros(robot.dof, dtype=torch.float64)
    names = robot.joint_names
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        for j, v in (("s0", sgn * 0.3), ("s1", -0.5), ("e0", 0.0), ("e1", 1.4), ("w0", 0.0),
                     ("w1", 0.6), ("w2", 0.0)):
            name = f"{side}_{j}"
            if name in names:
                q0[names.index(name)] = v
    return robot.clamp(q0)


def section_baxter(use_pink, laps=2):
    robot = difik.load("baxter")
    q0 = baxter_start(robot)
    frames = ["left_gripper", "right_gripper"]
    T0 = robot.fk(q0, frame=frames)
    targets = {"left_gripper": circle(T0[0], 0.1, 1000, laps, 1.0),
               "right_gripper": circle(T0[1], 0.1, 1000, laps, -1.0)}
    rows = {}
    Q, times = run_difik(robot, targets, q0, 0.01, single=False)
    rows["difik Tracker, both grippers"] = summary(robot, targets, Q, q0, 0.01, times, lap=1000)
    left = {"left_gripper": targets["left_gripper"]}
    Q1, t1 = run_difik(robot, left, q0, 0.01, single=False)
    rows["difik Tracker, left gripper alone"] = summary(robot, left, Q1, q0, 0.01, t1, lap=1000)
    if use_pink:
        Qp, tp = Pink(robot, frames, q0).run(targets, 0.01)
        rows["pink (daqp), both grippers"] = summary(robot, targets, Qp, q0, 0.01, tp, lap=1000)
    return rows


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------


class PinkHumanoid:
    """pink on a floating robot: a Pinocchio model of its URDF on a free flyer (reduced to
    difik's joints), frame tasks for the feet (pose) and a hand (position), a CoM task on its
    horizontal projection, a small posture task, configuration and velocity limits."""

    def __init__(self, robot, feet, hand, q0, posture_cost=1e-3):
        import pinocchio as pin
        import pink
        from pink.limits import ConfigurationLimit, VelocityLimit
        from pink.tasks import ComTask, FrameTask, PostureTask

        from difik.urdf import quiet

        self.pin, self.pink = pin, pink
        with quiet():
            full = pin.buildModelFromXML(robot.urdf, pin.JointModelFreeFlyer())
        keep = set(robot.fixed.joint_names)
        lock = [j for j in range(2, full.njoints) if full.names[j] not in keep]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        self.idx = [self.model.joints[self.model.getJointId(n)].idx_q
                    for n in robot.fixed.joint_names]
        self.data = self.model.createData()
        q = pin.neutral(self.model)
        q[:7] = q0[:7].numpy()
        q[self.idx] = q0[7:].numpy()
        self.conf = pink.Configuration(self.model, self.data, q)
        self.feet = {f: FrameTask(f, position_cost=1.0, orientation_cost=1.0) for f in feet}
        self.hand = FrameTask(hand, position_cost=1.0, orientation_cost=0.0)
        self.com = ComTask(cost=[1.0, 1.0, 0.0])
        self.posture = PostureTask(cost=posture_cost)
        self.posture.set_target(q)
        self.limits = [ConfigurationLimit(self.model), VelocityLimit(self.model)]

    def q_difik(self):
        q = self.conf.q
        return torch.from_numpy(np.concatenate([q[:7], q[self.idx]]))

    def run(self, foot_T: dict, hand_p, com_xy, dt):
        pin = self.pin
        tasks = list(self.feet.values()) + [self.hand, self.com, self.posture]
        for f, T in foot_T.items():
            T = T.numpy()
            self.feet[f].set_target(pin.SE3(T[:3, :3], T[:3, 3]))
        Q, times = [], []
        for p in hand_p.numpy():
            t0 = time.perf_counter()
            self.hand.set_target(pin.SE3(np.eye(3), p))
            self.com.set_target(np.array([com_xy[0], com_xy[1], 0.0]))
            v = self.pink.solve_ik(self.conf, tasks, dt, solver="daqp", limits=self.limits)
            self.conf.integrate_inplace(v, dt)
            times.append(time.perf_counter() - t0)
            Q.append(self.q_difik())
        return torch.stack(Q), times


def humanoid_judge(robot, Q, feet_T, hand, hand_p, com_xy, q0, dt, times):
    pos, rot = [], []
    for f, T in feet_T.items():
        P = robot.fk(Q, frame=f)
        pos.append((P[:, :3, 3] - T[:3, 3]).norm(dim=-1))
        rot.append(difik.geometry.rotation_error(T[:3, :3].expand(len(Q), 3, 3), P[:, :3, :3]))
    hand_err = (robot.fk(Q, frame=hand)[:, :3, 3] - hand_p).norm(dim=-1)
    com_err = (robot.com(Q)[:, :2] - com_xy).norm(dim=-1)
    feet_pos, feet_rot = torch.stack(pos).amax(0), torch.stack(rot).amax(0)
    ok = (feet_pos <= TOL[0]) & (feet_rot <= TOL[1]) & (hand_err <= TOL[0]) & (com_err <= TOL[0])
    prev = torch.cat([q0[None], Q[:-1]])
    vj = ((Q[:, 7:] - prev[:, 7:]).abs() / dt / robot.velocity_limits[6:]).max()
    return {"ticks": len(Q), "ok": float(ok.double().mean()), "max_hand_err": float(hand_err.max()),
            "max_feet_err": float(feet_pos.max()), "max_com_err": float(com_err.max()),
            "velocity_ratio": float(vj), "ms_median": 1e3 * float(np.median(times))}


def section_support(dt=0.01, ticks=200):
    """The G1 standing, the left hand reaching 30 cm forward and 10 cm out and up over 2 s (a
    cosine ramp), the feet held: the Tracker with the CoM in the feet's support region
    (``com_support``, margin 2 cm) beside the Tracker without a CoM target; then ``solve`` and
    ``solve_casadi`` at the reach's end."""
    robot = difik.load("g1", floating=True)
    q0 = robot.neutral()
    feet = ["left_ankle_roll_link", "right_ankle_roll_link"]
    hand = "left_rubber_hand"
    P = robot.fk(q0, frame=feet + [hand])
    feet_T = {f: P[i] for i, f in enumerate(feet)}
    sup = ik.Support.feet(robot, q0, feet, margin=0.02)
    s = 0.5 * (1 - torch.cos(math.pi * torch.arange(ticks, dtype=torch.float64) / (ticks - 1)))
    hand_p = P[2, :3, 3] + s[:, None] * torch.tensor([0.3, 0.1, 0.1], dtype=torch.float64)
    rows = {}
    for name, extra in (("difik Tracker, com_support", {"com_support": sup}),
                        ("difik Tracker, no CoM target", {})):
        tr = ik.Tracker(robot, q0=q0, dt=dt)
        tr.step({**feet_T, hand: hand_p[0], **extra})  # the programs, compiled once
        tr.step({**feet_T, hand: hand_p[0], "com_xy": robot.com(q0)[:2]})
        tr.reset(q0)
        Q, times, ok, active = [], [], [], 0
        for p in hand_p:
            t0 = time.perf_counter()
            res = tr.step({**feet_T, hand: p, **extra})
            times.append(time.perf_counter() - t0)
            Q.append(res.q)
            ok.append(bool(res.success))
            active += res.extra.get("support_resolved", 0)
        Q = torch.stack(Q)
        margin = sup.inside(robot.com(Q)[:, :2].numpy())
        prev = torch.cat([q0[None], Q[:-1]])
        vj = ((Q[:, 7:] - prev[:, 7:]).abs() / dt / robot.velocity_limits[6:]).max()
        rows[name] = {"ok": float(np.mean(ok)), "min_margin": float(margin.min()),
                      "active": active, "velocity_ratio": float(vj),
                      "ms_median": 1e3 * float(np.median(times))}
    end = {**feet_T, hand: hand_p[-1], "com_support": sup}
    for name, fn in (("solve", ik.solve), ("solve_casadi", ik.solve_casadi)):
        kw = dict(q0=q0, q_ref=q0) if fn is ik.solve else dict(q0=q0)
        fn(robot, end, **kw)
        t0 = time.perf_counter()
        r = fn(robot, end, **kw)
        rows[f"_{name}"] = {"success": bool(r.success), "ms": 1e3 * (time.perf_counter() - t0),
                            "margin": float(sup.inside(robot.com(r.q)[None, :2].numpy())[0]),
                            "pos_err": float(r.pos_err.max())}
    return rows


def section_humanoid(use_pink, laps=2, ticks_per_lap=200, dt=0.01):
    """The G1 standing: both feet held (poses), the CoM's projection held, the left hand on a
    5 cm circle; the Tracker beside pink; then a whole-body single call beside a Panda call."""
    robot = difik.load("g1", floating=True)
    q0 = robot.neutral()
    feet = ["left_ankle_roll_link", "right_ankle_roll_link"]
    hand = "left_rubber_hand"
    P = robot.fk(q0, frame=feet + [hand])
    c = robot.com(q0)[:2]
    a = 2 * math.pi * torch.arange(laps * ticks_per_lap, dtype=torch.float64) / ticks_per_lap
    hand_p = P[2, :3, 3] + torch.stack([torch.zeros_like(a), 0.05 * torch.sin(a),
                                        0.05 * (1 - torch.cos(a))], -1)
    feet_T = {f: P[i] for i, f in enumerate(feet)}
    rows = {}
    tr = ik.Tracker(robot, q0=q0, dt=dt)
    t0 = time.perf_counter()
    tr.step({**feet_T, hand: hand_p[0], "com_xy": c})  # the layout's program, compiled once
    first_s = time.perf_counter() - t0
    tr.reset(q0)
    Q, times = [], []
    for p in hand_p:
        t0 = time.perf_counter()
        res = tr.step({**feet_T, hand: p, "com_xy": c})
        times.append(time.perf_counter() - t0)
        Q.append(res.q)
    rows["difik Tracker"] = humanoid_judge(robot, torch.stack(Q), feet_T, hand, hand_p, c, q0,
                                           dt, times)
    rows["difik Tracker"]["first_tick_s"] = first_s
    if use_pink:
        Qp, tp = PinkHumanoid(robot, feet, hand, q0).run(feet_T, hand_p, c, dt)
        rows["pink (daqp)"] = humanoid_judge(robot, Qp, feet_T, hand, hand_p, c, q0, dt, tp)
    # the whole-body single call: feet poses, hand positions, com_xy, q0 = q_ref = standing
    hands = ["left_rubber_hand", "right_rubber_hand"]
    Ph = robot.fk(q0, frame=hands)[:, :3, 3]
    g = torch.Generator().manual_seed(0)
    calls, ok = [], []
    panda = difik.load("panda")
    Tp = panda.fk(panda.sample(30, g))
    ik.solve(panda, Tp[0])
    tgt0 = {**feet_T, hands[0]: Ph[0], hands[1]: Ph[1], "com_xy": c}
    t0 = time.perf_counter()
    ik.solve(robot, tgt0, q0=q0, q_ref=q0)  # the layout's kernel, compiled once
    first_call_s = time.perf_counter() - t0
    for k in range(30):
        off = 0.1 * (torch.rand(2, 3, generator=g, dtype=torch.float64) - 0.5)
        tgt = {**feet_T, hands[0]: Ph[0] + off[0], hands[1]: Ph[1] + off[1], "com_xy": c}
        t0 = time.perf_counter()
        r = ik.solve(robot, tgt, q0=q0, q_ref=q0)
        calls.append(time.perf_counter() - t0)
        ok.append(bool(r.success))
    pc = []
    for k in range(30):
        t0 = time.perf_counter()
        ik.solve(panda, Tp[k])
        pc.append(time.perf_counter() - t0)
    rows["_whole_body"] = {"ms_median": 1e3 * float(np.median(calls)), "first_call_s": first_call_s,
                           "panda_ms_median": 1e3 * float(np.median(pc)),
                           "success": float(np.mean(ok))}
    return rows


def table(rows: dict, judged=True):
    head = (f"  {'':36s} {'ticks ok':>9s} {'max pos err':>12s} {'max rot err':>12s} "
            f"{'v / v_max':>10s} {'drift':>9s} {'ms/tick':>8s}")
    print(head)
    for name, r in rows.items():
        drift = r.get("drift_last_vs_lap2")
        print(f"  {name:36s} {100 * r['ok']:8.2f}% {r['max_pos_err']:12.2e} "
              f"{r['max_rot_err']:12.2e} {r['velocity_ratio']:10.3f} "
              f"{'' if drift is None else f'{drift:.1e}':>9s} {r['ms_median']:8.3f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", nargs="+",
                    default=["circle", "replays", "so101", "baxter", "humanoid"],
                    choices=["circle", "replays", "so101", "baxter", "humanoid"])
    ap.add_argument("--laps", type=int, default=6, help="laps of the Panda circle")
    ap.add_argument("--no-pink", action="store_true", help="difik alone")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    use_pink = not args.no_pink
    if use_pink:
        try:
            import daqp  # noqa: F401
            import pink  # noqa: F401
        except ImportError:  # pragma: no cover
            print("pink is not installed (pip install pin-pink daqp): difik alone")
            use_pink = False
    print(f"difik tracking benchmark: torch {torch.__version__}, {platform.processor() or ''} "
          f"{torch.get_num_threads()} thread, tolerances {TOL[0]:g} m / {TOL[1]:g} rad\n")
    report = {}
    if "circle" in args.sections:
        rows = report["circle"] = section_circle(args.laps, use_pink)
        print(f"Panda circle: r = 0.15 m, 10 s a lap, 100 Hz, {args.laps} laps "
              f"(drift: joints at the start of lap {args.laps} against lap 2's, max over joints "
              "[rad])")
        table(rows)
        d = rows["difik Tracker"]
        goals = [("ticks at 1e-5 m / 1e-4 rad >= 99.9%", d["ok"] >= 0.999),
                 ("every step within the velocity limits", d["velocity_ratio"] <= 1 + 1e-9),
                 ("drift <= 1e-3 rad", d["drift_last_vs_lap2"] <= 1e-3)]
        if "pink (daqp)" in rows:
            p = rows["pink (daqp)"]
            ratio = d["ms_median"] / p["ms_median"]
            goals += [(f"median time per tick <= pink's (ratio {ratio:.2f})", ratio <= 1),
                      (f"stretch: <= 1/3 of pink's (ratio {ratio:.2f})", ratio <= 1 / 3)]
        for g, ok in goals:
            print(f"    [{'met' if ok else 'NOT met'}] {g}")
        print()
    if "humanoid" in args.sections:
        rows = report["humanoid"] = section_humanoid(use_pink)
        print("G1 on a free flyer, standing: both feet held (poses), the CoM's projection held, "
              "the left hand on a 5 cm circle (2 s a lap, 100 Hz, 2 laps); a tick is ok when "
              "feet, hand and CoM are within 1e-5 m (feet 1e-4 rad)")
        print(f"  {'':20s} {'ticks ok':>9s} {'hand err':>10s} {'feet err':>10s} {'CoM err':>10s} "
              f"{'v / v_max':>10s} {'ms/tick':>8s}")
        for name, r in rows.items():
            if name.startswith("_"):
                continue
            print(f"  {name:20s} {100 * r['ok']:8.2f}% {r['max_hand_err']:10.2e} "
                  f"{r['max_feet_err']:10.2e} {r['max_com_err']:10.2e} "
                  f"{r['velocity_ratio']:10.3f} {r['ms_median']:8.3f}")
        d = rows["difik Tracker"]
        print(f"  the Tracker's first tick (its program compiled): {d['first_tick_s']:.2f} s")
        goals = [("ticks exact >= 99.9%", d["ok"] >= 0.999),
                 ("every step within the velocity limits", d["velocity_ratio"] <= 1 + 1e-9)]
        if "pink (daqp)" in rows:
            ratio = d["ms_median"] / rows["pink (daqp)"]["ms_median"]
            goals.append((f"median tick <= pink's (ratio {ratio:.2f})", ratio <= 1))
        wb = rows["_whole_body"]
        ratio = wb["ms_median"] / wb["panda_ms_median"]
        print(f"  whole-body call (feet poses, both hands' positions, com_xy, q0 = q_ref = "
              f"standing): {wb['ms_median']:.2f} ms median, {100 * wb['success']:.0f}% success; "
              f"a Panda pose call {wb['panda_ms_median']:.3f} ms ({ratio:.1f}x); the layout's "
              f"first call (its kernel compiled, or loaded from the disk cache) "
              f"{wb['first_call_s']:.2f} s, later calls with other values compile nothing")
        goals.append((f"whole-body call <= 20x a Panda call ({ratio:.1f}x)", ratio <= 20))
        for g, ok in goals:
            print(f"    [{'met' if ok else 'NOT met'}] {g}")
        from kinematics import floating_section  # (benchmarks/kinematics.py, beside this file)

        print()
        floating_section([10000])  # floating FK against the fixed tree, one thread
        rows = report["humanoid_support"] = section_support()
        print("\n  the CoM in the feet's support region (com_support, margin 2 cm): the left hand "
              "reaching 30 cm forward, 10 cm out and up over 2 s, the feet held")
        print(f"  {'':30s} {'ticks ok':>9s} {'least CoM margin':>17s} {'edge ticks':>11s} "
              f"{'v / v_max':>10s} {'ms/tick':>8s}")
        for name, r in rows.items():
            if not name.startswith("_"):
                print(f"  {name:30s} {100 * r['ok']:8.2f}% {1e3 * r['min_margin']:14.2f} mm "
                      f"{r['active']:11d} {r['velocity_ratio']:10.3f} {r['ms_median']:8.3f}")
        for name in ("solve", "solve_casadi"):
            r = rows[f"_{name}"]
            print(f"  {name} at the reach's end: success {r['success']}, CoM margin "
                  f"{1e3 * r['margin']:.2f} mm, largest error {r['pos_err']:.1e} m, "
                  f"{r['ms']:.1f} ms")
        d = rows["difik Tracker, com_support"]
        goals = [("every tick exact with the CoM >= 2 cm inside (to 1e-5 m)",
                  d["ok"] == 1.0 and d["min_margin"] >= 0.02 - TOL[0]),
                 ("solve and solve_casadi keep it too", all(
                     rows[f"_{n}"]["success"] and rows[f"_{n}"]["margin"] >= 0.02 - TOL[0]
                     for n in ("solve", "solve_casadi")))]
        for g, ok in goals:
            print(f"    [{'met' if ok else 'NOT met'}] {g}")
        print()
    if "replays" in args.sections:
        rows = report["replays"] = section_replays(use_pink)
        print("Panda joint-space replays (300 steps, the hand's poses; jump = largest joint change "
              "between consecutive answers / the original's; the Tracker and pink at dt = 0.04 s, where the originals keep their velocity limits)")
        print(f"  {'seed':>4s} {'solve ok':>9s} {'jump':>6s} {'Tracker ok':>11s} {'jump':>6s}"
              f" {'v/v_max':>8s}" + (f" {'pink ok':>8s} {'jump':>6s}" if use_pink else "")
              + f" {'orig v/v_max':>13s} {'v_max dt / orig jump':>21s}")
        for s, r in rows.items():
            line = (f"  {s:4d} {100 * r['solve']['ok']:8.1f}% {r['solve']['jump_ratio']:6.2f} "
                    f"{100 * r['tracker']['ok']:10.1f}% {r['tracker']['jump_ratio']:6.2f} "
                    f"{r['tracker']['velocity_ratio']:8.3f}")
            if use_pink:
                line += f" {100 * r['pink']['ok']:7.1f}% {r['pink']['jump_ratio']:6.2f}"
            print(line + f" {r['original_velocity_ratio']:13.3f} {r['limit_step_ratio']:21.2f}")
        ok = all(r["solve"]["ok"] == 1 and r["solve"]["jump_ratio"] <= 1.5 for r in rows.values())
        okt = all(r["tracker"]["ok"] == 1 and r["tracker"]["jump_ratio"] <= 1.5
                  for r in rows.values())
        print(f"    [{'met' if ok else 'NOT met'}] solve(q0=, q_ref=): 100% success, jumps <= "
              "1.5x the original's")
        print(f"    [{'met' if okt else 'NOT met'}] Tracker: 100% success, jumps <= 1.5x the "
              "original's")
        print("    (the last column: one tick at the fastest joint's velocity limit against the "
              "original's largest step; where it is below 1.5, the goal leaves the velocity "
              "limits almost no use)\n")
    if "so101" in args.sections:
        rows = report["so101"] = section_so101(use_pink)
        print("SO-101 circle, r = 4 cm, 2 laps, rotation best effort (ticks ok: position within "
              "1e-5 m)")
        table(rows)
        d = rows["difik Tracker (best effort)"]
        print(f"    [{'met' if d['ok'] == 1 else 'NOT met'}] position reached at every tick\n")
    if "baxter" in args.sections:
        rows = report["baxter"] = section_baxter(use_pink)
        print("Baxter, both grippers on mirrored circles (r = 0.1 m, 10 s a lap, 100 Hz, 2 laps)")
        table(rows)
        d = rows["difik Tracker, both grippers"]
        print(f"    [{'met' if d['ok'] >= 0.999 else 'NOT met'}] >= 99.9% of ticks; "
              f"[{'met' if d['velocity_ratio'] <= 1 + 1e-9 else 'NOT met'}] velocity limits "
              "held\n")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)
    return report


if __name__ == "__main__":
    main()
