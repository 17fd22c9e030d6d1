"""Franka Emika Panda (7 dof): FK and Jacobian against Pinocchio, numerical IK, CasADi IK, learned IK, tracking.

    python examples/panda.py [--quick] [--out examples/out/panda] [--view [--port 8080]]

Prints one comparison table (success, errors, time per target) and writes
examples/out/panda/summary.json and ik_errors.png; --view then plays the IK answers in the browser
viewer (the workflow is in examples/arm_demo.py). Then replays the end-effector poses of a smooth
300-step joint trajectory one IK call per step in the tracking mode
(``solve(T_k, q0=q_prev, q_ref=q_prev)``) and plots the joint angles, original against replayed,
to tracking.png (the summary's "tracking" entry).
"""

import argparse
import json
import os
import sys

from arm_demo import run

import difik
from difik.threads import torch_threads
from tracking_demo import plot_joints, print_tracking, replay, smooth_trajectory, tracking_summary


def tracking(out: str, steps: int) -> dict:
    robot = difik.load("panda")
    q_orig = smooth_trajectory(robot, steps, seed=3)
    res = replay(robot, robot.fk(q_orig), q_orig[0])
    s = tracking_summary("panda", res, q_orig)
    print_tracking("Tracking replay (poses, q0 = q_ref = the previous answer)", s)
    png = plot_joints(robot, q_orig, res["q"], os.path.join(out, "tracking.png"),
                      f"Panda: a smooth trajectory's end-effector poses replayed by IK, one call "
                      f"per step (success {100 * s['success']:.0f}%, largest jump ratio "
                      f"{s['jump_ratio']:.2f})")
    if png:
        print(f"wrote {png}")
    return s


def main(argv=None):
    rc = run("panda", argv, description=__doc__)
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=os.path.join("examples", "out", "panda"))
    ap.add_argument("--threads", type=int, default=1)
    args, _ = ap.parse_known_args(argv)
    with torch_threads(args.threads):
        s = tracking(args.out, 60 if args.quick else 300)
    path = os.path.join(args.out, "summary.json")
    with open(path) as f:
        summary = json.load(f)
    summary["tracking"] = s
    with open(path, "w") as f:
        json.dump(summary, f, indent=2)
    # The replay's answers are continuous, but with q_ref = q_prev nothing pulls the elbow's
    # self-motion back: it drifts, and where it passes near a singularity the joints move faster
    # than the original's (README: Limitations).
    return rc if s["success"] == 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
