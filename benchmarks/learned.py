"""Learned FK and IK against the chain: every shipped model (Panda, UR5, SO-101) beside
IKFlow, refinement, training time; optionally difik's library defaults retrained.

    python benchmarks/learned.py [--quick] [--n 2000] [--refine-targets 1000] [--json out.json]
    python benchmarks/learned.py --library-defaults [--robots panda planar_2r ...]
    python benchmarks/learned.py --fk-study 4

Default: the models shipped with difik (``difik.learn.pretrained(name)`` and ``kind="fk"`` for
every name of ``difik.learn.pretrained.available()``), evaluated on held-out data (FK of uniform configurations drawn with ``difik.learn.EVAL_SEED``,
a seed the training streams never use):

- IK: the answer (best of K hypotheses by FK) with and without the model's built-in
  Gauss-Newton steps: mean, median and p90 position [mm] and rotation [deg] errors, inside-limits
  fraction, fraction within 10 mm / 2 deg; the mean over all K hypotheses; the diversity (mean
  pairwise joint distance among the hypotheses that each reach 10 mm / 2 deg). Beside it IKFlow's
  published Panda figures (quoted, not run): full model 6.66 mm / 2.03 deg mean over its sampled
  solutions, 0% outside the limits; lighter model 14.3 mm / 6.43 deg.
- FK: position MAE, rotation error, linear/angular Jacobian relative error.
- Refinement at 1e-5 m / 1e-4 rad: ``difik.ik.solve`` seeded by the net (``difik.learn.refine``)
  against the solver's default random seeding: success, iterations, FK+Jacobian evaluations per
  target, wall time.
- The training time and command of each shipped model (stored in its checkpoint).

``--quick``: 500 held-out targets and 50 refinement targets (a smoke test of the same code).
``--library-defaults``: the earlier table, retraining ``train_fk``/``train_ik`` with the library
defaults per robot (slow: minutes per robot). All timings are wall time on this machine's CPU in
this run; a shared machine makes them pessimistic.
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
#: IKFlow's published Panda figures (Ames et al. 2022, its repository's model table): mean
#: position [mm] and rotation [deg] error over its sampled solutions.
IKFLOW_PANDA = {"IKFlow full Panda model (published)": (6.66, 2.03),
                "IKFlow lighter Panda model (published)": (14.3, 6.43)}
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


def shipped(args) -> dict:
    """Every shipped model on held-out data, IKFlow beside the Panda's, and the refinement."""
    from difik.learn.pretrained import available  # noqa: PLC0415

    names = sorted({name for name, _ in available()}, key=lambda x: (x != "panda", x))
    kinds = set(available())
    n = args.n or (500 if args.quick else 2000)
    n_ref = args.refine_targets or (50 if args.quick else 1000)
    t0 = time.perf_counter()
    out = {}
    ik_rows_, fk_rows_, info = [], [], {}
    for name in names:
        robot = difik.load(name)
        out[name] = {}
        if (name, "ik") in kinds:
            ik = learn.pretrained(name)
            info[name, "ik"] = _training(name, "ik", robot)
            targets = learn.ik_targets(robot, n, seed=learn.EVAL_SEED, target=ik.target)
            rows = {}
            for steps in sorted({0, ik.refine_steps}):
                t1 = time.perf_counter()
                rows[steps] = learn.hypothesis_report(ik, robot, targets, steps=steps)
                rows[steps]["time_s"] = time.perf_counter() - t1
                ik_rows_.append((name, ik.target, steps, rows[steps]))
            out[name]["ik"] = {str(k): v for k, v in rows.items()}
        if (name, "fk") in kinds:
            fk = learn.pretrained(name, kind="fk")
            info[name, "fk"] = _training(name, "fk", robot)
            fkm = learn.held_out_report(fk, robot, n=n)
            fk_rows_.append((name, fk.config["hidden"], fkm))
            out[name]["fk"] = fkm

    print(f"\n### Learned IK: {n} held-out reachable targets per robot (seed {learn.EVAL_SEED})\n")
    print("'net alone' is the model's answer with steps=0 (the best of its K hypotheses by FK, "
          "no numerical refinement); the next row adds its built-in Gauss-Newton steps on the "
          "exact FK.\n")
    print("| robot | model | target | mean pos [mm] | median | p90 | mean rot [deg] | median | p90 "
          "| inside limits | within 10 mm & 2 deg | all K: mean pos [mm] / rot [deg] | "
          "good hyp./target | diversity [rad] | time [ms/target] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, target, steps, r in ik_rows_:
        label = (f"difik net alone (K={r['K']}, best by FK)" if steps == 0 else
                 f"difik net + {steps} built-in Gauss-Newton steps (K={r['K']})")
        rot = (f"{r['rot_mean_deg']:.3f} | {r['rot_median_deg']:.3f} | {r['rot_p90_deg']:.3f}"
               if target == "pose" else "- | - | -")
        all_rot = f"{r['all_rot_mean_deg']:.2f}" if target == "pose" else "-"
        print(f"| {name} | {label} | {target} | {r['pos_mean_mm']:.3f} | "
              f"{r['pos_median_mm']:.3f} | {r['pos_p90_mm']:.3f} | {rot} | "
              f"{100 * r['inside_limits']:.1f}% | {100 * r['within_10mm_2deg']:.1f}% | "
              f"{r['all_pos_mean_mm']:.2f} / {all_rot} | {r['good_per_target']:.2f} | "
              f"{r['diversity_rad']:.3f} | {1e3 * r['time_s'] / n:.3f} |")
    for label, (p, rr) in IKFLOW_PANDA.items():
        print(f"| panda | {label} | pose | {p} | - | - | {rr} | - | - | 100% | - | (its figures "
              f"average all sampled solutions) | - | - | - |")
    print("\n(IKFlow publishes no UR5 or SO-101 model; its Panda figures are quoted, not run.)")

    print(f"\n### Learned FK: {n} held-out configurations per robot\n")
    print("| robot | model | pos MAE [mm] | median | max | rot mean [deg] | median | lin. Jacobian "
          "rel. err | ang. Jacobian rel. err |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, hidden, fkm in fk_rows_:
        rot = (f"{fkm['rot_mean_deg']:.3f} | {fkm['rot_median_deg']:.3f}"
               if fkm["rot_mean_deg"] is not None else "- | -")
        ang = (f"{100 * fkm['jac_rel_angular']:.2f}%" if fkm["jac_rel_angular"] is not None
               else "-")
        print(f"| {name} | difik FK net {hidden} | {fkm['pos_mae_mm']:.3f} | "
              f"{fkm['pos_median_mm']:.3f} | {fkm['pos_max_mm']:.2f} | {rot} | "
              f"{100 * fkm['jac_rel']:.2f}% | {ang} |")

    print("\n### Training (stored in each checkpoint)\n")
    for (name, kind), tr in info.items():
        print(f"- {name} {kind}: {tr.get('train_minutes', float('nan')):.1f} min, "
              f"{tr.get('samples', '?')} samples, {tr.get('threads', '?')} thread(s) on "
              f"{tr.get('machine', '?')}; `{tr.get('command', '?')}`")

    refine = {}
    for name in names:
        if (name, "ik") not in kinds:
            continue
        robot = difik.load(name)
        ik = learn.pretrained(name)
        rt = learn.ik_targets(robot, n_ref, seed=learn.EVAL_SEED + 1, target=ik.target)
        gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
        ref_rows = []

        def add(label, res):
            ref_rows.append(dict(method=label, success=res.success_rate,
                                 iters_mean=float(res.iterations.float().mean()),
                                 evals=res.extra["evaluations"] / n_ref, time_s=res.time_s))

        add("solver, default random seeding", difik.ik.solve(robot, rt, generator=gen()))
        steps = ik.refine_steps
        ik.refine_steps = 0
        add("net alone as seed + solver", learn.refine(robot, ik, rt, generator=gen()))
        ik.refine_steps = steps
        add(f"net + {steps} GN steps as seed + solver", learn.refine(robot, ik, rt,
                                                                     generator=gen()))
        print(f"\n### Refinement, {name}: {n_ref} {ik.target} targets, difik.ik.solve at "
              f"1e-5 m / 1e-4 rad\n")
        print("| seeding | success | iterations (mean) | FK+J evals / target | time [s] |")
        print("|---|---|---|---|---|")
        for r in ref_rows:
            print(f"| {r['method']} | {100 * r['success']:.1f}% | {r['iters_mean']:.2f} | "
                  f"{r['evals']:.1f} | {r['time_s']:.2f} |")
        refine[name] = ref_rows
    print(f"\n(evaluation {time.perf_counter() - t0:.0f} s)")
    return {"models": out, "refine": refine,
            "training": {f"{k[0]}/{k[1]}": v for k, v in info.items()},
            "ikflow_published": IKFLOW_PANDA}


def _training(name, kind, robot) -> dict:
    from difik.learn.checkpoint import load_checkpoint_dict  # noqa: PLC0415
    from difik.learn.pretrained import pretrained_path  # noqa: PLC0415

    return load_checkpoint_dict(pretrained_path(name, kind), robot).get("training", {})


def fk_study(minutes: float) -> dict:
    """The learned-FK study's R3 and R5 (``examples/learned_fk_study.py``: the same arms, the same
    2000 test configurations and the same "another seed" set) with ``difik.learn.fit``: fresh
    samples every step and a cosine over ``minutes`` instead of the study's fixed 10,000
    samples, a 3 x 256 SiLU position net."""
    import importlib.util  # noqa: PLC0415
    import os  # noqa: PLC0415

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples",
                        "learned_fk_study.py")
    spec = importlib.util.spec_from_file_location("learned_fk_study", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    rows = {}
    print(f"\n### Learned-FK study arms, difik.learn.fit for {minutes:g} min each\n")
    print("| arm | original test MAE [m] | fit: test MAE [m] | another seed [m] | Jacobian MSE | "
          "lin. Jacobian rel. err | fresh samples |")
    print("|---|---|---|---|---|---|---|")
    for key in ("r3", "r5"):
        robot = difik.load(study.ROBOTS[key])
        q_test = study.test_configurations(robot, 0)
        model, hist = learn.fit(robot, "fk", minutes=minutes, hidden=(256, 256, 256),
                                output="position", progress=False, log=None)
        m = learn.evaluate_fk(model, robot, q=q_test)
        o = learn.evaluate_fk(model, robot, n=10_000, seed=study.OTHER_TEST_SEED)
        rows[key] = dict(test_mae=m.pos_mae, other_mae=o.pos_mae, jac_mse=m.jac_mse,
                         jac_rel=m.jac_rel, samples=hist.config["samples"])
        orig = study.ORIGINAL[key]["fk_test_mae_m"]
        print(f"| {key.upper()} | {orig:.1e} | {m.pos_mae:.2e} | {o.pos_mae:.2e} | "
              f"{m.jac_mse:.2e} | {100 * m.jac_rel:.2f}% | {hist.config['samples']} |")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer targets (a smoke test)")
    ap.add_argument("--n", type=int, default=None, help="held-out targets (default 2000)")
    ap.add_argument("--library-defaults", action="store_true",
                    help="retrain train_fk/train_ik with the library defaults per robot")
    ap.add_argument("--robots", nargs="+", default=["panda", *SMALL_ARMS],
                    help="with --library-defaults")
    ap.add_argument("--refine-targets", type=int, default=None,
                    help="targets for the refinement comparison (default 1000, quick 50; "
                         "library defaults: 10000)")
    ap.add_argument("--fk-study", type=float, default=None, metavar="MINUTES",
                    help="instead: the learned-FK study's R3/R5 with difik.learn.fit, MINUTES each")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a machine shared with other jobs, two "
                         "OpenMP threads that wait on each other run many times slower than one)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, difik "
          f"{difik.__version__}{', quick' if args.quick else ''}")
    if args.fk_study is not None:
        out = fk_study(args.fk_study)
    elif not args.library_defaults:
        out = shipped(args)
    else:
        n_refine = args.refine_targets or (50 if args.quick else 10_000)
        fk, ik = [], []
        for name in args.robots:
            robot = difik.load(name)
            fk += fk_rows(robot, args.quick, seed_eval=1000)
            ik += ik_rows(robot, args.quick, seed_eval=2000, n_refine=n_refine)
            print(f"  {name} done ({time.perf_counter() - t0:.0f} s)", flush=True)
        print_tables(fk, ik)
        out = {"fk": fk, "ik": ik}
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, default=str)


if __name__ == "__main__":
    main()
