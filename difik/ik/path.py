"""IK along a whole path: :func:`solve_path`, exact at every waypoint, no jumps, inside the
velocity limits, the whole path in view (``docs/path.md``).

The answer is the optimum of one stated problem over the joint path ``Q = (q_0 .. q_{N-1})``
(:mod:`difik.ik.path_nlp`)::

    min_Q  1/2 sum_k (dt_mean / dt_k)^2 |q_k - q_{k-1}|^2       the least total joint motion
           + 1/2 w_ref sum_k |q_k - q_ref|^2                     (with q_ref)
           + 1/2 w_rot sum_k |R_k - R_t,k|_F^2                   (best-effort rotations only)
    s.t.   every frame of every waypoint exact (position; vee(R_t^T R) = 0, trace >= 1)
           |q_k - q_{k-1}| <= v_max dt_k per joint (q_{-1} = q0 where given)
           lower <= q_k <= upper;  clearance(q_k) >= margin (world=, self_collision=)

**The method, the whole path in view.**

1. *Candidates*: ``PathOptions.tracks`` tracks of IK answers along the path
   (:func:`_tracks`): each waypoint's solve warm-started from the track's previous answer (one
   seed, no restart, so a track stays on its stretch of the self-motion), all tracks of a
   waypoint in one batched ``solve``; track 0 starts from ``q0``, the others from random seeds,
   and a track that fails or meets another starts again.
2. *A dynamic programme* (:func:`_dp`) picks one candidate per waypoint: the least total squared
   motion among the sequences whose steps stay inside the velocity limits. This is where a
   choice of self-motion that dooms a causal solver many waypoints later is avoided.
3. *The whole path at once* from the programme's path: Newton's method on the problem's block
   structure (:mod:`difik.ik.path_newton`), kept where it converges with every inequality
   inactive; else IPOPT on one sparse NLP whose Jacobian is block-diagonal and Hessian
   block-tridiagonal, cached per layout (frames, kinds, ``N``).
4. *Collisions*: clearance constraints on the (waypoint, pair)s the spheres put within
   :data:`CLEARANCE_BAND` of the margin, added until the answer is clear.
5. *Honest*: where the path cannot be followed, the waypoints from the first failure on become
   least-squares terms of the same problem (the path as close as the limits let it come, still
   inside the velocity limits, no jump).

**The verdict** per waypoint, recomputed from the returned ``q``: every frame within
``pos_tol``/``rot_tol`` (:func:`difik.ik.result.evaluate`), inside the joint limits, the step
from the previous waypoint (or ``q0``) within ``velocity_limits * dt`` per joint, and with
``world=``/``self_collision=`` clear by ``margin`` on the collision verdict every solver uses
(:func:`difik.collision.cpu.measure_function`). The first waypoint that fails ends the path
that can be executed: ``fraction`` is the share before it (MoveIt's word), ``first_failure``
its index and ``reason`` why: "out of reach" (no configuration inside the limits reaches it:
a plain ``solve`` of it fails too), "joint limit" / "velocity limit" (reachable alone, not
along this path), "collision" (held off the target by the clearance). Every waypoint after it
is a failure too.

**The gradient**: the answer is a KKT point of the problem above, so autograd through
``PathResult.q`` applies the implicit function theorem to its optimality conditions at the
answer (:meth:`difik.ik.path_nlp.PathNLP.adjoint`: Newton's or IPOPT's multipliers and active
set, CasADi's
Hessian of the Lagrangian, constraint Jacobian and parameter derivatives, one sparse solve).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import InputTypeError, InvalidArgumentError, ShapeError
from ..robot import Robot
from . import path_newton, path_nlp
from .com import COM_XY
from .problem import build_problem, pack_targets, resolve_options


#: ``PathResult.extra["status"]`` where Newton's method (:mod:`difik.ik.path_newton`) gave the
#: answer (IPOPT's ``return_status`` otherwise).
NEWTON_STATUS = "Newton_Converged"


@dataclass(frozen=True)
class PathOptions:
    """Options of :func:`solve_path`.

    Attributes:
        pos_tol, rot_tol: the tolerances of every waypoint [m, rad] (those of ``solve``).
        tracks: candidate answers per waypoint that the dynamic programme chooses among (each
            a track along the path: a few damped Gauss-Newton steps a waypoint from the track's
            last answer).
        tol: IPOPT's tolerance on the path problem (optimality and constraint violation).
        max_iterations: IPOPT's iterations.
        ref_weight: weight of ``1/2 |q_k - q_ref|^2`` against the path's squared motion.
        rotation_weight: weight of a best-effort rotation's ``1/2 |R - R_t|_F^2`` against
            the path's squared motion [rad^2 per unit]: large, so the rotation comes as close
            as the exact positions and the limits allow.
        newton: refine by Newton's method on the path's block structure first
            (:mod:`difik.ik.path_newton`: the same KKT point where every inequality is inactive,
            a fraction of IPOPT's time); False: IPOPT always.
    """

    pos_tol: float = 1e-5
    rot_tol: float = 1e-4
    tracks: int = 16
    tol: float = 1e-10
    max_iterations: int = 300
    ref_weight: float = 1e-3
    rotation_weight: float = 1e2
    newton: bool = True

    def __post_init__(self):
        for name in ("pos_tol", "rot_tol", "tol", "rotation_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    v > 0 and math.isfinite(v)):
                raise InvalidArgumentError(f"PathOptions.{name} must be a finite number > 0, "
                                           f"got {v!r}")
        v = self.ref_weight
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                v >= 0 and math.isfinite(v)):
            raise InvalidArgumentError(f"PathOptions.ref_weight must be a finite number >= 0, "
                                       f"got {v!r}")
        if not isinstance(self.newton, bool):
            raise InvalidArgumentError(f"PathOptions.newton must be a bool, got {self.newton!r}")
        for name, least in (("tracks", 1), ("max_iterations", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise InvalidArgumentError(f"PathOptions.{name} must be an int >= {least}, got "
                                           f"{v!r}")


@dataclass
class PathResult:
    """A joint path for a path of targets (:func:`solve_path`).

    Attributes:
        q: ``(N, dof)`` one configuration per waypoint.
        success: ``(N,)`` True for the waypoints of the executable prefix: each within the
            tolerances, inside the joint limits, its step from the previous one within
            ``velocity_limits * dt``, clear by ``margin`` where collisions are asked for.
        pos_err, rot_err: ``(N,)`` (``(N, F)`` for several frames) errors [m, rad].
        step_ratio: ``(N,)`` the largest ``|q_k - q_{k-1}| / (v_max dt_k)`` over the joints
            (<= 1 inside the velocity limits; 0 for a first waypoint without ``q0``).
        min_distance: ``(N,)`` the least clearance [m] where collisions are asked for, else None.
        fraction: the share of waypoints before the first failure (1.0: the whole path).
        first_failure: the index of the first failing waypoint, or None.
        reason: why it fails ("out of reach", "joint limit", "velocity limit", "collision"), or
            None; ``reasons`` per waypoint ("" where it passes, "after" behind a failure).
        iterations: path steps taken; time_s: wall time of the call [s].
    """

    q: torch.Tensor
    success: torch.Tensor
    pos_err: torch.Tensor
    rot_err: torch.Tensor
    step_ratio: torch.Tensor
    fraction: float
    first_failure: int | None
    reason: str | None
    reasons: list = field(default_factory=list)
    min_distance: torch.Tensor | None = None
    iterations: int = 0
    pos_tol: float = 1e-5
    rot_tol: float = 1e-4
    time_s: float = 0.0
    extra: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        n = self.success.numel()
        tail = "" if self.first_failure is None else (
            f", first failure at waypoint {self.first_failure} ({self.reason})")
        return (f"PathResult({int(self.success.sum())}/{n} waypoints, fraction "
                f"{self.fraction:.3f}{tail}, time {self.time_s:.3f} s)")


# --------------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------------


class _Path:
    """The path's data on the float64 CPU robot: targets per frame, the layout, the limits."""

    def __init__(self, robot, problem, dt, q0, q_ref, opt: PathOptions):
        self.robot, self.opt = robot, opt
        self.N, self.n = problem.n, robot.dof
        self.frames = [None] if problem.frames is None else list(problem.frames)
        if problem.frames is None:
            t = problem.target.reshape(self.N, *((4, 4) if problem.kind == "pose" else (3,)))
            self.targets = [t.detach()]
        else:
            self.targets = [problem.target[f].reshape(
                self.N, *((4, 4) if k == "pose" else (3,))).detach()
                for f, k in zip(problem.frames, problem.kinds)]
        self.layout = problem.layout
        self.weights = None if problem.frames is None else dict(zip(problem.frames,
                                                                    problem.weights))
        self.kinds, self.best = list(problem.kinds), list(problem.best)
        self.dt = dt  # (N,)
        self.c = 1.0 / (dt * dt)  # the speed weights
        self.q0, self.q_ref = q0, q_ref
        self.lo, self.hi = robot.lower.double(), robot.upper.double()
        self.cont = robot.continuous
        self.vmax = robot.velocity_limits.double()
        self.vdt = self.vmax[None, :] * dt[:, None]  # (N, n)
        self.soft = torch.zeros(self.N, dtype=torch.bool)  # out of reach: least squares
        self._packed = None

    def steps(self, Q):
        """``(N, n)``: ``q_k - q_{k-1}`` (the first: from ``q0``, zero without it)."""
        first = (Q[:1] - self.q0[None]) if self.q0 is not None else torch.zeros_like(Q[:1])
        return torch.cat([first, Q[1:] - Q[:-1]])

    def packed(self) -> np.ndarray:
        """The targets in the packed layout (:func:`pack_targets`), packed once."""
        if self._packed is None:
            self._packed = pack_targets([t.numpy() for t in self.targets])
        return self._packed


# --------------------------------------------------------------------------------------------
# The whole path in view: candidates, a dynamic programme, IPOPT
# --------------------------------------------------------------------------------------------


class _TrackStep:
    """One waypoint's step of every track, compiled (one SX function over the tracks' rows,
    :class:`difik.jit.Mapped`): ``ITERATIONS`` damped Gauss-Newton steps on the waypoint's task
    rows from the track's last answer, each capped at ``MAX_STEP`` and clamped into the joint
    limits, then the frames' errors: ``(q (K, n), tgt (K, 12 F)) -> [q, pos_err (F),
    rot_err (F)]``. Built once per robot and layout (the robot's data)."""

    ITERATIONS, MAX_STEP = 4, 0.2

    def __init__(self, robot, layout, rot_weight):
        from ..casadi_kinematics import import_casadi
        from ..jit import Mapped
        from .sx import frame_kinematics
        from .sx_math import _dls, frame_errors, task_error

        ca = import_casadi()
        n = robot.dof
        frames = [robot.ee] if layout.frames is None else list(layout.frames)
        F = len(frames)
        fk = [frame_kinematics(robot, f) for f in frames]
        lo = robot.lower.detach().cpu().double().numpy()
        hi = robot.upper.detach().cpu().double().numpy()
        cont = robot.continuous.cpu().numpy()
        q0, t = ca.SX.sym("q", n), ca.SX.sym("t", 12 * F)
        q = q0
        for _ in range(self.ITERATIONS):
            es, Js = [], []
            for i, (k, b, w) in enumerate(zip(layout.kinds, layout.best, layout.weights)):
                p, R, J = fk[i](q)
                full = k == "pose" and not b
                dp, er = task_error(ca, p, R, t[12 * i:12 * i + 12], full)
                es += [w * dp[r] for r in range(3)]
                Js += [[w * J[r, c] for c in range(n)] for r in range(3)]
                if full:
                    es += [w * rot_weight * er[r] for r in range(3)]
                    Js += [[w * rot_weight * J[3 + r, c] for c in range(n)] for r in range(3)]
            lam = 1e-9 + 1e-4 * sum(e * e for e in es)
            dq = ca.vertcat(*_dls(ca, Js, es, lam, len(es), n))
            big = ca.mmax(ca.fabs(dq))
            dq = dq * (self.MAX_STEP / ca.fmax(big, self.MAX_STEP))
            q = ca.vertcat(*[q[c] + dq[c] if cont[c] else ca.fmin(ca.fmax(q[c] + dq[c], lo[c]),
                                                                  hi[c]) for c in range(n)])
        errs = []
        for i, k in enumerate(layout.kinds):
            p, R, _ = fk[i](q)
            errs.append(frame_errors(ca, p, R, t[12 * i:12 * i + 12], k == "pose"))
        out = ca.vertcat(q, *[e[0] for e in errs], *[e[1] for e in errs])
        self.F, self.n = F, n
        self.judged = layout.judged
        self.lo, self.hi = lo, hi
        self.fn = Mapped(ca.Function("difik_path_track", [q0, t], [ca.densify(out)]),
                         "path_track")

    def __call__(self, q, tgt, pos_tol, rot_tol):
        """``(q (K, n), ok (K,))`` one waypoint on: the new answers and which are exact."""
        from .problem import judge

        out = self.fn(q, tgt)
        n, F = self.n, self.F
        qn, pos, rot = out[:, :n], out[:, n:n + F], out[:, n + F:]
        return qn, judge(qn, pos, rot, self.lo, self.hi, self.judged, pos_tol, rot_tol)


#: The rotation rows' weight [m/rad] in the tracks' Gauss-Newton steps (their scaling only).
TRACK_ROT_WEIGHT = 0.3


def _track_step(robot, layout, rot_weight):
    cache = robot.data.ik.setdefault("path_tracks", {})
    key = (layout, float(rot_weight))
    st = cache.get(key)
    if st is None:
        st = cache[key] = _TrackStep(robot, layout, rot_weight)
    return st


def _tracks(robot, path, q_start, generator, K):
    """``(N, K, n)`` candidate configurations per waypoint and ``(N, K)`` whether each is an
    answer (exact, inside the limits): ``K`` tracks along the path, each waypoint's answer a few
    damped Gauss-Newton steps from the track's previous one (:class:`_TrackStep`, all tracks in
    one compiled call: a track stays on its stretch of the self-motion), every other track from
    its previous answer plus its last step (the self-motion's velocity kept). Track 0 starts
    from ``q_start``; the others from random seeds. A track that fails or runs into another starts
    again from a plain solve (random seeds; the DP decides whether a jump to it is allowed)."""
    from .solve import solve

    opt = path.opt
    N, n = path.N, path.n
    kw = dict(pos_tol=opt.pos_tol, rot_tol=opt.rot_tol, kind=_kind(path),
              rotation=_rotation(path), weights=path.weights, **path.collision)
    step = None if path.collision else _track_step(robot, path.layout, TRACK_ROT_WEIGHT)
    tgt_all = path.packed()
    C = np.empty((N, K, n))
    ok = np.zeros((N, K), dtype=bool)
    q = np.repeat(q_start.numpy()[None], K, 0)
    fresh = np.ones(K, dtype=bool)
    fresh[0] = False
    # every other track continues its last step (a smooth path keeps its self-motion's
    # velocity; a least-norm step from the last answer stops it): two continuations of each
    # stretch of the self-motion for the programme to choose between
    keep = np.zeros(K, dtype=bool)
    keep[1::2] = True
    vel = np.zeros((K, n))
    lo, hi = path.lo.numpy(), path.hi.numpy()
    for k in range(N):
        if fresh.any():
            idx = np.flatnonzero(fresh)
            r = solve(robot, _path_targets(path, torch.full((len(idx),), k, dtype=torch.long)),
                      generator=generator, num_seeds=2, **kw)
            q[idx] = r.q.numpy()
            vel[idx] = 0.0
        if step is not None:
            q_prev = q.copy()
            guess = np.where(keep[:, None], np.clip(q + vel, lo, hi), q)
            q, good = step(guess, np.repeat(tgt_all[k:k + 1], K, 0), opt.pos_tol, opt.rot_tol)
            vel = q - q_prev
        else:  # collision-aware candidates: the clearance solve
            tk = _path_targets(path, torch.full((K,), k, dtype=torch.long))
            res = solve(robot, tk, q0=torch.from_numpy(q), num_seeds=0, restarts=False,
                        max_iterations=12, **kw)
            q, good = res.q.numpy().copy(), res.success.numpy()
        C[k], ok[k] = q, good
        # tracks that failed, or that met another one, start again
        dup = np.zeros(K, dtype=bool)
        if K > 1:
            dist = np.abs(q[:, None] - q[None]).max(-1) + np.triu(np.full((K, K), np.inf))
            dup = (dist < 1e-3).any(-1)
        fresh = ~good | dup
        if K > 1:  # track 0, the one from q0, lags rather than jumps while another track holds
            fresh[0] = fresh[0] and not good[1:].any()
    return torch.from_numpy(C), torch.from_numpy(ok)


def _dp(path, C, ok, q0):
    """The least-cost sequence of candidates (one per waypoint): cost ``sum_k |q_k -
    q_{k-1}|^2 / dt_k^2`` (plus ``q_ref``'s term), a transition allowed only inside the
    velocity limits (a hair inside) and only between answers; where no
    allowed sequence exists, the violations are paid for instead (and the verdict reports
    them). Returns ``(N, n)``."""
    N, K, n = C.shape
    Cn, okn = C.numpy(), ok.numpy()
    c = path.c.numpy()
    bound = path.vdt.numpy() * 0.999  # the velocity limits, a hair inside
    big = 1e6
    q_ref = None if path.q_ref is None else path.q_ref.numpy()

    def own(k):
        v = np.where(okn[k], 0.0, big * 1e3)
        if q_ref is not None:
            v = v + 0.5 * path.opt.ref_weight * ((Cn[k] - q_ref) ** 2).sum(-1)
        return v

    if q0 is not None:
        d = Cn[0] - q0.numpy()[None]
        V = own(0) + 0.5 * c[0] * (d * d).sum(-1) + big * (
            (np.abs(d) - bound[0]).clip(min=0) ** 2).sum(-1) * c[0]
    else:
        V = own(0)
    back = np.zeros((N, K), dtype=np.int64)
    for k in range(1, N):
        d = Cn[k][None, :, :] - Cn[k - 1][:, None, :]  # (from, to, n)
        cost = 0.5 * c[k] * (d * d).sum(-1) + big * c[k] * (
            (np.abs(d) - bound[k]).clip(min=0) ** 2).sum(-1)
        tot = V[:, None] + cost
        back[k] = tot.argmin(0)
        V = tot[back[k], np.arange(K)] + own(k)
    i = int(V.argmin())
    out = np.empty((N, n))
    for k in reversed(range(N)):
        out[k] = Cn[k, i]
        i = back[k, i]
    return torch.from_numpy(out)


#: Pairs the spheres put closer than ``margin`` + this [m] at a waypoint get a clearance
#: constraint there.
CLEARANCE_BAND = 0.03


def _near_pairs(robot, path, paths, world, self_collision) -> dict:
    """``{waypoint: (self pairs, world pairs)}`` closer than ``margin + CLEARANCE_BAND`` on the
    spheres in any of ``paths`` (each ``(N, n)``)."""
    from ..collision.distances import distances

    out = {}
    for Q in paths:
        with torch.no_grad():
            d = distances(robot, Q, world=world, self_collision=self_collision)
        near = (d.values < path.margin + CLEARANCE_BAND).nonzero().tolist()
        for k, i in near:
            sp, wp = out.setdefault(k, (set(), set()))
            (wp if bool(d.is_world[i]) else sp).add(tuple(d.pairs[i]))
    return out


def _kind(path):
    """The ``kind=`` of the path's targets for ``solve`` (a batch of three positions is
    ambiguous without it)."""
    return path.kinds[0] if path.frames == [None] else dict(zip(path.frames, path.kinds))


def _rotation(path):
    return ("best_effort" if path.best[0] else "full") if path.frames == [None] else {
        f: ("best_effort" if b else "full") for f, b in zip(path.frames, path.best)}


def _waypoint(path, k):
    return _path_targets(path, k)


def _path_targets(path, idx):
    """The targets of waypoints ``idx`` as ``solve`` takes them (``"com_xy"``: its two
    coordinates, the problem's third a padded zero)."""
    if path.frames == [None]:
        return path.targets[0][idx]
    return {f: t[idx][..., :2] if f == COM_XY else t[idx]
            for f, t in zip(path.frames, path.targets)}


def solve_path(robot, targets, q0=None, dt=0.05, *, q_ref=None, kind=None, rotation="full",
               weights=None, world=None, self_collision: bool = False, margin: float = 0.0,
               options: PathOptions | None = None, generator: torch.Generator | None = None,
               **overrides) -> PathResult:
    """IK along a whole path: one joint path exact at every waypoint, within the joint and
    velocity limits, no jumps, the optimum of the problem in the module docs.

    Args:
        robot: a :class:`difik.Robot` (float64 or float32, any device: solved in float64 on
            the CPU). A floating robot's path is its lifted robot's (:mod:`difik.ik.floating`)
            in one chart at the start's base pose (``q0``'s, else ``q_ref``'s, else the
            neutral pose; level with the ground where a centre-of-mass target asks for it):
            ``q (N, nq)`` on the free flyer, the steps and ``step_ratio`` in the chart's
            coordinates (the base's six, unbounded unless ``velocity_limits`` bound them).
        targets: ``(N, 4, 4)`` poses, ``(N, 3)`` positions, or a dict ``{frame: (N, ...)}`` as
            in :func:`difik.ik.solve`.
        q0: ``(dof,)`` the configuration the robot starts in: the first waypoint's step is
            from it (within the velocity limits). None: the start is free (the first waypoint
            from a plain ``solve``).
        dt: the time between waypoints [s]: a number or ``(N,)`` per waypoint (``dt[0]``: from
            ``q0`` to the first).
        q_ref: optional ``(dof,)`` posture the path relaxes towards (a secondary term).
        kind, rotation, weights: as in :func:`difik.ik.solve` (``rotation="best_effort"``: the
            positions exact, the rotations as close as they allow).
        world, self_collision, margin: collision-aware, as in ``solve``; judged by the same
            verdict.
        options: :class:`PathOptions`; ``**overrides`` set single fields.
        generator: seeds the candidates' random starts (default: a fixed seed, so the same
            path gives the same answer).

    Returns:
        :class:`PathResult`.

    Raises:
        ShapeError: targets without one batch axis, ``q0``/``q_ref``/``dt`` of the wrong shape.
        InvalidArgumentError: a non-positive ``dt``, bad options, a ``"com_support"`` target.
    """
    t_start = time.perf_counter()
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot must be a difik.Robot (see difik.load), got "
                             f"{type(robot).__name__}")
    if isinstance(targets, dict) and "com_support" in targets:
        raise InvalidArgumentError(
            "solve_path does not take a 'com_support' region yet (difik.ik.solve, the Tracker "
            "and solve_casadi do); hold the centre of mass with 'com_xy' along the path instead")
    if robot.floating:  # the lifted robot's path, in one chart at the start's base pose
        from . import floating

        return floating.solve_path(
            solve_path, robot, targets, q0, dt, q_ref=q_ref, kind=kind, rotation=rotation,
            weights=weights, world=world, self_collision=self_collision, margin=margin,
            options=options, generator=generator, **overrides)
    opt = resolve_options(options, PathOptions(), overrides, "path")
    if generator is None:  # the same path gives the same answer
        generator = torch.Generator().manual_seed(0)
    r64 = robot if (robot.dtype == torch.float64 and robot.device.type == "cpu") else \
        robot.data.memo.get("float64_cpu")
    if r64 is None:  # one float64 CPU copy per robot: its compiled kernels are kept
        r64 = robot.data.memo["float64_cpu"] = robot.to(torch.float64, "cpu")
    tg = {f: _cpu64(t) for f, t in targets.items()} if isinstance(targets, dict) else \
        _cpu64(targets)
    problem = build_problem(r64, tg, kind=kind, rotation=rotation, weights=weights)
    if len(problem.batch) != 1 or problem.n < 1:
        raise ShapeError("targets", tuple(problem.batch), "a path: (N, 4, 4) poses, (N, 3) "
                         "positions or a dict of them, N >= 1")
    N = problem.n
    dt_t = _as_dt(dt, N)
    q0_t = None if q0 is None else _vector(r64, q0, "q0")
    q_ref_t = None if q_ref is None else _vector(r64, q_ref, "q_ref")
    measure = None
    if world is not None or self_collision:
        from ..collision.cpu import measure_function
        from ..collision.model import check_request

        check_request(r64, world, self_collision)
        measure = measure_function(r64, world, self_collision, float(margin))
    path = _Path(r64, problem, dt_t, q0_t, q_ref_t, opt)
    path.margin = float(margin)
    path.leaf_targets = [targets[f] for f in path.frames] if isinstance(targets, dict) else \
        [targets]
    path.q0_leaf, path.q_ref_leaf = q0, q_ref
    # 1. a start for the path: the first waypoint from q0 (or a plain solve of it)
    if q0_t is not None:
        q_start = r64.clamp(q0_t)
    else:
        from .solve import solve

        q_start = solve(r64, _waypoint(path, 0), q_ref=q_ref_t, generator=generator,
                        pos_tol=opt.pos_tol, rot_tol=opt.rot_tol, kind=_kind(path),
                        rotation=_rotation(path), weights=path.weights).q
    # 2. candidates along the path and the dynamic programme's choice among them
    path.collision = dict(world=world, self_collision=self_collision, margin=margin) if (
        world is not None or self_collision) else {}
    C, ok = _tracks(r64, path, q_start, generator, opt.tracks)
    Q_dp = _dp(path, C, ok, q0_t)
    path.soft = _out_of_reach(r64, path, C, ok, generator)
    # 3. the whole path at once (IPOPT), from the programme's path
    run = _Run(r64, path, opt, q0_t, q_ref_t, dt_t)
    Q, status, its, lam_g, lam_x = run(Q_dp.numpy(), path.soft)
    path.soft_used = path.soft.clone()
    Q = torch.from_numpy(Q)
    res = _verdict(r64, robot, problem, path, Q, measure, its, t_start)
    if measure is not None:  # 4. clearance where the spheres come near, until clear
        Q, res, status, lam_g, lam_x, its = _clearance_stage(
            r64, robot, problem, path, run, Q, Q_dp, res, measure, world, self_collision, its,
            t_start, (status, lam_g, lam_x))
    if res.fraction < 1:  # 5. honest when the path cannot be followed
        res, Q, status, lam_g, lam_x, its = _honest(r64, robot, problem, path, run, res, Q,
                                                    Q_dp, status, measure, its, t_start,
                                                    (lam_g, lam_x))
    res.extra.update(status=status, start=Q_dp)
    if torch.is_grad_enabled() and path.soft_used is not None and status.startswith(
            ("Solve_Succeeded", "Solved_To_Acceptable", NEWTON_STATUS)):
        info = (run.nlp, Q.numpy().reshape(-1).copy(), run.params(path.soft_used), lam_g,
                lam_x, path.soft_used.numpy())
        res.q = _attach(path, res.q, info)
    res.time_s = time.perf_counter() - t_start
    return res


class _Run:
    """The path problem from a start, with a set of waypoints relaxed to least squares:
    Newton's method on its block structure (:mod:`difik.ik.path_newton`), else IPOPT on its NLP
    (:mod:`difik.ik.path_nlp`, built on first use: a path Newton answers without a gradient
    asked never builds it)."""

    def __init__(self, r64, path, opt, q0, q_ref, dt):
        self.r64, self.path, self.opt, self.q0, self.q_ref = r64, path, opt, q0, q_ref
        self._nlp, self._clear = None, False
        self.c = ((float(dt.mean()) / dt) ** 2).numpy()
        self.newton = opt.newton

    @property
    def nlp(self):
        if self._nlp is None:
            opt, path = self.opt, self.path
            self._nlp = path_nlp.build(self.r64, path.layout, path.N, self.q0 is not None,
                                       opt.tol, opt.max_iterations)
        return self._nlp

    def _args(self, soft):
        opt = self.opt
        return (self.path.packed(), soft.numpy(), self.c,
                None if self.q0 is None else self.q0.numpy(),
                None if self.q_ref is None else self.q_ref.numpy(),
                opt.ref_weight if self.q_ref is not None else 0.0, opt.rotation_weight)

    def __call__(self, X0, soft):
        path = self.path
        if not bool(soft.any()) and not self._clear and self.newton:
            # Newton on the block structure first (difik.ik.path_newton): IPOPT's KKT point
            # where every inequality is inactive, else None and IPOPT decides
            opt = self.opt
            X0 = np.clip(X0, path.lo.numpy(), path.hi.numpy())
            out = path_newton.refine(
                self.r64, path.layout, X0, path.packed(), self.c,
                None if self.q0 is None else self.q0.numpy(),
                None if self.q_ref is None else self.q_ref.numpy(),
                opt.ref_weight if self.q_ref is not None else 0.0, path.lo.numpy(),
                path.hi.numpy(), path.vdt.numpy(), opt.tol)
            if out is not None:
                Q, its, lam_g, lam_x = out
                return Q, NEWTON_STATUS, its, lam_g, lam_x
        return self.nlp.solve(X0, *self._args(soft), path.lo.numpy(), path.hi.numpy(),
                              path.vdt.numpy(), path.margin)

    def params(self, soft):
        return self.nlp.params(*self._args(soft))

    def with_clearance(self, world, sel):
        opt = self.opt
        self._clear = bool(sel)
        self._nlp = path_nlp.build(self.r64, self.path.layout, self.path.N, self.q0 is not None,
                                  opt.tol, opt.max_iterations, world=world, clear_sel=[
                                      (k, sorted(sp), sorted(wp))
                                      for k, (sp, wp) in sorted(sel.items())])


def _clearance_stage(r64, robot, problem, path, run, Q, Q_dp, res, measure, world,
                     self_collision, its, t_start, last):
    """Clearance constraints on the (waypoint, pair)s the spheres put near, added until the
    answer is clear (each run from the programme's path, whose candidates are clear)."""
    status, lam_g, lam_x = last
    sel = {}
    for _ in range(3):
        if not bool((res.min_distance < path.margin).any()):
            break
        grown = False
        for k, (sp, wp) in _near_pairs(r64, path, (Q, Q_dp), world, self_collision).items():
            old_sp, old_wp = sel.get(k, (set(), set()))
            if not (sp <= old_sp and wp <= old_wp):
                sel[k] = (old_sp | sp, old_wp | wp)
                grown = True
        if not grown:
            break
        run.with_clearance(world, sel)
        Qn, status, k_it, lam_g, lam_x = run(Q_dp.numpy(), path.soft)
        its += k_it
        Q = torch.from_numpy(Qn)
        res = _verdict(r64, robot, problem, path, Q, measure, its, t_start)
    return Q, res, status, lam_g, lam_x, its


def _honest(r64, robot, problem, path, run, res, Q, Q_dp, status, measure, its, t_start,
            last):
    """The waypoints from the first failure on as least-squares terms (the path as close as
    the limits let it come, no jump); where even that prefix is infeasible, an earlier one.
    Returns the best answer: its result, ``Q``, status, multipliers and the steps taken."""
    lam_g, lam_x = last
    alt = _verdict(r64, robot, problem, path, Q_dp, measure, 0, t_start)
    best = max((res, Q, status), (alt, Q_dp, "dynamic programme (IPOPT: " + status + ")"),
               key=lambda r: (r[0].fraction, int(r[0].success.sum())))
    j = best[0].first_failure
    for _ in range(4):
        soft = path.soft | (torch.arange(path.N) >= j)
        Qs, st, k, lg, lx = run(best[1].numpy(), soft)
        its += k
        Qs = torch.from_numpy(Qs)
        rs = _verdict(r64, robot, problem, path, Qs, measure, its, t_start)
        if st in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            best = (rs, Qs, st + f" (from waypoint {j} on: least squares)")
            lam_g, lam_x, path.soft_used = lg, lx, soft
            break
        j = max(0, j - max(1, path.N // 8))
    res, Q, status = best
    if status.startswith("dynamic"):
        path.soft_used = None
    return res, Q, status, lam_g, lam_x, its


def _cpu64(t):
    if isinstance(t, torch.Tensor):
        return t.detach().to(torch.float64, copy=False).cpu() if not t.requires_grad else \
            t.to(torch.float64).cpu()
    return t


def _as_dt(dt, N):
    d = torch.as_tensor(dt, dtype=torch.float64).detach().cpu()
    if d.dim() == 0:
        d = d.expand(N).clone()
    if d.shape != (N,):
        raise ShapeError("dt", tuple(d.shape), f"a number or ({N},): one per waypoint")
    if not bool((d > 0).all()) or not bool(torch.isfinite(d).all()):
        raise InvalidArgumentError(f"dt must be finite and > 0, got {d.tolist()[:5]}...")
    return d


def _vector(robot, x, name):
    v = torch.as_tensor(x, dtype=torch.float64).detach().cpu()
    if v.shape != (robot.dof,):
        raise ShapeError(name, tuple(v.shape), f"({robot.dof},): one configuration")
    if not bool(torch.isfinite(v).all()):
        raise InvalidArgumentError(f"{name} has NaN or inf entries")
    return v


def _out_of_reach(robot, path, C, ok, generator):
    """``(N,)`` bool: the waypoints no track reached that a plain solve (random seeds, inside
    the limits) does not reach either."""
    from .solve import solve

    far = ~ok.any(-1)
    soft = torch.zeros(path.N, dtype=torch.bool)
    if bool(far.any()):
        idx = far.nonzero().squeeze(-1)
        res = solve(robot, _path_targets(path, idx), generator=generator,
                    pos_tol=path.opt.pos_tol, rot_tol=path.opt.rot_tol, kind=_kind(path),
                    rotation=_rotation(path), weights=path.weights)
        soft[idx[~res.success]] = True
    return soft


def _verdict(r64, robot, problem, path, Q, measure, its, t_start):
    """The result: every waypoint judged from the returned ``q`` (module docs)."""
    from .result import evaluate

    opt = path.opt
    cont = path.cont
    Qw = torch.where(cont, torch.remainder(Q + math.pi, 2 * math.pi) - math.pi, Q) \
        if bool(cont.any()) else Q
    with torch.no_grad():
        pos, rot, ok = evaluate(r64, problem.target, problem.kind, Qw, opt.pos_tol, opt.rot_tol,
                                frames=problem.frames, kinds=problem.kinds, best=problem.best)
        pos, rot = pos.reshape(problem.batch + pos.shape[1:]), rot.reshape(problem.batch +
                                                                           rot.shape[1:])
        ok = ok.reshape(-1)
        ratio = (path.steps(Q).abs() / path.vdt).amax(-1)
        vel_ok = ratio <= 1.0
    dmin = None
    clear = torch.ones(path.N, dtype=torch.bool)
    if measure is not None:
        dmin = torch.from_numpy(np.asarray(measure(Qw.numpy()), dtype=np.float64))
        clear = dmin >= path.margin
    own = ok & vel_ok & clear
    reasons = []
    for k in range(path.N):
        if bool(own[k]):
            reasons.append("")
        elif not bool(ok[k]):
            if bool(path.soft[k]):
                reasons.append("out of reach")
            elif dmin is not None and float(dmin[k]) < path.margin + 1e-4:
                reasons.append("collision")  # held off the target by the clearance
            else:
                near = bool(((Qw[k] - path.lo).abs() < 1e-6).any() or
                            ((path.hi - Qw[k]).abs() < 1e-6).any())
                reasons.append("joint limit" if near or not bool(
                    r64.within_limits(Qw[k])) else "velocity limit")
        elif not bool(vel_ok[k]):
            reasons.append("velocity limit")
        else:
            reasons.append("collision")
    bad = (~own).nonzero()
    first = int(bad[0, 0]) if len(bad) else None
    success = own.clone()
    if first is not None:
        success[first:] = False
        for k in range(first + 1, path.N):
            reasons[k] = reasons[k] or "after"
    q_out = Qw
    dev, dtp = robot.device, robot.dtype
    return PathResult(
        q=q_out.to(dtype=dtp, device=dev), success=success.to(dev),
        pos_err=pos.to(dtype=dtp, device=dev), rot_err=rot.to(dtype=dtp, device=dev),
        step_ratio=ratio.to(dtype=dtp, device=dev), fraction=(first if first is not None
                                                              else path.N) / path.N,
        first_failure=first, reason=None if first is None else reasons[first], reasons=reasons,
        min_distance=None if dmin is None else dmin.to(dtype=dtp, device=dev), iterations=its,
        pos_tol=opt.pos_tol, rot_tol=opt.rot_tol, time_s=time.perf_counter() - t_start,
        extra={"out_of_reach": path.soft.clone()})


class _PathGrad(torch.autograd.Function):
    """``Q`` unchanged forward; backward: the implicit function theorem on the path problem's
    KKT conditions at the answer (:meth:`difik.ik.path_nlp.PathNLP.adjoint`)."""

    @staticmethod
    def forward(ctx, info, Q, *leaves):
        ctx.info = info
        ctx.shapes = [(t.shape, t.dtype, t.device) for t in leaves]
        return Q.detach().clone()

    @staticmethod
    def backward(ctx, gQ):
        nlp, x, p, lam_g, lam_x, soft, slots = ctx.info
        gp = nlp.adjoint(x, p, lam_g, lam_x, gQ.detach().double().cpu().reshape(-1).numpy(),
                         soft)
        N, n, F = nlp.N, nlp.n, nlp.F
        T = gp[:12 * F * N].reshape(N, 12 * F)
        o_q0 = 12 * F * N + 2 * N
        grads = []
        for (kind, i), (shape, dtype, device) in zip(slots, ctx.shapes):
            if kind == "pose":
                G = torch.zeros(N, 4, 4, dtype=torch.float64)
                G[:, :3, 3] = torch.from_numpy(T[:, 12 * i:12 * i + 3])
                G[:, :3, :3] = torch.from_numpy(T[:, 12 * i + 3:12 * i + 12].reshape(N, 3, 3))
            elif kind == "position":
                G = torch.from_numpy(T[:, 12 * i:12 * i + 3].copy())
            elif kind == "q0":
                G = torch.from_numpy(gp[o_q0:o_q0 + n].copy())
            else:  # q_ref
                G = torch.from_numpy(gp[o_q0 + n:o_q0 + 2 * n].copy())
            grads.append(G.reshape(shape).to(dtype=dtype, device=device))
        return (None, None, *grads)


def _attach(path, Q, info):
    """``Q`` with the gradient of the path problem's optimum attached (module docs)."""
    leaves, slots = [], []
    for i, (t, k) in enumerate(zip(path.leaf_targets, path.kinds)):
        if isinstance(t, torch.Tensor) and t.requires_grad:
            leaves.append(t)
            slots.append((k, i))
    for name, t in (("q0", path.q0_leaf), ("q_ref", path.q_ref_leaf)):
        if isinstance(t, torch.Tensor) and t.requires_grad:
            leaves.append(t)
            slots.append((name, None))
    if not leaves:
        return Q
    return _PathGrad.apply(info + (slots,), Q, *leaves)
