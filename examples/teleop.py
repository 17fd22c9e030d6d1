"""Teleoperation: the Panda hand on a circle and a figure-eight, difik.ik.Tracker beside pink.

    python examples/teleop.py [--laps 3] [--quick] [--out examples/out] [--no-pink]

A control loop at 100 Hz sends the hand a pose every tick: a horizontal circle (r = 0.15 m,
10 s a lap, the start orientation held), then a figure-eight in the same plane with the same
period, from q = [0, -0.3, 0, -2.2, 0, 2.0, 0.785], for ``--laps`` laps each (``--quick``: one).
Every tick is one ``Tracker.step(T)``::

    tr = difik.ik.Tracker(robot, q0=q_start, dt=0.01, q_ref=q_home)
    for T in poses:               # one per control tick
        q = tr.step(T).q          # |q - q_prev| <= velocity_limits * dt, posture in the null space

The same poses go to pink (Pinocchio's differential IK: ``FrameTask`` + a small ``PostureTask`` at
the start configuration, ``ConfigurationLimit`` and ``VelocityLimit``, one QP per tick solved by
daqp; ``pip install pin-pink daqp``) when it is installed. Per path and solver it prints the
ticks within 1e-5 m / 1e-4 rad (judged by difik's FK), the largest joint velocity over its limit,
the joint drift between laps (max over joints of |q at the start of the last lap - q at the start
of lap 2|: 0 when a closed path in the workspace gives a closed path in joint space) and the
median time per tick, and writes to ``--out``:

- ``teleop_<path>_joints.png``: the joints over time, difik and pink, one panel per joint, the
  lap boundaries marked;
- ``teleop_<path>_velocities.png``: the joint velocities over time with the velocity limits
  (+-v_max, from the URDF) drawn.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
import torch

import difik
from difik.threads import torch_threads

HZ = 100
LAP_S = 10.0
RADIUS = 0.15
TOL = (1e-5, 1e-4)  # [m, rad]: the Tracker's default tolerances
Q_START = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]


# --------------------------------------------------------------------------------------------
# Paths: (ticks, 4, 4) hand poses, the start pose's rotation held, starting at the start pose
# --------------------------------------------------------------------------------------------


def circle(T0: torch.Tensor, radius: float, ticks_per_lap: int, laps: int) -> torch.Tensor:
    """A horizontal circle through ``T0``'s position (its centre ``radius`` behind it along x)."""
    a = 2 * math.pi * torch.arange(laps * ticks_per_lap, dtype=torch.float64) / ticks_per_lap
    T = T0.expand(len(a), 4, 4).clone()
    T[:, 0, 3] = T0[0, 3] + radius * (torch.cos(a) - 1)
    T[:, 1, 3] = T0[1, 3] + radius * torch.sin(a)
    return T


def figure_eight(T0: torch.Tensor, radius: float, ticks_per_lap: int, laps: int) -> torch.Tensor:
    """A horizontal figure-eight crossing itself at ``T0``'s position: ``radius`` to either side
    along y, half of it along x (a lemniscate of Gerono)."""
    a = 2 * math.pi * torch.arange(laps * ticks_per_lap, dtype=torch.float64) / ticks_per_lap
    T = T0.expand(len(a), 4, 4).clone()
    T[:, 0, 3] = T0[0, 3] + 0.5 * radius * torch.sin(2 * a)
    T[:, 1, 3] = T0[1, 3] + radius * torch.sin(a)
    return T


# --------------------------------------------------------------------------------------------
# The two control loops
# --------------------------------------------------------------------------------------------


def run_difik(robot, poses, q0, dt):
    tr = difik.ik.Tracker(robot, q0=q0, dt=dt, q_ref=q0)
    Q, ms = torch.empty(len(poses), robot.dof, dtype=torch.float64), []
    for k in range(len(poses)):
        t0 = time.perf_counter()
        res = tr.step(poses[k])
        ms.append(1e3 * (time.perf_counter() - t0))
        Q[k] = res.q
    return Q, ms


class Pink:
    """pink on the same URDF, its joints in difik's order (the Panda's fingers locked)."""

    def __init__(self, robot, q0, posture_cost=1e-3):
        import pinocchio as pin
        import pink
        from pink.limits import ConfigurationLimit, VelocityLimit
        from pink.tasks import FrameTask, PostureTask

        from difik.urdf import quiet

        self.pin, self.pink = pin, pink
        with quiet():
            full = pin.buildModelFromXML(robot.urdf)
        keep = set(robot.joint_names)
        lock = [j for j in range(1, full.njoints) if full.names[j] not in keep]
        model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        self.idx = [model.joints[model.getJointId(n)].idx_q for n in robot.joint_names]
        q = pin.neutral(model)
        q[self.idx] = q0.numpy()
        self.conf = pink.Configuration(model, model.createData(), q)
        self.task = FrameTask(robot.ee, position_cost=1.0, orientation_cost=1.0)
        posture = PostureTask(cost=posture_cost)
        posture.set_target(q)
        self.tasks = [self.task, posture]
        self.limits = [ConfigurationLimit(model), VelocityLimit(model)]

    def run(self, poses, dt):
        P = poses.numpy()
        Q, ms = torch.empty(len(P), len(self.idx), dtype=torch.float64), []
        for k in range(len(P)):
            t0 = time.perf_counter()
            self.task.set_target(self.pin.SE3(P[k, :3, :3], P[k, :3, 3]))
            v = self.pink.solve_ik(self.conf, self.tasks, dt, solver="daqp", limits=self.limits)
            self.conf.integrate_inplace(v, dt)
            ms.append(1e3 * (time.perf_counter() - t0))
            Q[k] = torch.from_numpy(self.conf.q[self.idx])
        return Q, ms


def pink_available() -> str | None:
    """None when pink and daqp import, else why not."""
    try:
        import daqp  # noqa: F401
        import pink  # noqa: F401
        import pinocchio  # noqa: F401
    except ImportError as exc:
        return f"{exc.name} is not installed (pip install pin-pink daqp)"
    return None


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def summary(robot, poses, Q, q0, dt, ms, lap: int) -> dict:
    P = robot.fk(Q)
    pos = (P[:, :3, 3] - poses[:, :3, 3]).norm(dim=-1)
    rot = difik.geometry.rotation_error(poses[:, :3, :3], P[:, :3, :3])
    ok = (pos <= TOL[0]) & (rot <= TOL[1])
    V = torch.diff(torch.cat([q0[None], Q]), dim=0) / dt
    laps = len(Q) // lap
    # q at the start of lap k (1-based) is the answer of the last tick of lap k - 1
    drift = float((Q[(laps - 1) * lap - 1] - Q[lap - 1]).abs().max()) if laps >= 2 else None
    return {"ticks": len(Q), "ok": int(ok.sum()), "max_pos_err": float(pos.max()),
            "max_rot_err": float(rot.max()),
            "v_ratio": float((V.abs() / robot.velocity_limits).max()),
            "drift": drift, "ms_median": float(np.median(ms)), "V": V}


def print_table(name: str, laps: int, rows: dict) -> None:
    note = (f"drift: q at the start of lap {laps} - q at the start of lap 2, max over joints"
            if laps >= 3 else "drift: needs 3 laps or more")
    print(f"\n{name}: r = {RADIUS} m, {LAP_S:g} s a lap, {HZ} Hz, {laps} lap{'s' * (laps > 1)}"
          f" ({note})")
    print(f"  {'':16s} {'ticks within 1e-5 m / 1e-4 rad':>31s} {'max pos err':>12s} "
          f"{'max rot err':>12s} {'max v / v_max':>14s} {'drift [rad]':>12s} {'ms/tick':>8s}")
    for solver, r in rows.items():
        drift = "n/a" if r["drift"] is None or laps < 3 else f"{r['drift']:.1e}"
        share = f"{r['ok']}/{r['ticks']} ({100 * r['ok'] / r['ticks']:.2f}%)"
        print(f"  {solver:16s} {share:>31s} {r['max_pos_err']:12.1e} {r['max_rot_err']:12.1e} "
              f"{r['v_ratio']:14.3f} {drift:>12s} {r['ms_median']:8.3f}")


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib is not installed: pip install difik[plots] for the plots)")
        return None
    return plt


STYLE = {"difik Tracker": dict(color="C0", lw=1.6, ls="-"),
         "pink (daqp)": dict(color="C1", lw=1.2, ls="--")}


def _panels(plt, robot, laps, title):
    n = robot.dof
    cols = 2
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(12, 2.1 * rows + 0.8), sharex=True,
                             squeeze=False)
    flat = [axes[j // cols][j % cols] for j in range(rows * cols)]
    for ax in flat[n:]:
        ax.axis("off")
    for j, ax in enumerate(flat[:n]):
        for k in range(1, laps):
            ax.axvline(k * LAP_S, color="0.55", lw=0.8, ls=":",
                       label="lap boundary" if k == 1 else None)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    for j in range(n - cols, n):  # the lowest panel of each column gets the time axis
        flat[j].set_xlabel("time [s]", fontsize=9)
        flat[j].xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(title, fontsize=11)
    return fig, flat[:n]


def plot_joints(plt, robot, t, series: dict, laps: int, path: str, title: str) -> str:
    fig, axes = _panels(plt, robot, laps, title)
    for j, ax in enumerate(axes):
        for solver, Q in series.items():
            ax.plot(t, Q[:, j], label=solver, **STYLE[solver])
        ax.set_ylabel(f"{robot.joint_names[j]}\n[rad]", fontsize=8)
    _legend(fig, axes)
    return _save(plt, fig, path)


def plot_velocities(plt, robot, t, series: dict, laps: int, path: str, title: str) -> str:
    fig, axes = _panels(plt, robot, laps, title)
    vmax = robot.velocity_limits.numpy()
    for j, ax in enumerate(axes):
        for solver, V in series.items():
            ax.plot(t, V[:, j], label=solver, **STYLE[solver])
        for s in (1, -1):
            ax.axhline(s * vmax[j], color="C3", lw=1.2,
                       label="\u00b1v_max (URDF velocity limit)" if s > 0 else None)
        ax.set_ylim(-1.2 * vmax[j], 1.2 * vmax[j])
        peak = max(float(V[:, j].abs().max()) for V in series.values())
        # between the +v_max line (at 92% of the height) and the curves
        ax.text(0.99, 0.88, f"max |v| {peak:.2f} rad/s = {100 * peak / vmax[j]:.0f}% of v_max "
                f"({vmax[j]:.2f} rad/s)", transform=ax.transAxes, ha="right", va="top",
                fontsize=7.5,
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.8", alpha=0.9))
        ax.set_ylabel(f"{robot.joint_names[j]}\n[rad/s]", fontsize=8)
    _legend(fig, axes)
    return _save(plt, fig, path)


def _legend(fig, axes):
    handles, labels = axes[0].get_legend_handles_labels()
    # the eighth panel of the 4 x 2 grid is empty: the legend goes there
    fig.legend(handles, labels, loc="center", bbox_to_anchor=(0.75, 0.14), fontsize=9,
               frameon=True)


def _save(plt, fig, path):
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------


def track(robot, name: str, key: str, poses, q0, laps: int, use_pink: bool, out: str) -> dict:
    dt = 1.0 / HZ
    lap = int(round(LAP_S * HZ))
    Q, ms = run_difik(robot, poses, q0, dt)
    rows = {"difik Tracker": summary(robot, poses, Q, q0, dt, ms, lap)}
    qs = {"difik Tracker": Q}
    if use_pink:
        Qp, msp = Pink(robot, q0).run(poses, dt)
        rows["pink (daqp)"] = summary(robot, poses, Qp, q0, dt, msp, lap)
        qs["pink (daqp)"] = Qp
    print_table(name, laps, rows)
    plt = _pyplot()
    if plt is not None:
        t = (torch.arange(len(poses), dtype=torch.float64) + 1) * dt
        who = " and ".join(qs)
        p1 = plot_joints(plt, robot, t, qs, laps, os.path.join(out, f"teleop_{key}_joints.png"),
                         f"Panda hand on a {name} (r = {RADIUS} m, {LAP_S:g} s a lap, {HZ} Hz, "
                         f"{laps} laps): joints, {who}")
        p2 = plot_velocities(plt, robot, t, {s: r["V"] for s, r in rows.items()}, laps,
                             os.path.join(out, f"teleop_{key}_velocities.png"),
                             f"Panda hand on a {name}: joint velocities (q_k - q_k-1) / dt and "
                             f"the velocity limits, {who}")
        print(f"  wrote {p1}\n  wrote {p2}")
    for r in rows.values():
        del r["V"]
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=int, default=3, help="laps of each path (default 3)")
    ap.add_argument("--quick", action="store_true", help="one lap of each path (for tests)")
    ap.add_argument("--out", default=os.path.join("examples", "out"))
    ap.add_argument("--no-pink", action="store_true", help="difik alone")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    laps = 1 if args.quick else args.laps
    if laps < 1:
        ap.error("--laps must be >= 1")
    use_pink = not args.no_pink
    if use_pink:
        why = pink_available()
        if why is not None:
            print(f"pink skipped: {why}; difik alone")
            use_pink = False
    robot = difik.load("panda")
    q0 = robot.clamp(torch.tensor(Q_START, dtype=torch.float64))
    T0 = robot.fk(q0)
    lap = int(round(LAP_S * HZ))
    report = {}
    with torch_threads(args.threads):
        for name, key, path in (("circle", "circle", circle),
                                ("figure-eight", "figure8", figure_eight)):
            poses = path(T0, RADIUS, lap, laps)
            report[key] = track(robot, name, key, poses, q0, laps, use_pink, args.out)
    good = all(r["difik Tracker"]["ok"] >= 0.999 * r["difik Tracker"]["ticks"]
               and r["difik Tracker"]["v_ratio"] <= 1 + 1e-9 for r in report.values())
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
