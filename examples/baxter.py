"""Baxter (two 7-joint arms, a head, two grippers): a whole bimanual robot in one call.

    python examples/baxter.py [--quick] [--n 1000] [--out examples/out/baxter]
                              [--view [--port 8080]]

Loads Baxter as a whole robot (17 coordinates: head pan, both arms, both grippers; each
gripper's second finger is a mimic joint), computes both grippers' poses and their Jacobians in
one call (``(n, 2, 4, 4)``, ``(n, 2, 6, 17)``), checks every frame's pose and both Jacobians
against Pinocchio, shows that each arm's Jacobian has zero columns for the other arm, and
draws the whole robot (matplotlib 3D skeleton from ``frame_poses``) to robot.png.
"""

import argparse
import json
import os
import sys
import time

import torch

import difik
from difik.reference import compare

GRIPPERS = ["left_gripper", "right_gripper"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small batch (the smoke test)")
    ap.add_argument("--n", type=int, default=1000, help="configurations")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "baxter"))
    ap.add_argument("--view", action="store_true",
                    help="afterwards, open the browser viewer (pip install \"difik[viz]\") until "
                         "Ctrl-C")
    ap.add_argument("--port", type=int, default=8080, help="the viewer's port (with --view)")
    args = ap.parse_args(argv)
    n = 64 if args.quick else args.n
    robot = difik.load("baxter")
    print(robot)
    print(f"coordinates ({robot.dof}): {', '.join(robot.joint_names)}")
    for m in robot.mimic:
        print(f"mimic: {m.joint} = {m.multiplier:g} * {m.master} + {m.offset:g}")
    q = robot.sample(n, torch.Generator().manual_seed(0))

    t0 = time.perf_counter()
    T, J = robot.fk_and_jacobian(q, frame=GRIPPERS)
    dt = time.perf_counter() - t0
    print(f"\nboth grippers' poses {tuple(T.shape)} and Jacobians {tuple(J.shape)} of {n} "
          f"configurations in {dt * 1e3:.1f} ms")
    arm = {side: [i for i, nm in enumerate(robot.joint_names) if nm.startswith(side + "_")]
           for side in ("left", "right")}
    cross_talk = {}
    for k, side in enumerate(("left", "right")):
        other = "right" if side == "left" else "left"
        cross_talk[side] = float(J[:, k][..., arm[other]].abs().max())
        print(f"  {GRIPPERS[k]:13s} reach from the base: {T[:, k, :3, 3].norm(dim=-1).mean():.3f} m "
              f"(mean); its Jacobian's {other}-arm columns: max |J| = {cross_talk[side]:.0e}")
    both = robot.frame_poses(q)
    print(f"every frame at once: {tuple(both.shape)}")

    err = compare(robot, q[:50], jacobian_frames=GRIPPERS)
    worst = max(err.values())
    print(f"\nagainst Pinocchio (50 configurations, all {len(robot.frames)} frames' poses, both "
          f"gripper Jacobians): max difference {worst:.1e}")

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "robot.png")
    try:
        from difik.plots import plot_robot_3d
        from matplotlib.figure import Figure

        fig = Figure(figsize=(11, 5.5), layout="constrained")
        poses = [torch.zeros(robot.dof, dtype=q.dtype), q[3]]
        for i, qi in enumerate(poses):
            ax = fig.add_subplot(1, 2, i + 1, projection="3d")
            plot_robot_3d(robot, qi, ax=ax, highlight=GRIPPERS, axes_every=0, elev=15, azim=-40,
                          title=["q = 0", "a random configuration"][i])
        fig.suptitle("Baxter, whole robot: every link from frame_poses, grippers as dots")
        fig.savefig(path, dpi=110)
        print(f"\nwrote {path}")
    except ImportError as exc:
        print(f"(no picture: {exc})")
    summary = {"robot": robot.name, "dof": robot.dof, "frames": len(robot.frames), "batch": n,
               "ms": dt * 1e3, "pinocchio_max_error": err, "cross_talk": cross_talk}
    with open(os.path.join(args.out, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)
    ok = worst < 1e-12 and max(cross_talk.values()) == 0
    if args.view:
        from difik import viz  # the viz extra, only when asked for

        viewer = viz.view(robot, port=args.port, targets=["left_gripper", "right_gripper"])
        print(f"\nthe whole robot, an IK target on each gripper: {viewer.url}  (Ctrl-C to stop)",
              flush=True)
        viewer.wait()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
