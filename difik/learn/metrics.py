"""Error figures of learned models against the chain.

- Position: Euclidean error [m] (mean = the MAE, median, max) and the mean absolute error per
  coordinate [m].
- Rotation: the angle of ``R_true^T R`` [rad] (:func:`difik.geometry.rotation_error`).
- Jacobian: between a model's own autograd Jacobian and the chain's (difik's convention, rows
  [v; w]): the mean squared difference of the entries and the relative Frobenius error
  ``||J_model - J||_F / ||J||_F`` per configuration, averaged. For position nets only the linear
  rows of the coordinates the net predicts count (a planar arm: the x and y rows).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch.func import jacfwd, vmap

from ..errors import InvalidArgumentError, ShapeError
from ..geometry import rotation_error
from .data import ik_targets, sample_configurations


def position_errors(p: torch.Tensor, p_true: torch.Tensor) -> dict:
    """Position errors of ``p`` against ``p_true`` (both ``(N, 3)`` [m]).

    Returns ``{"mae": mean Euclidean error, "median", "max", "mae_xyz": [mean |dx|, |dy|, |dz|]}``.
    """
    if p.shape != p_true.shape or p.shape[-1] != 3:
        raise ShapeError("p", tuple(p.shape), f"{tuple(p_true.shape)} with 3 coordinates last")
    d = (p - p_true).reshape(-1, 3).double()
    e = d.norm(dim=-1)
    return {"mae": float(e.mean()), "median": float(e.median()), "max": float(e.max()),
            "mae_xyz": [float(v) for v in d.abs().mean(0)]}


def jacobian_errors(J: torch.Tensor, J_true: torch.Tensor) -> dict:
    """``{"mse": mean of (J - J_true)^2 over all entries, "rel_frobenius": mean over the batch of
    ||J - J_true||_F / ||J_true||_F}`` for Jacobians ``(N, rows, dof)`` (or one ``(rows, dof)``)."""
    if J.shape != J_true.shape:
        raise ShapeError("J", tuple(J.shape), f"{tuple(J_true.shape)} (as J_true)")
    d = (J - J_true).double()
    if d.dim() == 2:
        d, J_true = d[None], J_true[None]
    num = d.flatten(1).norm(dim=-1)
    den = J_true.double().flatten(1).norm(dim=-1).clamp_min(1e-300)
    return {"mse": float((d * d).mean()), "rel_frobenius": float((num / den).mean())}


def model_jacobian(model, q: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
    """The autograd Jacobian of an FK model, in difik's convention.

    ``model`` maps ``q (*batch, dof)`` to positions ``(*batch, 3)`` or poses ``(*batch, 4, 4)``
    (any callable that also accepts one unbatched ``(dof,)``). Returns ``(*batch, 3, dof)`` for a
    position model and ``(*batch, 6, dof)`` rows [v; w] for a pose model, ``w_i = vee(dR/dq_i
    R^T)``. Forward mode (``jacfwd``) vectorised over the batch with ``vmap``; with
    ``create_graph=True`` the result stays differentiable (the Jacobian-supervised training
    backpropagates through it).
    """
    if q.dim() == 0:
        raise ShapeError("q", tuple(q.shape), "(*batch, dof)")
    batch, dof = q.shape[:-1], q.shape[-1]
    qf = q.reshape(-1, dof)

    def one(qi):
        out = model(qi)
        return out, out

    with torch.set_grad_enabled(create_graph or torch.is_grad_enabled()):
        dout, out = vmap(jacfwd(one, has_aux=True))(qf)
    if not create_graph:
        dout, out = dout.detach(), out.detach()
    if out.shape[1:] == (3,):
        J = dout  # (B, 3, dof)
    elif out.shape[1:] == (4, 4):
        v = dout[:, :3, 3, :]
        W = torch.einsum("bijk,blj->bkil", dout[:, :3, :3, :], out[:, :3, :3])  # dR_k R^T
        W = 0.5 * (W - W.transpose(-1, -2))
        w = torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1).transpose(1, 2)
        J = torch.cat([v, w], 1)
    else:
        raise ShapeError("model(q)", tuple(out.shape), "(*batch, 3) or (*batch, 4, 4)")
    return J.reshape(*batch, J.shape[-2], dof)


@dataclass
class FKMetrics:
    """Errors of an FK model on ``n`` configurations.

    Attributes:
        pos_mae, pos_median, pos_max: Euclidean position error [m]; pos_mae_xyz: per coordinate.
        rot_mean, rot_median, rot_max: rotation error [rad] (pose nets; None for position nets).
        jac_mse, jac_rel: linear-Jacobian mean squared error [m^2/rad^2] and relative Frobenius
            error over the rows of the coordinates the net predicts.
        jac_mse_angular, jac_rel_angular: the same for the angular rows (pose nets, else None).
    """

    n: int
    pos_mae: float
    pos_median: float
    pos_max: float
    pos_mae_xyz: list
    rot_mean: float | None
    rot_median: float | None
    rot_max: float | None
    jac_mse: float
    jac_rel: float
    jac_mse_angular: float | None
    jac_rel_angular: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def _chunks(n: int, size: int):
    for s in range(0, n, size):
        yield slice(s, min(n, s + size))


def evaluate_fk(model, robot, q: torch.Tensor | None = None, n: int = 10000,
                seed: int = 12345, chunk: int = 4096) -> FKMetrics:
    """Errors of the FK ``model`` against ``robot`` on ``q`` (default: ``n`` configurations drawn
    with ``seed``, a seed the training never uses by default: held-out data)."""
    if q is None:
        q = sample_configurations(robot, n, seed)
    q = robot.as_q(q).reshape(-1, robot.dof)
    ref = next(model.buffers(), None)
    mdev = ref.device if ref is not None else q.device
    axes = list(getattr(model, "config", {}).get("axes", [0, 1, 2]))
    preds, Jms, Ts, Jts = [], [], [], []
    for sl in _chunks(q.shape[0], chunk):
        qi = q[sl]
        with torch.no_grad():
            T, Jt = robot.fk_and_jacobian(qi)
            out = model(qi.to(mdev))
        Jm = model_jacobian(model, qi.to(mdev))
        preds.append(out.detach().double().cpu()), Jms.append(Jm.double().cpu())
        Ts.append(T.double().cpu()), Jts.append(Jt.double().cpu())
    out, Jm, T, Jt = torch.cat(preds), torch.cat(Jms), torch.cat(Ts), torch.cat(Jts)
    pose = out.shape[1:] == (4, 4)
    pe = position_errors(out[:, :3, 3] if pose else out, T[:, :3, 3])
    je = jacobian_errors(Jm[:, axes], Jt[:, axes])
    rot = rotation_error(T[:, :3, :3], out[:, :3, :3]) if pose else None
    ja = jacobian_errors(Jm[:, 3:], Jt[:, 3:]) if pose else None
    return FKMetrics(
        n=q.shape[0], pos_mae=pe["mae"], pos_median=pe["median"], pos_max=pe["max"],
        pos_mae_xyz=pe["mae_xyz"],
        rot_mean=float(rot.mean()) if pose else None,
        rot_median=float(rot.median()) if pose else None,
        rot_max=float(rot.max()) if pose else None,
        jac_mse=je["mse"], jac_rel=je["rel_frobenius"],
        jac_mse_angular=ja["mse"] if pose else None,
        jac_rel_angular=ja["rel_frobenius"] if pose else None)


@dataclass
class IKMetrics:
    """Errors of an IK model's answers, judged by the robot's FK.

    Attributes:
        pos_median, pos_mean, pos_p95, pos_max: position error [m].
        rot_median, rot_mean, rot_p95: rotation error [rad] (zeros for position targets).
        within_limits: fraction of answers inside the robot's joint limits (should be 1.0).
        within_10mm_2deg: fraction with pos_err <= 10 mm and rot_err <= 2 degrees (IKFlow's
            figure of merit).
    """

    n: int
    pos_median: float
    pos_mean: float
    pos_p95: float
    pos_max: float
    rot_median: float
    rot_mean: float
    rot_p95: float
    within_limits: float
    within_10mm_2deg: float

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_ik(model, robot, targets: torch.Tensor | None = None, n: int = 10000,
                seed: int = 12345) -> IKMetrics:
    """Errors of the IK ``model``'s answers for ``targets`` (default: FK of ``n`` configurations
    drawn with ``seed``: held-out targets)."""
    kind = getattr(model, "target", "pose")
    if targets is None:
        targets = ik_targets(robot, n, seed, kind)
    else:  # the targets say (a plain callable has no .target)
        kind = "pose" if tuple(targets.shape[-2:]) == (4, 4) else "position"
    with torch.no_grad():
        q = model(targets).to(dtype=robot.dtype, device=robot.device)
        T = robot.fk(q)
    tg = targets.to(dtype=T.dtype, device=T.device)
    if kind == "pose":
        pos = (T[..., :3, 3] - tg[..., :3, 3]).norm(dim=-1)
        rot = rotation_error(tg[..., :3, :3], T[..., :3, :3])
    else:
        pos = (T[..., :3, 3] - tg).norm(dim=-1)
        rot = torch.zeros_like(pos)
    pos, rot = pos.flatten().double(), rot.flatten().double()
    if pos.numel() == 0:
        raise InvalidArgumentError("evaluate_ik needs at least one target")
    inside = robot.within_limits(q).flatten()
    good = (pos <= 0.010) & (rot <= math.radians(2.0))
    return IKMetrics(
        n=pos.numel(), pos_median=float(pos.median()), pos_mean=float(pos.mean()),
        pos_p95=float(torch.quantile(pos, 0.95)), pos_max=float(pos.max()),
        rot_median=float(rot.median()), rot_mean=float(rot.mean()),
        rot_p95=float(torch.quantile(rot, 0.95)), within_limits=float(inside.double().mean()),
        within_10mm_2deg=float(good.double().mean()))


def hypothesis_report(model, robot, targets: torch.Tensor, steps: int | None = None,
                      good_pos: float = 0.010, good_rot: float = math.radians(2.0)) -> dict:
    """Figures of an IK net's answers *and* of all its hypotheses for ``targets``.

    ``steps``: the built-in Gauss-Newton steps to use (None: the model's ``refine_steps``).
    Returns a dict: the answer's (best of K by FK) ``pos_{mean,median,p90}_mm``,
    ``rot_{mean,median,p90}_deg``, ``inside_limits`` and ``within_10mm_2deg`` fractions; over
    all K hypotheses ``all_pos_mean_mm``, ``all_rot_mean_deg``, ``all_inside_limits``; the mean
    number of hypotheses per target within ``good_pos`` [m] and ``good_rot`` [rad]
    (``good_per_target``), and the diversity ``diversity_rad``: the mean pairwise Euclidean
    joint distance [rad] between those good hypotheses, over the targets with at least two
    (NaN when none has two).
    """
    steps = model.refine_steps if steps is None else int(steps)
    with torch.no_grad():
        hyp = model.hypotheses(targets, steps=steps).to(dtype=robot.dtype, device=robot.device)
        q = model(targets, steps=steps).to(dtype=robot.dtype, device=robot.device)
        T = robot.fk(q)
        Th = robot.fk(hyp)
    tg = targets.to(dtype=T.dtype, device=T.device)
    pose = tg.shape[-2:] == (4, 4)

    def errs(TT, t):
        if pose:
            return ((TT[..., :3, 3] - t[..., :3, 3]).norm(dim=-1),
                    rotation_error(t[..., :3, :3], TT[..., :3, :3]))
        p = (TT[..., :3, 3] - t).norm(dim=-1)
        return p, torch.zeros_like(p)

    pos, rot = errs(T, tg)
    hp, hr = errs(Th, tg[:, None] if pose else tg[:, None, :])
    good = (hp <= good_pos) & (hr <= good_rot)  # (N, K)
    d = torch.cdist(hyp, hyp)  # (N, K, K)
    pair = good[:, :, None] & good[:, None, :]
    pair = pair & ~torch.eye(hyp.shape[1], dtype=torch.bool, device=hyp.device)
    n_pair = pair.sum((1, 2))
    has = n_pair > 0
    div = ((d * pair).sum((1, 2))[has] / n_pair[has]).mean() if bool(has.any()) else \
        torch.tensor(float("nan"))
    pos, rot = pos.double(), rot.double()
    deg = 180.0 / math.pi
    return {
        "n": int(pos.numel()), "steps": steps, "K": int(hyp.shape[1]),
        "target": "pose" if targets.shape[-2:] == (4, 4) else "position",
        "pos_mean_mm": 1e3 * float(pos.mean()), "pos_median_mm": 1e3 * float(pos.median()),
        "pos_p90_mm": 1e3 * float(torch.quantile(pos, 0.9)),
        "rot_mean_deg": deg * float(rot.mean()), "rot_median_deg": deg * float(rot.median()),
        "rot_p90_deg": deg * float(torch.quantile(rot, 0.9)),
        "inside_limits": float(robot.within_limits(q).double().mean()),
        "within_10mm_2deg": float(((pos <= good_pos) & (rot <= good_rot)).double().mean()),
        "all_pos_mean_mm": 1e3 * float(hp.double().mean()),
        "all_rot_mean_deg": deg * float(hr.double().mean()),
        "all_inside_limits": float(robot.within_limits(hyp).double().mean()),
        "good_per_target": float(good.double().sum(-1).mean()),
        "diversity_rad": float(div),
    }
