"""Learned FK and IK against the chain: accuracy, Jacobians, refinement, training time.

    python benchmarks/learned.py [--quick] [--robots panda planar_2r ...] [--json out.json]

Per robot, with difik's library defaults (``--quick``: tiny trainings, a smoke test):

- FK net, plain and Jacobian-supervised (``jacobian_weight=1``): held-out position MAE, rotation
  error (pose nets), linear-Jacobian relative Frobenius error and MSE, training time.
- IK net, single head and multi-hypothesis (K = 8, winner-takes-all): held-out median position
  and rotation error, fraction within IKFlow's 10 mm / 2 degrees, fraction inside the limits.
- Refinement: ``difik.ik.solve`` seeded by the IK net (``difik.learn.refine``) against the
  solver's default random seeding, at 1e-5 m / 1e-4 rad: success, iterations of the winning seed,
  FK+Jacobian evaluations per target, wall time.

Held-out data are drawn with seeds the trainings never use. IKFlow (Ames et al., ICRA 2022) is
quoted, not run: its published Panda figure is solutions "within 10 millimeters and 2 degrees"
of the target. All timings are wall time on this machine's CPU in this run; a shared machine makes
them pessimistic.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch

import difik
import difik.ik
import difik.learn as learn

IKFLOW = "IKFlow (published, Panda): solutions within 10 mm and 2 deg"
SMALL_ARMS = ("planar_2r", "planar_3r", "planar_3link", "spatial_5r")


def fk_variants(robot, quick: bool):
    """``(label, train_fk options)``: library defaults, and Jacobian supervision at about the same
    training time (the Jacobian term costs ~4x per sample on a quarter of each batch, so it gets
    a tenth of each batch and half the epochs)."""
    base: dict = {}
    if quick:
        base = dict(n_samples=2000, epochs=3, hidden=(64, 64))
    elif robot.name in SMALL_ARMS:
        base = dict(n_samples=10_000, batch_size=128)  # the learned-FK study's dataset size
    epochs = base.get("epochs", learn.FKConfig.epochs)
    sob = dict(base, jacobian_weight=1.0, jacobian_fraction=0.1, epochs=max(1, epochs // 2),
               gamma=learn.FKConfig.gamma ** 2)
    return [("plain (defaults)", base), ("Jacobian-supervised", sob)]


def fk_rows(robot, quick: bool, seed_eval: int) -> list[dict]:
    rows = []
    n_eval = 2000 if quick else 10_000
    for label, kw in fk_variants(robot, quick):
        model, hist = learn.train_fk(robot, progress=False, **kw)
        m = learn.evaluate_fk(model, robot, n=n_eval, seed=seed_eval)
        other = learn.evaluate_fk(model, robot, n=n_eval, seed=seed_eval + 1)
        rows.append(dict(robot=robot.name, fk=label, output=model.output,
                         n_samples=hist.config["n_samples"], epochs=len(hist),
                         pos_mae_mm=1e3 * m.pos_mae, pos_mae_other_seed_mm=1e3 * other.pos_mae,
                         rot_median_deg=None if m.rot_median is None else math.degrees(
                             m.rot_median),
                         jac_rel=m.jac_rel, jac_mse=m.jac_mse, jac_rel_angular=m.jac_rel_angular,
                         train_s=hist.train_time_s))
    return rows


def ik_rows(robot, quick: bool, seed_eval: int, n_refine: int) -> list[dict]:
    kind = "pose" if robot.dof >= 6 else "position"
    targets = learn.ik_targets(robot, n_refine, seed=seed_eval, target=kind)

    def solver_row(label, res, **extra):
        return dict(robot=robot.name, ik=label, success=res.success_rate,
                    iters_mean=float(res.iterations.float().mean()),
                    evals_per_target=res.extra["evaluations"] / n_refine, time_s=res.time_s,
                    **extra)

    base = difik.ik.solve(robot, targets, generator=torch.Generator().manual_seed(0))
    rows = [solver_row("solver, default random seeding", base)]
    for K in (1, 8):
        kw: dict = dict(n_hypotheses=K)
        if quick:
            kw.update(n_samples=2000, epochs=3, hidden=(64, 64))
        elif robot.name in SMALL_ARMS:
            kw.update(n_samples=20_000, batch_size=256)
        model, hist = learn.train_ik(robot, progress=False, **kw)
        m = learn.evaluate_ik(model, robot, n=2000 if quick else 10_000, seed=seed_eval + 2)
        res = learn.refine(robot, model, targets, generator=torch.Generator().manual_seed(0))
        rows.append(solver_row(f"IK net K={K} + solver", res, K=K,
                               net_pos_median_mm=1e3 * m.pos_median,
                               net_rot_median_deg=math.degrees(m.rot_median) if kind == "pose"
                               else None,
                               net_within_10mm_2deg=m.within_10mm_2deg,
                               inside_limits=m.within_limits, train_s=hist.train_time_s))
    return rows


def fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def print_tables(fk: list[dict], ik: list[dict]):
    print("\n### Learned FK (held-out configurations)\n")
    print("| robot | FK net | output | samples | epochs | pos MAE [mm] | MAE other seed [mm] | "
          "rot median [deg] | lin. Jacobian rel. err | Jacobian MSE | train [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in fk:
        print(f"| {r['robot']} | {r['fk']} | {r['output']} | {r['n_samples']} | {r['epochs']} | "
              f"{fmt(r['pos_mae_mm'])} | {fmt(r['pos_mae_other_seed_mm'])} | "
              f"{fmt(r['rot_median_deg'])} | {fmt(100 * r['jac_rel'], '.2f')}% | "
              f"{fmt(r['jac_mse'])} | {fmt(r['train_s'], '.1f')} |")
    print("\n### Learned IK and refinement (held-out targets; refinement at 1e-5 m / 1e-4 rad)\n")
    print("| robot | method | net median pos [mm] | net median rot [deg] | net within 10 mm & "
          "2 deg | inside limits | success | iterations (mean) | FK+J evals / target | "
          "time [s] | train [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in ik:
        within = ("-" if "net_within_10mm_2deg" not in r
                  else f"{100 * r['net_within_10mm_2deg']:.1f}%")
        inside = "-" if "inside_limits" not in r else f"{100 * r['inside_limits']:.0f}%"
        print(f"| {r['robot']} | {r['ik']} | {fmt(r.get('net_pos_median_mm'))} | "
              f"{fmt(r.get('net_rot_median_deg'))} | "
              f"{within} | "
              f"{inside} | {100 * r['success']:.1f}% | "
              f"{fmt(r['iters_mean'], '.1f')} | {fmt(r['evals_per_target'], '.0f')} | "
              f"{fmt(r['time_s'], '.2f')} | {fmt(r.get('train_s'), '.1f')} |")
    print(f"\nReference: {IKFLOW}.")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny trainings (a smoke test)")
    ap.add_argument("--robots", nargs="+", default=["panda", *SMALL_ARMS])
    ap.add_argument("--refine-targets", type=int, default=None,
                    help="targets for the refinement comparison (default 10000, quick 50)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a machine shared with other jobs, two "
                         "OpenMP threads that wait on each other run many times slower than one)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n_refine = args.refine_targets or (50 if args.quick else 10_000)
    t0 = time.perf_counter()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, difik "
          f"{difik.__version__}{', quick' if args.quick else ''}")
    fk, ik = [], []
    for name in args.robots:
        robot = difik.load(name)
        fk += fk_rows(robot, args.quick, seed_eval=1000)
        ik += ik_rows(robot, args.quick, seed_eval=2000, n_refine=n_refine)
        print(f"  {name} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    print_tables(fk, ik)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"fk": fk, "ik": ik}, f, indent=1)


if __name__ == "__main__":
    main()
