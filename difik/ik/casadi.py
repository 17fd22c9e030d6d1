"""CasADi/IPOPT inverse kinematics with hard joint limits: the optimal baseline.

The kinematics are difik's own symbolic chain (:mod:`difik.casadi_kinematics`, float64 constants
from the URDF, checked against Pinocchio). Every NLP has the joints ``q (dof,)`` as variables, the
joint limits as hard bounds, exact first and second derivatives from CasADi (IPOPT's default
``hessian_approximation = exact``), and the target (and ``q_ref``) as parameters ``p``, so each NLP
is built once per robot and target kind (:func:`build_casadi_ik`, cached) and reused for every
target.

Two problems, chosen by whether ``q_ref`` is given:

*Pose error* (no ``q_ref``)::

    min_q  |p(q) - p_t|^2 + w^2 / 2 |R(q) - R_t|_F^2      s.t.  lower <= q <= upper

For rotations ``1/2 |R - R_t|_F^2 = 3 - trace(R_t^T R) = 2 (1 - cos theta) ~ theta^2`` (``theta``
the rotation angle), so the cost is ``~ |dp|^2 + (w theta)^2``: ``w = rot_weight`` [m/rad] trades one
radian for ``w`` meters. It is evaluated as a sum of squares, not as ``3 - trace``, which cancels to
rounding noise (it goes negative, ~-1e-16) once the angle is below ~1e-8 rad. Position targets use
``|p(q) - p_t|^2`` alone. Starts are tried in order (``q0`` first when given, then random
configurations inside the limits from a fixed-seed generator) and the first answer that meets the
tolerances is returned; otherwise the lowest-cost answer over all starts. A start that already
meets the tolerances is not handed to IPOPT (whose barrier would move it along the solution set of a
redundant arm) but only refined, and kept (status ``"Start_Meets_Tolerances"``).

Every IPOPT answer is finished by a few Gauss-Newton steps on the same residual ``r(q)`` (cost
``|r|^2``; minimum-norm least-squares steps with CasADi's exact Jacobian, projected into the bounds,
kept only when the cost drops). The reason: on a redundant arm the solutions form a manifold, and
along it the barrier term ``-mu sum log(gap)`` has gradient and curvature both ``~ mu``, so IPOPT's
Newton step along the manifold stays ``O(gap)`` as ``mu -> 0`` and it wanders at ~1e-9 m instead
of converging (measured on Panda: 22-70% of solves hit ``max_iter`` at ``tol`` 1e-10..1e-12). IPOPT
therefore stops at its "acceptable" level (``acceptable_tol`` 1e-6, 3 iterates) and one or two
Gauss-Newton steps take the error from there to ~1e-16 (quadratic convergence on a zero residual).

*Closest to q_ref* (the optimal baseline proper)::

    min_q  1/2 |q - q_ref|^2     s.t.  p(q) = p_t,  vee(R_t^T R - R^T R_t) / 2 = 0,
                                       trace(R_t^T R) >= 1,  lower <= q <= upper

The target is a *hard* equality constraint: position (3) and ``sin(theta) * axis`` (3, independent,
so the constraints are regular wherever the Jacobian has full rank); ``trace >= 1``
(``theta <= 90 deg``) rules out the spurious ``theta = pi`` root of the sine. Position targets keep
the position equalities only. Started from a far-away point this NLP often ends in IPOPT's
restoration phase ("Infeasible_Problem_Detected"), so each start goes through three solves:
(1) the pose-error problem above; if that reached the target, (2) the penalty problem
``1/2 |q - q_ref|^2 + penalty/2 * pose cost`` (bounds only, a robust descent towards ``q_ref``;
a moderate ``penalty`` also lets it cross to other solution branches), projected back onto the
target by Gauss-Newton; then (3) the constrained problem from there. The answer is the
configuration closest to ``q_ref`` among every point of (1)-(3) that meets the tolerances, over the
first ``q_ref_candidates`` starts that reached the target (``q0``, then ``q_ref`` projected into the
limits, then the random starts of the pose-error mode). Every candidate is first moved to its
copy nearest ``q_ref``: FK is 2 pi-periodic in each revolute angle, so a joint whose range spans
more than a turn (UR5: +-2 pi) moves by the multiple of 2 pi closest to ``q_ref`` that stays
inside its limits, which changes no pose. Since the pose-error answers of those starts
are candidates themselves, the result is never farther from ``q_ref`` than the pose-error mode's
answer for the same ``q0`` and ``seed`` (given ``q_ref_candidates >= 2``). This is a local method
over several starts, not a certificate of global optimality: more ``q_ref_candidates`` get closer
(measured on 50 Panda targets, mean distance 3.63 / 3.50 / 3.46 rad with 2 / 4 / 8 candidates at
``penalty`` 1e5). With fewer joints than equalities (a pose target for a 5-joint arm) step (3) is
skipped.

Joint limits and continuous joints: bounded joints are hard bounds with IPOPT's
``bound_relax_factor = 0`` (IPOPT otherwise relaxes bounds by 1e-8 relative) and the answer is
clipped into ``[lower, upper]`` anyway, so the returned ``q`` is exactly inside the limits.
Continuous joints are *free* (unbounded) during the solve, which avoids an artificial wall at
+-pi, and the answer is wrapped to [-pi, pi) (:meth:`difik.Robot.clamp`). Joint-space distances
to ``q_ref`` use the wrapped angle difference on continuous joints (:func:`joint_distance`).

``success``, ``pos_err`` and ``rot_err`` are recomputed from the returned ``q`` by
:func:`difik.ik.result.evaluate`; IPOPT's ``return_status`` of the solve that produced each answer
is kept in ``IKResult.status``.

*Clearance* (``world=``, ``self_collision=True``, ``margin=``): the pose-error problem with hard
inequality constraints on the robot's sphere model
(:class:`difik.ik.casadi_nlp.CasadiClearanceIK`)::

    min_q  pose cost     s.t.  lower <= q <= upper,   s_k(q) >= margin

one constraint per checked link pair and per (moving link, obstacle): ``s_k`` the soft minimum
``m - tau log sum exp((m - d_i) / tau)`` of its sphere distances ``d_i`` (sphere-sphere, or a
sphere against the obstacle's exact field: box, sphere, capsule, half-space, point cloud), all
symbolic (the spheres posed by the symbolic FK of their anchor frames). The soft minimum is
smooth (IPOPT gets exact first and second derivatives, where a plain minimum switches between
pairs), and it lies below the least distance by at most ``tau log(pairs)``
(``CasadiOptions.soft_min``, 1 mm: ~5 mm at worst over a link pair's 256 sphere pairs, ~1 mm
where a few pairs are near), so an answer that meets the constraints is clear on the sphere
model, which is itself conservative. The box field is non-smooth only inside the box, where no
answer stays. Every constraint is present for every start (no active set to refresh): the NLP
is built once per robot, world and pairs (seconds, cached) and the constraints cost ~70k SX
instructions per evaluation. ``min_distance`` and ``success`` are recomputed from the
returned ``q``, never taken from IPOPT, as :func:`difik.ik.solve` does (the spheres, and coal on
the convex hulls for the pairs the spheres put closer than ``margin``).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch

from ..errors import InputTypeError, InvalidArgumentError, ShapeError
from ..geometry import as_target, nearest_turn
from . import implicit, support
from .casadi_nlp import (CasadiOptions, build_casadi_clearance_ik, build_casadi_frames_ik,
                         build_casadi_ik, _errors_np)
from .result import IKResult, evaluate


# ------------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------------


def _wrap(a):
    return np.remainder(a + np.pi, 2 * np.pi) - np.pi


def joint_distance(robot, q, q_ref) -> torch.Tensor:
    """``|q - q_ref|`` [rad, m] over the joints, ``(*batch,)``; continuous joints count the wrapped
    angle difference (in [-pi, pi)). ``q`` and ``q_ref`` broadcast: ``(*batch, dof)``."""
    q = robot.as_q(q, "q").double()
    q_ref = robot.as_q(q_ref, "q_ref").double()
    d = q - q_ref
    d = torch.where(robot.continuous, torch.remainder(d + math.pi, 2 * math.pi) - math.pi, d)
    return d.norm(dim=-1)


def _broadcast_q(robot, value, name: str, batch: tuple, n: int) -> np.ndarray | None:
    """``(dof,)`` or ``(*batch, dof)`` (broadcastable) -> ``(n, dof)`` float64 numpy, or None."""
    if value is None:
        return None
    q = robot.as_q(value, name=name).detach().to("cpu", torch.float64)
    if not bool(torch.isfinite(q).all()):
        raise InvalidArgumentError(f"{name} contains NaN or inf")
    try:
        shape = torch.broadcast_shapes(tuple(q.shape[:-1]), batch)
    except RuntimeError:
        shape = None
    if shape != batch:
        raise ShapeError(name, tuple(q.shape), f"({robot.dof},) or (*batch, {robot.dof}) with "
                         f"batch = {batch} (leading axes broadcastable to the target's)")
    return q.expand(*batch, robot.dof).reshape(n, robot.dof).numpy().copy()


# ------------------------------------------------------------------------------------------------
# Solving
# ------------------------------------------------------------------------------------------------


def solve_casadi(robot, target, q0=None, q_ref=None,
                 options: CasadiOptions | None = None, *, kind: str | None = None,
                 rotation: str = "full", world=None, self_collision: bool = False,
                 margin: float = 0.0, generator: torch.Generator | None = None,
                 weights=None) -> IKResult:
    """IK with IPOPT under hard joint limits: ``target (*batch, 4, 4) | (*batch, 3)`` -> IKResult.

    Without ``q_ref`` it minimises the pose error; with ``q_ref`` it returns the configuration
    closest to ``q_ref`` that reaches the target (module docstring: the costs, the starts, the
    handling of continuous joints).

    Args:
        robot: a :class:`difik.Robot` (the solve runs in float64 on the CPU whatever its dtype;
            ``q`` comes back in the robot's dtype and device).
        target: poses ``T_base_ee (*batch, 4, 4)`` or positions ``(*batch, 3)`` [m]. A single
            target gives unbatched results.
        q0: optional first start, ``(dof,)`` or ``(*batch, dof)``; projected into the limits. A
            ``q0`` that already meets the tolerances is kept (refined by Gauss-Newton only).
        q_ref: optional reference configuration, ``(dof,)`` or ``(*batch, dof)`` (it may lie
            outside the limits, e.g. an all-zero configuration).
        options: :class:`CasadiOptions` (defaults: 1e-6 m, 1e-5 rad, up to 32 starts).
        kind: "pose" or "position" (needed for a ``(..., 3, 3)`` target of positions).
            Several frames: ``target`` a dict ``{frame: pose or position}`` (as
            :func:`difik.ik.solve`), solved by minimising the sum of the frames' pose costs over
            the starts (the first start that meets every frame's tolerances wins); ``q_ref`` and
            ``rotation="best_effort"`` are single-frame only there. ``weights={frame: w}``
            (default 1 each, as in :func:`difik.ik.solve`) scales each frame's cost by ``w^2``.
        rotation: "full", or "best_effort" (pose targets): the optimal baseline of
            ``difik.ik.solve(..., rotation="best_effort")``: ``min 1/2 |R(q) - R_t|_F^2`` (the
            rotation angle, monotonically) subject to ``p(q) = p_t`` and the hard limits, over
            the first ``q_ref_candidates`` starts that reach the position (the least rotation
            error wins). ``success`` then judges the position only; ``rot_err`` is what remains.
            Not combined with ``q_ref``.
        world: a :class:`difik.World` of obstacles in the base frame: hard constraints keep
            every moving link at least ``margin`` from each obstacle
            (:class:`difik.ik.casadi_nlp.CasadiClearanceIK`: one smooth constraint per link and
            obstacle on the robot's sphere model).
        self_collision: the same for the robot's self-collision pairs
            (:func:`difik.collision.pairs`). With ``world`` or ``self_collision``: pose or
            position targets of the end effector, without ``q_ref`` or best effort.
        margin: the clearance [m] (>= 0) the constraints keep and ``success`` requires.
        generator: a ``torch.Generator`` for the random starts, as in :func:`difik.ik.solve`
            (default: the starts of :attr:`CasadiOptions.seed`).

    With ``world`` or ``self_collision`` each target is first solved without the constraints
    (as above); an answer that meets the tolerances and is ``margin`` clear on the sphere model
    is kept (the constraints are inactive there, so it is an answer of the constrained problem
    too). Otherwise the constrained NLP runs from up to ``clearance_starts`` starts: that
    answer, the seed table's entries nearest the target that are clear, then the random starts;
    each IPOPT answer is refined by Gauss-Newton on the pose only where that keeps it clear, and
    the first that meets the tolerances and the clearance wins (else the clear answer of least
    pose cost, else the least violation).

    Returns:
        :class:`IKResult`: ``q (*batch, dof)`` inside the limits (continuous joints wrapped to
        [-pi, pi)); ``success``, ``pos_err`` [m], ``rot_err`` [rad] recomputed by FK of that ``q``;
        ``iterations`` (IPOPT iterations of the winning start, all its solves); ``status`` (a flat
        list, one per target in row-major order: IPOPT's ``return_status`` of the solve that gave
        the answer, or ``"Start_Meets_Tolerances"`` when the answer is a start that already met
        the tolerances and was only refined); ``time_s``. ``extra`` holds ``starts`` and
        ``solves`` (IPOPT calls) per target, and with ``q_ref`` also ``q_ref_distance``
        (:func:`joint_distance` of the answer: the baseline cost). With ``world`` or
        ``self_collision``: ``min_distance (*batch,)`` [m], the least distance of the returned
        ``q`` over the checked pairs (recomputed, not IPOPT's: the spheres, raised to the convex
        hulls' distance where the spheres are below ``margin``, as
        ``difik.collision.min_distance(..., hulls_below=margin)``), which ``success`` requires
        to be ``>= margin``; ``extra["constrained"]`` says which targets needed the
        constrained problem.

    Raises:
        ShapeError: a target of another shape, or ``q0``/``q_ref`` of the wrong width or batch.
        InvalidTargetError: NaN/inf in the target, a non-orthonormal rotation, a bad bottom row.
        InvalidArgumentError: NaN/inf in ``q0``/``q_ref``.
        InputTypeError: a non-numeric input, ``robot`` not a Robot, ``options`` not
            :class:`CasadiOptions`.
    """
    from ..robot import Robot

    t_start = time.perf_counter()
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot must be a difik.Robot (see difik.load), got "
                             f"{type(robot).__name__}")
    clear = world is not None or self_collision is not False
    if clear or margin != 0.0:
        margin = _check_clearance(robot, target, q_ref, rotation, world, self_collision, margin)
    options = _seeded(options, generator)
    if isinstance(target, dict) and support.COM_SUPPORT in target:
        target = support.checked(target)
    if robot.floating:  # IPOPT on the lifted robot (difik.ik.floating)
        from . import floating

        return floating.solve(solve_casadi, robot, target, q0, q_ref, options, kind=kind,
                              rotation=rotation, weights=weights, world=world,
                              self_collision=self_collision, margin=margin)
    opt = options if options is not None else CasadiOptions()
    if not isinstance(opt, CasadiOptions):
        raise InputTypeError(f"options must be a CasadiOptions, got {type(opt).__name__}")
    if isinstance(target, dict):
        return _solve_casadi_frames(robot, target, q0, q_ref, opt, kind, rotation, t_start,
                                    weights)
    if weights is not None:
        raise InvalidArgumentError("weights= is for several frames (a dict target); for one "
                                   "frame use CasadiOptions.rot_weight")

    if rotation not in ("full", "best_effort"):
        raise InvalidArgumentError(f"rotation must be 'full' or 'best_effort', got {rotation!r}")
    t64, kind = as_target(target, torch.float64, "cpu", kind=kind)
    best_effort = rotation == "best_effort" and kind == "pose"
    if best_effort and q_ref is not None:
        raise InvalidArgumentError("solve_casadi: rotation='best_effort' is not combined with "
                                   "q_ref (it minimises the rotation error)")
    batch = tuple(t64.shape[:-2]) if kind == "pose" else tuple(t64.shape[:-1])
    n = math.prod(batch)
    t_np = t64.detach()  # the solve itself is not differentiated (the gradient: implicit.py)
    targets = t_np.reshape(n, 4, 4).numpy() if kind == "pose" else t_np.reshape(n, 3).numpy()
    q0_np = _broadcast_q(robot, q0, "q0", batch, n)
    q_ref_np = _broadcast_q(robot, q_ref, "q_ref", batch, n)

    dof = robot.dof
    lower = np.asarray(robot.spec.lower, dtype=np.float64)
    upper = np.asarray(robot.spec.upper, dtype=np.float64)
    cont = np.asarray(robot.spec.is_continuous, dtype=bool)

    def project(q):  # into the limits; continuous joints wrapped
        return np.where(cont, _wrap(q), np.clip(q, lower, upper))

    # Random starts: always an (n, num_seeds, dof) draw, so target b gets the same starts whatever
    # q0 and q_ref are (the q_ref mode's guarantee rests on it); q0 takes the last one's place.
    n_random = opt.num_seeds - (1 if q0_np is not None else 0)
    gen = torch.Generator().manual_seed(int(opt.seed))
    u = torch.rand(n, opt.num_seeds, dof, generator=gen, dtype=torch.float64).numpy()
    bounded = np.isfinite(lower) & np.isfinite(upper)  # a floating base's chart: starts at 0
    random_starts = (np.where(bounded, lower, 0.0) + u * np.where(bounded, upper - lower, 0.0)
                     )[:, :n_random]

    q_out, status, iterations, n_starts_used, n_solves, constrained = _solve_targets(
        robot, opt, kind, targets, q0_np, q_ref_np, best_effort, random_starts, project, cont,
        (world, self_collision, margin) if clear else None)

    return _result(robot, opt, t64, kind, q_out, batch, best_effort, status, iterations,
                   n_starts_used, n_solves, constrained, q_ref, q_ref_np,
                   (world, self_collision, margin) if clear else None, t_start)


def _check_clearance(robot, target, q_ref, rotation, world, self_collision, margin) -> float:
    """The checked ``margin`` of a collision-aware :func:`solve_casadi` call; refuses what it
    does not take (several frames, ``q_ref``, best effort, a floating base)."""
    from ..collision import check_request
    from ..collision.cpu import _check_margin
    from ..world import World

    margin = _check_margin(margin)
    if world is not None and not isinstance(world, World):
        raise InputTypeError(f"world must be a difik.World or None, got {type(world).__name__}")
    if not isinstance(self_collision, bool):
        raise InputTypeError(f"self_collision must be a bool, got {self_collision!r}")
    if world is None and not self_collision:
        raise InvalidArgumentError("margin= needs world= or self_collision=True (the "
                                   "clearance it keeps is from obstacles or between links)")
    check_request(robot, world, self_collision, margin)
    if robot.floating or isinstance(target, dict) or q_ref is not None or rotation != "full":
        raise InvalidArgumentError(
            "solve_casadi with world= / self_collision=True takes pose or position targets "
            "of the end effector of a fixed-base robot, without q_ref or rotation="
            "'best_effort' (difik.ik.solve takes several frames with collisions)")
    return margin


def _seeded(options, generator):
    """``options`` with the random starts' seed drawn from ``generator`` (None: as they are)."""
    if generator is None:
        return options
    if not isinstance(generator, torch.Generator):
        raise InputTypeError(f"generator must be a torch.Generator, got "
                             f"{type(generator).__name__}")
    base = options if options is not None else CasadiOptions()
    if not isinstance(base, CasadiOptions):
        raise InputTypeError(f"options must be a CasadiOptions, got {type(base).__name__}")
    seed = int(torch.randint(0, 2 ** 31 - 1, (1,), generator=generator))
    return dataclasses.replace(base, seed=seed)


def _solve_targets(robot, opt, kind, targets, q0_np, q_ref_np, best_effort, random_starts,
                   project, cont, clearance):
    """Every target's IPOPT solves from its starts (``q0``, ``q_ref``, the random ones), then
    with ``clearance = (world, self_collision, margin)`` the constrained problem for the answers
    too close. Returns ``q (n, dof), status, iterations, starts, solves, constrained``."""
    n, dof = len(targets), robot.dof
    q_out = np.zeros((n, dof))
    status, iterations = [], np.zeros(n, dtype=np.int64)
    n_starts_used, n_solves = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    constrained = None
    if not n:
        return q_out, status, iterations, n_starts_used, n_solves, constrained
    prob = build_casadi_ik(robot, kind, opt)
    fk = prob.kinematics.fk
    w2 = opt.rot_weight ** 2

    def check(q, b):
        """(meets the tolerances, pose cost) of a projected q for target b."""
        pe, re = _errors_np(np.asarray(fk(q), dtype=np.float64), targets[b], kind)
        ok = pe <= opt.pos_tol and re <= opt.rot_tol
        return ok, pe * pe + w2 * re * re

    for b in range(n):
        p = prob.params(targets[b])
        starts = [] if q0_np is None else [project(q0_np[b])]
        if q_ref_np is not None:
            starts.append(project(q_ref_np[b]))
        starts.extend(random_starts[b])
        if best_effort:
            res = _solve_best_effort(prob, p, starts, b, fk, targets, project, opt)
        elif q_ref_np is None:
            res = _solve_error_only(prob, p, starts, b, check, project,
                                    opt.refine_iterations)
        else:
            res = _solve_q_ref(prob, p, starts, b, check, project, q_ref_np[b], cont,
                               opt.q_ref_candidates, opt.refine_iterations)
        q_out[b], st, iterations[b], n_starts_used[b], n_solves[b] = res
        status.append(st)
    if clearance is not None:
        world, self_collision, margin = clearance
        _, constrained = _clear_answers(
            robot, prob, opt, targets, kind, q_out, status, iterations, n_starts_used,
            n_solves, random_starts, check, project, world, self_collision, margin)
    return q_out, status, iterations, n_starts_used, n_solves, constrained


def _result(robot, opt, t64, kind, q_out, batch, best_effort, status, iterations,
            n_starts_used, n_solves, constrained, q_ref, q_ref_np, clearance, t_start):
    """The :class:`IKResult` of ``q_out``: clamped into the limits in the robot's dtype, its
    errors and flags recomputed by FK (and the clearance verdict), the implicit gradient."""
    n, dof = len(q_out), robot.dof
    # The answer in the robot's dtype/device, exactly inside the limits, and evaluated honestly.
    q = robot.clamp(torch.as_tensor(q_out, dtype=robot.dtype, device=robot.device))
    q = q.reshape(*batch, dof)
    t_eval = t64.to(dtype=robot.dtype, device=robot.device)
    pos_err, rot_err, success = evaluate(robot, t_eval, kind, q, opt.pos_tol, opt.rot_tol,
                                         best=[best_effort])
    extra = {"starts": torch.as_tensor(n_starts_used).reshape(batch),
             "solves": torch.as_tensor(n_solves).reshape(batch)}
    min_distance = None
    if clearance is not None:  # measured at the returned q, as solve's verdict
        from ..collision.cpu import measure_function

        world, self_collision, margin = clearance
        qm = q.detach().reshape(n, dof).cpu().double().numpy()
        dm = measure_function(robot, world, self_collision, margin)(qm)
        success = success & torch.as_tensor(dm >= margin, device=success.device).reshape(batch)
        min_distance = torch.as_tensor(dm, dtype=robot.dtype, device=robot.device).reshape(batch)
        extra["constrained"] = torch.as_tensor(constrained if n else np.zeros(0, bool)
                                               ).reshape(batch)
    if q_ref_np is not None:
        extra["q_ref_distance"] = joint_distance(
            robot, q, torch.as_tensor(q_ref_np, dtype=torch.float64).reshape(*batch, dof))
    grad_ref = isinstance(q_ref, torch.Tensor) and q_ref.requires_grad
    if torch.is_grad_enabled() and (t_eval.requires_grad or grad_ref):  # implicit.py
        if best_effort:
            raise InvalidArgumentError("gradients through rotation='best_effort' are not "
                                       "implemented: pass targets that do not require grad")
        q = implicit.attach(robot, q, [(None, kind, t_eval, (1.0, opt.rot_weight))], success,
                            q_ref=q_ref if q_ref_np is not None else None, residual="chordal")
    return IKResult(q=q, success=success, pos_err=pos_err, rot_err=rot_err,
                    iterations=torch.as_tensor(iterations).reshape(batch), pos_tol=opt.pos_tol,
                    rot_tol=opt.rot_tol, status=status, time_s=time.perf_counter() - t_start,
                    extra=extra, min_distance=min_distance)


def _clear_answers(robot, prob, opt, targets, kind, q_out, status, iterations, n_starts_used,
                   n_solves, random_starts, check, project, world, self_collision, margin):
    """The answers of :func:`solve_casadi` kept ``margin`` clear (its docstring): ``q_out`` and
    the per-target records are updated in place for the targets that needed the constrained
    NLP; returns the sphere-model clearance of every answer and which were constrained."""
    from ..collision.cpu import _kinematics, _pair_set, measure_function

    kin, pairs = _kinematics(robot), _pair_set(robot, world, self_collision)
    measure = measure_function(robot, world, self_collision, margin)
    n = len(q_out)
    dist = measure(q_out)
    constrained = np.zeros(n, dtype=bool)
    todo = [b for b in range(n) if not (dist[b] >= margin and check(q_out[b], b)[0])]
    if not todo:
        return dist, constrained
    cprob = build_casadi_clearance_ik(robot, world, self_collision, kind, opt)
    table = _clear_table_seeds(robot, targets[todo], kind, kin, pairs, margin)

    def clearance(q):
        return float(measure(q[None])[0])

    for t, b in enumerate(todo):
        constrained[b] = True
        p = prob.params(targets[b])
        starts = [q_out[b]] + list(table[t]) + list(random_starts[b])
        best = None  # (rank, q, status, iters, d): rank (not clear, not ok, cost)
        k = 0
        for k, x0 in enumerate(starts[:opt.clearance_starts]):
            q, st, it = cprob.solve(x0, p, margin)
            n_solves[b] += 1
            if not np.all(np.isfinite(q)):
                continue
            q = project(q)
            if opt.refine_iterations:  # the pose's last digits, where that keeps it clear
                q_r = project(prob.refine(q, p, opt.refine_iterations)[0])
                if clearance(q_r) >= margin and check(q_r, b)[1] <= check(q, b)[1]:
                    q = q_r
            ok, cost = check(q, b)
            d = clearance(q)
            rank = (d < margin, not ok, cost if d >= margin else -d)
            if best is None or rank < best[0]:
                best = (rank, q, st, it, d)
            if ok and d >= margin:
                break
        n_starts_used[b] += k + 1
        if best is not None and (best[0][0] is False or dist[b] < best[4]):
            q_out[b], status[b], iterations[b], dist[b] = best[1], best[2], best[3], best[4]
    return dist, constrained


def _clear_table_seeds(robot, targets, kind, kin, pairs, margin, count: int = 8):
    """``(k, count', dof)`` seed-table entries nearest each target that are clear by 1 cm on
    the sphere model (nearest first; fewer where fewer are), as starts."""
    from .seeds import fk_function, seed_table

    k = len(targets)
    table = seed_table(robot, fk_function(robot))
    if kind == "pose":
        near = table.nearest(np.ascontiguousarray(targets[:, :3, 3]), targets[:, :3, :3], 32)
    else:
        near = table.nearest(np.ascontiguousarray(targets), None, 32)
    C = near.shape[1]
    d = pairs.min(kin.positions(near.reshape(-1, near.shape[-1]))).reshape(k, C)
    out = []
    for t in range(k):
        out.append(near[t][d[t] >= margin + 0.01][:count])
    return out


#: ``IKResult.status`` of an answer that is a start which already met the tolerances (no solve).
START_MEETS_TOLERANCES = "Start_Meets_Tolerances"


def _pose_error_step(prob, x0, p, b, check, project, refine):
    """One start of the pose-error problem: ``(q, ok, cost, status, iters, solves)``.

    A start that already meets the tolerances (a ``q0`` from another solver, say) is only refined
    by Gauss-Newton, not handed to IPOPT: on a redundant arm IPOPT's barrier would move it along
    the solution manifold, away from where the caller put it."""
    ok, cost = check(x0, b)
    if ok:
        q = project(prob.refine(x0, p, refine)[0]) if refine else x0
        ok_r, cost_r = check(q, b)
        if not ok_r:
            q, cost_r = x0, cost
        return q, True, cost_r, START_MEETS_TOLERANCES, 0, 0
    q, st, it = prob.solve_error(x0, p, refine)
    q = project(q)
    ok, cost = check(q, b)
    return q, ok, cost, st, it, 1


def _solve_error_only(prob, p, starts, b, check, project, refine):
    """Pose-error IK over the starts in order; the first that meets the tolerances wins."""
    best = None  # (cost, q, status, iters)
    solves = 0
    for k, x0 in enumerate(starts):
        q, ok, cost, st, it, ns = _pose_error_step(prob, x0, p, b, check, project, refine)
        solves += ns
        if ok:
            return q, st, it, k + 1, solves
        if best is None or cost < best[0]:
            best = (cost, q, st, it)
    return best[1], best[2], best[3], len(starts), solves


def _solve_best_effort(prob, p, starts, b, fk, targets, project, opt):
    """Position first, the least rotation error: over the starts in order, until
    ``q_ref_candidates`` of them reached the position; the reached answer with the smallest
    rotation error wins (else the answer closest to the position)."""
    best = None  # (rot, q, status, iters)
    best_fail = None  # (pos, q, status, iters)
    solves, reached, k = 0, 0, 0
    for k, x0 in enumerate(starts):
        qa, qb, st, it = prob.solve_best_effort(x0, p, opt.refine_iterations)
        solves += 1 if qb is None else 2
        for q in ([qa] if qb is None else [qa, qb]):
            q = project(q)
            pe, re = _errors_np(np.asarray(fk(q), dtype=np.float64), targets[b], "pose")
            if pe <= opt.pos_tol:
                if best is None or re < best[0]:
                    best = (re, q, st, it)
            elif best_fail is None or pe < best_fail[0]:
                best_fail = (pe, q, st, it)
        if best is not None:
            reached += 1
            if reached >= opt.q_ref_candidates:
                break
    win = best if best is not None else best_fail
    return win[1], win[2], win[3], k + 1, solves


def _solve_q_ref(prob, p, starts, b, check, project, q_ref, cont, n_candidates, refine):
    """The closest configuration to q_ref that reaches the target (module docstring)."""

    def dist(q):
        d = q - q_ref
        return float(np.linalg.norm(np.where(cont, _wrap(d), d)))

    lo, hi = prob.lbx, prob.ubx  # -inf/inf on continuous joints
    revolute = prob.revolute

    def near_ref(q):
        """The copy of q nearest to q_ref: each revolute joint at its 2 pi copy closest to
        q_ref inside its limits (:func:`difik.geometry.nearest_turn`). Exact: it changes no pose."""
        with np.errstate(invalid="ignore"):
            return np.where(revolute, nearest_turn(q, q_ref, lo, hi), q)

    best_fail = None  # (cost, q, status, iters)
    best = None  # (dist, q, status, iters)
    solves, reached, k = 0, 0, 0
    for k, x0 in enumerate(starts):
        q1, ok, cost, st1, it1, ns = _pose_error_step(prob, x0, p, b, check, project, refine)
        solves += ns
        if not ok:
            if best_fail is None or cost < best_fail[0]:
                best_fail = (cost, q1, st1, it1)
            continue
        reached += 1
        cands = [(q1, st1, it1)]
        q2, st2, it2 = prob.solve_penalty(near_ref(q1), p, q_ref)
        solves += 1
        if refine and np.all(np.isfinite(q2)):  # the penalty optimum is off the target a
            q2 = prob.refine(q2, p, refine)[0]     # little: project it onto the target
        q2 = project(q2)
        if check(q2, b)[0]:
            cands.append((q2, st2, it1 + it2))
        if prob.can_constrain:
            q3, st3, it3 = prob.solve_constrained(near_ref(q2), p, q_ref)
            solves += 1
            if refine and np.all(np.isfinite(q3)):
                q3 = prob.refine(q3, p, refine)[0]
            q3 = project(q3)
            if check(q3, b)[0]:
                cands.append((q3, st3, it1 + it2 + it3))
        for q, st, it in cands:
            q = project(near_ref(q))
            d = dist(q)
            if best is None or d < best[0]:
                best = (d, q, st, it)
        if reached >= n_candidates:
            break
    if best is None:
        return best_fail[1], best_fail[2], best_fail[3], len(starts), solves
    return best[1], best[2], best[3], k + 1, solves


# ------------------------------------------------------------------------------------------------
# Several frames
# ------------------------------------------------------------------------------------------------


def _solve_casadi_frames(robot, target, q0, q_ref, opt, kind, rotation, t_start, weights=None):
    """solve_casadi for a dict of frame targets (pose-error minimisation over the starts)."""
    from .problem import build_problem

    if q_ref is not None or rotation != "full":
        raise InvalidArgumentError("solve_casadi with several frames minimises the pose error: "
                                   "q_ref and rotation='best_effort' are single-frame options "
                                   "there (difik.ik.solve takes both with several frames)")
    target, sup, sup_index = support.split(target)
    problem = build_problem(robot, target, q0, kind=kind, weights=weights)
    batch, n, dof = problem.batch, problem.n, robot.dof
    frames, kinds = problem.frames, problem.kinds
    rows = [[problem.target[f].reshape(n, *((4, 4) if k == "pose" else (3,)))[b]
             .detach().cpu().double().numpy() for f, k in zip(frames, kinds)] for b in range(n)]
    edges = 0 if sup is None else sup.normals.shape[1]
    prob = build_casadi_frames_ik(robot, frames, kinds, opt, problem.weights, edges)
    if sup is not None:  # the half-planes as parameters, the margin taken off b
        A, b_ = sup._rows(n)
        extra = [np.concatenate([A[b].reshape(-1), b_[b] - sup.margin]) for b in range(n)]
    lower = robot.lower.detach().cpu().double().numpy()
    upper = robot.upper.detach().cpu().double().numpy()
    cont = robot.continuous.cpu().numpy()
    gen = torch.Generator().manual_seed(int(opt.seed))
    u = torch.rand(n, opt.num_seeds, dof, generator=gen, dtype=torch.float64).numpy()
    bounded = np.isfinite(lower) & np.isfinite(upper)  # a floating base's chart: starts at 0
    starts_all = np.where(bounded, lower, 0.0) + u * np.where(bounded, upper - lower, 0.0)
    seeds = problem.seeds.detach().cpu().double().numpy()
    q_out = np.zeros((n, dof))
    status, iterations = [], np.zeros(n, dtype=np.int64)
    n_used = np.zeros(n, dtype=np.int64)

    def project(q):
        return np.where(cont, _wrap(q), np.clip(q, lower, upper))

    for b in range(n):
        p = prob.params(rows[b])
        if sup is not None:
            p = np.concatenate([p, extra[b]])
        starts = list(seeds[b]) + list(starts_all[b, :opt.num_seeds - seeds.shape[1]])
        best = None
        for k, x0 in enumerate(starts):
            q, st, it = prob.solve(x0, p)
            q = project(q)
            pe, re = prob.errors(q, rows[b])
            out = max(prob.support_violation(q, p), 0.0)  # outside the support region
            cost = (pe * pe + re * re, out) if out > opt.pos_tol else (0.0, pe * pe + re * re)
            cost = (out > opt.pos_tol,) + cost
            if best is None or cost < best[0]:
                best = (cost, q, st, it)
            if pe <= opt.pos_tol and re <= opt.rot_tol and out <= opt.pos_tol:
                break
        q_out[b], status_b, iterations[b] = best[1], best[2], best[3]
        status.append(status_b)
        n_used[b] = k + 1
    q = robot.clamp(torch.as_tensor(q_out, dtype=robot.dtype, device=robot.device))
    q = q.reshape(*batch, dof)
    pos_err, rot_err, success = evaluate(robot, problem.target, "frames", q, opt.pos_tol,
                                         opt.rot_tol, frames=frames, kinds=kinds,
                                         best=problem.best)
    terms = [(f, k, problem.target[f], (w, w * opt.rot_weight))
             for f, k, w in zip(frames, kinds, problem.weights)]
    if torch.is_grad_enabled() and any(t[2].requires_grad for t in terms):  # implicit.py
        q = implicit.attach(robot, q, terms, success, residual="chordal")
    res = IKResult(q=q, success=success, pos_err=pos_err, rot_err=rot_err,
                   iterations=torch.as_tensor(iterations).reshape(batch), pos_tol=opt.pos_tol,
                   rot_tol=opt.rot_tol, status=status, time_s=time.perf_counter() - t_start,
                   extra={"starts": torch.as_tensor(n_used).reshape(batch)})
    if sup is not None:
        res = support.finish(robot, res, sup, sup_index, opt.pos_tol)
    return res
