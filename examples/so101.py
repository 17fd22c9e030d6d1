"""SO-101 low-cost arm (5 dof: position targets): FK and Jacobian against Pinocchio, numerical IK, CasADi IK, learned IK, teleoperation replay.

    python examples/so101.py [--quick] [--out examples/out/so101]

Prints one comparison table (success, errors, time per target) and writes
examples/out/so101/summary.json and ik_errors.png (the workflow is in examples/arm_demo.py).
Then a LeRobot-style teleoperation replay: the end-effector poses of a smooth 300-step joint
trajectory, perturbed the way a handheld controller (phone, VR) sends them (a 2 mm / 0.05 rad
tremor, so most poses are out of a 5-joint arm's reach), replayed one call per step with
``rotation="best_effort"`` (the position exactly, the rotation as close as the joints allow) in
the tracking mode (``q0 = q_ref = the previous answer``); teleop.png plots the joint angles,
original against replayed (the summary's "teleoperation" entry).
"""

import argparse
import json
import os
import sys

from arm_demo import run

import difik
from difik.threads import torch_threads
from tracking_demo import (handheld, plot_joints, print_tracking, replay, smooth_trajectory,
                           tracking_summary)


def teleoperation(out: str, steps: int) -> dict:
    robot = difik.load("so101")
    q_orig = smooth_trajectory(robot, steps, seed=4)
    poses = handheld(robot.fk(q_orig), seed=5)
    res = replay(robot, poses, q_orig[0], rotation="best_effort")
    s = tracking_summary("so101", res, q_orig)
    full = difik.ik.solve(robot, poses, q0=q_orig, max_iterations=50)
    s["full_pose_success"] = full.success_rate
    print_tracking("Teleoperation replay (handheld poses, rotation='best_effort', tracking)", s)
    print(f"(the same poses with rotation='full': {100 * full.success_rate:.0f}% reachable)")
    png = plot_joints(robot, q_orig, res["q"], os.path.join(out, "teleop.png"),
                      f"SO-101: handheld-controller poses replayed with rotation='best_effort', "
                      f"one call per step (position reached {100 * s['success']:.0f}%, largest "
                      f"jump ratio {s['jump_ratio']:.2f})")
    if png:
        print(f"wrote {png}")
    return s


def main(argv=None):
    rc = run("so101", argv, description=__doc__)
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=os.path.join("examples", "out", "so101"))
    ap.add_argument("--threads", type=int, default=1)
    args, _ = ap.parse_known_args(argv)
    with torch_threads(args.threads):
        s = teleoperation(args.out, 60 if args.quick else 300)
    path = os.path.join(args.out, "summary.json")
    with open(path) as f:
        summary = json.load(f)
    summary["teleoperation"] = s
    with open(path, "w") as f:
        json.dump(summary, f, indent=2)
    ok = s["success"] == 1.0 and s["jump_ratio"] <= 1.5
    return rc if ok else 1


if __name__ == "__main__":
    sys.exit(main())
