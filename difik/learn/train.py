"""Training the learned FK and IK models against the robot's chain.

Both use the same loop: Adam, an ``ExponentialLR`` decay of the learning rate by ``gamma`` per
epoch (with ``max_time_s``: a cosine over that time budget instead, see ``_fit``), mini-batches of a fixed dataset (``batch_size=None``: full batch), the training and
validation loss recorded every epoch in a :class:`History`, and a tqdm bar in a terminal or a
notebook, plain lines to stderr elsewhere (every 30 s and at the end; ``progress=False`` turns
both off).

Losses (both in [m^2], so that a position-only loss is exactly ``torch.nn.MSELoss``):

- a position target: the mean squared error over the coordinates that vary (a planar arm's x, y);
- a pose target: ``(sum_axes dp^2 + rot_scale^2 ||R - R_t||_F^2) / (n_axes + 9)``, the MSE over
  the position and the 9 rotation entries scaled by ``rot_scale`` [m]. ``||dR||_F^2`` is about
  ``2 theta^2``, so the default ``rot_scale = 0.2`` m weighs 10 mm like 0.035 rad (2 degrees).

The FK net learns from ``robot.fk`` of sampled configurations (optionally also from
``robot.jacobian``: Sobolev training); a pose net's objective regresses the raw 6D output on the
target's first two columns (see ``_fk_sample_loss``), the recorded losses are those of its actual
output. The IK net learns *through* the differentiable ``robot.fk``: its loss is the error of
``robot.fk(model(target))`` against the target, so no IK dataset is needed, and any of a redundant
arm's solutions is as good as another (optionally a pseudo-Huber of it: ``robust_delta``).

Speed: the training is compute-bound in the MLP. On a CPU shared with other jobs, two OpenMP
threads that wait on each other run many times slower than one: ``torch.set_num_threads(1)`` then
(the library never changes the thread count itself).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import torch
from torch.func import jacfwd, vmap

from ..errors import InvalidArgumentError
from ..geometry import as_target, skew
from . import progress as _progress
from .data import fk_data, generator, ik_targets, position_normalisation, split_indices
from .models import FKNet, IKNet, target_error

# --------------------------------------------------------------------------------------------
# Options and history
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FKConfig:
    """Options of :func:`train_fk`. The defaults train a Panda pose net in under 4 minutes on one
    free CPU core (measured: 205 s, one thread), to 5.4 mm position MAE, 1.5 degrees median
    rotation error and 2.8% linear-Jacobian error on held-out configurations.

    Attributes:
        output: ``"pose"`` (``(*batch, 4, 4)``) or ``"position"`` (``(*batch, 3)``); None picks
            pose for robots with >= 6 joints and position otherwise (fewer joints cannot reach
            arbitrary orientations; the planar and 5-joint study arms are position tasks).
        hidden: hidden-layer widths. activation: see ``difik.learn.models.ACTIVATIONS``; keep a
            smooth one (silu, tanh) when the Jacobian matters: ReLU nets have piecewise-constant
            Jacobians.
        n_samples: size of the fixed dataset (configurations sampled inside the limits).
        val_fraction: held out for the validation loss.
        epochs, batch_size (None: full batch), lr, gamma (learning-rate decay per epoch).
        jacobian_weight: weight of the Jacobian (Sobolev) term; 0 turns it off. The term is the
            mean squared difference between the net's autograd Jacobian and ``robot.jacobian``
            (linear rows of the active coordinates; for pose nets also the angular rows, scaled
            by ``rot_scale``), on ``jacobian_fraction`` of each batch.
        noise_std: [m] Gaussian noise on the training positions (validation stays exact).
        rot_scale: [m] weight of rotation against position errors (module docstring).
        seed: data, split, initialisation and shuffling.
        dtype: of the network and the training kinematics.
        max_time_s: the training's wall-time budget [s]: the learning rate then follows a
            cosine over it (from ``lr`` to ``lr * gamma ** epochs``), and the run stops after
            the epoch that passes it (None: run every epoch, ``gamma`` per epoch).
    """

    output: str | None = None
    hidden: tuple = (256, 256, 256)
    activation: str = "silu"
    n_samples: int = 200_000
    val_fraction: float = 0.05
    epochs: int = 75
    batch_size: int | None = 1024
    lr: float = 3e-3
    gamma: float = 0.96
    jacobian_weight: float = 0.0
    jacobian_fraction: float = 0.25
    noise_std: float = 0.0
    rot_scale: float = 0.2
    seed: int = 0
    dtype: torch.dtype = torch.float32
    max_time_s: float | None = None


@dataclass(frozen=True)
class IKConfig:
    """Options of :func:`train_ik`. The defaults train a Panda pose net in under 5 minutes on one
    free CPU core (measured: 271 s, one thread), to a held-out median error of 12 mm / 2.6
    degrees (K = 1: 16 mm / 3.3 degrees in 168 s), always inside the limits.

    Attributes:
        target: ``"pose"`` or ``"position"``; None: pose for robots with >= 6 joints, else
            position (and the kind of ``targets`` when those are given).
        hidden, activation: the MLP (the planar study: ``hidden=(12, 24)``, ``"relu"``).
        max_angle: [rad] bound every revolute/continuous joint to ``[-max_angle, max_angle]``
            (intersected with its limits) by a scaled tanh. None: joints with limits are still
            bounded by them (a scaled tanh), continuous joints have no output activation.
        n_hypotheses: K outputs per target, trained winner-takes-all (the best of K gets the
            loss, the others ``wta_epsilon`` of it so that none is left untrained); the model
            returns the best, ``model.hypotheses(target)`` all K.
        wta_epsilon: see above.
        robust_delta: [m] None: the loss is the squared error (MSE). A length: the pseudo-Huber
            loss ``delta^2 (sqrt(1 + e / delta^2) - 1)`` of each target's squared error ``e``,
            quadratic below ``delta`` and linear above, so that the few targets the net cannot
            fit (near a change of solution branch) do not dominate the gradient. ``history`` keeps
            reporting the MSE.
        n_samples: targets sampled as FK of random configurations (when no ``targets`` given).
        val_fraction, epochs, batch_size, lr, gamma, rot_scale, seed, dtype, max_time_s:
            as in :class:`FKConfig`.
    """

    target: str | None = None
    hidden: tuple = (256, 256, 256, 256)
    activation: str = "silu"
    max_angle: float | None = None
    n_hypotheses: int = 8
    wta_epsilon: float = 0.05
    robust_delta: float | None = 0.02
    n_samples: int = 200_000
    val_fraction: float = 0.05
    epochs: int = 50
    batch_size: int | None = 1024
    lr: float = 2e-3
    gamma: float = 0.95
    rot_scale: float = 0.2
    seed: int = 0
    dtype: torch.dtype = torch.float32
    max_time_s: float | None = None


@dataclass
class History:
    """Per-epoch record of a training run.

    Attributes:
        train_loss: mean training loss per epoch [m^2] (the data term; for IK the best
            hypothesis' error).
        val_loss: validation loss after each epoch [m^2] (data term only; NaN without a
            validation set).
        initial_val_loss: the validation loss before the first step.
        val_metric: ``metric`` on the validation set after each epoch.
        metric: its name: ``"val_pos_mae_m"`` (FK) or ``"val_pos_median_m"`` (IK).
        lr: learning rate used in each epoch. epoch_time_s: wall time at the end of each epoch.
        train_time_s: total wall time [s]. stopped_early: ``max_time_s`` ended the run.
        config: the options it ran with (a dict).
    """

    train_loss: list = field(default_factory=list)
    val_loss: list = field(default_factory=list)
    initial_val_loss: float = float("nan")
    val_metric: list = field(default_factory=list)
    metric: str = ""
    lr: list = field(default_factory=list)
    epoch_time_s: list = field(default_factory=list)
    train_time_s: float = 0.0
    stopped_early: bool = False
    config: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.train_loss)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def replace_config(cls, config, overrides):
    """``config`` (default ``cls()``) with ``overrides`` applied; refuses another type and
    unknown option names, listing the options."""
    if config is None:
        config = cls()
    elif not isinstance(config, cls):
        raise InvalidArgumentError(f"config must be a {cls.__name__}, got {type(config).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise InvalidArgumentError(
            f"unknown option(s) {', '.join(unknown)} for {cls.__name__}; the options are: "
            f"{', '.join(sorted(names))}")
    return dataclasses.replace(config, **overrides)


def _config(cls, config, overrides):
    cfg = replace_config(cls, config, overrides)
    for name in ("epochs", "n_samples"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise InvalidArgumentError(f"{name} must be an integer >= 1, got {v!r}")
    if cfg.batch_size is not None and (int(cfg.batch_size) != cfg.batch_size or
                                       cfg.batch_size < 1):
        raise InvalidArgumentError(f"batch_size must be None or an integer >= 1, "
                                   f"got {cfg.batch_size!r}")
    if not (cfg.lr > 0 and math.isfinite(cfg.lr)):
        raise InvalidArgumentError(f"lr must be > 0, got {cfg.lr}")
    if not 0 < cfg.gamma <= 1:
        raise InvalidArgumentError(f"gamma must be in (0, 1], got {cfg.gamma}")
    if cfg.rot_scale < 0:
        raise InvalidArgumentError(f"rot_scale must be >= 0 [m], got {cfg.rot_scale}")
    if cfg.dtype not in (torch.float32, torch.float64):
        raise InvalidArgumentError(f"dtype must be torch.float32 or torch.float64, not {cfg.dtype}")
    return cfg


def _jsonable(cfg) -> dict:
    d = dataclasses.asdict(cfg)
    d["dtype"] = str(cfg.dtype).replace("torch.", "")
    d["hidden"] = list(cfg.hidden)
    return d


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def _fit(model, batch_loss, evaluate, n_train: int, cfg, progress: bool, desc: str,
         metric: str, history: History) -> History:
    """Adam over mini-batches of ``range(n_train)``.

    The learning rate: without ``max_time_s``, ``ExponentialLR`` by ``gamma`` per epoch. With
    ``max_time_s``, it follows the *time* budget instead, at every step: a cosine from ``lr``
    at the start to ``lr * gamma ** epochs`` (the exponential schedule's final value) when
    ``max_time_s`` or the last epoch is reached, whichever comes first (progress =
    ``max(elapsed / max_time_s, steps / total_steps)``), so a short budget still ends with a
    small learning rate instead of stopping at a large one.

    ``batch_loss(idx) -> (objective, data_loss)``; ``evaluate() -> (val_loss, val_metric)``.
    """
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    timed = cfg.max_time_s is not None
    sched = None if timed else torch.optim.lr_scheduler.ExponentialLR(opt, gamma=cfg.gamma)
    final = float(cfg.gamma) ** int(cfg.epochs)
    shuffle = generator(cfg.seed + 2)
    bs = n_train if cfg.batch_size is None else min(int(cfg.batch_size), n_train)
    steps_per_epoch = -(-n_train // bs)
    total_steps = steps_per_epoch * int(cfg.epochs)
    history.metric = metric
    t0 = time.perf_counter()
    model.eval()
    with torch.no_grad():
        history.initial_val_loss = evaluate()[0]
    t0 = time.perf_counter()  # the budget is the training's, not the first evaluation's
    mode = ("bar" if _progress.interactive() else "lines") if progress else "off"
    every = _progress.LINE_EVERY_S if not timed else min(_progress.LINE_EVERY_S,
                                                         cfg.max_time_s / 6)
    bar = _progress.Progress(int(cfg.epochs), desc=desc, unit="epoch", mode=mode,
                             every_s=every, leave=False)
    label, unit = metric_label(metric)
    step = 0
    figures = {}
    for epoch in range(int(cfg.epochs)):
        model.train()
        perm = torch.randperm(n_train, generator=shuffle) if bs < n_train else torch.arange(n_train)
        total, count = 0.0, 0
        lr = opt.param_groups[0]["lr"]
        for s in range(0, n_train, bs):
            if timed:
                prog = max((time.perf_counter() - t0) / cfg.max_time_s, step / total_steps)
                lr = cfg.lr * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi *
                                                                         min(prog, 1.0))))
                for g in opt.param_groups:
                    g["lr"] = lr
            idx = perm[s:s + bs]
            objective, data_loss = batch_loss(idx)
            opt.zero_grad(set_to_none=True)
            objective.backward()
            opt.step()
            step += 1
            total += float(data_loss) * len(idx)
            count += len(idx)
        if sched is not None:
            sched.step()
        model.eval()
        with torch.no_grad():
            val_loss, val_metric = evaluate()
        history.train_loss.append(total / count)
        history.val_loss.append(val_loss)
        history.val_metric.append(val_metric)
        history.lr.append(lr)
        history.epoch_time_s.append(time.perf_counter() - t0)
        el = time.perf_counter() - t0
        figures = {"time": f"{el:.{0 if el >= 10 else 1}f} s", "train": f"{total / count:.3g}",
                   "val": f"{val_loss:.3g}", label: f"{val_metric:.3g}{unit}"}
        bar.update(epoch + 1, **figures)
        if timed and time.perf_counter() - t0 > cfg.max_time_s:
            history.stopped_early = len(history) < cfg.epochs
            break
    bar.close(len(history), **figures)
    history.train_time_s = time.perf_counter() - t0
    return history


def metric_label(metric: str) -> tuple[str, str]:
    """``(label, unit)`` of a metric name: its unit suffix split off (``"val_pos_median_m"`` ->
    ``("val_pos_median", " m")``), so that the bar shows ``val_pos_median=0.012 m``."""
    for suffix, unit in (("_m2", " m^2"), ("_mm", " mm"), ("_m", " m"), ("_rad", " rad"),
                         ("_deg", " deg")):
        if metric.endswith(suffix) and len(metric) > len(suffix):
            return metric[:-len(suffix)], unit
    return metric, ""


def _loss_unit(scale, axes) -> float:
    """The optimiser sees the loss divided by the squared size of the data (mean of the position
    std^2 over the active axes), so its values are O(1) for every robot: Adam's epsilon would
    otherwise damp the steps once a loss in m^2 gets tiny."""
    return float(sum(scale[a] ** 2 for a in axes) / len(axes))


def _device(robot, device):
    return robot.device if device is None else torch.device(device)


# --------------------------------------------------------------------------------------------
# FK
# --------------------------------------------------------------------------------------------


def _fk_sample_loss(model, q, pos, rot, axes, rot_scale, raw: bool = False):
    """Per-sample FK data loss (module docstring).

    ``raw=True`` (the training objective of pose nets) compares the raw 6D output with the
    target's first two columns instead of the Gram-Schmidt rotation with the whole matrix,
    weighted 9/6 so that it is ``||dR||_F^2`` near the solution: a plain regression whose target
    vectors have unit norm, which keeps the 6D output well scaled (Gram-Schmidt's derivative is
    ``1/|a|``; left free, ``|a|`` drifts and the rotation's Jacobian with it).
    """
    idx = model.axes_idx
    if model.output == "pose" and raw:
        p, r6 = model.raw(q)
        dp = (p - pos)[..., idx]
        dr = r6 - torch.cat([rot[..., :, 0], rot[..., :, 1]], -1)
        return ((dp * dp).sum(-1) + 1.5 * rot_scale ** 2 * (dr * dr).sum(-1)) / (len(axes) + 9)
    out = model(q)
    if model.output == "pose":
        dp = (out[..., :3, 3] - pos)[..., idx]
        dR = (out[..., :3, :3] - rot).flatten(-2)
        return ((dp * dp).sum(-1) + rot_scale ** 2 * (dR * dR).sum(-1)) / (len(axes) + 9)
    dp = (out - pos)[..., idx]
    return (dp * dp).mean(-1)


def _fk_jacobian_loss(model, q, J, rot, axes, rot_scale):
    """Mean squared difference between the net's autograd Jacobian (forward mode, vectorised,
    differentiable: it is trained through) and the chain's ``J (B, 6, dof)``.

    Pose nets: the linear rows, and the derivatives of the raw 6D output against those of the
    target's first two columns, ``d R[:, c] / dq_i = ([w_i]_x R)[:, c]`` (weighted like the data
    term). Matching the derivative of the raw output (a plain regression) trains well; matching the
    Gram-Schmidt rotation's angular velocity directly stalls the rotation at a constant.
    """
    idx = model.axes_idx
    if model.output == "pose":
        dp, dr6 = vmap(jacfwd(model.raw))(q)  # (B, 3, dof), (B, 6, dof)
        dv = dp[:, idx] - J[:, :3][:, idx]
        dR_true = skew(J[:, 3:].transpose(1, 2)) @ rot[:, None]  # (B, dof, 3, 3): [w_i]x R
        d6_true = torch.cat([dR_true[..., :, 0], dR_true[..., :, 1]], -1).transpose(1, 2)
        dr = dr6 - d6_true
        n = (len(axes) + 9) * J.shape[-1]
        return ((dv * dv).flatten(1).sum(-1) +
                1.5 * rot_scale ** 2 * (dr * dr).flatten(1).sum(-1)) / n
    dv = vmap(jacfwd(model))(q)[:, idx] - J[:, :3][:, idx]
    return (dv * dv).flatten(1).mean(-1)


def train_fk(robot, config: FKConfig | None = None, *, progress: bool = True, device=None,
             **overrides) -> tuple[FKNet, History]:
    """Train a neural FK for ``robot``: ``(model, history)``.

    Args:
        robot: a :class:`difik.Robot`; labels come from its ``fk`` (and ``jacobian``).
        config: an :class:`FKConfig`; ``overrides`` replace its fields
            (``train_fk(robot, epochs=10, jacobian_weight=1.0)``).
        progress: show a tqdm bar (a terminal or a notebook); where stderr is neither (a log
            file, CI), plain lines there instead: one every 30 s and the last epoch's figures.
            False: nothing.
        device: where to train (default: the robot's); the robot is moved with ``robot.to``.

    Returns:
        ``model``: an :class:`FKNet` in eval mode, on ``device``, in ``config.dtype``, with
        ``model(q (*batch, dof))`` -> ``(*batch, 4, 4)`` or ``(*batch, 3)``; ``history``: a
        :class:`History`. Measure it on held-out data with :func:`difik.learn.evaluate_fk`.
    """
    cfg = _config(FKConfig, config, overrides)
    output = cfg.output or ("pose" if robot.dof >= 6 else "position")
    if output not in ("pose", "position"):
        raise InvalidArgumentError(f"output must be 'pose', 'position' or None, got {output!r}")
    if not 0 < cfg.jacobian_fraction <= 1:
        raise InvalidArgumentError(f"jacobian_fraction must be in (0, 1], "
                                   f"got {cfg.jacobian_fraction}")
    if cfg.jacobian_weight < 0:
        raise InvalidArgumentError(f"jacobian_weight must be >= 0, got {cfg.jacobian_weight}")
    dev = _device(robot, device)
    use_jac = cfg.jacobian_weight > 0
    data = fk_data(robot.to(device=dev), int(cfg.n_samples), cfg.seed, jacobian=use_jac)
    tr_idx, va_idx = split_indices(len(data), cfg.val_fraction, cfg.seed)
    kw = dict(dtype=cfg.dtype, device=dev)
    train, val = data.subset(tr_idx.to(dev)).to(**kw), data.subset(va_idx.to(dev)).to(**kw)
    # The task coordinates come from the clean positions: noise must not turn a planar arm's
    # constant z into a coordinate to learn.
    offset, scale, axes = position_normalisation(train.position)
    if cfg.noise_std > 0:  # noise on the training positions' task coordinates only
        noise = torch.randn(train.position.shape, generator=generator(cfg.seed + 1),
                            dtype=torch.float64)
        noise[:, [i for i in range(3) if i not in axes]] = 0.0
        train.position = train.position + (cfg.noise_std * noise).to(**kw)
    torch.manual_seed(cfg.seed)
    model = FKNet(joint_types=robot.joint_types, lower=robot.lower.tolist(),
                  upper=robot.upper.tolist(), hidden=cfg.hidden, activation=cfg.activation,
                  output=output, axes=axes, pos_offset=offset, pos_scale=scale,
                  robot_name=robot.name, fingerprint=robot.fingerprint).to(**kw)
    n_jac = lambda b: max(1, int(round(b * cfg.jacobian_fraction)))  # noqa: E731

    unit = _loss_unit(scale, axes)

    def batch_loss(idx):
        idx = idx.to(dev)
        q, pos, rot = train.q[idx], train.position[idx], train.rotation[idx]
        objective = _fk_sample_loss(model, q, pos, rot, axes, cfg.rot_scale, raw=True).mean()
        if output == "pose":  # the recorded loss is the one of the model's own output
            with torch.no_grad():
                data_loss = _fk_sample_loss(model, q, pos, rot, axes, cfg.rot_scale).mean()
        else:
            data_loss = objective.detach()
        if use_jac:
            m = n_jac(len(idx))
            jl = _fk_jacobian_loss(model, q[:m], train.jacobian[idx[:m]], rot[:m], axes,
                                   cfg.rot_scale).mean()
            objective = objective + cfg.jacobian_weight * jl
        return objective / unit, data_loss

    def evaluate():
        if len(val) == 0:
            return float("nan"), float("nan")
        losses, errs = [], []
        for s in range(0, len(val), 8192):
            q, pos, rot = val.q[s:s + 8192], val.position[s:s + 8192], val.rotation[s:s + 8192]
            losses.append(_fk_sample_loss(model, q, pos, rot, axes, cfg.rot_scale))
            errs.append((model.position(q) - pos).norm(dim=-1))
        return float(torch.cat(losses).mean()), float(torch.cat(errs).mean())

    history = History(config=_jsonable(dataclasses.replace(cfg, output=output)))
    _fit(model, batch_loss, evaluate, len(train), cfg, progress, f"train_fk {robot.name}",
         "val_pos_mae_m", history)
    model.eval()
    return model, history


# --------------------------------------------------------------------------------------------
# IK
# --------------------------------------------------------------------------------------------


def train_ik(robot, config: IKConfig | None = None, *, targets=None, val_targets=None,
             progress: bool = True, device=None, **overrides) -> tuple[IKNet, History]:
    """Train a neural IK for ``robot`` through its differentiable FK: ``(model, history)``.

    Self-supervised: the loss is the error of ``robot.fk(model(target))`` against ``target``
    (module docstring), so it needs targets only, no IK solutions.

    Args:
        robot: a :class:`difik.Robot`.
        config: an :class:`IKConfig`; ``overrides`` replace its fields
            (``train_ik(robot, hidden=[12, 24], max_angle=None, lr=0.01, epochs=1000,
            gamma=0.995, batch_size=None)``).
        targets: ``(N, 4, 4)`` poses or ``(N, 3)`` positions to train on (default: FK of
            ``n_samples`` random configurations); split by ``val_fraction`` unless
            ``val_targets`` is given.
        val_targets: the validation targets (same kind), or None.
        progress, device: as in :func:`train_fk`.

    Returns:
        ``model``: an :class:`IKNet` (eval mode, ``config.dtype``, on ``device``, the robot
        attached) with ``model(target)`` -> ``(*batch, dof)`` inside the limits; ``history``.
    """
    cfg = _config(IKConfig, config, overrides)
    if int(cfg.n_hypotheses) != cfg.n_hypotheses or cfg.n_hypotheses < 1:
        raise InvalidArgumentError(f"n_hypotheses must be an integer >= 1, got {cfg.n_hypotheses}")
    if not 0 <= cfg.wta_epsilon <= 1:
        raise InvalidArgumentError(f"wta_epsilon must be in [0, 1], got {cfg.wta_epsilon}")
    if cfg.robust_delta is not None and not cfg.robust_delta > 0:
        raise InvalidArgumentError(f"robust_delta must be None or > 0 [m], got {cfg.robust_delta}")
    dev = _device(robot, device)
    kw = dict(dtype=cfg.dtype, device=dev)
    kin = robot.to(dtype=cfg.dtype, device=dev)  # the training kinematics
    if targets is None:
        kind = cfg.target or ("pose" if robot.dof >= 6 else "position")
        if kind not in ("pose", "position"):
            raise InvalidArgumentError(f"target must be 'pose', 'position' or None, got {kind!r}")
        all_t = ik_targets(robot.to(device=dev), int(cfg.n_samples), cfg.seed, kind)
    else:
        all_t, kind = as_target(targets, robot.dtype, dev, "targets")
        if cfg.target is not None and cfg.target != kind:
            raise InvalidArgumentError(f"target={cfg.target!r} but the targets given are {kind}s")
        all_t = all_t.reshape(-1, *all_t.shape[-2:]) if kind == "pose" else all_t.reshape(-1, 3)
    if val_targets is None:
        tr_idx, va_idx = split_indices(all_t.shape[0], cfg.val_fraction, cfg.seed)
        train, val = all_t[tr_idx.to(dev)].to(**kw), all_t[va_idx.to(dev)].to(**kw)
    else:
        val, vkind = as_target(val_targets, robot.dtype, dev, "val_targets")
        if vkind != kind:
            raise InvalidArgumentError(f"val_targets are {vkind}s but targets are {kind}s")
        train = all_t.to(**kw)
        val = (val.reshape(-1, 4, 4) if kind == "pose" else val.reshape(-1, 3)).to(**kw)
    pos = train[:, :3, 3] if kind == "pose" else train
    offset, scale, axes = position_normalisation(pos)
    torch.manual_seed(cfg.seed)
    model = IKNet(joint_types=robot.joint_types, lower=robot.lower.tolist(),
                  upper=robot.upper.tolist(), hidden=cfg.hidden, activation=cfg.activation,
                  target=kind, axes=axes, pos_offset=offset, pos_scale=scale,
                  max_angle=cfg.max_angle, n_hypotheses=cfg.n_hypotheses,
                  rot_scale=cfg.rot_scale, robot_name=robot.name,
                  fingerprint=robot.fingerprint).to(**kw)
    K = model.n_hypotheses
    unit = _loss_unit(scale, axes)

    def errors(t):
        hyp = model.hypotheses(t)  # (B, K, dof)
        tt = t[:, None] if kind == "pose" else t[:, None, :]
        return target_error(kin, hyp, tt, axes, cfg.rot_scale)  # (B, K)

    def robust(e):
        if cfg.robust_delta is None:
            return e
        d2 = cfg.robust_delta ** 2
        return d2 * (torch.sqrt(1 + e / d2) - 1)

    def batch_loss(idx):
        err = errors(train[idx.to(dev)])
        best = err.min(-1).values
        objective = robust(best).mean()
        if K > 1 and cfg.wta_epsilon > 0:
            objective = (1 - cfg.wta_epsilon) * objective + cfg.wta_epsilon * robust(err).mean()
        return objective / unit, best.mean().detach()

    def evaluate():
        if val.shape[0] == 0:
            return float("nan"), float("nan")
        losses, perr = [], []
        for s in range(0, val.shape[0], 8192):
            t = val[s:s + 8192]
            err = errors(t)
            best = err.argmin(-1)
            losses.append(err.gather(-1, best[:, None]).squeeze(-1))
            q = torch.gather(model.hypotheses(t), 1,
                             best[:, None, None].expand(-1, 1, robot.dof)).squeeze(1)
            p = kin.fk(q)[:, :3, 3]
            perr.append((p - (t[:, :3, 3] if kind == "pose" else t)).norm(dim=-1))
        return float(torch.cat(losses).mean()), float(torch.cat(perr).median())

    history = History(config=_jsonable(dataclasses.replace(cfg, target=kind)))
    _fit(model, batch_loss, evaluate, train.shape[0], cfg, progress, f"train_ik {robot.name}",
         "val_pos_median_m", history)
    model.eval()
    model.attach(robot.to(device=dev))
    return model, history
