"""A Panda drawing a star on a table: IK along the whole path, beside a greedy solver.

    python examples/path.py [--laps 2] [--quick] [--out examples/out] [--view [--port 8080]]

The pen (the hand, pointing down) traces a five-pointed star 16 cm across, 12 cm above the
base, centred 0.4 m in front of it, ``--laps`` times at 20 Hz (20 cm/s). Two ways to turn the
pose path into a joint path:

- greedy: one ``difik.ik.solve(T_k, q0=q_prev, q_ref=q_prev)`` per waypoint: every waypoint
  exact, but where a joint runs into its limit the next answer is found somewhere else on the
  arm's self-motion: a jump no robot can execute;
- ``difik.ik.solve_path(robot, T, q0=q_start, dt=0.05)``: the whole path at once, exact at every
  waypoint, every step inside the velocity limits, the least total joint motion.

It prints, for both, the waypoints within 1e-5 m / 1e-4 rad (difik's FK), the largest joint
step, the steps over the velocity limits and the time, and writes to ``--out``:

- ``path_joints.png``: the seven joints over time, greedy (left) beside ``solve_path`` (right),
  the greedy jumps marked, the joint limits drawn;
- ``path_star.png``: the star the pen traces (both joint paths give the same one: the waypoints
  are exact) and, for ``solve_path``, each step's largest fraction of its velocity limit.

``--view`` plays ``solve_path``'s answer in the browser viewer (``pip install difik[viz]``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import torch

import difik

HZ = 20
Q_START = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
CENTER, HEIGHT = (0.4, 0.0), 0.12
R_OUT, R_IN = 0.16, 0.065


def star(points_per_edge: int, laps: int) -> torch.Tensor:
    """``(N, 2)`` the star's outline (five points, ten straight edges), ``laps`` times."""
    corners = []
    for i in range(10):
        r = R_OUT if i % 2 == 0 else R_IN
        a = math.pi / 2 + math.pi * i / 5
        corners.append((r * math.cos(a), r * math.sin(a)))
    corners.append(corners[0])
    out = []
    for _ in range(laps):
        for (x0, y0), (x1, y1) in zip(corners[:-1], corners[1:]):
            for s in range(points_per_edge):
                t = s / points_per_edge
                out.append((x0 + t * (x1 - x0), y0 + t * (y1 - y0)))
    return torch.tensor(out, dtype=torch.float64)


def figures(robot, T, Q, q0, dt, seconds):
    P = robot.fk(Q)
    pe, re = difik.geometry.pose_errors(T, P)
    steps = (Q - torch.cat([q0[None], Q[:-1]])).abs()
    over = (steps > robot.velocity_limits * dt).any(-1)
    return {"exact": float(((pe <= 1e-5) & (re <= 1e-4)).double().mean()),
            "max_step": float(steps.max()), "over": int(over.sum()), "s": seconds,
            "inside": bool(robot.within_limits(Q).all()), "jumps": over.nonzero().squeeze(-1)}


def plot(robot, T, Qg, Qp, fg, fp, dt, out_dir):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib is not installed: pip install difik[plots] for the plots)")
        return []
    os.makedirs(out_dir, exist_ok=True)
    t = torch.arange(len(T)) * dt
    lo, hi = robot.lower.numpy(), robot.upper.numpy()
    fig, axes = plt.subplots(robot.dof, 2, figsize=(12, 1.5 * robot.dof + 1), sharex=True)
    for col, (Q, f, title) in enumerate(((Qg, fg, "greedy: solve(q0=q_prev, q_ref=q_prev)"),
                                         (Qp, fp, "solve_path: the whole path at once"))):
        for j in range(robot.dof):
            ax = axes[j, col]
            ax.plot(t, Q[:, j].numpy(), lw=1.2, color="C0" if col == 0 else "C2")
            ax.axhline(lo[j], color="0.6", lw=0.8, ls="--")
            ax.axhline(hi[j], color="0.6", lw=0.8, ls="--")
            for k in f["jumps"].tolist():
                ax.axvline(float(t[k]), color="C3", lw=0.8, alpha=0.7)
            ax.set_ylabel(f"q{j + 1} [rad]", fontsize=8)
            ax.tick_params(labelsize=7)
        axes[0, col].set_title(f"{title}\nlargest step {f['max_step']:.3f} rad, "
                               f"{f['over']} steps over the velocity limits", fontsize=9)
        axes[-1, col].set_xlabel("time [s]")
    fig.suptitle("Panda drawing a star: the joint paths (dashed: joint limits; red: a jump "
                 "over the velocity limits)", fontsize=10)
    fig.tight_layout()
    p1 = os.path.join(out_dir, "path_joints.png")
    fig.savefig(p1, dpi=110)
    plt.close(fig)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.4))
    P = robot.fk(Qp)[:, :3, 3].numpy()
    a1.plot(T[:, 0, 3].numpy(), T[:, 1, 3].numpy(), color="0.7", lw=4, label="the target path")
    a1.plot(P[:, 0], P[:, 1], color="C2", lw=1.2, label="the pen (solve_path's joints)")
    a1.set_aspect("equal")
    a1.set_xlabel("x [m]")
    a1.set_ylabel("y [m]")
    a1.legend(fontsize=8, loc="upper left")
    a1.set_title("the star, seen from above", fontsize=9)
    steps = (Qp - torch.cat([Qp[:1], Qp[:-1]])).abs() / (robot.velocity_limits * dt)
    a2.plot(t.numpy(), steps.amax(-1).numpy(), color="C2", lw=1.0)
    a2.axhline(1.0, color="C3", lw=1.0, ls="--", label="the velocity limit")
    a2.set_ylim(0, 1.2)
    a2.set_xlabel("time [s]")
    a2.set_ylabel("largest |dq| / (v_max dt)")
    a2.legend(fontsize=8)
    a2.set_title("solve_path: each step against the velocity limits", fontsize=9)
    fig.tight_layout()
    p2 = os.path.join(out_dir, "path_star.png")
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [p1, p2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=int, default=2, help="times round the star (default 2)")
    ap.add_argument("--quick", action="store_true", help="one lap (for tests)")
    ap.add_argument("--out", default=os.path.join("examples", "out"))
    ap.add_argument("--view", action="store_true", help="play solve_path's answer in the viewer")
    ap.add_argument("--port", type=int, default=8080, help="the viewer's port (with --view)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    robot = difik.load("panda")
    q_home = robot.clamp(torch.tensor(Q_START, dtype=torch.float64))
    xy = star(20, 1 if args.quick else args.laps)
    T = robot.fk(q_home).repeat(len(xy), 1, 1)  # the hand's orientation held: pen down
    T[:, 0, 3] = CENTER[0] + xy[:, 0]
    T[:, 1, 3] = CENTER[1] + xy[:, 1]
    T[:, 2, 3] = HEIGHT
    dt = 1.0 / HZ
    q0 = difik.ik.solve(robot, T[0], q0=q_home, q_ref=q_home).q  # the pen on the first point
    print(f"A Panda drawing a star: {len(T)} waypoints at {HZ} Hz, from q = {Q_START}")
    t = time.perf_counter()
    Qg, q = [], q0
    for k in range(len(T)):  # (seeded: the same run gives the same picture)
        q = difik.ik.solve(robot, T[k], q0=q, q_ref=q,
                           generator=torch.Generator().manual_seed(k)).q
        Qg.append(q)
    Qg = torch.stack(Qg)
    fg = figures(robot, T, Qg, q0, dt, time.perf_counter() - t)
    t = time.perf_counter()
    res = difik.ik.solve_path(robot, T, q0=q0, dt=dt)
    fp = figures(robot, T, res.q, q0, dt, time.perf_counter() - t)
    print(f"  {'':28s} {'exact':>7s} {'largest step':>13s} {'over v_max':>11s} {'time':>7s}")
    for name, f in (("greedy solve(q_ref=q_prev)", fg), ("solve_path", fp)):
        print(f"  {name:28s} {100 * f['exact']:6.1f}% {f['max_step']:10.3f} rad "
              f"{f['over']:11d} {f['s']:6.2f}s")
    print(f"  solve_path: {res}")
    for p in plot(robot, T, Qg, res.q, fg, fp, dt, args.out):
        print(f"  wrote {p}")
    if args.view:
        from difik import viz

        viewer = viz.show(robot, res.q, port=args.port, fps=HZ)
        print(f"\nsolve_path's answer on the viewer's timeline: {viewer.url}  (Ctrl-C to stop)",
              flush=True)
        viewer.wait()
    ok = fp["exact"] == 1.0 and fp["over"] == 0 and fp["inside"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
