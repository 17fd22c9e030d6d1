"""The per-robot example workflow shared by examples/<robot>.py.

Each step prints what it measured: FK and Jacobian against Pinocchio, then (as they are available)
the numerical IK, the CasADi/IPOPT baseline and a small learned IK refined by the numerical IK.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import difik  # noqa: E402


def check_against_pinocchio(robot, n: int) -> dict:
    q = robot.sample(n, generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    err = difik.reference.compare(robot, q)
    print(f"\nFK and Jacobian vs Pinocchio, float64, {n} random configurations "
          f"({time.perf_counter() - t0:.2f} s):")
    print(f"  max |position error|      {err['fk_pos']:.1e} m")
    print(f"  max |rotation entry err|  {err['fk_rot']:.1e}")
    print(f"  max |Jacobian entry err|  {err['jacobian']:.1e}")
    return err


def run(name: str, argv=None, description: str = "") -> int:
    ap = argparse.ArgumentParser(description=description.splitlines()[0] if description else None)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    ap.add_argument("--out", default=os.path.join("examples", "out", name))
    args = ap.parse_args(argv)
    robot = difik.load(name)
    print(robot)
    print("joints:", ", ".join(f"{n} [{lo:.2f}, {hi:.2f}]" for n, lo, hi in
                               zip(robot.joint_names, robot.lower.tolist(), robot.upper.tolist())))
    err = check_against_pinocchio(robot, 100 if args.quick else 1000)
    ok = max(err.values()) < 1e-12
    print("  agreement at 1e-12:", "yes" if ok else "NO")
    return 0 if ok else 1
