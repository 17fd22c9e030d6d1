"""The Unitree G1 on a floating base: whole-body IK that reaches with both hands while standing.

    python examples/humanoid.py [--quick] [--n 50] [--out examples/out/humanoid]
                                [--view [--port 8080]]

The G1 (example-robot-data's 29-joint URDF) is loaded with ``floating=True``: ``q`` is the
pelvis's position and quaternion (Pinocchio's free flyer) and the 29 joints. Each reach is one
``difik.ik.solve`` with four frames and the centre of mass: both feet held as poses where they
stand (weighted 10x, so they hold when a hand cannot get there), both hands as positions, and
the centre of mass's horizontal projection (``"com_xy"``) kept where it is at the neutral
stance, over the feet; ``q_ref`` picks the solution closest to the neutral posture. The pelvis
moves (it crouches for a low reach, shifts back to balance a forward one). The answers are
checked by FK and the base quaternion stays on the unit sphere.

Then the benchmark of the issue: ``--n`` random reachable four-frame targets (both feet and
both hands as full poses, from random joints and base poses), solved from the neutral
configuration, with the success rate at 1e-5 m / 1e-4 rad and the time per call. Pictures:
``humanoid.png`` (the reaches), ``summary.json``.
"""

import argparse
import json
import os
import sys
import time

import torch

import difik
from difik.floating import quat_exp

FEET = ["left_ankle_roll_link", "right_ankle_roll_link"]
HANDS = ["left_rubber_hand", "right_rubber_hand"]

# Hand positions [m] relative to the neutral hands (x forward, y left, z up); each reach keeps
# the centre of mass over the neutral stance (its horizontal projection, "com_xy").
REACHES = {
    "both hands forward": ([0.15, 0.0, 0.10], [0.15, 0.0, 0.10]),
    "low: crouch": ([0.10, -0.05, -0.25], [0.10, 0.05, -0.25]),
    "up and apart": ([0.0, 0.10, 0.35], [0.0, -0.10, 0.35]),
    "left hand to the side": ([0.05, 0.20, 0.0], [0.05, 0.05, 0.0]),
}


def reach(robot, q0, feet_T, hands_neutral, offsets, com_xy):
    target = {FEET[0]: feet_T[0], FEET[1]: feet_T[1]}
    for h, p0, d in zip(HANDS, hands_neutral, offsets):
        target[h] = p0 + torch.tensor(d, dtype=torch.float64)
    target["com_xy"] = com_xy  # balance: the centre of mass over the stance
    t = time.perf_counter()
    # q_ref: of the whole-body solutions, the one closest to the neutral posture
    res = difik.ik.solve(robot, target, q0=q0, q_ref=q0,
                         weights={FEET[0]: 10.0, FEET[1]: 10.0},
                         generator=torch.Generator().manual_seed(0))
    return res, target, time.perf_counter() - t


def random_targets(robot, n, seed=0):
    """Reachable four-frame targets: FK of random joints and a random base pose near upright."""
    gen = torch.Generator().manual_seed(seed)
    q = robot.sample(n, generator=gen)
    q[:, :3] = 0.2 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    q[:, 3:7] = quat_exp(0.3 * torch.randn(n, 3, generator=gen, dtype=torch.float64))
    P = robot.fk(q, frame=FEET + HANDS)
    return {f: P[:, i] for i, f in enumerate(FEET + HANDS)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 random targets (the smoke test)")
    ap.add_argument("--n", type=int, default=50, help="random four-frame targets")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "humanoid"))
    ap.add_argument("--view", action="store_true",
                    help="afterwards, show the reaches in the browser viewer (pip install "
                         "\"difik[viz]\") until Ctrl-C")
    ap.add_argument("--port", type=int, default=8080, help="the viewer's port (with --view)")
    args = ap.parse_args(argv)
    n = 8 if args.quick else args.n

    g1 = difik.load("g1", floating=True)
    print(g1)
    q0 = g1.neutral()
    feet_T = g1.fk(q0, frame=FEET)
    hands0 = g1.fk(q0, frame=HANDS)[:, :3, 3]
    com0 = g1.com(q0)[:2]  # the neutral stance's centre of mass, over the feet
    print(f"q: {g1.nq} numbers (pelvis position and quaternion, then {g1.n_joints} joints); "
          f"velocities and Jacobian columns: {g1.nv}")

    rows, answers, targets = [], [], []
    difik.ik.solve(g1, {f: feet_T[i] for i, f in enumerate(FEET)}, q0=q0)  # build the kernel once
    print("\nreaching while standing (feet held as poses, hands as positions):")
    for name, offsets in REACHES.items():
        res, target, dt = reach(g1, q0, feet_T, hands0, offsets, com0)
        feet_err = float(res.pos_err[:2].max())
        hands_err = float(res.pos_err[2:4].max())
        pelvis = res.q[:3]
        line = (f"  {name:28s} success={bool(res.success)!s:5s} feet {feet_err:.1e} m / "
                f"{float(res.rot_err[:2].max()):.1e} rad, hands {hands_err:.1e} m, pelvis moved "
                f"{float(pelvis.norm()):.3f} m (z {float(pelvis[2]):+.3f}), {dt * 1e3:.0f} ms")
        com = g1.com(res.q)
        line += (f", CoM {float((com[:2] - com0).norm()) * 1e3:.3f} mm off the stance's "
                 f"(its height {float(com[2]):+.3f} m)")
        print(line)
        rows.append({"reach": name, "success": bool(res.success), "feet_pos_err": feet_err,
                     "hands_pos_err": hands_err, "ms": dt * 1e3,
                     "pelvis": pelvis.tolist(), "com": com.tolist(),
                     "quaternion_norm": float(res.q[3:7].norm())})
        answers.append(res.q)
        targets.append(target)

    print(f"\n{n} random reachable targets (both feet and both hands as poses), from the "
          "neutral configuration:")
    tg = random_targets(g1, n)
    t = time.perf_counter()
    res = difik.ik.solve(g1, tg, q0=q0, generator=torch.Generator().manual_seed(1))
    batch_s = time.perf_counter() - t
    ok = float(res.success.float().mean())
    got = g1.fk(res.q, frame=FEET + HANDS)
    true_pos = max(float((got[:, i, :3, 3] - tg[f][:, :3, 3]).norm(dim=-1)[res.success].max())
                   for i, f in enumerate(FEET + HANDS)) if bool(res.success.any()) else float("nan")
    single = []
    for b in range(min(n, 10)):
        t1 = time.perf_counter()
        difik.ik.solve(g1, {f: v[b] for f, v in tg.items()}, q0=q0,
                       generator=torch.Generator().manual_seed(b))
        single.append(time.perf_counter() - t1)
    single.sort()
    print(f"  success {ok * 100:.0f}% at 1e-5 m / 1e-4 rad (goal >= 95%); worst position error "
          f"of a success by FK {true_pos:.1e} m; quaternion norms within "
          f"{float((res.q[:, 3:7].norm(dim=-1) - 1).abs().max()):.0e} of 1")
    print(f"  time: {batch_s / n * 1e3:.0f} ms per target in one batched call; one call per "
          f"target: median {single[len(single) // 2] * 1e3:.0f} ms")

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "humanoid.png")
    try:
        from matplotlib.figure import Figure

        from difik.plots import plot_robot_3d

        fig = Figure(figsize=(13, 4.4), layout="constrained")
        for k, (name, q, target) in enumerate(zip(REACHES, answers, targets)):
            ax = fig.add_subplot(1, len(REACHES), k + 1, projection="3d")
            plot_robot_3d(g1, q, ax=ax, axes_every=0, highlight=FEET + HANDS, elev=12, azim=-35,
                          title=name)
            for h in HANDS:
                p = target[h]
                ax.scatter([p[0]], [p[1]], [p[2]], marker="*", s=160, color="gold",
                           edgecolor="k", depthshade=False, zorder=5)
            z = float(feet_T[0, 2, 3]) - 0.03  # the sole's height, roughly: the floor
            xs = torch.tensor([-0.4, 0.6])
            ys = torch.tensor([-0.5, 0.5])
            X, Y = torch.meshgrid(xs, ys, indexing="ij")
            ax.plot_surface(X.numpy(), Y.numpy(), torch.full_like(X, z).numpy(), alpha=0.15,
                            color="0.5")
            c = g1.com(q)
            ax.scatter([c[0]], [c[1]], [z], marker="x", s=60, color="k")
            ax.set_xlim(-0.5, 0.7)
            ax.set_ylim(-0.6, 0.6)
            ax.set_zlim(z, z + 1.4)
            ax.set_box_aspect((1.2, 1.2, 1.4))
        fig.suptitle("G1 on a floating base: feet held, hands (dots) on their targets (stars); "
                     "one solve each; x: the centre of mass on the floor")
        fig.savefig(path, dpi=100)
        print(f"\nwrote {path}")
    except ImportError as exc:
        print(f"(no picture: {exc})")
    summary = {"robot": "g1", "nq": g1.nq, "nv": g1.nv, "reaches": rows,
               "random_targets": n, "success_rate": ok, "ms_per_target_batched": batch_s / n * 1e3,
               "ms_per_call_median": single[len(single) // 2] * 1e3}
    with open(os.path.join(args.out, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)
    if args.view:
        from difik import viz  # the viz extra, only when asked for

        viewer = viz.show(g1, torch.stack(answers), port=args.port, fps=0.5)
        print(f"\nthe reaches, one after the other: {viewer.url}  (Ctrl-C to stop)", flush=True)
        viewer.wait()
    good = all(r["success"] for r in rows) and ok >= (0.95 if n >= 20 else 0.75)
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
