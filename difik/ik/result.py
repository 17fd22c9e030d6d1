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
            as recomputed by forward kinematics of the returned ``q``.
        pos_err: ``(*batch,)`` position error of ``q`` [m].
        rot_err: ``(*batch,)`` rotation error of ``q`` [rad]; zeros for position-only targets.
        iterations: ``(*batch,)`` iterations the solver spent on the winning seed.
        pos_tol, rot_tol: the tolerances ``success`` was judged with [m, rad].
        status: solver-specific status per target (IPOPT's return status), or None.
        time_s: wall time of the whole call [s].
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

    @property
    def success_rate(self) -> float:
        return float(self.success.float().mean()) if self.success.numel() else 0.0

    def __repr__(self) -> str:
        n = self.success.numel()
        return (f"IKResult({int(self.success.sum())}/{n} succeeded at {self.pos_tol:g} m / "
                f"{self.rot_tol:g} rad, max pos_err {float(self.pos_err.max()) if n else 0:.2e} m, "
                f"time {self.time_s:.3f} s)")


def evaluate(robot, target: torch.Tensor, kind: str, q: torch.Tensor, pos_tol: float,
             rot_tol: float, limit_tol: float = 0.0):
    """Errors and the truthful success flag of ``q`` for ``target`` (validated by ``as_target``).

    Returns ``(pos_err, rot_err, success)``, each ``(*batch,)``.
    """
    with torch.no_grad():
        T = robot.fk(q)
        if kind == "pose":
            pos_err, rot_err = pose_errors(target, T)
        else:
            pos_err = (T[..., :3, 3] - target).norm(dim=-1)
            rot_err = torch.zeros_like(pos_err)
        inside = robot.within_limits(q, tol=limit_tol)
        finite = torch.isfinite(q).all(-1)
        success = (pos_err <= pos_tol) & (rot_err <= rot_tol) & inside & finite
    return pos_err, rot_err, success
