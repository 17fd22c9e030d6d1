"""The per-robot example workflow shared by examples/<robot>.py.

1. FK and Jacobian against Pinocchio on random configurations (float64).
2. Random reachable pose targets (FK of random configurations inside the limits).
3. The numerical IK (``difik.ik.solve``) on all of them.
4. The CasADi/IPOPT baseline (``difik.ik.solve_casadi``) on the first few.
5. A small learned IK (``difik.learn.train_ik``), alone and refined by the numerical IK; for a
   robot with a shipped model (``difik.learn.pretrained``), that model alone too.
6. One comparison table, ``summary.json`` and ``ik_errors.png`` in ``--out``.
7. With ``--view``: the numerical IK's answers played in the browser viewer (``difik.viz``).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

import difik
import difik.learn
from difik.threads import torch_threads


def check_against_pinocchio(robot, n: int) -> dict:
    q = robot.sample(n, generator=torch.Generator().manual_seed(0))
    err = difik.reference.compare(robot, q)
    print(f"\nFK and Jacobian vs Pinocchio, float64, {n} random configurations: max |error| "
          f"position {err['fk_pos']:.1e} m, rotation {err['fk_rot']:.1e}, "
          f"Jacobian {err['jacobian']:.1e}")
    return err


def row(name, res, n_iter=None, note="") -> dict:
    n = res.success.numel()
    return {
        "method": name,
        "targets": n,
        "success": float(res.success.float().mean()),
        "median_pos_err_m": float(res.pos_err.median()),
        "max_pos_err_m": float(res.pos_err.max()),
        "median_rot_err_rad": float(res.rot_err.median()),
        "max_rot_err_rad": float(res.rot_err.max()),
        "ms_per_target": 1e3 * res.time_s / n,
        "mean_iterations": float(res.iterations.float().mean()) if n_iter is None else n_iter,
        "tolerance": f"{res.pos_tol:g} m / {res.rot_tol:g} rad",
        "note": note,
        "_pos_err": res.pos_err.tolist(),
    }


def available_models():
    from difik.learn.pretrained import available

    return available()


def network_only(robot, model, targets, steps: int = 0) -> difik.ik.IKResult:
    """The learned IK's answers, judged like a solver's (1 cm / 0.035 rad): the network alone
    (``steps=0``), or after its ``steps`` built-in Gauss-Newton steps on the exact FK."""
    from difik.geometry import as_target
    from difik.ik import IKResult, evaluate

    t0 = time.perf_counter()
    with torch.no_grad():
        q = model(targets.to(dtype=next(model.parameters()).dtype), steps=steps).to(robot.dtype)
    dt = time.perf_counter() - t0
    t, kind = as_target(targets, robot.dtype, robot.device)
    pos, rot, ok = evaluate(robot, t, kind, q, 1e-2, 0.035)
    return IKResult(q=q, success=ok, pos_err=pos, rot_err=rot,
                    iterations=torch.zeros(len(q), dtype=torch.long), pos_tol=1e-2, rot_tol=0.035,
                    time_s=dt)


def print_table(rows):
    print(f"\n{'method':34s} {'targets':>7s} {'success':>8s} {'med pos [m]':>12s} "
          f"{'max pos [m]':>12s} {'med rot [rad]':>13s} {'ms/target':>10s} {'iters':>6s}  tolerance")
    for r in rows:
        print(f"{r['method']:34s} {r['targets']:7d} {100 * r['success']:7.1f}% "
              f"{r['median_pos_err_m']:12.1e} {r['max_pos_err_m']:12.1e} "
              f"{r['median_rot_err_rad']:13.1e} {r['ms_per_target']:10.3f} "
              f"{r['mean_iterations']:6.1f}  {r['tolerance']}")


def plot_errors(rows, path, title):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib is not installed: pip install difik[plots] for the plot)")
        return None
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for r in rows:
        e = torch.tensor(r["_pos_err"]).clamp_min(1e-17).sort().values
        ax.step(e, torch.arange(1, len(e) + 1) / len(e), where="post",
                label=f"{r['method']} (success {100 * r['success']:.0f}%)")
    ax.axvline(1e-5, color="k", ls="--", lw=0.8)
    ax.text(1.2e-5, 0.03, "1e-5 m", fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("position error of the returned q [m]")
    ax.set_ylabel("fraction of targets")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run(name: str, argv=None, description: str = "") -> int:
    ap = argparse.ArgumentParser(description=description.splitlines()[0] if description else None)
    ap.add_argument("--quick", action="store_true", help="small sizes: a smoke test")
    ap.add_argument("--out", default=os.path.join("examples", "out", name))
    ap.add_argument("--targets", type=int, default=500, help="targets of the numerical IK")
    ap.add_argument("--casadi-targets", type=int, default=20)
    ap.add_argument("--train-seconds", type=float, default=90.0,
                    help="time budget of the learned IK's training")
    ap.add_argument("--view", action="store_true",
                    help="afterwards, play the numerical IK's answers in the browser viewer "
                         "(pip install \"difik[viz]\") until Ctrl-C")
    ap.add_argument("--port", type=int, default=8080, help="the viewer's port (with --view)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: these small tensors gain nothing from more, "
                         "and a shared machine makes more much slower)")
    args = ap.parse_args(argv)
    with torch_threads(args.threads):
        return _run(name, args)


def _run(name: str, args) -> int:
    if args.quick:
        args.targets, args.casadi_targets, args.train_seconds = 50, 3, 4.0
    os.makedirs(args.out, exist_ok=True)
    t_start = time.perf_counter()

    robot = difik.load(name)
    print(robot)
    err = check_against_pinocchio(robot, 100 if args.quick else 1000)

    q_true = robot.sample(args.targets, generator=torch.Generator().manual_seed(1))
    targets = robot.fk(q_true)
    kind = "pose" if robot.dof >= 6 else "position"
    if kind == "position":
        targets = targets[..., :3, 3]
    print(f"\n{args.targets} random reachable {kind} targets")

    rows = []
    # the first solve on a robot builds its seed table and SX loop (a one-time cost, ~0.3 s to
    # a few s): warm up on the same targets so that the table shows the time of a solve
    difik.ik.solve(robot, targets, generator=torch.Generator().manual_seed(3), kind=kind)
    res = difik.ik.solve(robot, targets, generator=torch.Generator().manual_seed(2), kind=kind)
    rows.append(row("numerical IK (random seeds)", res))

    k = min(args.casadi_targets, args.targets)
    cas = difik.ik.solve_casadi(robot, targets[:k], kind=kind)
    rows.append(row("CasADi/IPOPT (hard bounds)", cas))

    print(f"\ntraining a learned IK for {args.train_seconds:g} s ...")
    hidden = (64, 64) if args.quick else (256, 256, 256)
    model, hist = difik.learn.train_ik(robot, target=kind, hidden=hidden,
                                       max_time_s=args.train_seconds, n_samples=20000 if
                                       args.quick else 200000, progress=not args.quick)
    rows.append(row("learned IK alone", network_only(robot, model, targets),
                    note="judged at 1 cm / 0.035 rad"))
    ref = difik.learn.refine(robot, model, targets)
    rows.append(row("learned IK + numerical refinement", ref))
    if (name, "ik") in available_models() and kind == "pose":
        shipped = difik.learn.pretrained(name, robot=robot)  # trained for 28 min (README)
        rows.append(row("shipped IK model alone", network_only(robot, shipped, targets),
                        note="difik.learn.pretrained, net(T, steps=0), judged at 1 cm / 0.035 rad"))
        if shipped.refine_steps:
            rows.append(row(f"shipped IK model + its {shipped.refine_steps} built-in steps",
                            network_only(robot, shipped, targets, steps=shipped.refine_steps),
                            note="net(T): Gauss-Newton on the exact FK inside the model"))

    print_table(rows)
    inside = bool(robot.within_limits(res.q).all() and robot.within_limits(cas.q).all()
                  and robot.within_limits(ref.q).all())
    print(f"every returned q inside the joint limits: {'yes' if inside else 'NO'}")
    png = plot_errors(rows, os.path.join(args.out, "ik_errors.png"),
                      f"{name}: IK position errors ({kind} targets)")
    summary = {"robot": name, "dof": robot.dof, "pinocchio_max_error": err,
               "target_kind": kind, "inside_limits": inside,
               "rows": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
               "wall_time_s": time.perf_counter() - t_start}
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"\nwrote {os.path.join(args.out, 'summary.json')}" + (f" and {png}" if png else "")
          + f" ({summary['wall_time_s']:.0f} s)")
    ok = max(err.values()) < 1e-12 and inside and rows[0]["success"] > 0.95
    if args.view:
        view_answers(robot, res.q[:100], args.port)
    return 0 if ok else 1


def view_answers(robot, q, port: int) -> None:
    """Play configurations ``q (T, dof)`` on the browser viewer's timeline until Ctrl-C."""
    import difik.viz

    viewer = difik.viz.show(robot, q, port=port, fps=2.0)
    print(f"\nthe first {len(q)} numerical IK answers, one per step: {viewer.url}  "
          "(Ctrl-C to stop)", flush=True)
    viewer.wait()
