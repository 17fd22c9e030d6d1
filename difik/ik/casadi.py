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
inequality constraints on the robot's sphere model (:class:`CasadiClearanceIK`)::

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

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, fields

import numpy as np
import torch

from ..casadi_kinematics import import_casadi, symbolic_kinematics
from ..errors import InputTypeError, InvalidArgumentError, ShapeError
from ..geometry import as_target, nearest_turn
from . import implicit
from .result import IKResult, evaluate


@dataclass(frozen=True)
class CasadiOptions:
    """Options of :func:`solve_casadi`. The defaults reach 1e-6 m / 1e-5 rad on 6-7 joint arms.

    Attributes:
        pos_tol: position tolerance [m] of ``success`` and of the early exit over starts.
        rot_tol: rotation tolerance [rad] (ignored for position targets).
        n_starts: starts per target: ``q0`` (when given) plus random ones inside the limits
            (with ``q_ref``, the projected ``q_ref`` is one more, after ``q0``). Without ``q_ref``
            the first start that meets the tolerances ends the search: most targets use 1 or 2
            (one IPOPT solve succeeds from ~60% of random starts on Panda and UR5), a hard one
            may need 20+, and an unreachable one pays for all.
        q_ref_candidates: with ``q_ref``: how many starts that reach the target are refined
            towards ``q_ref`` (more: closer to the global optimum, slower). With
            ``rotation="best_effort"``: how many starts that reach the position are refined to
            the least rotation error (the smallest is returned).
        seed: seed of the random starts (results are reproducible).
        rot_weight: ``w`` [m/rad] of the pose cost ``|dp|^2 + w^2 / 2 |R - R_t|_F^2``.
        penalty: weight [rad^2/m^2] of the pose cost against ``1/2 |q - q_ref|^2`` in the q_ref
            step (2). Moderate values let that step cross to other solution branches (30 was the
            best of 3 ... 1e5 tried on Panda and UR5); large ones keep it on the start's branch.
        tol: IPOPT ``tol`` of the pose-error problem.
        acceptable_tol, acceptable_iter: IPOPT's "acceptable" stop of the pose-error problem:
            after ``acceptable_iter`` iterates below ``acceptable_tol`` IPOPT returns (the
            Gauss-Newton refinement then finishes the last digits).
        refine_iterations: Gauss-Newton steps on the pose residual after every solve (0: none).
        ref_tol: IPOPT ``tol`` of the q_ref problems (2) and (3).
        constr_viol_tol: IPOPT ``constr_viol_tol`` of the constrained q_ref problem [m, -].
        max_iter: IPOPT ``max_iter`` per solve.
        verbose: IPOPT's console output (print_level 5) instead of silence.
        clearance_starts: with ``world=`` / ``self_collision=True``: starts of the constrained
            problem per target whose unconstrained answer is too close (its answer, then the
            seed table's clear entries nearest the target, then the random starts).
        soft_min: with ``world=`` / ``self_collision=True``: the smoothing length [m] of the
            soft minimum over a link pair's sphere distances (one constraint per link pair; a
            lower bound of the least distance, within ``soft_min * log(pairs)`` of it).
        ipopt: extra IPOPT options as ``(("name", value), ...)`` (a dict is accepted; names get
            the ``ipopt.`` prefix), applied to every NLP after the ones above.
    """

    pos_tol: float = 1e-6
    rot_tol: float = 1e-5
    n_starts: int = 32
    q_ref_candidates: int = 4
    seed: int = 0
    rot_weight: float = 0.3
    penalty: float = 30.0
    tol: float = 1e-12
    acceptable_tol: float = 1e-6
    acceptable_iter: int = 3
    refine_iterations: int = 3
    ref_tol: float = 1e-9
    constr_viol_tol: float = 1e-11
    max_iter: int = 300
    verbose: bool = False
    clearance_starts: int = 8
    soft_min: float = 1e-3
    ipopt: tuple = ()

    def __post_init__(self):
        for name in ("pos_tol", "rot_tol", "rot_weight", "penalty", "tol", "acceptable_tol",
                     "ref_tol", "constr_viol_tol", "soft_min"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise InvalidArgumentError(f"CasadiOptions.{name} must be a finite number > 0, "
                                           f"got {v!r}")
        for name, least in (("n_starts", 1), ("q_ref_candidates", 1), ("max_iter", 1),
                            ("clearance_starts", 1),
                            ("seed", 0), ("acceptable_iter", 0), ("refine_iterations", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
                raise InvalidArgumentError(f"CasadiOptions.{name} must be an integer >= {least}, "
                                           f"got {v!r}")
        extra = self.ipopt
        if isinstance(extra, dict):
            extra = tuple(sorted(extra.items()))
        try:
            extra = tuple((str(k), v) for k, v in extra)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError("CasadiOptions.ipopt must be a dict or (name, value) "
                                       f"pairs, got {self.ipopt!r}") from exc
        object.__setattr__(self, "ipopt", extra)

    def _nlp_key(self) -> tuple:
        """The fields baked into the NLPs (the cache key); the rest are per-call."""
        per_call = {"pos_tol", "rot_tol", "n_starts", "q_ref_candidates", "seed",
                    "clearance_starts",
                    "refine_iterations"}
        return tuple((f.name, getattr(self, f.name)) for f in fields(self)
                     if f.name not in per_call)


# ------------------------------------------------------------------------------------------------
# The NLPs of one robot and target kind
# ------------------------------------------------------------------------------------------------


class CasadiIK:
    """The IPOPT problems of one chain and target kind, built once and reused for every target.

    Attributes:
        kind: ``"pose"`` or ``"position"``.
        dof: number of joints.
        lbx, ubx: ``(dof,)`` variable bounds: the joint limits, ``-inf/inf`` on continuous joints.
        continuous, revolute: ``(dof,)`` bool (revolute includes continuous).
        kinematics: the :class:`difik.casadi_kinematics.SymbolicKinematics` it is built on.
        can_constrain: whether the constrained q_ref problem is posed (dof >= its equalities).

    ``solve_error``, ``solve_penalty`` and ``solve_constrained`` each run one IPOPT solve from
    ``x0 (dof,)`` for the parameter vector of :meth:`params` and return ``(q, status, iters)``.
    The q_ref problems are built on first use.
    """

    def __init__(self, spec, kind: str, options: CasadiOptions):
        ca = import_casadi()
        if kind not in ("pose", "position"):
            raise InvalidArgumentError(f"kind must be 'pose' or 'position', got {kind!r}")
        self._ca = ca
        self.kind = kind
        self.dof = spec.dof
        self.options = options
        self.continuous = np.asarray(spec.is_continuous, dtype=bool)
        self.revolute = np.asarray(spec.is_revolute, dtype=bool)  # continuous included
        self.lbx = np.where(self.continuous, -np.inf, np.asarray(spec.lower, dtype=np.float64))
        self.ubx = np.where(self.continuous, np.inf, np.asarray(spec.upper, dtype=np.float64))
        self.kinematics = sk = symbolic_kinematics(spec)
        q = sk.q
        self._p_t = ca.SX.sym("p_target", 3)
        if kind == "pose":
            self._R_t = ca.reshape(ca.SX.sym("R_target", 9), 3, 3)  # column-major
            self._p = ca.vertcat(self._p_t, ca.vec(self._R_t))
            self._trace = ca.sum1(ca.sum2(self._R_t * sk.R))  # trace(R_t^T R)
            # 1/2 |R - R_t|_F^2 = 3 - trace(R_t^T R) for rotations, but as a sum of squares it
            # has no cancellation: 3 - trace loses everything below ~1e-16 absolute, i.e. angles
            # below ~1e-8 rad, and IPOPT's line search then stalls on rounding noise.
            self._cost = (ca.sumsqr(sk.p - self._p_t)
                          + 0.5 * options.rot_weight ** 2 * ca.sumsqr(sk.R - self._R_t))
        else:
            self._p = self._p_t
            self._cost = ca.sumsqr(sk.p - self._p_t)
        # The residual r(q) with cost = |r|^2, and its Jacobian, for the Gauss-Newton refinement.
        if kind == "pose":
            r = ca.vertcat(sk.p - self._p_t,
                           math.sqrt(0.5) * options.rot_weight * ca.vec(sk.R - self._R_t))
        else:
            r = sk.p - self._p_t
        self._residual = ca.Function("difik_ik_residual", [q, self._p], [r, ca.jacobian(r, q)])
        self._q_ref = ca.SX.sym("q_ref", self.dof)
        n_eq = 6 if kind == "pose" else 3
        self.can_constrain = self.dof >= n_eq
        self._error = ca.nlpsol("difik_ik_error", "ipopt", {"x": q, "p": self._p, "f": self._cost},
                                self._ipopt(options.tol, early_acceptable=True))
        self._penalty = None
        self._constrained = None
        self._lbg = self._ubg = None

    def _ipopt(self, tol: float, constr_viol_tol: float | None = None,
               early_acceptable: bool = False) -> dict:
        o = self.options
        opts = {
            "print_time": bool(o.verbose),
            "error_on_fail": False,
            "ipopt.print_level": 5 if o.verbose else 0,
            "ipopt.tol": float(tol),
            "ipopt.max_iter": int(o.max_iter),
            "ipopt.mu_strategy": "adaptive",
            # Bounds are exact: no relaxation (the default 1e-8 lets q leave the limits).
            "ipopt.bound_relax_factor": 0.0,
        }
        if early_acceptable:
            # On a redundant chain the barrier keeps IPOPT moving along the solution manifold
            # near the end (module docstring); stop on "acceptable" early, refine() finishes.
            opts["ipopt.acceptable_tol"] = float(o.acceptable_tol)
            opts["ipopt.acceptable_iter"] = int(o.acceptable_iter)
        if not o.verbose:
            opts["ipopt.sb"] = "yes"  # no banner
        if constr_viol_tol is not None:
            opts["ipopt.constr_viol_tol"] = float(constr_viol_tol)
        for k, v in o.ipopt:
            opts[k if k.startswith("ipopt.") else f"ipopt.{k}"] = v
        return opts

    def _build_q_ref(self):
        ca, sk, o = self._ca, self.kinematics, self.options
        dist = 0.5 * ca.sumsqr(sk.q - self._q_ref)
        p_ref = ca.vertcat(self._p, self._q_ref)
        self._penalty = ca.nlpsol("difik_ik_penalty", "ipopt",
                                  {"x": sk.q, "p": p_ref, "f": dist + 0.5 * o.penalty * self._cost},
                                  self._ipopt(o.ref_tol))
        if not self.can_constrain:
            return
        if self.kind == "pose":
            E = ca.mtimes(self._R_t.T, sk.R)
            vee = 0.5 * ca.vertcat(E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1])
            g = ca.vertcat(sk.p - self._p_t, vee, self._trace)
            self._lbg = np.r_[np.zeros(6), 1.0]
            self._ubg = np.r_[np.zeros(6), np.inf]
        else:
            g = sk.p - self._p_t
            self._lbg = self._ubg = np.zeros(3)
        self._constrained = ca.nlpsol("difik_ik_q_ref", "ipopt",
                                      {"x": sk.q, "p": p_ref, "f": dist, "g": g},
                                      self._ipopt(o.ref_tol, o.constr_viol_tol))

    def _build_best(self):
        """The best-effort NLPs of a pose target: (a) the position error alone, (b) the
        rotation error subject to reaching the position exactly (both inside the bounds)."""
        ca, sk, o = self._ca, self.kinematics, self.options
        dp = sk.p - self._p_t
        self._pos_only = ca.nlpsol("difik_ik_position_first", "ipopt",
                                   {"x": sk.q, "p": self._p, "f": ca.sumsqr(dp)},
                                   self._ipopt(o.tol, early_acceptable=True))
        # 1/2 |R - R_t|_F^2 = 2 (1 - cos theta): monotone in the angle, as a sum of squares.
        self._best = ca.nlpsol("difik_ik_best_effort", "ipopt",
                               {"x": sk.q, "p": self._p, "f": 0.5 * ca.sumsqr(sk.R - self._R_t),
                                "g": dp}, self._ipopt(o.ref_tol, o.constr_viol_tol))
        self._pos_residual = ca.Function("difik_ik_pos_residual", [sk.q, self._p],
                                         [dp, ca.jacobian(dp, sk.q)])

    def solve_best_effort(self, x0, p, refine_iterations: int = 0):
        """Position first from ``x0``: reach the position (a), then minimise the rotation error
        on it (b); ``(q_a, q_b, status_b, iters)`` (``q_b`` None when (a) missed the position
        by more than 1e-3 m)."""
        if getattr(self, "_best", None) is None:
            self._build_best()
        qa, sta, ita = self._run(self._pos_only, x0, p)
        if refine_iterations and np.all(np.isfinite(qa)):
            qa = self.refine_position(qa, p, refine_iterations)
        r = np.asarray(self._pos_residual(qa, p)[0]).reshape(-1)
        if not (np.all(np.isfinite(qa)) and float(r @ r) < 1e-6):
            return qa, None, sta, ita
        qb, stb, itb = self._run(self._best, qa, p, lbg=np.zeros(3), ubg=np.zeros(3))
        if refine_iterations and np.all(np.isfinite(qb)):
            qb = self.refine_position(qb, p, refine_iterations)
        return qa, qb, stb, ita + itb

    def refine_position(self, q, p, iterations: int = 3):
        """Minimum-norm Gauss-Newton steps on the position residual alone (they leave the
        rotation where it is to first order), projected into the bounds, kept while the
        position error drops."""
        r, J = self._pos_residual(q, p)
        r, J = np.asarray(r).reshape(-1), np.asarray(J)
        cost = float(r @ r)
        for _ in range(iterations):
            if not cost > 0.0:
                break
            q_new = np.clip(q + np.linalg.lstsq(J, -r, rcond=None)[0], self.lbx, self.ubx)
            r_new, J_new = self._pos_residual(q_new, p)
            r_new = np.asarray(r_new).reshape(-1)
            cost_new = float(r_new @ r_new)
            if not cost_new < cost:
                break
            q, r, J, cost = q_new, r_new, np.asarray(J_new), cost_new
        return q

    def params(self, target_row: np.ndarray) -> np.ndarray:
        """The parameter vector of one target: ``(4, 4)`` pose or ``(3,)`` position, float64."""
        if self.kind == "pose":
            return np.concatenate([target_row[:3, 3], target_row[:3, :3].reshape(-1, order="F")])
        return np.asarray(target_row, dtype=np.float64).reshape(3)

    def _run(self, solver, x0, p, **kw):
        sol = solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, **kw)
        stats = solver.stats()
        q = np.asarray(sol["x"], dtype=np.float64).reshape(-1)
        return q, str(stats.get("return_status", "unknown")), int(stats.get("iter_count", 0))

    def solve_error(self, x0, p, refine_iterations: int = 0):
        """Pose-error (or position-error) minimisation from ``x0``, then ``refine_iterations``
        Gauss-Newton steps (:meth:`refine`)."""
        q, status, iters = self._run(self._error, x0, p)
        if refine_iterations and np.all(np.isfinite(q)):
            q = self.refine(q, p, refine_iterations)[0]
        return q, status, iters

    def refine(self, q, p, iterations: int = 3):
        """Gauss-Newton steps on the residual (minimum-norm least squares, projected into the
        bounds), each kept only if it lowers the cost: ``q (dof,) -> (q, cost)``."""
        r, J = self._residual(q, p)
        r, J = np.asarray(r).reshape(-1), np.asarray(J)
        cost = float(r @ r)
        for _ in range(iterations):
            if not cost > 0.0:
                break
            dq = np.linalg.lstsq(J, -r, rcond=None)[0]
            q_new = np.clip(q + dq, self.lbx, self.ubx)
            r_new, J_new = self._residual(q_new, p)
            r_new = np.asarray(r_new).reshape(-1)
            cost_new = float(r_new @ r_new)
            if not cost_new < cost:
                break
            q, r, J, cost = q_new, r_new, np.asarray(J_new), cost_new
        return q, cost

    def solve_penalty(self, x0, p, q_ref):
        """``1/2 |q - q_ref|^2 + penalty/2 * cost`` from ``x0`` (bounds only)."""
        if self._penalty is None:
            self._build_q_ref()
        return self._run(self._penalty, x0, np.r_[p, q_ref])

    def solve_constrained(self, x0, p, q_ref):
        """``min 1/2 |q - q_ref|^2`` subject to reaching the target, from ``x0``."""
        if self._penalty is None:
            self._build_q_ref()
        if self._constrained is None:
            raise InvalidArgumentError(
                f"a {self.kind} constraint needs at least {6 if self.kind == 'pose' else 3} "
                f"joints, the chain has {self.dof}")
        return self._run(self._constrained, x0, np.r_[p, q_ref], lbg=self._lbg, ubg=self._ubg)


#: (robot fingerprint, kind, options) -> CasadiIK, least recently used last out.
_CACHE: "OrderedDict[tuple, CasadiIK]" = OrderedDict()
_CACHE_SIZE = 32


def build_casadi_ik(robot, kind: str = "pose", options: CasadiOptions | None = None) -> CasadiIK:
    """The cached :class:`CasadiIK` of ``robot`` for ``kind`` (``"pose"`` or ``"position"``).

    Built once per robot chain (by :attr:`difik.Robot.fingerprint`), target kind and the options
    baked into the NLPs (weights, IPOPT tolerances, verbosity); later calls return the same object.
    """
    options = options if options is not None else CasadiOptions()
    key = (robot.fingerprint, kind, options._nlp_key())
    prob = _CACHE.get(key)
    if prob is None:
        prob = CasadiIK(robot.spec, kind, options)
        _CACHE[key] = prob
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return prob


# ------------------------------------------------------------------------------------------------
# Clearance constraints
# ------------------------------------------------------------------------------------------------


def _soft_min(ca, v, tau: float):
    """``m - tau log sum exp((m - v_k) / tau)`` with ``m = min v``: a smooth lower bound of
    ``min v`` (within ``tau log len(v)`` of it). The shift ``m`` cancels exactly in value and in
    every derivative (the expression's derivative in ``m`` is identically zero), so the
    non-smooth ``mmin`` only keeps the exponentials <= 1."""
    if v.numel() == 1:
        return v
    m = ca.mmin(v)
    return m - tau * ca.log(ca.sum1(ca.exp((m - v) / tau)))


class CasadiClearanceIK:
    """The pose-error NLP of :class:`CasadiIK` with hard clearance constraints::

        min_q  pose cost     s.t.  lower <= q <= upper,   s_k(q) >= margin  for every checked pair

    ``s_k`` is the soft minimum (:func:`_soft_min`, length ``options.soft_min``) of a link pair's
    sphere distances ``|c_i - c_j| - r_i - r_j`` (the self-collision pairs of
    :func:`difik.collision.pairs`) or of a moving link's spheres against one obstacle
    (``sdf(c_i) - r_i``, :meth:`difik.World.signed_distance_casadi`), all from the same sphere
    model (``robot.collision``) posed by the symbolic FK of the spheres' anchor frames
    (:func:`difik.casadi_kinematics.symbolic_kinematics` with ``frame=``). One smooth
    constraint per link pair and per (link, obstacle): a lower bound of the least distance, so
    a point that meets them is clear on the sphere model; exact first and second derivatives.

    Attributes:
        base: the :class:`CasadiIK` whose cost, parameters, bounds and refinement it shares.
        names: the constraints' pairs (``(link_a, link_b)`` then ``(link, obstacle)``).
    """

    def __init__(self, robot, kind: str, options: CasadiOptions, world, self_pairs):
        from ..casadi_kinematics import symbolic_kinematics as sym_fk
        from ..collision.cpu import _kinematics

        base = self.base = build_casadi_ik(robot, kind, options)
        ca = self._ca = base._ca
        q = base.kinematics.q
        r64 = _kinematics(robot).robot
        model = r64.collision
        poses = []
        for a in model.anchor_frames:
            sk = sym_fk(r64, frame=a, name=f"anchor_{len(poses)}")
            poses.append(ca.Function(f"difik_anchor_{len(poses)}", [sk.q], [sk.p, sk.R])(q))
        local = model._local_np
        anchor = model.sphere_anchor.cpu().numpy()
        r = model.sphere_radius.cpu().double().numpy()
        X = ca.horzcat(*[poses[a][0] + ca.mtimes(poses[a][1], ca.DM(local[i]))
                         for i, a in enumerate(anchor.tolist())])  # (3, S)
        tau = float(options.soft_min)
        g, names = [], []
        link = model.sphere_link.cpu().numpy()
        if self_pairs:  # every sphere pair at once, then a soft minimum per link pair
            I, J, seg = model.self_sphere_pairs(self_pairs)
            D = X[:, I.tolist()] - X[:, J.tolist()]
            d = ca.sqrt(ca.sum1(D * D)) - ca.DM(r[I] + r[J]).T  # (1, pairs)
            for k, pair in enumerate(self_pairs):
                g.append(_soft_min(ca, d[0, np.flatnonzero(seg == k).tolist()].T, tau))
                names.append(tuple(pair))
        if world is not None and len(world):
            checked = [n for n in model.links if model.moving[n]]
            W = np.concatenate([np.flatnonzero(link == model.link_index(n)) for n in checked])
            sd = world.signed_distance_casadi(X[:, W.tolist()])  # per obstacle (rows, |W|)
            rW = ca.DM(r[W]).T
            for o, name in zip(sd, world.names):
                o = o - ca.repmat(rW, o.shape[0], 1)
                for n in checked:
                    cols = np.flatnonzero(link[W] == model.link_index(n)).tolist()
                    g.append(_soft_min(ca, ca.vec(o[:, cols]), tau))
                    names.append((n, name))
        self.names = names
        self.n_constraints = len(g)
        gv = ca.vertcat(*g) if g else ca.SX(0, 1)
        self.constraints = ca.Function("difik_clearance", [q], [gv])
        self._solver = ca.nlpsol("difik_ik_clearance", "ipopt",
                                 {"x": q, "p": base._p, "f": base._cost, "g": gv},
                                 base._ipopt(options.ref_tol, options.constr_viol_tol))

    def solve(self, x0, p, margin: float):
        """The constrained pose-error problem from ``x0`` with every constraint ``>= margin``
        (plus :data:`CLEARANCE_SLACK`): ``(q, status, iters)``."""
        base = self.base
        lbg = np.full(self.n_constraints, margin + CLEARANCE_SLACK)
        return base._run(self._solver, x0, p, lbg=lbg, ubg=np.full(self.n_constraints, np.inf))


#: Added to ``margin`` in the IPOPT constraints [m]: IPOPT meets inequalities to its constraint
#: tolerance, the answer is judged on the sphere model at ``margin`` itself.
CLEARANCE_SLACK = 1e-6

_CLEAR_CACHE: "OrderedDict[tuple, tuple]" = OrderedDict()


def build_casadi_clearance_ik(robot, world=None, self_collision: bool = True, kind: str = "pose",
                              options: CasadiOptions | None = None) -> CasadiClearanceIK:
    """The cached :class:`CasadiClearanceIK` of ``robot``, ``world`` (as it is now: a changed
    world builds again) and its self-collision pairs (``self_collision``), for ``kind``."""
    from .. import collision

    options = options if options is not None else CasadiOptions()
    key = (robot.fingerprint, kind, options._nlp_key(), id(world),
           None if world is None else world._version, bool(self_collision))
    hit = _CLEAR_CACHE.get(key)
    if hit is not None and hit[0] is world:
        _CLEAR_CACHE.move_to_end(key)
        return hit[1]
    pairs = tuple(collision.self_pairs(robot).pairs) if self_collision else ()
    prob = CasadiClearanceIK(robot, kind, options, world, pairs)
    _CLEAR_CACHE[key] = (world, prob)
    while len(_CLEAR_CACHE) > 8:
        _CLEAR_CACHE.popitem(last=False)
    return prob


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


def _errors_np(T: np.ndarray, target: np.ndarray, kind: str) -> tuple[float, float]:
    """(pos_err [m], rot_err [rad]) of a pose ``T (4, 4)``, same formulas as difik.geometry."""
    if kind == "position":
        return float(np.linalg.norm(T[:3, 3] - target)), 0.0
    pos = float(np.linalg.norm(T[:3, 3] - target[:3, 3]))
    E = target[:3, :3].T @ T[:3, :3]
    s = math.sqrt((E[2, 1] - E[1, 2]) ** 2 + (E[0, 2] - E[2, 0]) ** 2 + (E[1, 0] - E[0, 1]) ** 2)
    return pos, math.atan2(s, E[0, 0] + E[1, 1] + E[2, 2] - 1.0)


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
                 margin: float = 0.0) -> IKResult:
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
            ``rotation="best_effort"`` are single-frame only there.
        rotation: "full", or "best_effort" (pose targets): the optimal baseline of
            ``difik.ik.solve(..., rotation="best_effort")``: ``min 1/2 |R(q) - R_t|_F^2`` (the
            rotation angle, monotonically) subject to ``p(q) = p_t`` and the hard limits, over
            the first ``q_ref_candidates`` starts that reach the position (the least rotation
            error wins). ``success`` then judges the position only; ``rot_err`` is what remains.
            Not combined with ``q_ref``.
        world: a :class:`difik.World` of obstacles in the base frame: hard constraints keep
            every moving link at least ``margin`` from each obstacle (:class:`CasadiClearanceIK`:
            one smooth constraint per link and obstacle on the robot's sphere model).
        self_collision: the same for the robot's self-collision pairs
            (:func:`difik.collision.pairs`). With ``world`` or ``self_collision``: pose or
            position targets of the end effector, without ``q_ref`` or best effort.
        margin: the clearance [m] (>= 0) the constraints keep and ``success`` requires.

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
        from ..collision.cpu import _check_margin

        margin = _check_margin(margin)
        if world is not None:
            from ..world import World

            if not isinstance(world, World):
                raise InputTypeError(f"world must be a difik.World or None, got "
                                     f"{type(world).__name__}")
        if not isinstance(self_collision, bool):
            raise InputTypeError(f"self_collision must be a bool, got {self_collision!r}")
        if not clear:
            raise InvalidArgumentError("margin= needs world= or self_collision=True (the "
                                       "clearance it keeps is from obstacles or between links)")
        from ..collision import check_request

        check_request(robot, world, self_collision, margin)
        if robot.floating or isinstance(target, dict) or q_ref is not None or \
                rotation != "full":
            raise InvalidArgumentError(
                "solve_casadi with world= / self_collision=True takes pose or position targets "
                "of the end effector of a fixed-base robot, without q_ref or rotation="
                "'best_effort' (difik.ik.solve takes several frames with collisions)")
    if robot.floating:  # IPOPT on the lifted robot (difik.ik.floating)
        from . import floating

        return floating.solve(solve_casadi, robot, target, q0, q_ref, options, kind=kind,
                              rotation=rotation)
    opt = options if options is not None else CasadiOptions()
    if not isinstance(opt, CasadiOptions):
        raise InputTypeError(f"options must be a CasadiOptions, got {type(opt).__name__}")
    if isinstance(target, dict):
        return _solve_casadi_frames(robot, target, q0, q_ref, opt, kind, rotation, t_start)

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

    # Random starts: always an (n, n_starts, dof) draw, so target b gets the same starts whatever
    # q0 and q_ref are (the q_ref mode's guarantee rests on it); q0 takes the last one's place.
    n_random = opt.n_starts - (1 if q0_np is not None else 0)
    gen = torch.Generator().manual_seed(int(opt.seed))
    u = torch.rand(n, opt.n_starts, dof, generator=gen, dtype=torch.float64).numpy()
    bounded = np.isfinite(lower) & np.isfinite(upper)  # a floating base's chart: starts at 0
    random_starts = (np.where(bounded, lower, 0.0) + u * np.where(bounded, upper - lower, 0.0)
                     )[:, :n_random]

    q_out = np.zeros((n, dof))
    status, iterations = [], np.zeros(n, dtype=np.int64)
    n_starts_used, n_solves = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    if n:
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
        if clear:
            _, constrained = _clear_answers(
                robot, prob, opt, targets, kind, q_out, status, iterations, n_starts_used,
                n_solves, random_starts, check, project, world, self_collision, margin)

    # The answer in the robot's dtype/device, exactly inside the limits, and evaluated honestly.
    q = robot.clamp(torch.as_tensor(q_out, dtype=robot.dtype, device=robot.device))
    q = q.reshape(*batch, dof)
    t_eval = t64.to(dtype=robot.dtype, device=robot.device)
    pos_err, rot_err, success = evaluate(robot, t_eval, kind, q, opt.pos_tol, opt.rot_tol,
                                         best=[best_effort])
    extra = {"starts": torch.as_tensor(n_starts_used).reshape(batch),
             "solves": torch.as_tensor(n_solves).reshape(batch)}
    min_distance = None
    if clear:  # measured on the sphere model at the returned q
        from ..collision.cpu import measure_function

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


class CasadiFramesIK:
    """The pose-error NLP of several frames of one robot: ``min sum_f |p_f - p_t,f|^2 +
    w^2 / 2 |R_f - R_t,f|_F^2`` (position frames: the first term), inside the hard limits.

    Each frame's symbolic FK is its own base-to-frame chain (:meth:`difik.Robot.chain`, read from
    the robot's constants), fed with ``scale * q[coord] + offset`` (mimic joints follow their
    masters); joints shared by several frames are one variable."""

    def __init__(self, robot, frames, kinds, options: CasadiOptions):
        from ..casadi_kinematics import symbolic_kinematics as sym_fk

        ca = import_casadi()
        self._ca = ca
        self.frames, self.kinds, self.options = list(frames), list(kinds), options
        dof = robot.dof
        cont = np.asarray(robot.continuous.cpu().numpy(), dtype=bool)
        self.lbx = np.where(cont, -np.inf, robot.lower.detach().cpu().double().numpy())
        self.ubx = np.where(cont, np.inf, robot.upper.detach().cpu().double().numpy())
        q = ca.SX.sym("q", dof)
        cost, params, outs = 0, [], []
        for i, (f, k) in enumerate(zip(frames, kinds)):
            ch = robot.chain(f)
            if ch.spec is None or len(ch.coord) == 0:
                T0 = robot.fk(torch.zeros(dof, dtype=torch.float64), frame=f).cpu().numpy()
                p_f, R_f = ca.DM(T0[:3, 3]), ca.DM(T0[:3, :3])
            else:
                sk = sym_fk(ch.spec, name=f"frame_{i}")
                fk_f = ca.Function(f"difik_fk_{i}", [sk.q], [sk.p, sk.R])
                th = ca.vertcat(*[float(ch.scale[j]) * q[int(ch.coord[j])] + float(ch.offset[j])
                                  for j in range(len(ch.coord))])
                p_f, R_f = fk_f(th)
            p_t = ca.SX.sym(f"p_t{i}", 3)
            params.append(p_t)
            cost = cost + ca.sumsqr(p_f - p_t)
            if k == "pose":
                r_t = ca.SX.sym(f"R_t{i}", 9)
                params.append(r_t)
                cost = cost + 0.5 * options.rot_weight ** 2 * ca.sumsqr(R_f - ca.reshape(r_t, 3, 3))
            outs += [p_f, R_f]
        self._fk = ca.Function("difik_fk_frames", [q], outs)
        self._solver = ca.nlpsol("difik_ik_frames", "ipopt",
                                 {"x": q, "p": ca.vertcat(*params), "f": cost},
                                 _ipopt_options(options))

    def params(self, rows) -> np.ndarray:
        """Parameters of one target: ``rows`` the per-frame ``(4, 4)`` / ``(3,)`` arrays."""
        out = []
        for k, t in zip(self.kinds, rows):
            if k == "pose":
                out += [t[:3, 3], t[:3, :3].reshape(-1, order="F")]
            else:
                out.append(np.asarray(t).reshape(3))
        return np.concatenate(out)

    def errors(self, q, rows):
        """(max position error [m], max rotation error [rad]) over the frames at ``q``."""
        vals = self._fk(q)
        pe, re = 0.0, 0.0
        for i, (k, t) in enumerate(zip(self.kinds, rows)):
            T = np.eye(4)
            T[:3, 3] = np.asarray(vals[2 * i]).reshape(3)
            T[:3, :3] = np.asarray(vals[2 * i + 1])
            p, r = _errors_np(T, t, k)
            pe, re = max(pe, p), max(re, r)
        return pe, re

    def solve(self, x0, p):
        sol = self._solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx)
        stats = self._solver.stats()
        return (np.asarray(sol["x"], dtype=np.float64).reshape(-1),
                str(stats.get("return_status", "unknown")), int(stats.get("iter_count", 0)))


def _ipopt_options(o: CasadiOptions) -> dict:
    opts = {"print_time": bool(o.verbose), "error_on_fail": False,
            "ipopt.print_level": 5 if o.verbose else 0, "ipopt.tol": float(o.tol),
            "ipopt.max_iter": int(o.max_iter), "ipopt.mu_strategy": "adaptive",
            "ipopt.bound_relax_factor": 0.0, "ipopt.acceptable_tol": float(o.acceptable_tol),
            "ipopt.acceptable_iter": int(o.acceptable_iter)}
    if not o.verbose:
        opts["ipopt.sb"] = "yes"
    for k, v in o.ipopt:
        opts[k if k.startswith("ipopt.") else f"ipopt.{k}"] = v
    return opts


def _solve_casadi_frames(robot, target, q0, q_ref, opt, kind, rotation, t_start):
    """solve_casadi for a dict of frame targets (pose-error minimisation over the starts)."""
    from .numerical import build_problem

    if q_ref is not None or rotation != "full":
        raise InvalidArgumentError("solve_casadi with several frames minimises the pose error: "
                                   "q_ref and rotation='best_effort' are single-frame options "
                                   "there (difik.ik.solve takes both with several frames)")
    problem = build_problem(robot, target, q0, kind=kind)
    batch, n, dof = problem.batch, problem.n, robot.dof
    frames, kinds = problem.frames, problem.kinds
    rows = [[problem.target[f].reshape(n, *((4, 4) if k == "pose" else (3,)))[b]
             .detach().cpu().double().numpy() for f, k in zip(frames, kinds)] for b in range(n)]
    key = (robot.fingerprint, tuple(frames), tuple(kinds), opt._nlp_key(), "frames")
    prob = _CACHE.get(key)
    if prob is None:
        prob = _CACHE[key] = CasadiFramesIK(robot, frames, kinds, opt)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    lower = robot.lower.detach().cpu().double().numpy()
    upper = robot.upper.detach().cpu().double().numpy()
    cont = robot.continuous.cpu().numpy()
    gen = torch.Generator().manual_seed(int(opt.seed))
    u = torch.rand(n, opt.n_starts, dof, generator=gen, dtype=torch.float64).numpy()
    starts_all = lower + u * (upper - lower)
    seeds = problem.seeds.detach().cpu().double().numpy()
    q_out = np.zeros((n, dof))
    status, iterations = [], np.zeros(n, dtype=np.int64)
    n_used = np.zeros(n, dtype=np.int64)

    def project(q):
        return np.where(cont, _wrap(q), np.clip(q, lower, upper))

    for b in range(n):
        p = prob.params(rows[b])
        starts = list(seeds[b]) + list(starts_all[b, :opt.n_starts - seeds.shape[1]])
        best = None
        for k, x0 in enumerate(starts):
            q, st, it = prob.solve(x0, p)
            q = project(q)
            pe, re = prob.errors(q, rows[b])
            cost = pe * pe + re * re
            if best is None or cost < best[0]:
                best = (cost, q, st, it)
            if pe <= opt.pos_tol and re <= opt.rot_tol:
                break
        q_out[b], status_b, iterations[b] = best[1], best[2], best[3]
        status.append(status_b)
        n_used[b] = k + 1
    q = robot.clamp(torch.as_tensor(q_out, dtype=robot.dtype, device=robot.device))
    q = q.reshape(*batch, dof)
    pos_err, rot_err, success = evaluate(robot, problem.target, "frames", q, opt.pos_tol,
                                         opt.rot_tol, frames=frames, kinds=kinds,
                                         best=problem.best)
    terms = [(f, k, problem.target[f], (1.0, opt.rot_weight)) for f, k in zip(frames, kinds)]
    if torch.is_grad_enabled() and any(t[2].requires_grad for t in terms):  # implicit.py
        q = implicit.attach(robot, q, terms, success, residual="chordal")
    return IKResult(q=q, success=success, pos_err=pos_err, rot_err=rot_err,
                    iterations=torch.as_tensor(iterations).reshape(batch), pos_tol=opt.pos_tol,
                    rot_tol=opt.rot_tol, status=status, time_s=time.perf_counter() - t_start,
                    extra={"starts": torch.as_tensor(n_used).reshape(batch)})
