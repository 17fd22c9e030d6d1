"""Allegro hand (16 joints, 4 fingers): fingertip positions and Jacobians of a whole tree.

    python examples/allegro.py [--quick] [--n 1000] [--out examples/out/allegro]
                               [--view [--port 8080]]

Loads the right Allegro hand as a whole robot (every joint a coordinate), computes the four
fingertip positions of a batch of hand configurations and their Jacobians (``(n, 4, 6, 16)``,
zero columns for the other fingers' joints), checks every frame and the fingertip Jacobians
(at a point 1 cm in front of each tip) against Pinocchio and finite differences, times the
batch, and draws the hand (matplotlib 3D skeleton from ``frame_poses``) to hand.png.
"""

import argparse
import json
import os
import sys
import time

import torch

import difik
from difik.reference import compare

TIPS = ["link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip"]  # index, middle, ring, thumb


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small batch (the smoke test)")
    ap.add_argument("--n", type=int, default=1000, help="hand configurations")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "allegro"))
    ap.add_argument("--view", action="store_true",
                    help="afterwards, open the browser viewer (pip install \"difik[viz]\") until "
                         "Ctrl-C")
    ap.add_argument("--port", type=int, default=8080, help="the viewer's port (with --view)")
    args = ap.parse_args(argv)
    n = 64 if args.quick else args.n
    robot = difik.load("allegro_right")
    print(robot)
    print(f"frames ({len(robot.frames)}): {', '.join(robot.frames)}")
    q = robot.sample(n, torch.Generator().manual_seed(0))

    t0 = time.perf_counter()
    T, J = robot.fk_and_jacobian(q, frame=TIPS)  # (n, 4, 4, 4), (n, 4, 6, 16)
    dt = time.perf_counter() - t0
    tips = T[..., :3, 3]
    print(f"\nfingertip positions {tuple(tips.shape)} and Jacobians {tuple(J.shape)} of {n} "
          f"configurations in {dt * 1e3:.1f} ms")
    finger_of = [[i for i, name in enumerate(robot.joint_names) if int(name.split("_")[1]
                                                                       .split(".")[0]) // 4 == f]
                 for f in range(4)]
    for f, tip in enumerate(TIPS):
        others = [i for i in range(robot.dof) if i not in finger_of[f]]
        print(f"  {tip:14s} mean position {tips[:, f].mean(0).numpy().round(3)} m, Jacobian "
              f"columns of the other fingers: max |J| = {J[:, f][..., others].abs().max():.0e}")

    point = [0.0, 0.0, 0.01]
    err = compare(robot, q[:50], jacobian_frames=TIPS, points=[point] * 4)
    worst = max(err.values())
    print(f"\nagainst Pinocchio (50 configurations, every frame's pose, fingertip Jacobians at "
          f"{point} m): max difference {worst:.1e}")
    # finite differences of the point's position
    h, k = 1e-6, 0
    Jp = robot.jacobian(q[:5], frame=TIPS[k], point=point)
    fd = []
    for i in range(robot.dof):
        e = torch.zeros(robot.dof, dtype=q.dtype)
        e[i] = h
        p = lambda x: (lambda T_: T_[..., :3, :3] @ torch.tensor(point, dtype=q.dtype) + T_[..., :3, 3])(
            robot.fk(x, frame=TIPS[k]))
        fd.append((p(q[:5] + e) - p(q[:5] - e)) / (2 * h))
    fd_err = float((torch.stack(fd, -1) - Jp[:, :3]).abs().max())
    print(f"against central finite differences (h = 1e-6): max difference {fd_err:.1e}")

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "hand.png")
    try:
        from difik.plots import plot_robot_3d
        from matplotlib.figure import Figure

        fig = Figure(figsize=(11, 5.2), layout="constrained")
        for i, qi in enumerate([torch.zeros(robot.dof, dtype=q.dtype), q[1]]):
            ax = fig.add_subplot(1, 2, i + 1, projection="3d")
            plot_robot_3d(robot, qi, ax=ax, highlight=TIPS, elev=25, azim=-130,
                          title=["open hand (q = 0)", "a random configuration"][i])
        fig.suptitle("Allegro right hand: links from frame_poses, fingertips as dots")
        fig.savefig(path, dpi=110)
        print(f"\nwrote {path}")
    except ImportError as exc:
        print(f"(no picture: {exc})")
    summary = {"robot": robot.name, "dof": robot.dof, "frames": len(robot.frames),
               "batch": n, "ms": dt * 1e3, "pinocchio_max_error": err, "fd_max_error": fd_err}
    with open(os.path.join(args.out, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)
    ok = worst < 1e-12 and fd_err < 1e-7
    if args.view:
        from difik import viz  # the viz extra, only when asked for

        viewer = viz.view(robot, port=args.port, targets=TIPS)
        print(f"\nthe hand, an IK target on each fingertip: {viewer.url}  (Ctrl-C to stop)",
              flush=True)
        viewer.wait()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
