"""Teleoperating a standing humanoid: the G1's hands follow two paths, its feet held and its
centre of mass kept inside the support polygon, one difik.ik.Tracker tick at a time, beside pink.

    python examples/humanoid_teleop.py [--laps 2] [--quick] [--no-pink] [--out examples/out]
                                       [--view [--port 8080]]

The G1 stands on a free flyer (``difik.load("g1", floating=True)``, the neutral stance). Every
tick at 100 Hz sends one target dict to the Tracker::

    sup = difik.ik.Support.feet(g1, g1.neutral(), FEET, margin=0.02)
    tr = difik.ik.Tracker(g1, q0=g1.neutral(), dt=0.01)
    res = tr.step({"left_ankle_roll_link": T_left_foot, "right_ankle_roll_link": T_right_foot,
                   "left_rubber_hand": p_left, "right_rubber_hand": p_right,
                   "com_support": sup})

the feet held as poses where they stand; the left hand reaching 25 cm forward over the first
lap while it runs a 6 cm circle (2 s a lap); the right hand on a recorded path (a smooth
random motion of a few centimetres, from a seeded generator); the centre of mass's horizontal
projection kept at least 2 cm inside the support polygon (the convex hull of the contact
points under the soles, the feet's collision spheres): an inequality, so the CoM moves freely
inside and stops at the margin when the reach would carry it out. pink (a free-flyer model,
frame tasks, configuration and velocity limits, daqp; ``pip install pin-pink daqp``) has no
support-region inequality, so it gets a CoM task holding the projection where it stands.

It prints the ticks within 1e-5 m on every target (and the CoM at least the margin inside), the
largest hand error, the least CoM margin (its distance inside the support polygon) and the
median tick time, and writes ``humanoid_teleop.png`` to ``--out``: both hands' errors, the CoM
margin and the tick times over time, difik beside pink. ``--view`` plays the Tracker's answer
in the browser viewer.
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

HZ = 100
FEET = ["left_ankle_roll_link", "right_ankle_roll_link"]
HANDS = ["left_rubber_hand", "right_rubber_hand"]
TOL = 1e-5


MARGIN = 0.02  # how far inside the support polygon the CoM stays [m]
REACH = (0.25, 0.0, 0.05)  # the left hand's reach over the first lap [m]


def hand_paths(P0, ticks, laps):
    """``(T, 3)`` each: the left hand on a circle (6 cm, in the y-z plane) whose centre reaches
    :data:`REACH` forward over the first lap (a cosine ramp), the right hand on a smooth recorded
    motion (a sum of sines from a seeded generator)."""
    t = torch.arange(ticks * laps, dtype=torch.float64) / ticks  # [laps]
    a = 2 * math.pi * t
    ramp = 0.5 * (1 - torch.cos(math.pi * t.clamp(max=1.0)))
    left = P0[0] + torch.stack([torch.zeros_like(a), 0.06 * torch.sin(a),
                                0.06 * (1 - torch.cos(a))], -1) \
        + ramp[:, None] * torch.tensor(REACH, dtype=torch.float64)
    g = torch.Generator().manual_seed(7)
    f = 0.5 + torch.rand(3, 3, generator=g, dtype=torch.float64)
    ph = 2 * math.pi * torch.rand(3, 3, generator=g, dtype=torch.float64)
    amp = torch.tensor([0.04, 0.03, 0.05], dtype=torch.float64)
    right = P0[1] + sum(amp * (torch.sin(2 * math.pi * f[i] * t[:, None] + ph[i])
                               - torch.sin(ph[i])) / 3 for i in range(3))
    return left, right


def run_difik(robot, feet_T, left, right, sup):
    tr = difik.ik.Tracker(robot, q0=robot.neutral(), dt=1.0 / HZ)
    first = {**feet_T, HANDS[0]: left[0], HANDS[1]: right[0]}
    t0 = time.perf_counter()
    tr.step({**first, "com_support": sup})  # the layouts' programs, compiled once: the tick,
    tr.step({**first, "com_xy": robot.com(robot.neutral())[:2]})  # and the one at the edge
    compile_s = time.perf_counter() - t0
    tr.reset(robot.neutral())
    Q, times, edge = [], [], 0
    for pl, pr in zip(left, right):
        t0 = time.perf_counter()
        res = tr.step({**feet_T, HANDS[0]: pl, HANDS[1]: pr, "com_support": sup})
        times.append(time.perf_counter() - t0)
        Q.append(res.q)
        edge += res.extra.get("support_resolved", 0)
    return torch.stack(Q), np.array(times), compile_s, edge


def run_pink(robot, feet_T, left, right, c):
    import pinocchio as pin
    import pink
    from pink.limits import ConfigurationLimit, VelocityLimit
    from pink.tasks import ComTask, FrameTask, PostureTask

    from difik.urdf import quiet

    with quiet():
        full = pin.buildModelFromXML(robot.urdf, pin.JointModelFreeFlyer())
    keep = set(robot.fixed.joint_names)
    lock = [j for j in range(2, full.njoints) if full.names[j] not in keep]
    model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
    idx = [model.joints[model.getJointId(n)].idx_q for n in robot.fixed.joint_names]
    q = pin.neutral(model)
    q0 = robot.neutral()
    q[:7], q[idx] = q0[:7].numpy(), q0[7:].numpy()
    conf = pink.Configuration(model, model.createData(), q)
    feet = [FrameTask(f, position_cost=1.0, orientation_cost=1.0) for f in FEET]
    for task, f in zip(feet, FEET):
        T = feet_T[f].numpy()
        task.set_target(pin.SE3(T[:3, :3], T[:3, 3]))
    hands = [FrameTask(h, position_cost=1.0, orientation_cost=0.0) for h in HANDS]
    com = ComTask(cost=[1.0, 1.0, 0.0])
    com.set_target(np.array([float(c[0]), float(c[1]), 0.0]))
    posture = PostureTask(cost=1e-3)
    posture.set_target(q)
    limits = [ConfigurationLimit(model), VelocityLimit(model)]
    tasks = feet + hands + [com, posture]
    Q, times = [], []
    for pl, pr in zip(left.numpy(), right.numpy()):
        t0 = time.perf_counter()
        hands[0].set_target(pin.SE3(np.eye(3), pl))
        hands[1].set_target(pin.SE3(np.eye(3), pr))
        v = pink.solve_ik(conf, tasks, 1.0 / HZ, solver="daqp", limits=limits)
        conf.integrate_inplace(v, 1.0 / HZ)
        times.append(time.perf_counter() - t0)
        Q.append(torch.from_numpy(np.concatenate([conf.q[:7], conf.q[idx]])))
    return torch.stack(Q), np.array(times)


def figures(robot, Q, feet_T, left, right, sup):
    """Every tick judged by FK of its answer: both hands, the feet, the CoM's margin inside
    the support polygon (:meth:`difik.ik.Support.inside`)."""
    err_l = (robot.fk(Q, frame=HANDS[0])[:, :3, 3] - left).norm(dim=-1).numpy()
    err_r = (robot.fk(Q, frame=HANDS[1])[:, :3, 3] - right).norm(dim=-1).numpy()
    feet = torch.stack([difik.geometry.pose_errors(feet_T[f].expand(len(Q), 4, 4),
                                                   robot.fk(Q, frame=f))[0]
                        for f in FEET]).amax(0).numpy()
    margin = sup.inside(robot.com(Q)[:, :2].numpy())
    ok = (err_l <= TOL) & (err_r <= TOL) & (feet <= TOL) & (margin >= MARGIN - TOL)
    return {"err_l": err_l, "err_r": err_r, "feet": feet, "margin": margin, "ok": ok}


def plot(rows, out_dir):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib is not installed: pip install difik[plots] for the plot)")
        return None
    os.makedirs(out_dir, exist_ok=True)
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    colors = {"difik Tracker": "C2", "pink (daqp)": "C1"}
    for name, r in rows.items():
        t = np.arange(len(r["err_l"])) / HZ
        col = colors[name]
        axes[0].semilogy(t, np.maximum(r["err_l"], 1e-12), color=col, lw=1, label=name)
        axes[1].semilogy(t, np.maximum(r["err_r"], 1e-12), color=col, lw=1, label=name)
        axes[2].plot(t, 1e3 * r["margin"], color=col, lw=1.2, label=name)
        axes[3].plot(t, 1e3 * r["times"], color=col, lw=0.8,
                     label=f"{name}: median {1e3 * np.median(r['times']):.2f} ms")
    for ax in axes[:2]:
        ax.axhline(TOL, color="C3", lw=0.8, ls="--", label="1e-5 m")
    axes[0].set_ylabel("left hand error [m]")
    axes[0].set_title("the left hand on a 6 cm circle, reaching 25 cm forward over the first "
                      "lap", fontsize=9)
    axes[1].set_ylabel("right hand error [m]")
    axes[1].set_title("the right hand on a recorded path", fontsize=9)
    axes[2].axhline(0.0, color="C3", lw=0.8, ls="--", label="the polygon's edge")
    axes[2].axhline(1e3 * MARGIN, color="C3", lw=0.8, ls=":", label="the margin (2 cm)")
    axes[2].set_ylabel("CoM margin [mm]")
    axes[2].set_title("the centre of mass inside the support polygon (its distance to the "
                      "nearest edge)", fontsize=9)
    axes[3].set_ylabel("tick [ms]")
    axes[3].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle("G1 teleoperation: feet held, the centre of mass kept 2 cm inside the support "
                 "polygon (pink: held at a point), both hands following", fontsize=10)
    fig.tight_layout()
    path = os.path.join(out_dir, "humanoid_teleop.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="one lap, fewer ticks (for tests)")
    ap.add_argument("--no-pink", action="store_true", help="difik alone")
    ap.add_argument("--out", default=os.path.join("examples", "out"))
    ap.add_argument("--view", action="store_true", help="play the Tracker's answer")
    ap.add_argument("--port", type=int, default=8080)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    robot = difik.load("g1", floating=True)
    q0 = robot.neutral()
    P = robot.fk(q0, frame=FEET + HANDS)
    feet_T = {f: P[i] for i, f in enumerate(FEET)}
    sup = difik.ik.Support.feet(robot, q0, FEET, margin=MARGIN)
    c = robot.com(q0)[:2]  # where it stands, inside the polygon: pink's CoM target
    ticks = 100 if args.quick else 2 * HZ
    left, right = hand_paths(P[2:, :3, 3], ticks, 1 if args.quick else args.laps)
    print(f"G1 standing, {len(left)} ticks at {HZ} Hz; support polygon {len(sup.vertices[0])} "
          f"corners, the CoM {1e3 * float(sup.inside(c.numpy()[None])[0]):.0f} mm inside it at "
          f"the start, kept >= {1e3 * MARGIN:.0f} mm inside")
    rows = {}
    Q, times, compile_s, edge = run_difik(robot, feet_T, left, right, sup)
    rows["difik Tracker"] = {**figures(robot, Q, feet_T, left, right, sup), "times": times}
    use_pink = not args.no_pink
    if use_pink:
        try:
            Qp, tp = run_pink(robot, feet_T, left, right, c)
            rows["pink (daqp)"] = {**figures(robot, Qp, feet_T, left, right, sup), "times": tp}
        except ImportError:
            print("(pink or daqp is not installed: pip install pin-pink daqp; difik alone)")
    print(f"  {'':16s} {'ticks ok':>9s} {'left hand':>10s} {'right hand':>11s} {'feet':>9s} "
          f"{'CoM margin':>11s} {'ms/tick':>8s}")
    for name, r in rows.items():
        print(f"  {name:16s} {100 * r['ok'].mean():8.2f}% {r['err_l'].max():10.2e} "
              f"{r['err_r'].max():11.2e} {r['feet'].max():9.1e} {1e3 * r['margin'].min():9.1f} mm "
              f"{1e3 * np.median(r['times']):8.3f}")
    print(f"  (the Tracker's CoM at the margin on {edge} of {len(Q)} ticks; its first ticks, "
          f"the programs compiled: {compile_s:.2f} s)")
    path = plot(rows, args.out)
    if path:
        print(f"  wrote {path}")
    if args.view:
        from difik import viz

        viewer = viz.show(robot, Q, port=args.port, fps=HZ / 4)
        print(f"\nthe Tracker's answer on the viewer's timeline: {viewer.url}  (Ctrl-C to stop)",
              flush=True)
        viewer.wait()
    d = rows["difik Tracker"]
    return 0 if d["ok"].mean() >= 0.999 and d["margin"].min() >= MARGIN - TOL else 1


if __name__ == "__main__":
    sys.exit(main())
