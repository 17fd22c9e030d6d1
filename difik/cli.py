"""The ``difik`` command.

    difik robots                 list the robots difik.load knows, with dof, base and end effector
    difik check ROBOT [--n N]    FK and Jacobian against Pinocchio on N random configurations
                                 (an MJCF robot: every body and site against MuJoCo)
    difik fk ROBOT Q1 Q2 ...     the end-effector pose (or --frame LINK's) at one configuration
    difik view ROBOT [--port P] [--host H] [--target FRAME ...]
                                 serve the browser viewer (extra `viz`) and print its URL
    difik train ik|fk ROBOT --minutes M --out PATH [--resume PATH] ...
                                 train a learned IK or FK net on a time budget (fresh samples
                                 every step, learning rate on a cosine over the budget, periodic
                                 checkpoints), then print its held-out figures; under
                                 ``torchrun --nproc_per_node=N -m difik train ...`` with DDP
"""

from __future__ import annotations

import argparse
import os
import sys

import torch


def main(argv=None) -> int:
    """Run the ``difik`` command; returns its exit status. A reader that stops early
    (``difik robots | head``) ends it quietly, as Python's "Note on SIGPIPE" advises: the rest
    of the output goes to devnull, status 1, no traceback."""
    try:
        rc = _main(argv)
        sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
        return rc
    except BrokenPipeError:
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):  # a stdout without a file descriptor
            pass
        return 1


def _main(argv=None) -> int:
    import difik

    ap = argparse.ArgumentParser(prog="difik", description="difik: differentiable kinematics")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("robots", help="list the known robots")
    c = sub.add_parser("check", help="compare FK and Jacobian with Pinocchio (MJCF: MuJoCo)")
    c.add_argument("robot", help="a known name, a URDF path or URDF text")
    c.add_argument("--ee", default=None)
    c.add_argument("--base", default=None)
    c.add_argument("--n", type=int, default=1000)
    c.add_argument("--floating", action="store_true",
                   help="put the base on a free flyer (checked against Pinocchio's "
                        "JointModelFreeFlyer, at random base poses)")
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
    _train_parser(sub)
    args = ap.parse_args(argv)
    try:
        if args.cmd == "train":
            return _train(args)
        if args.cmd == "robots":
            for name in difik.known_robots():
                r = difik.load(name)
                what = f"{r.base} -> {r.ee}" if r.is_chain else (
                    f"whole tree from {r.base}, {len(r.frames)} frames, {len(r.mimic)} mimic joints"
                    + (f", default frame {r.ee}" if r.ee else ""))
                print(f"{name:16s} dof={r.dof:<3d} {what}")
            return 0
        if args.cmd == "check":
            robot = difik.load(args.robot, ee=args.ee, base=args.base,
                               floating=True if args.floating else None)
            if robot.source_format == "mjcf":  # MuJoCo is the reference of an MJCF robot
                err = difik.mjcf.check_against_mujoco(robot, args.n)
                print(f"{robot}\nmax |difik - MuJoCo| over {args.n} configurations (float64), "
                      f"every body and site: position {err['fk_pos']:.1e} m, rotation "
                      f"{err['fk_rot']:.1e}, Jacobian {err['jacobian']:.1e}"
                      + (f", centre of mass {err['com']:.1e} m" if "com" in err else ""))
                return 0 if max(err.values()) < 1e-12 else 1
            gen = torch.Generator().manual_seed(0)
            q = robot.sample(args.n, gen)
            if robot.floating:  # random base poses too (sample() keeps the base at neutral)
                q[:, :3] = torch.randn(args.n, 3, generator=gen, dtype=torch.float64)
                quat = torch.randn(args.n, 4, generator=gen, dtype=torch.float64)
                q[:, 3:7] = quat / quat.norm(dim=-1, keepdim=True)
            err = difik.reference.compare(robot, q)
            print(f"{robot}\nmax |difik - Pinocchio| over {args.n} configurations (float64), "
                  f"every frame: position {err['fk_pos']:.1e} m, rotation {err['fk_rot']:.1e}, "
                  f"Jacobian {err['jacobian']:.1e} (at "
                  + (f"the end effector {robot.ee}" if robot.ee else
                     f"the {len(robot.leaves)} leaves") + ")")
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


def _train_parser(sub) -> None:
    from .learn.budget import FitConfig

    d = FitConfig()
    t = sub.add_parser(
        "train", help="train a learned IK or FK net on a time budget (DDP under torchrun)",
        description="Train a learned IK or FK net on fresh samples for --minutes, with a "
                    "learning rate on a cosine over that budget, checkpoints every "
                    "--checkpoint-every seconds, and the held-out figures at the end. Under "
                    "torchrun (WORLD_SIZE > 1) it trains with DistributedDataParallel: gloo on "
                    "CPU, NCCL with --device cuda.")
    t.add_argument("kind", choices=["ik", "fk"])
    t.add_argument("robot", help="a known name, a URDF path or URDF text")
    t.add_argument("--ee", default=None)
    t.add_argument("--minutes", type=float, required=True,
                   help="training budget [min] (in total, when resuming)")
    t.add_argument("--out", required=True, help="checkpoint path (rewritten periodically)")
    t.add_argument("--resume", default=None, help="continue from this checkpoint of difik train")
    t.add_argument("--hidden", type=int, nargs="+", default=None,
                   help="hidden-layer widths (default: 4 x 384 for IK, 4 x 512 for FK)")
    t.add_argument("--activation", default=d.activation)
    t.add_argument("--batch-size", type=int, default=d.batch_size, help="per rank")
    t.add_argument("--lr", type=float, default=d.lr)
    t.add_argument("--lr-final", type=float, default=d.lr_final,
                   help="final learning rate, a fraction of --lr")
    t.add_argument("--warmup", type=float, default=d.warmup, help="fraction of the budget")
    t.add_argument("--hypotheses", type=int, default=d.n_hypotheses, help="IK: K")
    t.add_argument("--refine-steps", type=int, default=d.refine_steps,
                   help="IK: Gauss-Newton steps built into the model (0: the net alone)")
    t.add_argument("--target", choices=["pose", "position"], default=None, help="IK target kind")
    t.add_argument("--output", choices=["pose", "position"], default=None, help="FK output kind")
    t.add_argument("--seed", type=int, default=d.seed)
    t.add_argument("--checkpoint-every", type=float, default=d.checkpoint_every_s,
                   help="[s] between checkpoints")
    t.add_argument("--eval", type=int, default=2000,
                   help="held-out samples for the final figures (0: none)")
    t.add_argument("--threads", type=int, default=1, help="torch threads per process")
    t.add_argument("--device", default=None, help="cpu, cuda (each rank its LOCAL_RANK GPU)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--report", default=None, help="also write the figures to this JSON file")
    t.add_argument("--hash-dir", default=None,
                   help="write each rank's final weights hash to DIR/rank<R>.sha256 (checks "
                        "that the DDP ranks agree)")


def _train(args) -> int:
    import json

    import difik

    from .learn import budget

    torch.set_num_threads(max(1, args.threads))
    device = args.device
    if device == "cuda":
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    if device is not None:  # a device this machine lacks: difik's message, before DDP starts
        from .robot import as_device

        device = as_device(device)
    distributed = budget.init_distributed(device)
    try:
        robot = difik.load(args.robot, ee=args.ee)
        if device is not None:
            robot = robot.to(device=device)
        cfg = budget.FitConfig(
            minutes=args.minutes, hidden=None if args.hidden is None else tuple(args.hidden),
            activation=args.activation, batch_size=args.batch_size, lr=args.lr,
            lr_final=args.lr_final, warmup=args.warmup, n_hypotheses=args.hypotheses,
            refine_steps=args.refine_steps, target=args.target, output=args.output,
            seed=args.seed, checkpoint_every_s=args.checkpoint_every)
        model, hist = budget.fit(robot, args.kind, cfg, out=args.out, resume=args.resume,
                                 progress=not args.no_progress)
        rank = int(os.environ.get("RANK", "0")) if distributed else 0
        if args.hash_dir:
            os.makedirs(args.hash_dir, exist_ok=True)
            with open(os.path.join(args.hash_dir, f"rank{rank}.sha256"), "w") as fh:
                fh.write(budget.weights_hash(model) + "\n")
        if rank == 0 and args.eval > 0:
            rep = budget.held_out_report(model, robot.to(dtype=torch.float64), n=args.eval)
            print(budget.format_report(rep, args.kind))
            if args.report:
                with open(args.report, "w") as fh:
                    json.dump({"held_out": rep, "train": hist.config,
                               "train_time_s": hist.train_time_s}, fh, indent=1)
        return 0
    finally:
        if distributed:
            import torch.distributed as dist

            dist.destroy_process_group()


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
