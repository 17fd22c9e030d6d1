"""IK as a differentiable layer: the gradient of an IK answer with respect to its targets.

The solvers run without autograd; when a target (or ``q_ref``) requires grad, the returned ``q`` is
passed through :func:`attach`, whose forward returns ``q*`` unchanged and whose backward applies
the implicit function theorem *at the returned solution*: no unrolled iterations, one small
batched linear solve per target. This is the one place the rule is written down.

The residual of a term (one frame's target) is the solvers' own error, in the base frame::

    pose:      e = [p_t - p(q);  log(R_t R(q)^T)]   (6,)  rows [v; w], like the Jacobian
    position:  e = p_t - p(q)                        (3,)

so ``de/dq = -J`` (the geometric Jacobian, rows ``[v; w]``). A change of the target's rotation
``dR_t = [dw]_x R_t`` (``dw`` in the base frame) changes ``e`` by ``dw``; a change of its position
by ``dp``. Gradients are returned for the 4x4 entries of the target through the map
``dT -> dx = (dp, dw)`` with ``[dw]_x = asym(dR_t R_t^T)`` (the derivative of ``log(R_t' R_t^T)`` at
``R_t' = R_t``; for an unreached target, the derivative of the actual residual): on tangent
perturbations (``R_t + dR_t`` still a rotation) this is exactly the chain rule; the 16 entries are
not independent, and on the other directions it is the first-order extension of ``log``. A
composed function whose target is built from a parameter (a twist, a quaternion, a network's 6D
output) therefore gets the exact derivative. A reached target's answer is treated as an exact
solution: the rule does not depend on the residual left inside the tolerances.

Let ``F`` be the free joints at the answer: continuous joints, and bounded joints not on a bound
(within ``active_tol``). Joints on a bound are held: their gradient is zero (the active set of the
answer; the derivative is the one-sided one that keeps them there). Rows are weighted like the
solver's cost (``W``: the rotation rows by ``rot_weight``), ``Jw = W J``.

1. *Reached target, no* ``q_ref`` (``reached`` is the solver's truthful ``success``): the
   minimum-norm rule that the solver's own local step follows::

       dq_F = Jw_F^+ W de,     i.e.  dq = J_F^+ [dp; dw],     position targets  dq = J_vF^+ dp

   For a redundant arm the solutions near ``q*`` form a manifold; this picks the smallest joint
   change (the first-order step of a warm-started re-solve). With more rows than free joints it is
   the weighted least-squares change. ``Jw_F^+`` is ``Jw_F^T (Jw_F Jw_F^T)^-1`` where that exists,
   else the SVD pseudo-inverse (rank-deficient Jacobians included).

2. *Target not reached* (no ``q_ref``, or ``q_ref`` with an unreached target: both solvers then
   return a least-squares answer): the derivative of the least-squares answer by the implicit
   function theorem on its first-order condition ``G(q, T) = d/dq_F 1/2 |W e|^2 = 0``::

       H_FF dq_F = -dG/dT dT,    H = d^2/dq^2 1/2 |W e|^2 = Jw^T Jw - sum_k (W e)_k d^2(W e)_k/dq^2

   with the curvature terms (second derivatives of the FK, by autograd through difik's kernel).
   ``H_FF^+`` is a pseudo-inverse with relative cutoff ``sqrt(eps)``: where the least-squares
   answers form a manifold too, the minimum-norm change is returned. For the CasADi solver the
   cost is its own (``residual="chordal"``: ``|p - p_t|^2 + w^2 / 2 |R - R_t|_F^2``).

3. *With* ``q_ref``, *reached*: the answer is (a local)
   ``argmin 1/2 |q - q_ref|^2 s.t. e(q, T) = 0`` (``solve_casadi(..., q_ref=)``, and the tracking
   mode of the numerical solve). Its derivative is
   the KKT sensitivity, curvature included. The multiplier is estimated at the returned ``q`` by
   least squares from stationarity, ``d_F + A_F^T lam = 0`` with ``d = q - q_ref`` (continuous
   joints wrapped) and ``A = de/dq = -J``; then, over the free joints::

       [H   A^T] [dq ]   [dq_ref - d(A^T lam)/dT dT]
       [A   0  ] [dlam] = [-de/dT dT               ],     H = I + d^2(lam^T e)/dq^2

   The backward solves the (symmetric) transposed system ``K [u; v] = [g; 0]`` for the incoming
   gradient ``g``: ``dL/dq_ref = u`` and ``dL/dT = -d/dT (u^T A^T lam + v^T e)``.

Cost of the backward: case 1 is one ``fk_and_jacobian`` pass and one batched M x M Cholesky solve
(an SVD pseudo-inverse where the Jacobian is rank-deficient, and in float32);
cases 2 and 3 add ``dof`` double-backward passes through the FK for the Hessian. Nothing runs in
the forward pass, and the solvers only call :func:`attach` when something requires grad.

Several frames: ``terms`` is a list, one entry per frame target, stacked into one residual; the
rule is the same with ``J`` the stacked Jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import InputTypeError, InvalidArgumentError, ShapeError
from ..geometry import log_so3

_KINDS = ("pose", "position")
_RESIDUALS = ("log", "chordal")


@dataclass(frozen=True)
class Term:
    """One frame's target in the residual.

    Attributes:
        frame: the frame (link) name, or None for the robot's end effector.
        kind: ``"pose"`` (target ``(*batch, 4, 4)``) or ``"position"`` (target ``(*batch, 3)`` [m]).
        target: the target tensor, in the robot's dtype and device (it may require grad).
        weight: the weight of the term's rows: a number for all of them, or a pair
            ``(position weight, rotation weight [m/rad])``; the solver's ``rot_weight`` is
            ``(1.0, rot_weight)``.
    """

    frame: str | None
    kind: str
    target: torch.Tensor
    weight: float | tuple = 1.0

    @property
    def rows(self) -> int:
        return 6 if self.kind == "pose" else 3


def _as_term(t) -> Term:
    if isinstance(t, Term):
        term = t
    else:
        try:
            term = Term(*t)
        except TypeError as exc:
            raise InputTypeError("a term is a difik.ik.implicit.Term or a tuple (frame, kind, "
                                 f"target[, weight]), got {t!r}") from exc
    if term.kind not in _KINDS:
        raise InvalidArgumentError(f"term kind must be 'pose' or 'position', got {term.kind!r}")
    if not isinstance(term.target, torch.Tensor):
        raise InputTypeError(f"a term's target must be a tensor, got {type(term.target).__name__}")
    w = term.weight
    pair = tuple(w) if isinstance(w, (tuple, list)) else (w, w)
    if len(pair) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                 and math.isfinite(v) and v > 0 for v in pair):
        raise InvalidArgumentError(f"a term's weight must be a number > 0 or a pair (position, "
                                   f"rotation) of them, got {w!r}")
    return Term(term.frame, term.kind, term.target, (float(pair[0]), float(pair[1])))


def _fk_and_jacobian(robot, q, frame):
    from .com import fk_and_jacobian

    return fk_and_jacobian(robot, q, frame)


def _fk(robot, q, frame):
    from .com import fk

    return fk(robot, q, frame)


class _Plan:
    """What the backward needs besides tensors: the robot, the terms, which rows were reached."""

    def __init__(self, robot, terms, reached, residual, active_tol, has_q_ref):
        self.robot, self.terms, self.reached = robot, terms, reached
        self.residual, self.active_tol, self.has_q_ref = residual, active_tol, has_q_ref


def attach(robot, q: torch.Tensor, terms, reached, q_ref: torch.Tensor | None = None,
           residual: str = "log", active_tol: float | None = None) -> torch.Tensor:
    """Return ``q`` (the solver's answer) carrying the implicit gradient w.r.t. the targets.

    Args:
        robot: the :class:`difik.Robot` that was solved for.
        q: ``(*batch, dof)`` the answer (its own graph, if any, is dropped).
        terms: a list of :class:`Term` or tuples ``(frame, kind, target, weight)``; each target
            ``(*batch, 4, 4)`` or ``(*batch, 3)`` with the answer's batch shape.
        reached: ``(*batch,)`` bool, the solver's ``success``: which rule applies (module
            docstring).
        q_ref: optional ``(dof,)`` or ``(*batch, dof)`` reference: the answer is the closest
            solution to it (KKT rule); gradients flow to it too.
        residual: the least-squares cost of unreached targets: ``"log"`` (the numerical solver's
            ``|dp|^2 + w^2 |log(R_t R^T)|^2``) or ``"chordal"`` (the CasADi solver's
            ``|dp|^2 + w^2 / 2 |R_t - R|_F^2``).
        active_tol: a bounded joint this close to a bound [rad or m] is held (zero gradient).
            Default 1e-8 in float64, 1e-5 in float32.

    Returns:
        ``(*batch, dof)``: equal to ``q``; differentiable w.r.t. every target and ``q_ref``.

    Raises:
        ShapeError: a target or ``q_ref`` whose batch shape is not ``q``'s.
        InvalidArgumentError, InputTypeError: a bad term, ``residual`` or ``active_tol``.
    """
    if residual not in _RESIDUALS:
        raise InvalidArgumentError(f"residual must be one of {_RESIDUALS}, got {residual!r}")
    terms = [_as_term(t) for t in terms]
    if not terms:
        raise InvalidArgumentError("attach needs at least one term")
    q = robot.as_q(q, "q").detach()
    batch, dof = tuple(q.shape[:-1]), robot.dof
    n = math.prod(batch)
    targets = []
    for t in terms:
        tail = (4, 4) if t.kind == "pose" else (3,)
        if tuple(t.target.shape) != batch + tail:
            raise ShapeError("target", tuple(t.target.shape),
                             f"{batch + tail} (the answer's batch shape {batch} + {tail})")
        targets.append(t.target.to(dtype=robot.dtype, device=robot.device).reshape(n, *tail))
    reached = torch.as_tensor(reached, device=robot.device).to(torch.bool)
    if tuple(reached.shape) != batch:
        raise ShapeError("reached", tuple(reached.shape), f"{batch}")
    qr = None
    if q_ref is not None:
        qr = robot.as_q(q_ref, "q_ref")
        try:
            shape = torch.broadcast_shapes(tuple(qr.shape[:-1]), batch)
        except RuntimeError:
            shape = None
        if shape != batch:
            raise ShapeError("q_ref", tuple(qr.shape), f"({dof},) or {batch + (dof,)}")
        qr = qr.expand(*batch, dof).reshape(n, dof)
    if active_tol is None:
        active_tol = 1e-8 if robot.dtype == torch.float64 else 1e-5
    if isinstance(active_tol, bool) or not isinstance(active_tol, (int, float)) or not (
            active_tol >= 0 and math.isfinite(active_tol)):
        raise InvalidArgumentError(f"active_tol must be a finite number >= 0, got {active_tol!r}")
    plan = _Plan(robot, [Term(t.frame, t.kind, None, t.weight) for t in terms],
                 reached.reshape(n), residual, float(active_tol), qr is not None)
    out = _Implicit.apply(plan, q.reshape(n, dof), qr, *targets)
    return out.reshape(*batch, dof)


class _Implicit(torch.autograd.Function):
    @staticmethod
    def forward(ctx, plan, q, q_ref, *targets):
        ctx.plan = plan
        ctx.save_for_backward(q, q_ref, *targets)
        return q.clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        q, q_ref, *targets = ctx.saved_tensors
        plan = ctx.plan
        n = q.shape[0]
        need_t = ctx.needs_input_grad[3:]
        need_ref = ctx.needs_input_grad[2]
        grad_t = [torch.zeros_like(t) if need else None for t, need in zip(targets, need_t)]
        grad_ref = torch.zeros_like(q) if need_ref else None
        if n == 0 or not (any(need_t) or need_ref):
            return (None, None, grad_ref, *grad_t)
        free = _free_joints(plan.robot, q, plan.active_tol)
        g = torch.where(free, g, 0.0)
        reached = plan.reached
        with torch.enable_grad():
            if plan.has_q_ref:
                idx = reached.nonzero().squeeze(-1)
                if idx.numel():
                    gt, gr = _kkt_backward(plan, q[idx], q_ref[idx], [t[idx] for t in targets],
                                           free[idx], g[idx])
                    _scatter(grad_t, gt, idx)
                    if grad_ref is not None:
                        grad_ref[idx] = gr
            else:
                idx = reached.nonzero().squeeze(-1)
                if idx.numel():
                    gt = _min_norm_backward(plan, q[idx], [t[idx] for t in targets], free[idx],
                                            g[idx])
                    _scatter(grad_t, gt, idx)
            idx = (~reached).nonzero().squeeze(-1)
            if idx.numel():
                gt = _least_squares_backward(plan, q[idx], [t[idx] for t in targets], free[idx],
                                             g[idx])
                _scatter(grad_t, gt, idx)
        return (None, None, grad_ref, *grad_t)


def _scatter(grads, parts, idx):
    for gsum, part in zip(grads, parts):
        if gsum is not None and part is not None:
            gsum[idx] = part.to(gsum.dtype)


def _free_joints(robot, q, tol):
    """``(R, dof)`` bool: continuous joints and bounded joints off their bounds by more than tol."""
    inside = (q > robot.lower + tol) & (q < robot.upper - tol)
    return robot.continuous | inside


def _residual(plan, q, targets, chordal=False, weighted=True):
    """The stacked residual ``(R, M)`` of every term at ``q (R, dof)`` (differentiable)."""
    parts = []
    for term, t in zip(plan.terms, targets):
        T = _fk(plan.robot, q, term.frame)
        wp, wr = term.weight if weighted else (1.0, 1.0)
        if term.kind == "position":
            parts.append(wp * (t - T[:, :3, 3]))
            continue
        ep = wp * (t[:, :3, 3] - T[:, :3, 3])
        if chordal:
            er = (wr * math.sqrt(0.5)) * (t[:, :3, :3] - T[:, :3, :3]).reshape(-1, 9)
        else:
            er = wr * _log_twice_differentiable(t[:, :3, :3] @ T[:, :3, :3].transpose(-1, -2))
        parts += [ep, er]
    return torch.cat(parts, -1)


#: Below this rotation angle [rad] the log is evaluated by its series (see below).
_SERIES_ANGLE = 1e-4


def _log_twice_differentiable(M):
    """``log_so3(M) (R, 3)`` with finite first and second derivatives at ``M = I`` too.

    ``log_so3`` goes through ``|vee(M - M^T)|``, whose autograd Hessian is 0/0 = NaN at the
    identity, where reached targets sit. Near it (angle below ``_SERIES_ANGLE``) the series
    ``log = (1 + |a|^2 / 6 + 3 |a|^4 / 40) a`` of ``a = vee(M - M^T) / 2 = sin(theta) axis`` is used
    (error ~theta^7, polynomial in the entries); elsewhere ``log_so3`` on inputs that keep the other
    branch finite (``torch.where`` would propagate a NaN of the branch it does not select)."""
    a = 0.5 * torch.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0],
                           M[:, 1, 0] - M[:, 0, 1]], -1)
    a2 = (a * a).sum(-1, keepdim=True)
    series = a * (1 + a2 / 6 + 0.075 * a2 * a2)
    with torch.no_grad():
        trace = M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]
        small = (a2.squeeze(-1) < _SERIES_ANGLE ** 2) & (trace > 1.0)
    if not bool(small.any()):
        return log_so3(M)
    far = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=M.dtype,
                       device=M.device)  # 90 degrees about x: a safe input for the other branch
    M_safe = torch.where(small[:, None, None], far, M)
    return torch.where(small[:, None], series, log_so3(M_safe))


def _jacobian(plan, q, weighted=True):
    """The stacked (weighted) Jacobian ``(R, M, dof)`` = ``-de/dq`` at ``q`` (no graph)."""
    rows = []
    with torch.no_grad():
        for term in plan.terms:
            J = _fk_and_jacobian(plan.robot, q, term.frame)[1]
            wp, wr = term.weight if weighted else (1.0, 1.0)
            if term.kind == "position":
                rows.append(wp * J[:, :3])
            else:
                rows += [wp * J[:, :3], wr * J[:, 3:]]
    return torch.cat(rows, -2)


def _leaves(targets):
    return [t.detach().requires_grad_(True) for t in targets]


def _min_norm_backward(plan, q, targets, free, g):
    """Rule 1: ``dq_F = Jw_F^+ W de``, so ``dL/dT = (dWe/dT)^T (Jw_F^+)^T g``."""
    Jw = _jacobian(plan, q) * free.unsqueeze(-2).to(q.dtype)
    y = _pinv_transpose_times(Jw, g, free)
    leaves = _leaves(targets)
    return torch.autograd.grad(_target_change(plan, leaves), leaves, y, allow_unused=True)


def _pinv_transpose_times(Jw, g, free):
    """``(Jw^+)^T g (R, M)`` for ``Jw (R, M, dof)`` (held columns zero) and ``g (R, dof)``.

    In float64, rows with at least M free joints use ``(Jw Jw^T)^-1 Jw g`` by Cholesky (exact when
    ``Jw`` has full row rank; ~10x faster than a batched SVD); the others, those whose Cholesky
    fails (rank-deficient), and float32 (where squaring the condition number costs too much)
    use the SVD pseudo-inverse."""
    M = Jw.shape[-2]
    Jg = (Jw @ g.unsqueeze(-1))  # (R, M, 1)
    if Jw.dtype == torch.float64:
        L, info = torch.linalg.cholesky_ex(Jw @ Jw.transpose(-1, -2))
        y = torch.cholesky_solve(Jg, L).squeeze(-1)
        d = L.diagonal(dim1=-2, dim2=-1).abs()
        # The Gram matrix squares the condition number: ill-conditioned rows (cond(Jw) above
        # ~1e3 by the Cholesky diagonal) go to the SVD, keeping the relative error near 1e-10.
        bad = (info != 0) | (free.sum(-1) < M) | ~torch.isfinite(y).all(-1) | (
            d.amin(-1) < 1e-3 * d.amax(-1))
    else:
        y = torch.empty(Jw.shape[:-1], dtype=Jw.dtype, device=Jw.device)
        bad = torch.ones(Jw.shape[0], dtype=torch.bool, device=Jw.device)
    if bool(bad.any()):
        idx = bad.nonzero().squeeze(-1)
        P = torch.linalg.pinv(Jw[idx])  # (k, dof, M)
        y[idx] = (P.transpose(-1, -2) @ g[idx].unsqueeze(-1)).squeeze(-1)
    return y


def _target_change(plan, leaves):
    """``W dx (R, M)`` as a function of the targets' entries, around their values: ``dx = (dp, dw)``
    with ``[dw]_x = asym(dR_t R_t^T)``, the derivative of ``log(R_t' R_t^T)`` at ``R_t' = R_t``.

    This is ``de/dT`` at a zero residual: it treats the answer as an exact solution, so the
    derivative does not depend on the residual left within the tolerances."""
    parts = []
    for term, t in zip(plan.terms, leaves):
        wp, wr = term.weight
        if term.kind == "position":
            parts.append(wp * t)
            continue
        R0 = t[:, :3, :3].detach()
        parts += [wp * t[:, :3, 3], wr * log_so3(t[:, :3, :3] @ R0.transpose(-1, -2))]
    return torch.cat(parts, -1)


def _hessian(G, q):
    """``(R, dof, dof)``: the rows' Hessians from their gradients ``G (R, dof)`` (rows independent,
    so one backward pass of ``G[:, i].sum()`` gives row i of every row's Hessian)."""
    cols = [torch.autograd.grad(G[:, i].sum(), q, retain_graph=True)[0]
            for i in range(G.shape[1])]
    return torch.stack(cols, -2)


def _masked(H, free):
    """Zero the held joints' rows and columns of ``H (R, dof, dof)``."""
    f = free.to(H.dtype)
    return H * f.unsqueeze(-1) * f.unsqueeze(-2)


def _least_squares_backward(plan, q, targets, free, g):
    """Rule 2: IFT on ``G = d/dq 1/2 |We|^2 = 0``: ``dL/dT = -(dG/dT)^T H_FF^+ g``."""
    leaves = _leaves(targets)
    ql = q.detach().requires_grad_(True)
    e = _residual(plan, ql, leaves, chordal=plan.residual == "chordal")
    cost = 0.5 * (e * e).sum()
    G = torch.autograd.grad(cost, ql, create_graph=True)[0]
    H = _masked(_hessian(G, ql).detach(), free)
    rtol = math.sqrt(torch.finfo(q.dtype).eps)
    u = (torch.linalg.pinv(H, rtol=rtol, hermitian=True) @ g.unsqueeze(-1)).squeeze(-1)
    out = torch.autograd.grad(G, leaves, -u, allow_unused=True)
    return out


def _kkt_backward(plan, q, q_ref, targets, free, g):
    """Rule 3: the KKT sensitivity of ``min 1/2 |q - q_ref|^2 s.t. e(q, T) = 0``."""
    robot = plan.robot
    dof = robot.dof
    d = q - q_ref
    d = torch.where(robot.continuous, torch.remainder(d + math.pi, 2 * math.pi) - math.pi, d)
    fm = free.to(q.dtype)
    A = -_jacobian(plan, q, weighted=False) * fm.unsqueeze(-2)  # (R, M, dof) = de/dq, free cols
    d = d * fm
    lam = -(torch.linalg.pinv(A.transpose(-1, -2)) @ d.unsqueeze(-1)).squeeze(-1)  # (R, M)
    leaves = _leaves(targets)
    ql = q.detach().requires_grad_(True)
    e = _residual(plan, ql, leaves, weighted=False)
    Gq = torch.autograd.grad((lam.detach() * e).sum(), ql, create_graph=True)[0]  # A^T lam
    Hc = _hessian(Gq, ql).detach()
    eye = torch.eye(dof, dtype=q.dtype, device=q.device)
    H = _masked(Hc, free) + eye  # identity on held joints decouples them (their g is 0)
    M = A.shape[1]
    K = torch.cat([torch.cat([H, A.transpose(-1, -2)], -1),
                   torch.cat([A, torch.zeros(A.shape[0], M, M, dtype=q.dtype, device=q.device)],
                             -1)], -2)
    rhs = torch.cat([g, torch.zeros(g.shape[0], M, dtype=g.dtype, device=g.device)], -1)
    sol, info = torch.linalg.solve_ex(K, rhs.unsqueeze(-1))
    bad = (info != 0) | ~torch.isfinite(sol).all(-1).all(-1)
    if bool(bad.any()):  # a singular KKT system (rank-deficient J): the minimum-norm solution
        sol = torch.where(bad[:, None, None],
                          torch.linalg.pinv(K, hermitian=True) @ rhs.unsqueeze(-1), sol)
    sol = sol.squeeze(-1)
    u, v = sol[:, :dof] * fm, sol[:, dof:]
    s = (Gq * u).sum() + (e * v).sum()
    gt = torch.autograd.grad(s, leaves, allow_unused=True)
    gt = [None if x is None else -x for x in gt]
    return gt, u
