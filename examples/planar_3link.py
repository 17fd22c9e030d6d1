"""3-link planar arm: an IK network trained through difik's FK, refined by numerical IK.

Reproduces the original 3-link IK-network study on the bundled ``planar_3link`` robot (three unit
links, continuous joints, end effector ``tip``)::

    x = cos t1 + cos(t1 + t2) + cos(t1 + t2 + t3),   y = sin t1 + sin(t1 + t2) + sin(t1 + t2 + t3)

A network maps a target (x, y) to (t1, t2, t3); the loss is the mean squared error between the
target and the xy of ``robot.fk(net(target))``, so no joint-space labels are needed: the gradient
flows through difik's forward kinematics. Everything runs in float64 (difik's precision reference;
an epoch of the largest prescribed net on 8,000 points takes ~15 ms on one CPU core).

MSE, everywhere in this script, is torch's ``mse_loss``: the mean over both coordinates of every
point, ``sum((xy - target)^2) / (2 N)``. The original study's "summed squared error of about 1.4
over 8,000 training points (MSE about 1e-4)" is read the same way: 1.4 / 16,000 = 8.75e-5 per
coordinate (per point it would be 1.75e-4, which does not round to 1e-4).

Runs: the six of the original study, then a seventh "difik" run (SiLU, a cosine schedule, more
epochs) that beats the original figure. Then the best network's guesses on the validation targets
seed :func:`difik.ik.solve`, compared with the solver's default random seeding, and the reach of
the bounded (``max_angle``) networks is measured.

Run::

    python examples/planar_3link.py                 # full study, ~3 min on one CPU core
    python examples/planar_3link.py --quick         # smoke test (~10 % of the epochs)

Writes into ``--out`` (default ``examples/out/planar_3link``): ``loss_<run>.png`` and
``pred_<run>.png`` per run, ``arm.png`` and ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from torch import nn

import difik
import difik.ik
from difik.threads import torch_threads

#: Original study: summed squared error of its best network over its 8,000 training points.
ORIGINAL_TRAIN_SSE = 1.4
ORIGINAL_TRAIN_POINTS = 8000

#: The original study's six runs, then difik's seventh. ``schedule`` None: ExponentialLR(gamma).
RUNS = [
    dict(name="1_h12", hidden=[12], max_angle=None, lr=0.01, epochs=1000, gamma=0.995),
    dict(name="2_h24x24", hidden=[24, 24], max_angle=None, lr=0.01, epochs=1000, gamma=0.995),
    dict(name="3_h48x48x48", hidden=[48, 48, 48], max_angle=None, lr=0.01, epochs=1000,
         gamma=0.995),
    dict(name="4_h48x48_maxpi2", hidden=[48, 48], max_angle=math.pi / 2, lr=0.01, epochs=1000,
         gamma=0.995),
    dict(name="5_h48x48_lr1", hidden=[48, 48], max_angle=None, lr=1.0, epochs=1000, gamma=1.0),
    dict(name="6_h48x48_max2_lr1e-4", hidden=[48, 48], max_angle=2.0, lr=1e-4, epochs=300,
         gamma=1.0),
    dict(name="7_difik_silu64x3_cosine", hidden=[64, 64, 64], max_angle=None, lr=0.005,
         epochs=2000, gamma=1.0, activation="silu", schedule="cosine"),
]
N_ORIGINAL_RUNS = 6

ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU}

#: The arm drawing's target [m].
ARM_TARGET = (1.3, 1.5)


# ------------------------------------------------------------------------------------------------
# Model and data
# ------------------------------------------------------------------------------------------------


class IKNet(nn.Module):
    """(x, y) [m] -> (t1, t2, t3) [rad]: ``(*batch, 2) -> (*batch, 3)``.

    Args:
        hidden_layer_sizes: widths of the hidden layers; ``[12, 24]`` is 2 -> 12 -> 24 -> 3.
        max_angle: None: no output activation (unbounded angles); ``a``: every angle is
            ``a * tanh(.)``, inside (-a, a) [rad].
        activation: the module after each hidden layer (the original study: ``nn.ReLU``).
    """

    def __init__(self, hidden_layer_sizes, max_angle=None, activation=nn.ReLU):
        super().__init__()
        layers, width = [], 2
        for h in hidden_layer_sizes:
            layers += [nn.Linear(width, h), activation()]
            width = h
        layers.append(nn.Linear(width, 3))
        self.net = nn.Sequential(*layers)
        self.max_angle = max_angle

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        out = self.net(xy)
        if self.max_angle is not None:
            out = self.max_angle * torch.tanh(out)
        return out


def make_data(seed: int, dtype=torch.float64):
    """The 100 x 100 meshgrid of (x, y) on [0, 2]^2 [m], split at random 80 % / 20 % (seeded).

    Returns ``(X_train (8000, 2), X_val (2000, 2))``.
    """
    g = torch.linspace(0.0, 2.0, 100, dtype=dtype)
    X = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    perm = torch.randperm(X.shape[0], generator=torch.Generator().manual_seed(seed))
    n_train = int(0.8 * X.shape[0])
    return X[perm[:n_train]], X[perm[n_train:]]


def grid_targets(dtype=torch.float64) -> torch.Tensor:
    """The plotting grid 0.1, 0.3, ..., 1.9 in x and y: ``(100, 2)`` [m]."""
    g = torch.arange(10, dtype=dtype) * 0.2 + 0.1
    return torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)


def xy_of(robot, q: torch.Tensor) -> torch.Tensor:
    """End-effector (x, y) [m] of ``q (*batch, 3)`` through difik's differentiable FK."""
    return robot.fk(q)[..., :2, 3]


def mse(robot, model, X: torch.Tensor) -> float:
    """MSE (mean over both coordinates) between ``X`` and the FK of ``model(X)`` [m^2]."""
    with torch.no_grad():
        return float(nn.functional.mse_loss(xy_of(robot, model(X)), X))


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------


def train(model, X_train, X_val, lr, epochs, gamma, create_plot=None, *, robot=None,
          scheduler=None, title=None, log=print):
    """Train ``model`` full batch with Adam on MSE(X, xy of FK(model(X))).

    Args:
        model: an :class:`IKNet` (or any ``(*, 2) -> (*, 3)`` module) in the robot's dtype.
        X_train, X_val: ``(N, 2)`` targets [m].
        lr: Adam's learning rate.
        epochs: full-batch steps.
        gamma: ExponentialLR decay per epoch (1: constant rate).
        create_plot: a path for the loss-curve PNG (training and validation, log scale), or
            None / False for no plot.
        robot: the planar arm (default: ``difik.load("planar_3link")``, float64).
        scheduler: optional ``f(optimizer, epochs) -> LR scheduler`` replacing ExponentialLR.
        title: the plot's title.
        log: where the progress lines go (one every ``epochs // 25`` epochs).

    Returns:
        history: dict with ``train`` and ``val``: lists of ``epochs + 1`` MSEs [m^2], entry ``e``
        for the parameters after ``e`` epochs (0: the initial network); ``lr``: the rate of each
        epoch; ``time_s``: wall time [s].
    """
    robot = robot if robot is not None else difik.load("planar_3link")
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = (scheduler(opt, epochs) if scheduler is not None
             else torch.optim.lr_scheduler.ExponentialLR(opt, gamma=gamma))
    every = max(1, epochs // 25)
    # hist[k][e]: MSE of the parameters after e epochs, e = 0 .. epochs (train and val alike).
    hist = {"train": [], "val": [], "lr": []}
    t0 = time.perf_counter()
    for epoch in range(epochs + 1):
        model.train()
        loss = nn.functional.mse_loss(xy_of(robot, model(X_train)), X_train)
        model.eval()
        hist["train"].append(loss.item())
        hist["val"].append(mse(robot, model, X_val))
        if epoch % every == 0 or epoch == epochs:
            log(f"  epoch {epoch:5d}/{epochs}  train {hist['train'][-1]:.3e}  "
                f"val {hist['val'][-1]:.3e}  lr {opt.param_groups[0]['lr']:.2e}")
        if epoch == epochs:
            break
        hist["lr"].append(opt.param_groups[0]["lr"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    hist["time_s"] = time.perf_counter() - t0
    if create_plot:
        plot_loss(hist, create_plot, title or "training")
    return hist


def cosine_schedule(opt, epochs):
    return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)


# ------------------------------------------------------------------------------------------------
# Reach of a bounded network
# ------------------------------------------------------------------------------------------------


def reachable_with_bound(targets_xy: torch.Tensor, a: float, n_t1: int = 1001) -> torch.Tensor:
    """``(N,)`` bool: can the arm reach each target ``(N, 2)`` [m] with every ``|t_i| <= a``?

    Scans t1 over ``n_t1`` values in [-a, a]; for each, the remaining two unit links must reach
    ``p' = R(-t1) p - (1, 0)``, which has the closed form ``t3 = +-acos((|p'|^2 - 2) / 2)``,
    ``t2 = atan2(p') - t3 / 2``, both checked against the bound. Exact up to the t1 spacing
    (targets within ~``2a / n_t1`` rad of the boundary may be misjudged).
    """
    t1 = torch.linspace(-a, a, n_t1, dtype=torch.float64)[:, None]
    c, s = torch.cos(t1), torch.sin(t1)
    eps = 1e-12
    out = []
    for p in targets_xy.double().split(1000):  # (n_t1, 1000) work arrays
        px = c * p[:, 0] + s * p[:, 1] - 1.0
        py = -s * p[:, 0] + c * p[:, 1]
        cos_t3 = (px * px + py * py - 2.0) / 2.0
        ok = cos_t3.abs() <= 1.0
        t3 = torch.acos(cos_t3.clamp(-1.0, 1.0))
        phi = torch.atan2(py, px)
        reach = torch.zeros_like(ok)
        for sign in (1.0, -1.0):
            t2 = torch.remainder(phi - sign * t3 / 2 + math.pi, 2 * math.pi) - math.pi
            reach |= ok & (t3 <= a + eps) & (t2.abs() <= a + eps)
        out.append(reach.any(0))
    return torch.cat(out)


def bounded_robot(a: float, dtype=torch.float64):
    """The planar arm with revolute joints limited to [-a, a] [rad] (for the numerical IK)."""
    base = difik.load("planar_3link")
    limit = f'<limit lower="{-a!r}" upper="{a!r}" effort="1" velocity="1"/>'
    text = base.urdf.replace('type="continuous">', 'type="revolute">')
    text = text.replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 1"/>' + limit)
    robot = difik.load(text, dtype=dtype)
    if robot.joint_types != ["revolute"] * 3:
        raise RuntimeError(f"bounded robot has joints {robot.joint_types}")
    return robot


def reach_study(a: float, X_data: torch.Tensor, seed: int) -> dict:
    """How much of the targets a network bounded by ``a`` can reach, and the best grid MSE any
    such network can get (the bounded numerical IK's distance to the reachable set)."""
    grid = grid_targets()
    reach_grid = reachable_with_bound(grid, a)
    reach_data = reachable_with_bound(X_data, a)
    robot_b = bounded_robot(a)
    xyz = torch.cat([grid, torch.zeros(len(grid), 1, dtype=grid.dtype)], -1)
    res = difik.ik.solve(robot_b, xyz, generator=torch.Generator().manual_seed(seed),
                         num_seeds=32, max_iterations=400)
    # The bounded IK returns the lowest-error q inside the limits: for an unreachable target its
    # error is (a local estimate of) the distance to the reachable set; MSE per coordinate.
    floor = float((res.pos_err ** 2).sum() / (2 * len(grid)))
    agree = float((res.success == reach_grid).double().mean())
    return {
        "max_angle_rad": a,
        "grid_reachable_fraction": float(reach_grid.double().mean()),
        "data_reachable_fraction": float(reach_data.double().mean()),
        "ik_bounded_success_fraction": res.success_rate,
        "ik_agrees_with_closed_form_fraction": agree,
        "grid_mse_floor": floor,
        "unreachable_grid_targets": grid[~reach_grid].tolist(),
    }


# ------------------------------------------------------------------------------------------------
# Plots (matplotlib is imported lazily: it is a tool of the example, not of difik)
# ------------------------------------------------------------------------------------------------


def _plt():
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover
        raise ImportError("the plots need matplotlib: pip install matplotlib") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_loss(hist, path, title):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ep = range(len(hist["train"]))
    ax.semilogy(ep, hist["train"], label=f"training (final {hist['train'][-1]:.2e})")
    ax.semilogy(ep, hist["val"], label=f"validation (final {hist['val'][-1]:.2e})", alpha=0.8)
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE [m$^2$] (mean over x and y)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_predictions(robot, model, path, title, unreachable=None):
    plt = _plt()
    grid = grid_targets()
    with torch.no_grad():
        pred = xy_of(robot, model(grid))
    err = float(nn.functional.mse_loss(pred, grid))
    fig, ax = plt.subplots(figsize=(5.6, 5.6))
    ax.scatter(grid[:, 0], grid[:, 1], s=60, facecolors="none", edgecolors="k", label="target")
    ax.scatter(pred[:, 0], pred[:, 1], s=12, c="red", label="FK(network)")
    if unreachable is not None and len(unreachable):
        u = torch.as_tensor(unreachable)
        ax.scatter(u[:, 0], u[:, 1], s=90, marker="x", c="tab:blue", linewidths=1,
                   label="unreachable within the bound")
    ax.text(0.02, 0.98, f"grid MSE = {err:.2e} m$^2$", transform=ax.transAxes, va="top",
            fontsize=11, bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"))
    ax.set_xlim(-0.1, 2.1)
    ax.set_ylim(-0.1, 2.25)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return err, pred


def plot_arm(robot, arms, target, path):
    """Draw configurations ``arms`` (list of ``(label, q (3,))``) reaching ``target`` (x, y)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 5.6))
    styles = ["-o", "--s", ":^"]
    for (label, q), style in zip(arms, styles):
        with torch.no_grad():
            P = robot.link_poses(q)[:, :2, 3]  # (n_links, 2): base, link1, link2, link3, tip
        ax.plot(P[:, 0], P[:, 1], style, lw=2.5, ms=6, label=label)
    ax.plot(*target, "k+", ms=16, mew=2, label=f"target ({target[0]}, {target[1]})")
    ax.add_patch(plt.Rectangle((0, 0), 2, 2, fill=False, ls="--", ec="gray",
                               label="data [0, 2]$^2$"))
    ang = torch.linspace(-0.3, math.pi / 2 + 0.3, 100)
    ax.plot(3 * torch.cos(ang), 3 * torch.sin(ang), c="gray", lw=0.8, label="reach 3 m")
    ax.set_aspect("equal")
    ax.set_xlim(-1.0, 3.2)
    ax.set_ylim(-1.0, 3.2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"planar_3link: links {', '.join(robot.link_names)}", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------
# Numerical IK refinement
# ------------------------------------------------------------------------------------------------


def _ik_stats(res, q_net=None) -> dict:
    xy_err = res.pos_err  # z of the targets and of the arm are 0: the xy error
    out = {
        "mse_after": float((xy_err ** 2).sum() / (2 * xy_err.numel())),
        "max_pos_err_m": float(xy_err.max()),
        "success_rate": res.success_rate,
        "iterations_mean": float(res.iterations.double().mean()),
        "iterations_max": int(res.iterations.max()),
        "time_s": res.time_s,
        # FK + Jacobian rows evaluated, over all seeds (the cost of the solve, machine-free)
        "fk_jacobian_evaluations": int(torch.as_tensor(res.extra["evaluations"]).sum()),
    }
    if q_net is not None:
        # How far the solution is from the network's guess (wrapped): a change over 0.5 rad is
        # another posture on the arm's one-dimensional self-motion manifold.
        dq = (torch.remainder(res.q - q_net + math.pi, 2 * math.pi) - math.pi).abs().amax(-1)
        out["max_joint_change_from_network_rad"] = float(dq.max())
        out["fraction_other_posture_than_network"] = float((dq > 0.5).double().mean())
    return out


def refine(robot, model, X_val, seed) -> dict:
    """Seed ``difik.ik.solve`` with the network's guesses on ``X_val``, against default seeding."""
    xyz = torch.cat([X_val, torch.zeros(len(X_val), 1, dtype=X_val.dtype)], -1)
    t0 = time.perf_counter()
    with torch.no_grad():
        q_net = model(X_val)
    net_time = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(seed)
    seeded = difik.ik.solve(robot, xyz, q0=q_net, num_seeds=0, generator=gen)
    tight = difik.ik.solve(robot, xyz, q0=q_net, num_seeds=0, pos_tol=1e-10)
    gen = torch.Generator().manual_seed(seed)
    default = difik.ik.solve(robot, xyz, generator=gen)
    return {
        "targets": len(X_val),
        "pos_tol_m": seeded.pos_tol,
        "network_time_s": net_time,
        "mse_before": mse(robot, model, X_val),
        "network_seed_only": _ik_stats(seeded, q_net),
        "network_seed_only_pos_tol_1e-10": _ik_stats(tight, q_net),
        "default_seeding": _ik_stats(default, q_net),
    }


# ------------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------------


def _finite(x):
    return x if isinstance(x, float) and math.isfinite(x) else None


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="examples/out/planar_3link", help="output folder")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: epochs x 0.1 (unless --epochs-scale is given)")
    ap.add_argument("--epochs-scale", type=float, default=None,
                    help="multiply every run's epochs (the per-epoch decay is raised to 1/scale, "
                         "so each schedule ends at the same learning rate)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (the nets are small: one thread is the fastest on a "
                         "shared machine)")
    args = ap.parse_args(argv)
    scale = args.epochs_scale if args.epochs_scale is not None else (0.1 if args.quick else 1.0)
    if not scale > 0:
        ap.error(f"--epochs-scale must be > 0, got {scale}")
    if args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    with torch_threads(args.threads):
        return _study(args, scale)


def _study(args, scale) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    robot = difik.load("planar_3link", dtype=torch.float64)
    X_train, X_val = make_data(args.seed)
    grid = grid_targets()
    print(f"{robot}; {len(X_train)} training / {len(X_val)} validation targets, float64, "
          f"epochs x {scale:g}")

    reach = {}
    for a in sorted({r["max_angle"] for r in RUNS if r["max_angle"] is not None}):
        reach[f"{a:.6g}"] = reach_study(a, torch.cat([X_train, X_val]), args.seed)

    runs, models = {}, {}
    for i, cfg in enumerate(RUNS):
        epochs = max(1, round(cfg["epochs"] * scale))
        gamma = cfg["gamma"] ** (cfg["epochs"] / epochs)
        act = cfg.get("activation", "relu")
        cosine = cfg.get("schedule") == "cosine"
        torch.manual_seed(args.seed + i)
        model = IKNet(cfg["hidden"], cfg["max_angle"], ACTIVATIONS[act]).double()
        title = (f"{cfg['name']}: hidden {cfg['hidden']}, max_angle "
                 f"{'None' if cfg['max_angle'] is None else format(cfg['max_angle'], '.4g')}, "
                 f"{act}\nlr {cfg['lr']:g}, {epochs} epochs, "
                 f"{'cosine' if cosine else f'gamma {gamma:.4g}'}")
        print(f"run {title.replace(chr(10), ', ')}")
        hist = train(model, X_train, X_val, cfg["lr"], epochs, gamma,
                     create_plot=out / f"loss_{cfg['name']}.png", robot=robot,
                     scheduler=cosine_schedule if cosine else None, title=title)
        a_key = None if cfg["max_angle"] is None else f"{cfg['max_angle']:.6g}"
        grid_mse, pred = plot_predictions(
            robot, model, out / f"pred_{cfg['name']}.png", title,
            unreachable=None if a_key is None else reach[a_key]["unreachable_grid_targets"])
        tail = hist["train"][-max(1, epochs // 10):]
        train_mse = mse(robot, model, X_train)
        runs[cfg["name"]] = {
            "hidden": cfg["hidden"], "max_angle": cfg["max_angle"], "activation": act,
            "lr": cfg["lr"], "epochs": epochs, "gamma": gamma,
            "schedule": "cosine" if cosine else "exponential",
            "train_mse": train_mse, "val_mse": mse(robot, model, X_val), "grid_mse": grid_mse,
            "train_sse": train_mse * 2 * len(X_train),
            # std of the predicted xy over the grid, mean of x and y [m] (the targets: 0.574):
            # ~0 means the network collapsed to one constant answer.
            "grid_prediction_spread_m": float(pred.std(0).mean()),
            "train_mse_best_epoch": min(hist["train"]),
            "train_mse_last10pct_min": min(tail), "train_mse_last10pct_max": max(tail),
            "time_s": hist["time_s"], "original": i < N_ORIGINAL_RUNS,
        }
        models[cfg["name"]] = model
        print(f"  -> train {train_mse:.3e}  val {runs[cfg['name']]['val_mse']:.3e}  "
              f"grid {grid_mse:.3e}  ({hist['time_s']:.1f} s)")

    best = min(runs, key=lambda k: runs[k]["val_mse"])
    best_orig = min((k for k in runs if runs[k]["original"]), key=lambda k: runs[k]["val_mse"])
    model = models[best]

    refinement = refine(robot, model, X_val, args.seed)
    refinement["network"] = best

    # The arm drawing: the best network's answer and its numerical-IK refinement for one target.
    tgt = torch.tensor([ARM_TARGET], dtype=torch.float64)
    with torch.no_grad():
        q_arm = model(tgt)
    r_arm = difik.ik.solve(robot, torch.cat([tgt, torch.zeros(1, 1, dtype=tgt.dtype)], -1),
                           q0=q_arm, num_seeds=0)
    with torch.no_grad():
        e_net = float((xy_of(robot, q_arm) - tgt).norm())
    plot_arm(robot, [(f"network {best} (tip error {e_net * 1e3:.1f} mm)", q_arm[0]),
                     (f"refined by difik.ik.solve ({float(r_arm.pos_err[0]) * 1e3:.1e} mm)",
                      r_arm.q[0])],
             ARM_TARGET, out / "arm.png")

    orig_mse = ORIGINAL_TRAIN_SSE / (2 * ORIGINAL_TRAIN_POINTS)
    comparison = {
        "original_train_sse": ORIGINAL_TRAIN_SSE,
        "original_train_points": ORIGINAL_TRAIN_POINTS,
        "original_train_mse_per_coordinate": orig_mse,
        "interpretation": "MSE = mean over both coordinates of every point (torch mse_loss); "
                          "SSE = MSE * 2 * N_train",
        "best_original_run": best_orig,
        "best_original_run_train_sse": runs[best_orig]["train_sse"],
        "best_run": best,
        "best_run_train_sse": runs[best]["train_sse"],
        "improvement_factor": orig_mse / runs[best]["train_mse"],
        "beats_original": runs[best]["train_mse"] < orig_mse,
        "after_numerical_ik_val_mse": refinement["network_seed_only"]["mse_after"],
    }

    summary = {
        "robot": robot.name, "dtype": "float64", "seed": args.seed, "quick": args.quick,
        "epochs_scale": scale, "train_points": len(X_train), "val_points": len(X_val),
        "grid_points": len(grid), "runs": runs, "best_run": best, "reach": reach,
        "refinement": refinement, "original_comparison": comparison,
        "wall_time_s": time.perf_counter() - t_start,
    }
    for r in runs.values():
        for k, v in r.items():
            if isinstance(v, float):
                r[k] = _finite(v)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    # ---------------------------------------------------------------- printed summary
    print("\nrun                          train MSE   val MSE     grid MSE    train SSE   time")
    for k, r in runs.items():
        f = lambda v: f"{v:.3e}" if v is not None else "   nan   "
        print(f"{k:28s} {f(r['train_mse'])}   {f(r['val_mse'])}   {f(r['grid_mse'])}   "
              f"{r['train_sse']:9.3f}   {r['time_s']:5.1f} s")
    for a, st in reach.items():
        print(f"|t_i| <= {float(a):.4g} rad: {st['grid_reachable_fraction']:.0%} of the grid and "
              f"{st['data_reachable_fraction']:.1%} of the data targets reachable (bounded IK "
              f"agrees on {st['ik_agrees_with_closed_form_fraction']:.0%}); best possible grid "
              f"MSE {st['grid_mse_floor']:.2e}")
    s, d = refinement["network_seed_only"], refinement["default_seeding"]
    print(f"refinement of {best} on {refinement['targets']} validation targets: MSE "
          f"{refinement['mse_before']:.2e} -> {s['mse_after']:.2e}, success {s['success_rate']:.1%}"
          f", iterations mean {s['iterations_mean']:.2f} max {s['iterations_max']}, "
          f"{s['time_s']:.3f} s (+ network {refinement['network_time_s'] * 1e3:.1f} ms)")
    t = refinement["network_seed_only_pos_tol_1e-10"]
    print(f"  same at pos_tol 1e-10: MSE -> {t['mse_after']:.2e}, success {t['success_rate']:.1%}, "
          f"iterations mean {t['iterations_mean']:.2f} max {t['iterations_max']}")
    print(f"default seeding ({difik.ik.IKOptions().num_seeds} random seeds): MSE -> "
          f"{d['mse_after']:.2e}, success {d['success_rate']:.1%}, iterations mean "
          f"{d['iterations_mean']:.2f} max {d['iterations_max']}, {d['time_s']:.3f} s, "
          f"{d['fk_jacobian_evaluations']} FK+Jacobian rows (network seed: "
          f"{s['fk_jacobian_evaluations']}); {d['fraction_other_posture_than_network']:.0%} in "
          f"another posture than the network's")
    verdict = (f"{comparison['improvement_factor']:.1f}x lower" if comparison["beats_original"]
               else f"does not beat it (x{1 / comparison['improvement_factor']:.1f})")
    print(f"original best: train SSE {ORIGINAL_TRAIN_SSE} (MSE {orig_mse:.2e}); difik best "
          f"{best}: SSE {runs[best]['train_sse']:.3f} (MSE {runs[best]['train_mse']:.2e}), "
          f"{verdict}; best of the six: {best_orig} SSE {runs[best_orig]['train_sse']:.3f}")
    print(f"wrote {len(list(out.glob('*.png')))} PNGs and summary.json to {out} "
          f"in {summary['wall_time_s']:.0f} s")
    return summary


if __name__ == "__main__":
    main()
