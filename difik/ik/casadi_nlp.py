"""The NLPs of the CasADi/IPOPT baseline (:mod:`difik.ik.casadi` solves them): the options
(:class:`CasadiOptions`), the pose-error NLP over the robot's symbolic FK with hard joint
bounds (:class:`CasadiIK`), and the same with one smooth clearance inequality per checked pair
(:class:`CasadiClearanceIK`), each built once per robot and kind and cached."""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from dataclasses import InitVar, dataclass, fields

import numpy as np
import torch

from ..casadi_kinematics import import_casadi, symbolic_kinematics
from ..errors import InvalidArgumentError


@dataclass(frozen=True)
class CasadiOptions:
    """Options of :func:`solve_casadi`. The defaults reach 1e-6 m / 1e-5 rad on 6-7 joint arms.

    Attributes:
        pos_tol: position tolerance [m] of ``success`` and of the early exit over starts.
        rot_tol: rotation tolerance [rad] (ignored for position targets).
        num_seeds: starts per target (``n_starts``, its name before 0.3, still works this
            release with a DeprecationWarning): ``q0`` (when given) plus random ones inside the
            limits (with ``q_ref``, the projected ``q_ref`` is one more, after ``q0``). Without ``q_ref``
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
    num_seeds: int = 32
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
    n_starts: InitVar[int | None] = None

    def __post_init__(self, n_starts):
        if n_starts is not None:  # the old name (difik.ik.IKOptions says num_seeds)
            warnings.warn("CasadiOptions(n_starts=) is deprecated: use num_seeds= (the name "
                          "difik.ik.IKOptions uses); the old name goes in the next release",
                          DeprecationWarning, stacklevel=3)
            object.__setattr__(self, "num_seeds", n_starts)
        for name in ("pos_tol", "rot_tol", "rot_weight", "penalty", "tol", "acceptable_tol",
                     "ref_tol", "constr_viol_tol", "soft_min"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise InvalidArgumentError(f"CasadiOptions.{name} must be a finite number > 0, "
                                           f"got {v!r}")
        for name, least in (("num_seeds", 1), ("q_ref_candidates", 1), ("max_iter", 1),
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
        per_call = {"pos_tol", "rot_tol", "num_seeds", "q_ref_candidates", "seed",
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
        return self._gauss_newton(self._pos_residual, q, p, iterations)[0]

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
        return self._gauss_newton(self._residual, q, p, iterations)

    def _gauss_newton(self, residual, q, p, iterations: int):
        """Gauss-Newton on ``residual(q, p) -> (r, J)``: minimum-norm least-squares steps
        projected into the bounds, each kept only if it lowers ``|r|^2``: ``(q, cost)``."""
        r, J = residual(q, p)
        r, J = np.asarray(r).reshape(-1), np.asarray(J)
        cost = float(r @ r)
        for _ in range(iterations):
            if not cost > 0.0:
                break
            dq = np.linalg.lstsq(J, -r, rcond=None)[0]
            q_new = np.clip(q + dq, self.lbx, self.ubx)
            r_new, J_new = residual(q_new, p)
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


class CasadiClearanceIK:
    """The pose-error NLP of :class:`CasadiIK` with hard clearance constraints::

        min_q  pose cost     s.t.  lower <= q <= upper,   s_k(q) >= margin  for every checked pair

    ``s_k`` is the soft minimum (:func:`difik.collision.symbolic.soft_min`, length ``options.soft_min``) of a link pair's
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
        from ..collision.cpu import _kinematics
        from ..collision.symbolic import clearances

        base = self.base = build_casadi_ik(robot, kind, options)
        ca = self._ca = base._ca
        q = base.kinematics.q
        g, names = clearances(ca, _kinematics(robot).robot, q, self_pairs, world,
                              float(options.soft_min))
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


def _errors_np(T: np.ndarray, target: np.ndarray, kind: str) -> tuple[float, float]:
    """(pos_err [m], rot_err [rad]) of a pose ``T (4, 4)``, same formulas as difik.geometry."""
    if kind == "position":
        return float(np.linalg.norm(T[:3, 3] - target)), 0.0
    pos = float(np.linalg.norm(T[:3, 3] - target[:3, 3]))
    E = target[:3, :3].T @ T[:3, :3]
    s = math.sqrt((E[2, 1] - E[1, 2]) ** 2 + (E[0, 2] - E[2, 0]) ** 2 + (E[1, 0] - E[0, 1]) ** 2)
    return pos, math.atan2(s, E[0, 0] + E[1, 1] + E[2, 2] - 1.0)


class CasadiFramesIK:
    """The pose-error NLP of several frames of one robot: ``min sum_f |p_f - p_t,f|^2 +
    w^2 / 2 |R_f - R_t,f|_F^2`` (position frames: the first term), inside the hard limits.

    Each frame's symbolic FK is its own base-to-frame chain (:meth:`difik.Robot.chain`, read from
    the robot's constants), fed with ``scale * q[coord] + offset`` (mimic joints follow their
    masters); joints shared by several frames are one variable."""

    def __init__(self, robot, frames, kinds, options: CasadiOptions, weights=None, edges=0):
        from ..casadi_kinematics import symbolic_kinematics as sym_fk
        from . import com

        ca = import_casadi()
        self._ca = ca
        self.frames, self.kinds, self.options = list(frames), list(kinds), options
        dof = robot.dof
        cont = np.asarray(robot.continuous.cpu().numpy(), dtype=bool)
        self.lbx = np.where(cont, -np.inf, robot.lower.detach().cpu().double().numpy())
        self.ubx = np.where(cont, np.inf, robot.upper.detach().cpu().double().numpy())
        q = ca.SX.sym("q", dof)
        cost, params, outs = 0, [], []
        weights = [1.0] * len(frames) if weights is None else [float(w) for w in weights]
        for i, (f, k, w) in enumerate(zip(frames, kinds, weights)):
            ch = None if com.is_com(robot, f) else robot.chain(f)
            if ch is None:  # the centre of mass (its horizontal projection: z = 0)
                p_f, R_f = com.symbolic(robot, f)(q)[0], ca.DM.eye(3)
            elif ch.spec is None or len(ch.coord) == 0:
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
            w2 = w * w  # the frame's weight, as in solve (1.0 * x is x, bit for bit)
            cost = cost + w2 * ca.sumsqr(p_f - p_t)
            if k == "pose":
                r_t = ca.SX.sym(f"R_t{i}", 9)
                params.append(r_t)
                cost = cost + (w2 * 0.5 * options.rot_weight ** 2) * ca.sumsqr(
                    R_f - ca.reshape(r_t, 3, 3))
            outs += [p_f, R_f]
        self._fk = ca.Function("difik_fk_frames", [q], outs)
        nlp = {"x": q, "p": ca.vertcat(*params), "f": cost}
        self.edges = int(edges)
        if edges:  # the support region's half-planes a_k . c_xy <= b_k (b_k less the margin)
            a = ca.SX.sym("support_a", 2 * edges)
            b = ca.SX.sym("support_b", edges)
            c = com.symbolic(robot, com.COM)(q)[0]
            nlp["p"] = ca.vertcat(nlp["p"], a, b)
            nlp["g"] = ca.vertcat(*[a[2 * k] * c[0] + a[2 * k + 1] * c[1] - b[k]
                                    for k in range(edges)])
            self._g = ca.Function("difik_support", [q, a, b], [ca.mmax(nlp["g"])])
        self._solver = ca.nlpsol("difik_ik_frames", "ipopt", nlp, _ipopt_options(options))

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

    def support_violation(self, q, p) -> float:
        """The largest ``a_k . c_xy - b_k`` at ``q`` (<= 0: inside), 0 without a region."""
        if not self.edges:
            return 0.0
        e = self.edges
        return float(self._g(q, p[-3 * e:-e], p[-e:]))

    def solve(self, x0, p):
        kw = dict(lbg=-np.inf, ubg=0.0) if self.edges else {}
        sol = self._solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, **kw)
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


def build_casadi_frames_ik(robot, frames, kinds, options: CasadiOptions,
                           weights=None, edges=0) -> "CasadiFramesIK":
    """The cached :class:`CasadiFramesIK` of ``robot`` for these frames, kinds and weights
    (and ``edges`` half-planes of a support region for the centre of mass, 0: none)."""
    weights = tuple(1.0 for _ in frames) if weights is None else tuple(float(w) for w in weights)
    key = (robot.fingerprint, tuple(frames), tuple(kinds), options._nlp_key(), "frames", weights,
           int(edges))
    prob = _CACHE.get(key)
    if prob is None:
        prob = _CACHE[key] = CasadiFramesIK(robot, frames, kinds, options, weights, edges)
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return prob
