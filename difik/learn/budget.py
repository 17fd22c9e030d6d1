"""Training on a time budget, on fresh samples, in one process or under DDP.

:func:`fit` is what ``difik train ik|fk ROBOT --minutes M`` runs. Unlike :func:`train_fk` /
:func:`train_ik` (a fixed dataset, epochs), it draws a fresh batch of uniform configurations at
every step (difik's FK labels more than 1e6 configurations per second, so no dataset is stored
and no sample is seen twice) and the learning rate follows the *time* budget: a linear warm-up
over the first ``warmup`` of it, then a cosine from ``lr`` down to ``lr * lr_final`` at the end
of the budget, whatever the number of steps it allows.

Losses are those of :mod:`difik.learn.train`: the FK net regresses ``robot.fk`` (the raw 6D
rotation on the target's first two columns), the IK net is trained through the differentiable
``robot.fk`` (K hypotheses, winner-takes-all, pseudo-Huber), so neither needs labels beyond FK.

Distributed: when ``torch.distributed`` is initialised (``torchrun`` sets ``WORLD_SIZE``;
:func:`init_distributed` starts the process group, gloo on CPU, NCCL on CUDA), the loss module is
wrapped in ``torch.nn.parallel.DistributedDataParallel``: every rank draws its own stream (its
generator is seeded by ``seed`` and the rank), DDP averages the gradients, so all ranks hold the
same weights; rank 0's clock decides the schedule and the end (broadcast every step, so every rank
takes the same number of steps), and only rank 0 writes checkpoints and prints.

A checkpoint (every ``checkpoint_every_s`` and at the end) is an ordinary difik checkpoint
(:func:`difik.learn.load_model` reads it) that also carries the optimiser state, the step and
the elapsed training time, so ``resume=`` continues the same schedule where it stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
from dataclasses import dataclass

import torch
from torch import nn

from ..errors import CheckpointError, InvalidArgumentError
from . import progress as _progress
from .checkpoint import load_checkpoint_dict, load_model, save
from .data import generator, position_normalisation
from .metrics import evaluate_fk
from .models import FKNet, IKNet, target_error
from .train import History, _fk_sample_loss, _loss_unit, replace_config

#: Seed of the held-out data :func:`fit` reports at the end (training streams never use it:
#: they are seeded ``seed * 1_000_003 + 7919 * (rank + 1)``).
EVAL_SEED = 987_654_321


@dataclass(frozen=True)
class FitConfig:
    """Options of :func:`fit`.

    Attributes:
        minutes: the training budget [min] (wall time of the optimisation steps; the schedule
            follows it).
        hidden, activation: the MLP (None: 4 x 384 for IK, 4 x 512 for FK).
        batch_size: fresh samples per step and rank.
        lr, lr_final, warmup: peak learning rate, the final one as a fraction of it, and the
            warm-up as a fraction of the budget.
        n_hypotheses, wta_epsilon, robust_delta, max_angle, target, rot_scale: the IK net and
            its loss (as in :class:`difik.learn.IKConfig`).
        refine_steps: built-in Gauss-Newton steps of the IK model (:class:`IKNet`); they do not
            take part in the training, they run on the trained net's hypotheses.
        output: FK net output (None: pose for >= 6 joints, else position).
        checkpoint_every_s: [s] between checkpoints (rank 0).
        log_every_s: [s] between points of the history (running training loss, learning rate).
        n_norm: configurations drawn (seed ``seed``) to set the input/output normalisation.
        seed: initialisation and data streams. dtype: of the network and the training FK.
    """

    minutes: float = 5.0
    hidden: tuple | None = None
    activation: str = "silu"
    batch_size: int = 1024
    lr: float = 2e-3
    lr_final: float = 0.01
    warmup: float = 0.02
    n_hypotheses: int = 8
    wta_epsilon: float = 0.05
    robust_delta: float | None = 0.02
    max_angle: float | None = None
    target: str | None = None
    rot_scale: float = 0.2
    refine_steps: int = 0
    output: str | None = None
    checkpoint_every_s: float = 60.0
    log_every_s: float = 10.0
    n_norm: int = 20_000
    seed: int = 0
    dtype: torch.dtype = torch.float32

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["dtype"] = str(self.dtype).replace("torch.", "")
        d["hidden"] = None if self.hidden is None else list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FitConfig":
        d = dict(d)
        d["dtype"] = getattr(torch, d.get("dtype", "float32"))
        if d.get("hidden") is not None:
            d["hidden"] = tuple(d["hidden"])
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


DEFAULT_HIDDEN = {"ik": (384, 384, 384, 384), "fk": (512, 512, 512, 512)}


def lr_factor(progress: float, warmup: float, final: float) -> float:
    """The learning rate as a fraction of its peak at ``progress`` = elapsed / budget in [0, 1]:
    linear warm-up to 1 over ``[0, warmup]``, then a cosine down to ``final`` at 1."""
    p = min(max(progress, 0.0), 1.0)
    if warmup > 0 and p < warmup:
        return max(p / warmup, 1e-3)
    x = (p - warmup) / max(1.0 - warmup, 1e-12)
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * x))


def _check(cfg: FitConfig) -> None:
    if not (cfg.minutes > 0 and math.isfinite(cfg.minutes)):
        raise InvalidArgumentError(f"minutes must be > 0, got {cfg.minutes}")
    if isinstance(cfg.batch_size, bool) or int(cfg.batch_size) != cfg.batch_size or \
            cfg.batch_size < 1:
        raise InvalidArgumentError(f"batch_size must be an integer >= 1, got {cfg.batch_size!r}")
    if not (cfg.lr > 0 and math.isfinite(cfg.lr)):
        raise InvalidArgumentError(f"lr must be > 0, got {cfg.lr}")
    if not 0 <= cfg.lr_final <= 1:
        raise InvalidArgumentError(f"lr_final must be in [0, 1] (a fraction of lr), "
                                   f"got {cfg.lr_final}")
    if not 0 <= cfg.warmup < 1:
        raise InvalidArgumentError(f"warmup must be in [0, 1) (a fraction of the budget), "
                                   f"got {cfg.warmup}")
    if cfg.checkpoint_every_s <= 0 or cfg.log_every_s <= 0:
        raise InvalidArgumentError("checkpoint_every_s and log_every_s must be > 0 [s]")
    if int(cfg.n_norm) != cfg.n_norm or cfg.n_norm < 2:
        raise InvalidArgumentError(f"n_norm must be an integer >= 2, got {cfg.n_norm!r}")
    if cfg.dtype not in (torch.float32, torch.float64):
        raise InvalidArgumentError(f"dtype must be torch.float32 or torch.float64, not {cfg.dtype}")


# --------------------------------------------------------------------------------------------
# Distributed
# --------------------------------------------------------------------------------------------


def init_distributed(device=None) -> bool:
    """Start ``torch.distributed`` from torchrun's environment (``WORLD_SIZE`` > 1): NCCL when
    ``device`` is CUDA, gloo otherwise. Returns True when running distributed."""
    import torch.distributed as dist  # noqa: PLC0415

    if dist.is_available() and dist.is_initialized():
        return True
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if not dist.is_available():
        raise InvalidArgumentError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    cuda = device is not None and torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend="nccl" if cuda else "gloo")
    return True


def _dist():
    import torch.distributed as dist  # noqa: PLC0415

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def weights_hash(model: nn.Module) -> str:
    """sha256 of a model's parameters and buffers (bit-exact): equal on every DDP rank."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# Loss modules (what DDP wraps)
# --------------------------------------------------------------------------------------------


class _IKLoss(nn.Module):
    def __init__(self, model: IKNet, kin, cfg: FitConfig, unit: float):
        super().__init__()
        self.model, self.cfg, self.unit = model, cfg, unit
        self.kin = kin  # a Robot, not a module

    def forward(self, t):
        m, cfg = self.model, self.cfg
        hyp = m.raw_hypotheses(t)
        tt = t[:, None] if m.target == "pose" else t[:, None, :]
        err = target_error(self.kin, hyp, tt, m.config["axes"], cfg.rot_scale)  # (B, K)
        best = err.min(-1).values

        def robust(e):
            if cfg.robust_delta is None:
                return e
            d2 = cfg.robust_delta ** 2
            return d2 * (torch.sqrt(1 + e / d2) - 1)

        obj = robust(best).mean()
        if m.n_hypotheses > 1 and cfg.wta_epsilon > 0:
            obj = (1 - cfg.wta_epsilon) * obj + cfg.wta_epsilon * robust(err).mean()
        return obj / self.unit, best.mean().detach()


class _FKLoss(nn.Module):
    def __init__(self, model: FKNet, cfg: FitConfig, unit: float):
        super().__init__()
        self.model, self.cfg, self.unit = model, cfg, unit

    def forward(self, q, pos, rot):
        m = self.model
        obj = _fk_sample_loss(m, q, pos, rot, m.config["axes"], self.cfg.rot_scale, raw=True)
        obj = obj.mean()
        return obj / self.unit, obj.detach()


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def _build(robot, kind: str, cfg: FitConfig, dev):
    """A fresh model with its normalisation measured on ``n_norm`` configurations (seed
    ``cfg.seed``), identical on every rank."""
    kw = dict(dtype=cfg.dtype, device=dev)
    q = robot.sample(int(cfg.n_norm), generator=generator(cfg.seed))
    with torch.no_grad():
        p = robot.fk(q)[:, :3, 3]
    offset, scale, axes = position_normalisation(p)
    hidden = cfg.hidden or DEFAULT_HIDDEN[kind]
    torch.manual_seed(cfg.seed)
    common = dict(joint_types=robot.joint_types, lower=robot.lower.tolist(),
                  upper=robot.upper.tolist(), hidden=hidden, activation=cfg.activation,
                  axes=axes, pos_offset=offset, pos_scale=scale, robot_name=robot.name,
                  fingerprint=robot.fingerprint)
    if kind == "ik":
        target = cfg.target or ("pose" if robot.dof >= 6 else "position")
        if target not in ("pose", "position"):
            raise InvalidArgumentError(f"target must be 'pose', 'position' or None, got {target!r}")
        model = IKNet(target=target, max_angle=cfg.max_angle, n_hypotheses=cfg.n_hypotheses,
                      rot_scale=cfg.rot_scale, refine_steps=cfg.refine_steps, **common)
    else:
        output = cfg.output or ("pose" if robot.dof >= 6 else "position")
        model = FKNet(output=output, **common)
    return model.to(**kw), _loss_unit(scale, axes)


def _resumed(resume, robot, kind: str, cfg: FitConfig):
    """``(config, training state)`` of a run that resumes from the checkpoint ``resume`` (its
    architecture options, ``cfg``'s budget and intervals), or ``(cfg, None)``."""
    if resume is None:
        return cfg, None
    ckpt = load_checkpoint_dict(resume, robot)
    if ckpt["kind"] != kind:
        raise CheckpointError(f"{os.fspath(resume)}: a {ckpt['kind']} checkpoint, not {kind}")
    state = ckpt.get("train_state")
    if not isinstance(state, dict) or "optimizer" not in state:
        raise CheckpointError(f"{os.fspath(resume)}: no training state to resume from (a "
                              f"checkpoint of difik.learn.save, not of fit/difik train)")
    old = FitConfig.from_dict(state["config"])
    keep = {f: getattr(cfg, f) for f in ("minutes", "checkpoint_every_s", "log_every_s",
                                         "refine_steps")}
    return dataclasses.replace(old, **keep), state


def _batches(robot, kind: str, cfg: FitConfig, g, pose_target: bool):
    """A function drawing one batch of training data from the robot's FK (stream ``g``)."""
    def batch():
        q = robot.sample(int(cfg.batch_size), generator=g)
        with torch.no_grad():
            T = robot.fk(q)
        if kind == "ik":
            t = T if pose_target else T[:, :3, 3]
            return (t.to(dtype=cfg.dtype),)
        return (q.to(dtype=cfg.dtype), T[:, :3, 3].to(dtype=cfg.dtype),
                T[:, :3, :3].to(dtype=cfg.dtype))

    return batch


def _progress_bar(rank: int, progress: bool, log, budget: float, elapsed0: float, desc: str,
                  say):
    """The run's progress over its budget: a bar where stderr is a terminal, plain lines in a
    log (every 30 s, or a minute without ``progress``), nothing off rank 0."""
    if rank != 0:
        mode, every = "off", 0.0
    elif progress:
        mode = "bar" if _progress.interactive() else ("lines" if log is not None else "off")
        every = min(_progress.LINE_EVERY_S, budget / 6)
    else:  # no bar; a log still gets a line a minute
        mode = "lines" if log is not None else "off"
        every = min(_progress.QUIET_LINE_EVERY_S, budget / 2)
    return _progress.Progress(round(budget), initial=min(round(elapsed0), round(budget)),
                              unit="s", desc=desc, mode=mode, every_s=every,
                              write=lambda text: say(text, flush=True))


def fit(robot, kind: str, config: FitConfig | None = None, *, out=None, resume=None,
        progress: bool = True, device=None, log=print, **overrides):
    """Train an IK (``kind="ik"``) or FK (``"fk"``) net for ``robot`` on a time budget:
    ``(model, history)``.

    Args:
        robot: a :class:`difik.Robot` (labels from its float64 FK, cast to ``config.dtype``).
        kind: ``"ik"`` or ``"fk"``.
        config: a :class:`FitConfig`; ``overrides`` replace its fields
            (``fit(robot, "ik", minutes=0.5, hidden=(64, 64))``).
        out: checkpoint path written every ``checkpoint_every_s`` and at the end (rank 0), or
            None.
        resume: a checkpoint written by ``fit``: its weights, optimiser state, step and elapsed
            time are restored and the run continues the same schedule up to ``minutes`` in
            total (its architecture options win over ``config``'s; the budget and the
            checkpoint interval are taken from ``config``).
        progress: a tqdm bar over the budget (rank 0 only) where stderr is a terminal or in a
            notebook; elsewhere (a log file) plain lines through ``log``, every 30 s (or a
            sixth of the budget), each with the true step count. False: no bar, and a plain
            line a minute (or at half the budget) through ``log``.
        device: where to train (default: the robot's).
        log: where rank 0's messages go (``print``; None: nowhere).

    Returns:
        the model (eval mode; an IK net has the robot attached) and a :class:`History` whose
        entries are taken every ``log_every_s`` (``train_loss`` the running mean of the data
        term [m^2], ``lr``, ``epoch_time_s`` the elapsed time). ``history.config`` holds the
        options plus ``steps`` and ``samples`` (over all ranks).
    """
    if kind not in ("ik", "fk"):
        raise InvalidArgumentError(f"kind must be 'ik' or 'fk', got {kind!r}")
    cfg = replace_config(FitConfig, config, overrides)
    rank, world = _dist()
    dev = robot.device if device is None else torch.device(device)
    robot = robot.to(device=dev)
    say = (log if log is not None else (lambda *a, **k: None)) if rank == 0 else \
        (lambda *a, **k: None)

    cfg, state = _resumed(resume, robot, kind, cfg)
    _check(cfg)
    budget = 60.0 * float(cfg.minutes)
    if state is None:
        model, unit = _build(robot, kind, cfg, dev)
    else:
        model = load_model(resume, robot, device=dev).to(dtype=cfg.dtype)
        if kind == "ik":
            model.refine_steps = int(cfg.refine_steps)
            model.config["refine_steps"] = int(cfg.refine_steps)
        unit = _loss_unit(model.config["pos_scale"], model.config["axes"])
    kin = robot.to(dtype=cfg.dtype, device=dev)
    loss_mod = _IKLoss(model, kin, cfg, unit) if kind == "ik" else _FKLoss(model, cfg, unit)
    ddp = world > 1
    if ddp:
        from torch.nn.parallel import DistributedDataParallel  # noqa: PLC0415

        wrapped = DistributedDataParallel(
            loss_mod, device_ids=[dev.index or 0] if dev.type == "cuda" else None)
    else:
        wrapped = loss_mod
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, elapsed0, samples = 0, 0.0, 0
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        step, elapsed0 = int(state["step"]), float(state["elapsed_s"])
        samples = int(state.get("samples", 0))
    # Each rank its own stream; a resumed run continues on new streams (never repeats one).
    g = generator(cfg.seed * 1_000_003 + 7919 * (rank + 1) + 104_729 * step)
    pose_target = kind == "ik" and model.target == "pose"

    batch = _batches(robot, kind, cfg, g, pose_target)

    history = History(config=dict(cfg.to_dict(), kind=kind, world_size=world))
    history.metric = "train_loss_m2"

    def checkpoint(elapsed):
        if out is None or rank != 0:
            return
        save(model, out, extra={"train_state": {
            "optimizer": opt.state_dict(), "step": step, "elapsed_s": elapsed,
            "samples": samples, "config": cfg.to_dict(), "world_size": world}}, robot=robot)

    say(f"difik train {kind} {robot.name}: {cfg.minutes:g} min budget, "
        f"{sum(p.numel() for p in model.parameters())} parameters, batch {cfg.batch_size} x "
        f"{world} rank(s), {torch.get_num_threads()} thread(s), device {dev}"
        + (f", resumed at step {step} ({elapsed0:.0f} s)" if state is not None else ""))
    bar = _progress_bar(rank, progress, log, budget, elapsed0, f"train {kind} {robot.name}",
                        say)
    t0 = time.perf_counter() - elapsed0
    last_ckpt = last_log = time.perf_counter()
    run_loss, run_n = 0.0, 0
    line_loss, line_n, last_loss = 0.0, 0, math.nan  # since the last plain line
    flag = torch.zeros(2, dtype=torch.float64, device=dev)
    model.train()
    while True:
        elapsed = time.perf_counter() - t0
        if ddp:  # rank 0's clock for everyone: the same schedule, the same number of steps
            import torch.distributed as dist  # noqa: PLC0415

            flag[0] = elapsed if rank == 0 else 0.0
            dist.broadcast(flag, src=0)
            elapsed = float(flag[0])
        if elapsed >= budget:
            break
        lr = cfg.lr * lr_factor(elapsed / budget, cfg.warmup, cfg.lr_final)
        for gr in opt.param_groups:
            gr["lr"] = lr
        obj, data_loss = wrapped(*batch())
        opt.zero_grad(set_to_none=True)
        obj.backward()
        opt.step()
        step += 1
        samples += int(cfg.batch_size) * world
        run_loss += float(data_loss)
        run_n += 1
        line_loss += float(data_loss)
        line_n += 1
        now = time.perf_counter()
        if now - last_log >= cfg.log_every_s:
            history.train_loss.append(run_loss / run_n)
            history.lr.append(lr)
            history.epoch_time_s.append(now - t0)
            bar.postfix(step=step, loss=f"{run_loss / run_n:.3g}", lr=f"{lr:.2g}")
            run_loss, run_n, last_log = 0.0, 0, now
        if bar.due():
            last_loss = line_loss / line_n
            bar.update(min(now - t0, budget), step=step, loss=f"{last_loss:.3g}",
                       lr=f"{lr:.2g}")
            line_loss, line_n = 0.0, 0
        else:
            bar.update(min(round(now - t0), round(budget)))
        if now - last_ckpt >= cfg.checkpoint_every_s:
            model.eval()
            checkpoint(now - t0)
            model.train()
            last_ckpt = now
    final = dict(step=step)
    if step:  # the loss since the last line (or the last line's), the last learning rate
        last_loss = line_loss / line_n if line_n else last_loss
        final.update(loss=f"{last_loss:.3g}", lr=f"{lr:.2g}")
    bar.close(min(round(time.perf_counter() - t0), round(budget)), **final)
    model.eval()
    history.train_time_s = min(time.perf_counter() - t0, max(budget, elapsed0))
    history.config.update(steps=step, samples=samples)
    checkpoint(max(budget, elapsed0))
    if kind == "ik":
        model.attach(robot)
    say(f"trained {step} steps, {samples} samples in {history.train_time_s:.0f} s"
        + (f"; checkpoint {os.fspath(out)}" if out is not None and rank == 0 else ""))
    return model, history


def held_out_report(model, robot, n: int = 2000, seed: int = EVAL_SEED) -> dict:
    """Figures of a trained model on ``n`` held-out samples drawn with ``seed``.

    IK: with and without the built-in Gauss-Newton steps (when it has some), the answer's mean,
    median and p90 position [mm] and rotation [deg] errors, inside-limits fraction, the fraction
    within 10 mm / 2 deg, the mean over all K hypotheses, and the diversity (mean pairwise joint
    distance [rad] among the hypotheses that each reach the target within 10 mm / 2 deg).
    FK: position MAE/median [mm], rotation mean/median [deg], linear/angular Jacobian relative
    errors.
    """
    if isinstance(model, FKNet):
        m = evaluate_fk(model, robot, n=n, seed=seed)
        return {"n": m.n, "pos_mae_mm": 1e3 * m.pos_mae, "pos_median_mm": 1e3 * m.pos_median,
                "pos_max_mm": 1e3 * m.pos_max,
                "rot_mean_deg": None if m.rot_mean is None else math.degrees(m.rot_mean),
                "rot_median_deg": None if m.rot_median is None else math.degrees(m.rot_median),
                "jac_rel": m.jac_rel, "jac_rel_angular": m.jac_rel_angular}
    from .data import ik_targets  # noqa: PLC0415
    from .metrics import hypothesis_report  # noqa: PLC0415

    targets = ik_targets(robot, n, seed, model.target)
    rows = {}
    for steps in sorted({0, model.refine_steps}):
        rows[f"steps_{steps}"] = hypothesis_report(model, robot, targets, steps=steps)
    return rows


def format_report(report: dict, kind: str) -> str:
    """Human-readable lines of :func:`held_out_report`."""
    if kind == "fk":
        r = report
        rot = "" if r["rot_mean_deg"] is None else (f", rotation mean {r['rot_mean_deg']:.3f} "
                                                    f"deg (median {r['rot_median_deg']:.3f})")
        ang = "" if r["jac_rel_angular"] is None else \
            f", angular {100 * r['jac_rel_angular']:.2f}%"
        return (f"held-out FK ({r['n']} configurations, seed {EVAL_SEED}): position MAE "
                f"{r['pos_mae_mm']:.3f} mm (median {r['pos_median_mm']:.3f}, max "
                f"{r['pos_max_mm']:.2f}){rot}; Jacobian rel. error linear "
                f"{100 * r['jac_rel']:.2f}%{ang}")
    lines = []
    for key, r in report.items():
        div = r["diversity_rad"]
        if div is not None and math.isfinite(div):
            div = f"diversity {div:.3f} rad"
        elif r["K"] < 2:
            div = "diversity n/a (one hypothesis per target)"
        else:  # hypothesis_report's NaN: no target with two good hypotheses to compare
            div = (f"diversity n/a (no target has two of its {r['K']} hypotheses within 10 mm "
                   f"& 2 deg)")
        if r.get("target", "pose") == "position":  # no rotation to report
            rot, good, all_rot = "position targets", "10 mm", ""
        else:
            rot = (f"rotation mean {r['rot_mean_deg']:.3f} deg / median "
                   f"{r['rot_median_deg']:.3f} / p90 {r['rot_p90_deg']:.3f}")
            good, all_rot = "10 mm & 2 deg", f" / {r['all_rot_mean_deg']:.3f} deg"
        lines.append(
            f"held-out IK ({r['n']} targets, seed {EVAL_SEED}), {r['steps']} built-in "
            f"Gauss-Newton steps: answer position mean {r['pos_mean_mm']:.3f} mm / median "
            f"{r['pos_median_mm']:.3f} / p90 {r['pos_p90_mm']:.3f}; {rot}; inside limits "
            f"{100 * r['inside_limits']:.1f}%; within {good} {100 * r['within_10mm_2deg']:.1f}%; "
            f"all {r['K']} hypotheses: mean {r['all_pos_mean_mm']:.3f} mm{all_rot}, "
            f"{r['good_per_target']:.2f} within {good} per target, {div}")
    return "\n".join(lines)
