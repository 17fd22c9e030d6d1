"""The step rule of the array backends, written once: the task error, the projected damped
least-squares (Levenberg-Marquardt) step, and the damping's update after a trial.

Every loop that solves targets outside CasADi takes its step from here: the PyTorch LM of
large CUDA batches (:mod:`difik.ik.numerical`), the PyTorch penalty loop of collision-aware
solves on CUDA and of the Tracker (:mod:`difik.ik.clearance_torch`), the numpy penalty loop of
collision-aware solves on the CPU (:mod:`difik.ik.clearance`) and the learned IK's built-in
refinement (``IKNet.gauss_newton``). The SX loops (the CPU solver and the Tracker's tick) take
theirs from :mod:`difik.ik.sx_math`, the same rule in CasADi SX; ``tests/test_lm.py`` pins the
backends to each other.

The step of a row at ``q`` with weighted residual ``r`` (target minus model) and Jacobian
``A`` (``r(q + dq) ~ r - A dq``)::

    dq = argmin |r - A dq|^2 + lam |dq|^2 over the free joints

where a joint on a bound of its box ``[lo, hi]`` whose descent direction ``g = A^T r`` points
out of the box is held (its column dropped): a projected, active-set step. The step's infinity
norm is then capped at ``max_step``, keeping its direction.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..geometry import log_so3

#: Below this many rows the torch step uses batched LAPACK (few ops); from it on, the
#: structure-of-arrays Cholesky (many ops, each streaming over all rows), ~5x faster on large
#: batches.
SOA_MIN_ROWS = 1024


# --------------------------------------------------------------------------------------------
# The task error
# --------------------------------------------------------------------------------------------


def pose_error(T, p_target, R_target=None):
    """``[p_t - p; log(R_t R^T)] (R, 6)`` of poses ``T (R, 4, 4)`` against ``p_target (R, 3)``
    and ``R_target (R, 3, 3)``, or ``p_t - p (R, 3)`` without a rotation [m, rad]: the residual
    in the Jacobian's convention (rows ``[v; w]``, base-aligned), so ``e(q + dq) ~ e - J dq``."""
    ep = p_target - T[:, :3, 3]
    if R_target is None:
        return ep
    return torch.cat([ep, log_so3(R_target @ T[:, :3, :3].transpose(-1, -2))], -1)


def task_rows(robot, q, frames, targets, weights, rot_weight):
    """Stacked weighted task error ``(R, m)`` and Jacobian ``(R, m, dof)`` of rows ``q`` for
    per-row targets ``targets[i]``: ``(R, 4, 4)`` poses or ``(R, 3)`` positions of
    ``frames[i]`` (None: the end effector); rows ``[w (p_t - p); w w_r log(R_t R^T)]``."""
    es, Js = [], []
    for f, t, w in zip(frames, targets, weights):
        T, J = robot.fk_and_jacobian(q) if f is None else robot.fk_and_jacobian(q, frame=f)
        if t.shape[-1] == 3 and t.dim() == 2:
            es.append(w * pose_error(T, t))
            Js.append(w * J[:, :3])
        else:
            e = pose_error(T, t[:, :3, 3], t[:, :3, :3])
            es.append(torch.cat([w * e[:, :3], w * rot_weight * e[:, 3:]], -1))
            Js.append(torch.cat([w * J[:, :3], w * rot_weight * J[:, 3:]], -2))
    return torch.cat(es, -1), torch.cat(Js, -2)


# --------------------------------------------------------------------------------------------
# The step (torch)
# --------------------------------------------------------------------------------------------


def held(q, g, lo, hi):
    """Joints on a bound of ``[lo, hi]`` whose descent direction ``g`` points outward (a bool
    mask like ``q``; an infinite bound holds nothing)."""
    return ((q <= lo) & (g < 0)) | ((q >= hi) & (g > 0))


def step(A, r, lam, q, lo, hi, max_step):
    """The projected damped least-squares step ``(R, dof)`` of every row (module docstring).

    ``A (R, m, dof)``, ``r (R, m)``, ``lam (R,)``, ``q (R, dof)``, bounds ``lo``/``hi``
    broadcastable to ``q`` (``-inf``/``inf`` where a joint is free: a continuous one). The
    smaller system is solved: ``(A A^T + lam I) y = r, dq = A^T y`` (m x m) when m <= dof, else
    ``(A^T A + lam I) dq = A^T r`` (dof x dof); both give the same dq.
    """
    R, m, dof = A.shape
    g = (A.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
    h = held(q, g, lo, hi)
    if bool(h.any()):
        A = A * (~h).to(A.dtype).unsqueeze(-2)
        g = g.masked_fill(h, 0.0)
    if R >= SOA_MIN_ROWS:
        dq = _solve_soa(A, r, g, lam).t()
    elif m <= dof:
        M = A @ A.transpose(-1, -2)
        M.diagonal(dim1=-2, dim2=-1).add_(lam[:, None])
        dq = (A.transpose(-1, -2) @ torch.linalg.solve(M, r.unsqueeze(-1))).squeeze(-1)
    else:
        H = A.transpose(-1, -2) @ A
        H.diagonal(dim1=-2, dim2=-1).add_(lam[:, None])
        dq = torch.linalg.solve(H, g.unsqueeze(-1)).squeeze(-1)
    return cap(dq, max_step)


def cap(dq, max_step):
    """``dq`` scaled so that its largest entry is at most ``max_step`` (direction kept; torch
    or numpy)."""
    if not math.isfinite(max_step):
        return dq
    if isinstance(dq, np.ndarray):
        big = np.abs(dq).max(-1, keepdims=True)
        return dq * (max_step / np.maximum(big, max_step))
    big = dq.abs().amax(-1, keepdim=True)
    return dq * (max_step / big.clamp_min(max_step))


def _solve_soa(A, r, g, lam):
    """The damped least-squares step in structure-of-arrays layout: ``(dof, R)``.

    Rows last, so every op streams over all rows; a batched matmul or LAPACK call on thousands
    of 6x7 matrices is several times slower on the CPU.
    """
    R, m, dof = A.shape
    if m <= dof:
        Jn = A.permute(2, 1, 0).contiguous()  # (dof, m, R)
        M = Jn[0, :, None] * Jn[0, None, :]  # (m, m, R) = sum over joints of J_i J_i^T
        for i in range(1, dof):
            M.addcmul_(Jn[i, :, None], Jn[i, None, :])
        M.diagonal(dim1=0, dim2=1).add_(lam[:, None])
        y = _cholesky_solve_soa(M, r.t())
        return (Jn * y.unsqueeze(0)).sum(1)
    Jm = A.permute(1, 2, 0).contiguous()  # (m, dof, R)
    H = Jm[0, :, None] * Jm[0, None, :]  # (dof, dof, R) = sum over error rows
    for k in range(1, m):
        H.addcmul_(Jm[k, :, None], Jm[k, None, :])
    H.diagonal(dim1=0, dim2=1).add_(lam[:, None])
    return _cholesky_solve_soa(H, g.t())


def _cholesky_solve_soa(A, b):
    """Solve ``A x = b`` for SPD ``A (k, k, R)`` (lower triangle read), ``b (k, R)`` -> ``(k, R)``.

    Unrolled Cholesky ``A = L L^T`` on ``(R,)`` vectors, then the two triangular solves.
    """
    k = A.shape[0]
    L = [[None] * k for _ in range(k)]
    inv = [None] * k  # 1 / L_jj
    for j in range(k):
        for i in range(j, k):
            s = A[i, j]
            for p in range(j):
                s = torch.addcmul(s, L[i][p], L[j][p], value=-1.0)
            if i == j:
                inv[j] = s.rsqrt()
            else:
                L[i][j] = s * inv[j]
    y = [None] * k
    for i in range(k):
        s = b[i]
        for p in range(i):
            s = torch.addcmul(s, L[i][p], y[p], value=-1.0)
        y[i] = s * inv[i]
    x = [None] * k
    for i in reversed(range(k)):
        s = y[i]
        for p in range(i + 1, k):
            s = torch.addcmul(s, L[p][i], x[p], value=-1.0)
        x[i] = s * inv[i]
    return torch.stack(x)


# --------------------------------------------------------------------------------------------
# The step (numpy: the CPU penalty loop's normal equations)
# --------------------------------------------------------------------------------------------


def step_normal(H, b, lam, q, lo, hi, max_step):
    """The same step from the normal equations: ``H = A^T A (R, dof, dof)``, ``b = A^T r
    (R, dof)`` (numpy float64; the penalty loop sums them over the task and the clearance
    hinges), ``(H + lam I) dq = b`` with the held joints' rows and columns replaced by the
    identity's."""
    n = H.shape[-1]
    eye = np.eye(n)
    H = H + lam[:, None, None] * eye
    h = held(q, b, lo, hi)
    if h.any():
        f = (~h).astype(np.float64)
        H = H * f[:, :, None] * f[:, None, :] + (1 - f)[:, :, None] * eye
        b = b * f
    return cap(np.linalg.solve(H, b[..., None])[..., 0], max_step)


# --------------------------------------------------------------------------------------------
# The damping
# --------------------------------------------------------------------------------------------

#: The range of the damping factor mu; a row whose mu reaches MU_MAX is stuck.
MU_MIN, MU_MAX = 1e-12, 1e3
#: A step "makes progress" when it lowers the cost by this fraction; a row that makes none for
#: ``PATIENCE`` iterations in a row is stalled (in a local minimum, often against a limit).
PROGRESS = 0.05
PATIENCE = 6


def damping_update(accept, mu, down=3.0, up=4.0):
    """``mu / down`` where the trial was accepted, ``mu * up`` where not, inside
    ``[MU_MIN, MU_MAX]`` (torch or numpy)."""
    if isinstance(mu, np.ndarray):
        return np.where(accept, np.maximum(mu / down, MU_MIN), np.minimum(mu * up, MU_MAX))
    return torch.where(accept, (mu / down).clamp_min(MU_MIN), (mu * up).clamp_max(MU_MAX))
