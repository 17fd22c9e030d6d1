"""Kinematics speed: difik vs pytorch-kinematics vs a Pinocchio loop, side by side.

    python benchmarks/kinematics.py [--robot panda] [--batches 1 1000 100000] [--threads N]
                                    [--section chain|tree|floating|all]
                                    [--trees allegro_right baxter ...]

Prints configurations per second for FK and the Jacobian, float32 and float64, and difik's speed-up
over each peer measured in the same run. The Pinocchio loop (float64, its only precision) calls
Pinocchio once per configuration from Python and stores each result into a batch array, on 20k
configurations (its rate does not depend on the batch). Timings are the best of repeated runs.

The tree section times whole robots: every frame's pose (difik ``frame_poses`` against
pytorch-kinematics' ``Chain.forward_kinematics``, its whole-tree FK, and a Pinocchio
``framesForwardKinematics`` loop), and the Jacobians of several frames at once (difik
``jacobian(q, frame=[...])`` against one pytorch-kinematics ``SerialChain.jacobian`` per frame,
and a Pinocchio ``computeJointJacobians`` + ``getFrameJacobian`` loop), at batch 1, 1000, 10000.

The floating section times the G1 on a free flyer against the same tree on a fixed base (batch
10000, float32): every frame's pose (the base pose applied inside the tree kernel's pass) and the
Jacobians of its four leaves; the goal is >= 0.5x the fixed tree for both.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import difik
from difik.reference import Reference
from difik.urdf import quiet


def header() -> str:
    """The versions and threads the numbers below were measured with."""
    from importlib import metadata

    try:
        pk_version = metadata.version("pytorch-kinematics")
    except metadata.PackageNotFoundError:
        pk_version = "not installed"
    return (f"# torch {torch.__version__} ({torch.get_num_threads()} threads, CPU capability "
            f"{torch.backends.cpu.get_cpu_capability()}), pytorch-kinematics {pk_version}, "
            f"difik {difik.__version__}; {os.cpu_count()} CPU cores")


def rate(fn, n_items: int, min_time: float = 0.5, max_reps: int = 2000) -> float:
    """Items per second of ``fn()``, best of repeated timings after a warm-up."""
    fn()
    reps, best = 0, float("inf")
    t_end = time.perf_counter() + min_time
    while reps < max_reps and (reps < 3 or time.perf_counter() < t_end):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
        reps += 1
    return n_items / best


def pk_chain(robot, dtype):
    import pytorch_kinematics as pk

    with quiet():
        chain = pk.build_serial_chain_from_urdf(robot.urdf.encode(), robot.ee, robot.base)
    return chain.to(dtype=dtype)


def pinocchio_rates(robot, n: int) -> tuple[float, float]:
    import pinocchio as pin

    ref = Reference(robot)
    qs = [ref.q_pin(q) for q in robot.sample(n, torch.Generator().manual_seed(0)).numpy()]
    m, d, fid = ref.model, ref.data, ref.ee_id
    T_out = np.empty((n, 4, 4))
    J_out = np.empty((n, 6, m.nv))

    def fk():  # joint placements, the end-effector frame, its matrix into a batch array
        for i, q in enumerate(qs):
            pin.forwardKinematics(m, d, q)
            T_out[i] = pin.updateFramePlacement(m, d, fid).homogeneous

    def jac():
        for i, q in enumerate(qs):
            J_out[i] = pin.computeFrameJacobian(m, d, q, fid, pin.LOCAL_WORLD_ALIGNED)

    return rate(fk, n, min_time=0.3, max_reps=5), rate(jac, n, min_time=0.3, max_reps=5)


#: The frames whose Jacobians the tree section asks for: end effectors, fingertips, feet.
TREE_FRAMES = {
    "allegro_right": ["link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip"],
    "baxter": ["left_gripper", "right_gripper"],
    "talos": ["gripper_left_base_link", "gripper_right_base_link", "left_sole_link",
              "right_sole_link"],
    "g1_with_hand": ["left_hand_palm_link", "right_hand_palm_link", "left_ankle_roll_link",
           "right_ankle_roll_link"],
    "panda_full": ["panda_leftfinger", "panda_rightfinger", "panda_hand_tcp"],
}


def pinocchio_tree_rates(robot, frames, n: int) -> tuple[float, float]:
    import pinocchio as pin

    ref = Reference(robot)
    qs = [ref.q_pin(q) for q in robot.sample(n, torch.Generator().manual_seed(0)).numpy()]
    m, d = ref.model, ref.data
    fids = [ref._body_frame(f) for f in frames]
    J_out = np.empty((n, len(fids), 6, m.nv))

    def fk():  # every frame's placement
        for q in qs:
            pin.framesForwardKinematics(m, d, q)

    def jac():
        for i, q in enumerate(qs):
            pin.computeJointJacobians(m, d, q)
            pin.updateFramePlacements(m, d)
            for k, fid in enumerate(fids):
                J_out[i, k] = pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)

    return rate(fk, n, min_time=0.3, max_reps=5), rate(jac, n, min_time=0.3, max_reps=5)


def tree_section(names, batches):
    import pytorch_kinematics as pk

    print("\n## Whole robots: every frame's pose, and several frames' Jacobians\n")
    print("| robot | dof | frames | dtype | batch | difik FK /s | pk FK /s | FK vs pk "
          "| FK vs Pinocchio | batch-1 FK [us] difik / pk | difik J /s | pk J /s | J vs pk "
          "| J vs Pinocchio |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|")
    for name in names:
        base = difik.load(name)
        frames = TREE_FRAMES[name]
        pin_fk, pin_jac = pinocchio_tree_rates(base, frames, 5000)
        for dtype in (torch.float32, torch.float64):
            robot = base.to(dtype=dtype)
            with quiet():
                tree = pk.build_chain_from_urdf(base.urdf.encode()).to(dtype=dtype)
                serial = [pk.build_serial_chain_from_urdf(base.urdf.encode(), f, base.base)
                          .to(dtype=dtype) for f in frames]
            n_pk = len(tree.get_joint_parameter_names())
            for B in batches:
                q = robot.sample(B, torch.Generator().manual_seed(1))
                q_pk = torch.rand(B, n_pk, generator=torch.Generator().manual_seed(1), dtype=dtype)
                q_ser = [torch.rand(B, len(c.get_joint_parameter_names()), dtype=dtype)
                         for c in serial]
                with torch.no_grad():
                    d_fk = rate(lambda: robot.frame_poses(q), B)
                    p_fk = rate(lambda: tree.forward_kinematics(q_pk), B)
                    d_j = rate(lambda: robot.jacobian(q, frame=frames), B)
                    p_j = rate(lambda: [c.jacobian(x) for c, x in zip(serial, q_ser)], B)
                call = f"{1e6 / d_fk:.0f} / {1e6 / p_fk:.0f}" if B == 1 else ""
                print(f"| {name} | {base.dof} | {len(base.frames)} | "
                      f"{str(dtype).replace('torch.', '')} | {B} | {d_fk:.3g} | {p_fk:.3g} | "
                      f"{d_fk / p_fk:.1f}x | {d_fk / pin_fk:.2g}x | {call} | {d_j:.3g} | "
                      f"{p_j:.3g} | {d_j / p_j:.1f}x | {d_j / pin_jac:.2g}x |", flush=True)
        print(f"| {name}: Pinocchio loop (float64) | | | | | {pin_fk:.3g} | | | | | {pin_jac:.3g} "
              f"({len(frames)} frames) | | | |")
    # Accuracy: every frame and the Jacobians against Pinocchio, float64
    print("\nmax abs error against Pinocchio, float64, 200 configurations, every frame:")
    for name in names:
        robot = difik.load(name)
        q = robot.sample(200, torch.Generator().manual_seed(2))
        err = difik.reference.compare(robot, q, jacobian_frames=TREE_FRAMES[name])
        print(f"  {name:14s} poses {max(err['fk_pos'], err['fk_rot']):.1e}   "
              f"Jacobians {err['jacobian']:.1e}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--batches", type=int, nargs="+", default=None,
                    help="default: 1 1000 100000 (chain), 1 1000 10000 (trees)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    ap.add_argument("--section", choices=["chain", "tree", "floating", "all"], default="all")
    ap.add_argument("--trees", nargs="+", default=list(TREE_FRAMES), choices=list(TREE_FRAMES))
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(header())
    if args.section in ("chain", "all"):
        chain_section(args.robot, args.batches or [1, 1000, 100000])
    if args.section in ("tree", "all"):
        tree_section(args.trees, args.batches or [1, 1000, 10000])
    if args.section in ("floating", "all"):
        floating_section(args.batches or [10000])


def floating_section(batches):
    """The G1 on a free flyer against the same tree bolted down: configurations per second."""
    fl = difik.load("g1", floating=True, dtype=torch.float32)
    fixed = fl.fixed
    leaves = ["left_rubber_hand", "right_rubber_hand", "left_ankle_roll_link",
              "right_ankle_roll_link"]
    print(f"# g1 floating ({fl.nq} q, {len(fl.frames)} frames) against its fixed-base tree, "
          f"float32")
    for B in batches:
        g = torch.Generator().manual_seed(2)
        qj = fixed.sample(B, generator=g)
        quat = torch.nn.functional.normalize(torch.randn(B, 4, generator=g), dim=-1)
        q = torch.cat([torch.randn(B, 3, generator=g), quat, qj], -1)
        for what, f_fixed, f_float in (
                ("every frame's pose", lambda: fixed.frame_poses(qj), lambda: fl.frame_poses(q)),
                ("4 leaves' Jacobians", lambda: fixed.jacobian(qj, frame=leaves),
                 lambda: fl.jacobian(q, frame=leaves))):
            a, b = rate(f_fixed, B), rate(f_float, B)
            ok = "PASS" if b >= 0.5 * a else "FAIL"
            print(f"  batch {B:6d} {what:22s} fixed {a:9.3g}/s  floating {b:9.3g}/s  "
                  f"{b / a:5.2f}x  (goal >= 0.5x: {ok})")


def chain_section(robot_name, batches):
    base = difik.load(robot_name)
    print(f"# {robot_name} ({base.dof} dof, {base.base} -> {base.ee})")
    pin_fk, pin_jac = pinocchio_rates(base, 20000)
    rows = []
    for dtype in (torch.float32, torch.float64):
        robot = base.to(dtype=dtype)
        chain = pk_chain(base, dtype)
        for B in batches:
            q = robot.sample(B, torch.Generator().manual_seed(1))
            with torch.no_grad():
                d_fk = rate(lambda: robot.fk(q), B)
                d_jac = rate(lambda: robot.jacobian(q), B)
                d_both = rate(lambda: robot.fk_and_jacobian(q), B)
                p_fk = rate(lambda: chain.forward_kinematics(q).get_matrix(), B)
                p_jac = rate(lambda: chain.jacobian(q), B)
            rows.append((str(dtype).replace("torch.", ""), B, d_fk, p_fk, d_jac, p_jac, d_both))
    print()
    print("| dtype | batch | difik FK /s | pk FK /s | FK vs pk | FK vs Pinocchio | difik J /s "
          "| pk J /s | J vs pk | J vs Pinocchio | difik FK+J /s | batch-1 call [us]: difik FK / pk FK |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for dt, B, d_fk, p_fk, d_jac, p_jac, d_both in rows:
        call = f"{1e6 / d_fk:.0f} / {1e6 / p_fk:.0f}" if B == 1 else ""
        print(f"| {dt} | {B} | {d_fk:.3g} | {p_fk:.3g} | {d_fk / p_fk:.1f}x | {d_fk / pin_fk:.2g}x "
              f"| {d_jac:.3g} | {p_jac:.3g} | {d_jac / p_jac:.1f}x | {d_jac / pin_jac:.2g}x "
              f"| {d_both:.3g} | {call} |")
    print(f"\nPinocchio loop from Python (float64): FK {pin_fk:.3g}/s, Jacobian {pin_jac:.3g}/s")

    # Accuracy of each against Pinocchio, float64, on 1000 configurations
    robot = base.to(dtype=torch.float64)
    q = robot.sample(1000, torch.Generator().manual_seed(2))
    T_ref, J_ref = Reference(robot).fk_and_jacobian(q)
    T, J = robot.fk_and_jacobian(q)
    chain = pk_chain(base, torch.float64)
    Tp = chain.forward_kinematics(q).get_matrix().numpy()
    Jp = chain.jacobian(q).numpy()
    print("\nmax abs error against Pinocchio, float64, 1000 configurations:")
    print(f"  difik:              FK {np.abs(T.numpy() - T_ref).max():.1e}   "
          f"J {np.abs(J.numpy() - J_ref).max():.1e}")
    print(f"  pytorch-kinematics: FK {np.abs(Tp - T_ref).max():.1e}   J {np.abs(Jp - J_ref).max():.1e}")


if __name__ == "__main__":
    main()
