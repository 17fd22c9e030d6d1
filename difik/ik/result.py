"""The result of every IK solver, with success recomputed from the returned ``q``."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..geometry import pose_errors


@dataclass
class IKResult:
    """Solutions of a batch of IK problems.

    Attributes:
        q: ``(*batch, dof)`` the best configuration found per target, always inside the joint
            limits (continuous joints wrapped to [-pi, pi)).
        success: ``(*batch,)`` bool, True only when ``q`` meets both tolerances *and* the limits,
            as recomputed by forward kinematics of the returned ``q`` (with
            ``rotation="best_effort"`` the rotation is reported, not judged; with several frames
            every frame must meet them).
        pos_err: ``(*batch,)`` position error of ``q`` [m]; ``(*batch, F)`` for several frames.
        rot_err: ``(*batch,)`` rotation error of ``q`` [rad]; zeros for position-only targets;
            ``(*batch, F)`` for several frames.
        iterations: ``(*batch,)`` iterations the solver spent on the winning seed.
        pos_tol, rot_tol: the tolerances ``success`` was judged with [m, rad].
        status: solver-specific status per target (IPOPT's return status), or None.
        time_s: wall time of the whole call [s].
        min_distance: ``(*batch,)`` the least clearance of ``q`` [m] over the checked collision
            pairs (negative: penetration) when the solve kept collisions out (``world=``,
            ``self_collision=True``), else None; ``success`` then requires ``>= margin``.
    """

    q: torch.Tensor
    success: torch.Tensor
    pos_err: torch.Tensor
    rot_err: torch.Tensor
    iterations: torch.Tensor
    pos_tol: float = 1e-5
    rot_tol: float = 1e-4
    status: list | None = None
    time_s: float = 0.0
    extra: dict = field(default_factory=dict)
    min_distance: torch.Tensor | None = None

    @property
    def success_rate(self) -> float:
        return float(self.success.float().mean()) if self.success.numel() else 0.0

    def __repr__(self) -> str:
        n = self.success.numel()
        return (f"IKResult({int(self.success.sum())}/{n} succeeded at {self.pos_tol:g} m / "
                f"{self.rot_tol:g} rad, max pos_err {float(self.pos_err.max()) if n else 0:.2e} m, "
                f"time {self.time_s:.3f} s)")


def evaluate(robot, target, kind: str, q: torch.Tensor, pos_tol: float, rot_tol: float,
             limit_tol: float = 0.0, *, frames=None, kinds=None, best=None):
    """Errors and the truthful success flag of ``q`` for ``target`` (validated by ``as_target``).

    Args:
        target: ``(*batch, 4, 4)`` / ``(*batch, 3)``, or for several frames a dict
            ``{frame: target}`` with ``frames`` (its keys, in order) and ``kinds`` (per frame).
        kind: "pose", "position" (one frame) or "frames".
        best: per frame, whether its rotation is best effort (not judged; still reported).

    Returns:
        ``(pos_err, rot_err, success)``: errors ``(*batch,)``, or ``(*batch, F)`` for several
        frames (in ``frames`` order); ``success (*batch,)`` needs every frame within
        ``pos_tol`` (and ``rot_tol`` for judged rotations) and ``q`` inside the limits.
    """
    with torch.no_grad():
        inside = robot.within_limits(q, tol=limit_tol)
        finite = torch.isfinite(q).all(-1)
        if frames is None:
            T = robot.fk(q)
            if kind == "pose":
                pos_err, rot_err = pose_errors(target, T)
            else:
                pos_err = (T[..., :3, 3] - target).norm(dim=-1)
                rot_err = torch.zeros_like(pos_err)
            judged = not (best and best[0])
            success = (pos_err <= pos_tol) & inside & finite
            if judged:
                success &= rot_err <= rot_tol
            return pos_err, rot_err, success
        from .com import fk as frames_fk

        T = frames_fk(robot, q, list(frames))  # (*batch, F, 4, 4), the CoM's too
        pos, rot = [], []
        success = inside & finite
        for i, f in enumerate(frames):
            Ti = T[..., i, :, :]
            if kinds[i] == "pose":
                p, r = pose_errors(target[f], Ti)
            else:
                p = (Ti[..., :3, 3] - target[f]).norm(dim=-1)
                r = torch.zeros_like(p)
            success = success & (p <= pos_tol)
            if kinds[i] == "pose" and not (best and best[i]):
                success = success & (r <= rot_tol)
            pos.append(p)
            rot.append(r)
    return torch.stack(pos, -1), torch.stack(rot, -1), success
