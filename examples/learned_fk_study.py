"""Learned FK on the 2-, 3- and 5-joint arms: accuracy, Jacobians, noisy data and LM IK.

Reproduces the original learned-FK study on difik's bundled arms ``planar_2r`` (R2),
``planar_3r`` (R3) and ``spatial_5r`` (R5): 0.1 m links, revolute joints limited to +-pi, the task
is the end-effector position (x, y for the planar arms, x, y, z for R5). Per robot:

1. **Data.** 10,000 configurations uniform inside the limits and their FK positions, split at
   random 80 % training / 20 % test (``difik.learn.fk_data`` / ``split_indices``: the held-out
   part of :func:`difik.learn.train_fk`'s own split, which the training never looks at except to
   record the validation loss).
2. **Learned FK.** ``difik.learn.train_fk(output="position")``: an MLP on the (sin q, cos q)
   encoding, SiLU, Adam with an exponential learning-rate decay, float32.
3. **Figures.** Test MAE (mean Euclidean position error, and per coordinate) [m]; the network's
   autograd Jacobian against the chain's linear-velocity Jacobian (difik's convention, checked
   against Pinocchio): mean squared difference [m^2/rad^2] and relative Frobenius error, over the
   rows of the task coordinates; the same on 10,000 configurations drawn with another seed.
4. **Variants.** The same net trained on noisy targets (Gaussian, 1 mm per coordinate) and trained
   with Jacobian (Sobolev) supervision, both measured on the clean test data.
5. **LM IK.** :func:`difik.ik.solve` (projected Levenberg-Marquardt) on 1,000 random reachable
   position targets: position MAE, success at 1e-5 m and mean iterations; also one random start
   without restarts, with the +-pi limits and with the joints unlimited (the classic LM setup).

Each robot's table sets difik's figures beside the original's; ``summary.json`` holds every
number. The original's units are not stated; its MAE are read as meters (its links were likely
~0.1 m like these).

Run::

    python examples/learned_fk_study.py                 # all three arms, ~5 min on one CPU core
    python examples/learned_fk_study.py --robot r5      # one arm
    python examples/learned_fk_study.py --quick         # smoke test (small nets, few epochs)

Writes into ``--out`` (default ``examples/out/learned_fk_study``): ``summary.json`` and one
figure per robot, ``<key>_<robot>.png`` (loss curves, validation MAE over training time, test
error histograms, IK error distributions).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

import torch

import difik
import difik.ik
import difik.learn as learn
from difik.threads import torch_threads

#: Study keys -> bundled robots.
ROBOTS = {"r2": "planar_2r", "r3": "planar_3r", "r5": "spatial_5r"}

#: The original study's figures. FK MAE [m] (units not stated; read as meters), Jacobian MSE
#: (its R5 analytic Jacobian was, by its own account, wrong), IK position MAE [m], iterations.
ORIGINAL = {
    "r2": {"fk_test_mae_m": 0.0009, "jacobian_mse": 6.9e-5, "ik_pos_mae_m": 5e-6,
           "ik_iterations": 38},
    "r3": {"fk_test_mae_m": 0.0019, "jacobian_mse": 3.5e-4, "ik_pos_mae_m": 7e-6,
           "ik_iterations": 24},
    "r5": {"fk_test_mae_m": 0.0035, "jacobian_mse": 3.0e-2, "ik_pos_mae_m": 4e-6,
           "ik_iterations": 16},
}

N_SAMPLES = 10_000       # configurations per robot (training + test)
TEST_FRACTION = 0.2      # held out: 2,000 test configurations
NOISE_STD = 1e-3         # [m] Gaussian noise per coordinate on the noisy run's training targets
JACOBIAN_WEIGHT = 1.0    # weight of the Sobolev term (Jacobian MSE, m^2/rad^2, like the data term)
IK_TOL = 1e-5            # [m] IK success tolerance

#: Training per robot (full run). A Jacobian-supervised epoch costs 4-5.5x a plain one, so that
#: run gets 0.3x the epochs (1.3-1.6x the plain run's wall time, measured). ``max_time_s`` is a
#: safety cap (an epoch that ends past it ends the run, before the rate has fully decayed).
TRAINING = {
    "r2": dict(hidden=(128, 128, 128), epochs=100, jacobian_epochs=30, max_time_s=90.0),
    "r3": dict(hidden=(128, 128, 128), epochs=150, jacobian_epochs=45, max_time_s=90.0),
    "r5": dict(hidden=(256, 256, 256), epochs=300, jacobian_epochs=90, max_time_s=120.0),
}
#: The learning rate decays exponentially from ``lr`` to ``lr_final`` over the planned epochs.
LR = {"lr": 6e-3, "lr_final": 6e-5}
#: The smoke test: small nets, few epochs, a higher rate (the 5-joint arm barely leaves the
#: mean-position plateau in 40 epochs at the full run's rate).
QUICK_TRAINING = {k: dict(hidden=(64, 64, 64), epochs=n, jacobian_epochs=3, max_time_s=10.0)
                  for k, n in (("r2", 30), ("r3", 30), ("r5", 40))}
QUICK_LR = {"lr": 1e-2, "lr_final": 1e-4}
#: Shared by every run: mini-batches of 128 of the 8,000 training samples.
COMMON = dict(output="position", activation="silu", n_samples=N_SAMPLES,
              val_fraction=TEST_FRACTION, batch_size=128)

#: The three trainings per robot (their FKConfig overrides are in :func:`train`).
VARIANTS = ("plain", "noisy", "jacobian")

# Seed offsets from --seed: each kind of randomness draws from its own stream.
OTHER_TEST_SEED = 1000   # the "dataset drawn with another seed"
IK_TARGET_SEED = 2000    # IK targets (FK of configurations drawn with this seed)
IK_SOLVER_SEED = 3000    # the IK's random starts


# ------------------------------------------------------------------------------------------------
# Data and metrics
# ------------------------------------------------------------------------------------------------


def task_axes(robot, seed: int = 0) -> list[int]:
    """The coordinates of the end-effector position that vary over the joint space: ``[0, 1]``
    for the planar arms (their z is constant), ``[0, 1, 2]`` for R5."""
    p = learn.fk_data(robot, 1000, seed).position
    std = p.std(0)
    return [i for i in range(3) if float(std[i]) > 1e-9 * float(std.max())]


def test_configurations(robot, seed: int) -> torch.Tensor:
    """``(2000, dof)``: the held-out 20 % of the ``N_SAMPLES`` configurations drawn with ``seed``
    (the same draw and split as ``train_fk(n_samples=N_SAMPLES, val_fraction=TEST_FRACTION,
    seed=seed)``)."""
    q = learn.sample_configurations(robot, N_SAMPLES, seed)
    _, test_idx = learn.split_indices(N_SAMPLES, TEST_FRACTION, seed)
    return q[test_idx]


def fk_metrics(model, robot, q: torch.Tensor, axes: list[int]) -> tuple[dict, torch.Tensor]:
    """Errors of the FK ``model`` on ``q (N, dof)`` against the chain (float64).

    Returns ``(metrics, errors (N,))``: ``pos_mae_m`` (mean Euclidean error; it includes any
    error of a coordinate the model wrongly predicts to vary), ``pos_median_m``, ``pos_max_m``,
    ``pos_mae_xyz_m``, and over the linear Jacobian rows ``axes``: ``jac_mse`` [m^2/rad^2] and
    ``jac_rel_frobenius``. The rows are the task's, the same for every model (``evaluate_fk``
    uses the model's own learned axes instead).
    """
    with torch.no_grad():
        T, J = robot.fk_and_jacobian(q)
        p = model(q).double()
    Jm = learn.model_jacobian(model, q).double()
    pe = learn.position_errors(p, T[:, :3, 3])
    je = learn.jacobian_errors(Jm[:, axes], J[:, :3][:, axes])
    err = (p - T[:, :3, 3]).norm(dim=-1)
    return ({"n": int(q.shape[0]), "pos_mae_m": pe["mae"], "pos_median_m": pe["median"],
             "pos_max_m": pe["max"], "pos_mae_xyz_m": pe["mae_xyz"], "jac_mse": je["mse"],
             "jac_rel_frobenius": je["rel_frobenius"]}, err)


def check_against_evaluate_fk(model, robot, q, mine: dict) -> float:
    """Largest relative difference between :func:`fk_metrics` and ``difik.learn.evaluate_fk`` on
    the same configurations (they must agree when the model learned exactly the task axes)."""
    lib = learn.evaluate_fk(model, robot, q=q)
    pairs = [(mine["pos_mae_m"], lib.pos_mae), (mine["jac_mse"], lib.jac_mse),
             (mine["jac_rel_frobenius"], lib.jac_rel)]
    return max(abs(a - b) / max(abs(b), 1e-300) for a, b in pairs)


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------


def train(robot, variant: str, settings: dict, lr: dict, seed: int, progress: bool):
    """One ``train_fk`` run of ``variant`` ("plain", "noisy", "jacobian"): ``(model, history)``."""
    epochs = settings["jacobian_epochs"] if variant == "jacobian" else settings["epochs"]
    kw = dict(COMMON, hidden=settings["hidden"], epochs=epochs, lr=lr["lr"],
              gamma=(lr["lr_final"] / lr["lr"]) ** (1.0 / epochs), seed=seed,
              max_time_s=settings["max_time_s"])
    if variant == "noisy":
        kw["noise_std"] = NOISE_STD
    elif variant == "jacobian":
        kw["jacobian_weight"] = JACOBIAN_WEIGHT
    model, hist = learn.train_fk(robot, progress=progress, **kw)
    print(f"  {variant:8s} {len(hist):4d}/{epochs} epochs in {hist.train_time_s:5.1f} s, "
          f"validation MAE {hist.val_metric[-1]:.2e} m"
          + ("  (stopped by the time cap)" if hist.stopped_early else ""))
    return model, hist


# ------------------------------------------------------------------------------------------------
# Levenberg-Marquardt IK
# ------------------------------------------------------------------------------------------------


def unlimited(robot):
    """The same chain with its revolute joints continuous (no limits): the classic unconstrained
    LM setup, where a random start cannot get pinned on a joint limit."""
    text = robot.urdf.replace('type="revolute"', 'type="continuous"')
    text = re.sub(r"<limit[^>]*/>", "", text)
    out = difik.load(text, dtype=robot.dtype)
    if out.joint_types != ["continuous"] * robot.dof:
        raise RuntimeError(f"unlimited {robot.name} has joints {out.joint_types}")
    return out


def _ik_row(res) -> dict:
    n = res.success.numel()
    it = res.iterations.double()
    evals = int(torch.as_tensor(res.extra.get("evaluations", 0)).sum())
    return {"targets": n, "pos_mae_m": float(res.pos_err.mean()),
            "pos_median_m": float(res.pos_err.median()), "pos_max_m": float(res.pos_err.max()),
            "success_rate": res.success_rate, "pos_tol_m": res.pos_tol,
            "iterations_mean": float(it.mean()), "iterations_max": int(it.max()),
            "loop_iterations": int(res.extra.get("loop_iterations", -1)),
            "fk_jacobian_evaluations_per_target": evals / n,
            "seeds_used_mean": float(torch.as_tensor(res.extra.get("seeds_used", 1)).double()
                                     .mean()),
            "time_s": res.time_s}


def ik_study(robot, n_targets: int, seed: int) -> tuple[dict, dict]:
    """LM IK on ``n_targets`` reachable position targets: ``(rows, errors)`` for three setups."""
    targets = learn.ik_targets(robot, n_targets, seed + IK_TARGET_SEED, target="position")

    def gen():
        return torch.Generator().manual_seed(seed + IK_SOLVER_SEED)

    runs = {
        # difik's solver as shipped: 4 random starts per target, restarts of stalled starts.
        "default": difik.ik.solve(robot, targets, generator=gen(), pos_tol=IK_TOL),
        # One random start, no restarts, inside the +-pi limits.
        "one_start": difik.ik.solve(robot, targets, generator=gen(), pos_tol=IK_TOL,
                                    num_seeds=1, restarts=False),
        # One random start, no restarts, joints unlimited: the classic LM.
        "one_start_unlimited": difik.ik.solve(unlimited(robot), targets, generator=gen(),
                                              pos_tol=IK_TOL, num_seeds=1, restarts=False),
    }
    return ({k: _ik_row(r) for k, r in runs.items()},
            {k: r.pos_err.detach().double() for k, r in runs.items()})


IK_LABELS = {"default": "difik.ik.solve (4 starts + restarts)",
             "one_start": "one start, no restarts, +-pi limits",
             "one_start_unlimited": "one start, no restarts, no limits"}


# ------------------------------------------------------------------------------------------------
# Plots (matplotlib is imported lazily: it is a tool of the example, not of difik)
# ------------------------------------------------------------------------------------------------


def _figure(**kw):
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover
        raise ImportError("the plots need matplotlib: pip install matplotlib") from exc
    return Figure(layout="constrained", **kw)


def plot_robot(path, key, robot, hists, fk_err, ik_err, res):
    """2 x 2 panels: the plain run's loss curves, validation MAE over training time, test error
    histograms of the three models, IK error distributions."""
    import difik.plots

    fig = _figure(figsize=(11, 8))
    ax = fig.subplots(2, 2)
    difik.plots.plot_losses(hists["plain"], ax=ax[0, 0],
                            title=f"{robot.name}: plain run, loss (MSE per coordinate)")

    a = ax[0, 1]
    for v in VARIANTS:
        h = hists[v]
        a.semilogy(h.epoch_time_s, h.val_metric, label=f"{v} ({len(h)} epochs)")
    a.axhline(ORIGINAL[key]["fk_test_mae_m"], color="k", ls="--", lw=0.8, label="original MAE")
    a.set_xlabel("training time [s]")
    a.set_ylabel("validation MAE [m]")
    a.set_title("validation MAE (clean targets) over training time")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)

    a = ax[1, 0]
    lo = min(float(e.clamp_min(1e-9).min()) for e in fk_err.values())
    hi = max(float(e.max()) for e in fk_err.values())
    bins = torch.logspace(math.log10(lo), math.log10(hi), 60).numpy()
    for v in VARIANTS:
        mae = res["fk"][v]["test"]["pos_mae_m"]
        a.hist(fk_err[v].clamp_min(1e-9).numpy(), bins=bins, histtype="step", lw=1.5,
               label=f"{v}: MAE {mae:.2e} m")
    a.axvline(ORIGINAL[key]["fk_test_mae_m"], color="k", ls="--", lw=0.8,
              label=f"original MAE {ORIGINAL[key]['fk_test_mae_m']:g} m")
    a.set_xscale("log")
    a.set_xlabel("test position error |p_net - p_fk| [m]")
    a.set_ylabel(f"count (of {len(fk_err['plain'])})")
    a.set_title("learned FK: test errors")
    a.legend(fontsize=8)
    a.grid(True, alpha=0.3)

    a = ax[1, 1]
    for k, e in ik_err.items():
        s = e.clamp_min(1e-17).sort().values
        r = res["ik"][k]
        a.step(s.numpy(), (torch.arange(1, len(s) + 1) / len(s)).numpy(), where="post",
               label=f"{IK_LABELS[k]}: {100 * r['success_rate']:.1f} %, "
                     f"{r['iterations_mean']:.1f} it")
    a.axvline(IK_TOL, color="k", ls="--", lw=0.8)
    a.set_xscale("log")
    a.set_xlabel("IK position error of the returned q [m]")
    a.set_ylabel("fraction of targets")
    a.set_title(f"LM IK on {len(ik_err['default'])} reachable targets")
    a.legend(fontsize=7, loc="lower right")
    a.grid(True, alpha=0.3)
    fig.suptitle(f"{key.upper()} ({robot.name}): learned FK and LM IK")
    fig.savefig(path, dpi=100)


# ------------------------------------------------------------------------------------------------
# Tables
# ------------------------------------------------------------------------------------------------


def _ratio(orig, ours):
    """``original / difik``: > 1 means difik's figure is lower."""
    return orig / ours if ours > 0 else float("inf")


def _verdict(orig, ours):
    r = _ratio(orig, ours)
    return f"{r:.1f}x lower" if r >= 1 else f"{1 / r:.1f}x HIGHER"


def print_table(key, robot, res):
    o, fk, ik = ORIGINAL[key], res["fk"], res["ik"]
    plain, noisy, jac = fk["plain"], fk["noisy"], fk["jacobian"]
    d = ik["default"]
    xyz = lambda m: "/".join(f"{v:.1e}" for v in m["pos_mae_xyz_m"])  # noqa: E731
    rows = [
        ("FK test MAE [m]", f"{o['fk_test_mae_m']:.1e}", f"{plain['test']['pos_mae_m']:.2e}",
         _verdict(o["fk_test_mae_m"], plain["test"]["pos_mae_m"])),
        ("  per coordinate x/y/z [m]", "-", xyz(plain["test"]), ""),
        ("  test set drawn with another seed", "-", f"{plain['other_seed']['pos_mae_m']:.2e}",
         f"{plain['other_seed']['n']} configurations"),
        ("Jacobian MSE [m^2/rad^2]", f"{o['jacobian_mse']:.1e}", f"{plain['test']['jac_mse']:.2e}",
         _verdict(o["jacobian_mse"], plain["test"]["jac_mse"])),
        ("  relative Frobenius error", "-", f"{plain['test']['jac_rel_frobenius']:.2e}", ""),
        ("  test set drawn with another seed", "-", f"{plain['other_seed']['jac_mse']:.2e}",
         f"rel. {plain['other_seed']['jac_rel_frobenius']:.2e}"),
        (f"noisy training ({NOISE_STD * 1e3:g} mm): test MAE", "-",
         f"{noisy['test']['pos_mae_m']:.2e}", f"x/y/z {xyz(noisy['test'])}"),
        ("  Jacobian MSE", "-", f"{noisy['test']['jac_mse']:.2e}",
         f"rel. {noisy['test']['jac_rel_frobenius']:.2e}"),
        ("Jacobian-supervised: test MAE", "-", f"{jac['test']['pos_mae_m']:.2e}",
         _verdict(o["fk_test_mae_m"], jac["test"]["pos_mae_m"]) + " than the original"),
        ("  Jacobian MSE", "-", f"{jac['test']['jac_mse']:.2e}",
         f"rel. {jac['test']['jac_rel_frobenius']:.2e}"),
        ("IK position MAE [m]", f"{o['ik_pos_mae_m']:.0e}", f"{d['pos_mae_m']:.2e}",
         _verdict(o["ik_pos_mae_m"], d["pos_mae_m"]) + f", success {100 * d['success_rate']:.1f}%"
         f" at {IK_TOL:g} m"),
        ("IK mean iterations", f"{o['ik_iterations']}", f"{d['iterations_mean']:.1f}",
         f"of the winning start; {d['fk_jacobian_evaluations_per_target']:.1f} FK+J per target"),
    ]
    for k in ("one_start", "one_start_unlimited"):
        r = ik[k]
        rows.append((f"  {IK_LABELS[k]}", "-",
                     f"{r['iterations_mean']:.1f} it",
                     f"success {100 * r['success_rate']:.1f}%, MAE {r['pos_mae_m']:.1e} m"))
    print(f"\n{key.upper()} ({robot.name}, {robot.dof} joints, task axes "
          f"{''.join('xyz'[a] for a in res['task_axes'])})")
    print(f"{'':42s} {'original':>9s} {'difik':>23s}  note")
    for name, orig, ours, note in rows:
        print(f"{name:42s} {orig:>9s} {ours:>23s}  {note}")
    times = ", ".join(f"{v} {fk[v]['train_time_s']:.0f} s" for v in VARIANTS)
    print(f"training time: {times}; IK {d['time_s']:.2f} s for {d['targets']} targets")


def print_overview(results):
    print("\nOverview (original / difik; the plain net's FK and Jacobian, difik.ik.solve)")
    print(f"{'':4s} {'FK test MAE [m]':>22s} {'Jacobian MSE':>22s} {'IK position MAE [m]':>22s} "
          f"{'IK iterations':>14s}")
    for key, res in results.items():
        o, p, d = ORIGINAL[key], res["fk"]["plain"]["test"], res["ik"]["default"]
        print(f"{key.upper():4s} {o['fk_test_mae_m']:>9.1e} / {p['pos_mae_m']:<9.2e} "
              f"{o['jacobian_mse']:>9.1e} / {p['jac_mse']:<9.2e} "
              f"{o['ik_pos_mae_m']:>9.0e} / {d['pos_mae_m']:<9.2e} "
              f"{o['ik_iterations']:>5d} / {d['iterations_mean']:<6.1f}")


# ------------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------------


def study(key: str, args, out: Path) -> dict:
    robot = difik.load(ROBOTS[key])
    settings = (QUICK_TRAINING if args.quick else TRAINING)[key]
    axes = task_axes(robot)
    print(f"\n== {key.upper()}: {robot}; {N_SAMPLES} samples, {1 - TEST_FRACTION:.0%} / "
          f"{TEST_FRACTION:.0%} split, net {list(settings['hidden'])}")
    q_test = test_configurations(robot, args.seed)
    n_other = 1000 if args.quick else N_SAMPLES
    q_other = learn.sample_configurations(robot, n_other, args.seed + OTHER_TEST_SEED)

    fk, hists, errs = {}, {}, {}
    for v in VARIANTS:
        model, hist = train(robot, v, settings, QUICK_LR if args.quick else LR, args.seed,
                            args.progress)
        test, errs[v] = fk_metrics(model, robot, q_test, axes)
        other, _ = fk_metrics(model, robot, q_other, axes)
        hists[v] = hist
        fk[v] = {"test": test, "other_seed": other, "epochs": len(hist),
                 "epochs_planned": hist.config["epochs"], "train_time_s": hist.train_time_s,
                 "stopped_by_time_cap": hist.stopped_early,
                 "final_train_loss_m2": hist.train_loss[-1],
                 "final_val_loss_m2": hist.val_loss[-1],
                 "final_val_mae_m": hist.val_metric[-1],
                 "learned_axes": list(model.config["axes"]),
                 "config": {k: hist.config[k] for k in ("hidden", "activation", "n_samples",
                            "val_fraction", "epochs", "batch_size", "lr", "gamma",
                            "jacobian_weight", "jacobian_fraction", "noise_std", "seed",
                            "dtype", "max_time_s")}}
        if model.config["axes"] == axes:
            fk[v]["evaluate_fk_max_rel_diff"] = check_against_evaluate_fk(model, robot, q_test,
                                                                          test)
    ik, ik_err = ik_study(robot, 200 if args.quick else 1000, args.seed)
    res = {"robot": robot.name, "dof": robot.dof, "task_axes": axes,
           "n_samples": N_SAMPLES, "n_test": int(q_test.shape[0]), "n_other_seed": n_other,
           "noise_std_m": NOISE_STD, "jacobian_weight": JACOBIAN_WEIGHT,
           "original": ORIGINAL[key], "fk": fk, "ik": ik,
           "comparison": {
               "fk_test_mae_ratio": _ratio(ORIGINAL[key]["fk_test_mae_m"],
                                           fk["plain"]["test"]["pos_mae_m"]),
               "jacobian_mse_ratio": _ratio(ORIGINAL[key]["jacobian_mse"],
                                            fk["plain"]["test"]["jac_mse"]),
               "ik_pos_mae_ratio": _ratio(ORIGINAL[key]["ik_pos_mae_m"],
                                          ik["default"]["pos_mae_m"]),
               "ik_iterations_ratio": _ratio(ORIGINAL[key]["ik_iterations"],
                                             ik["default"]["iterations_mean"]),
               "note": "original / difik: > 1 means difik's figure is lower"}}
    png = out / f"{key}_{robot.name}.png"
    plot_robot(png, key, robot, hists, errs, ik_err, res)
    res["figure"] = png.name
    print_table(key, robot, res)
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", choices=[*ROBOTS, "all"], default="all")
    ap.add_argument("--out", default="examples/out/learned_fk_study", help="output folder")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: (64, 64, 64) nets, 30-40 epochs (Jacobian-supervised: 3), "
                         "1,000 other-seed configurations, 200 IK targets")
    ap.add_argument("--seed", type=int, default=0,
                    help="data, split, initialisation; the other-seed test set and the IK use "
                         f"seed + {OTHER_TEST_SEED}, + {IK_TARGET_SEED}, + {IK_SOLVER_SEED}")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (the nets are small: one thread is the fastest on a "
                         "shared machine)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction,
                    default=sys.stderr.isatty(), help="tqdm bars during training")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with torch_threads(args.threads):
        keys = list(ROBOTS) if args.robot == "all" else [args.robot]
        results = {k: study(k, args, out) for k in keys}
    print_overview(results)
    summary = {"study": "learned FK on the R2, R3, R5 arms", "seed": args.seed,
               "quick": args.quick, "threads": args.threads, "dtype": "float32 nets, float64 chain",
               "training": {k: dict((QUICK_TRAINING if args.quick else TRAINING)[k],
                                    hidden=list((QUICK_TRAINING if args.quick else TRAINING)[k]
                                                ["hidden"])) for k in keys},
               "common": dict(COMMON, **(QUICK_LR if args.quick else LR)),
               "robots": results, "wall_time_s": time.perf_counter() - t_start}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\nwrote summary.json and {len(keys)} figure(s) to {out} in "
          f"{summary['wall_time_s']:.0f} s")
    return summary


if __name__ == "__main__":
    main()
