"""The ``difik`` command.

    difik robots                 list the robots difik.load knows, with dof, base and end effector
    difik check ROBOT [--n N]    FK and Jacobian against Pinocchio on N random configurations
    difik fk ROBOT Q1 Q2 ...     the end-effector pose (or --frame LINK's) at one configuration
    difik view ROBOT [--port P] [--host H] [--target FRAME ...]
                                 serve the browser viewer (extra `viz`) and print its URL
"""

from __future__ import annotations

import argparse
import sys

import torch


def main(argv=None) -> int:
    import difik

    ap = argparse.ArgumentParser(prog="difik", description="difik: differentiable kinematics")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("robots", help="list the known robots")
    c = sub.add_parser("check", help="compare FK and Jacobian with Pinocchio")
    c.add_argument("robot", help="a known name, a URDF path or URDF text")
    c.add_argument("--ee", default=None)
    c.add_argument("--base", default=None)
    c.add_argument("--n", type=int, default=1000)
    f = sub.add_parser("fk", help="end-effector pose at one configuration")
    f.add_argument("robot")
    f.add_argument("q", type=float, nargs="+")
    f.add_argument("--ee", default=None)
    f.add_argument("--frame", default=None, help="a frame (link) of the robot; default: its ee")
    v = sub.add_parser("view",
                       help='serve the 3D viewer in the browser (pip install "difik[viz]")')
    v.add_argument("robot", help="a known name, a URDF path or URDF text")
    v.add_argument("--port", type=int, default=8080, help="0: any free port (default 8080)")
    v.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)")
    v.add_argument("--ee", default=None, help="the end effector (a URDF with several leaves)")
    v.add_argument("--target", action="append", default=None, metavar="FRAME",
                   help="a frame that gets an IK target (repeat for several); default: the end "
                        "effector")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "robots":
            for name in difik.known_robots():
                r = difik.load(name)
                what = f"{r.base} -> {r.ee}" if r.is_chain else (
                    f"whole tree from {r.base}, {len(r.frames)} frames, {len(r.mimic)} mimic joints"
                    + (f", default frame {r.ee}" if r.ee else ""))
                print(f"{name:16s} dof={r.dof:<3d} {what}")
            return 0
        if args.cmd == "check":
            robot = difik.load(args.robot, ee=args.ee, base=args.base)
            err = difik.reference.compare(robot, robot.sample(args.n, torch.Generator().manual_seed(0)))
            print(f"{robot}\nmax |difik - Pinocchio| over {args.n} configurations (float64): "
                  f"position {err['fk_pos']:.1e} m, rotation {err['fk_rot']:.1e}, "
                  f"Jacobian {err['jacobian']:.1e}")
            return 0 if max(err.values()) < 1e-12 else 1
        if args.cmd == "view":
            return _view(args)
        robot = difik.load(args.robot, ee=args.ee)
        T = robot.fk(torch.tensor(args.q, dtype=torch.float64), frame=args.frame)
        print(T.numpy())
        return 0
    except difik.DifikError as exc:
        print(f"difik: {exc}", file=sys.stderr)
        return 2


def _view(args) -> int:
    from . import viz

    viewer = viz.view(args.robot, host=args.host, port=args.port, targets=args.target,
                      ee=args.ee)
    for f in viewer.missing_meshes:
        print(f"difik: mesh file not found, drawn as a simple shape: {f}", file=sys.stderr)
    print(f"difik view {viewer.robot.name}: {viewer.url}  (Ctrl-C to stop)", flush=True)
    viewer.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
