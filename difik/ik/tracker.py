"""IK for control loops: :class:`Tracker`, one bounded step per tick, no drift, no jumps.

``tr = Tracker(robot, q0=q_start, dt=0.01, posture=q_home)`` then ``res = tr.step(target)`` once
per control tick. Each tick starts from the previous answer and moves the joints inside the box

    max(lower, q_prev - v_max dt) <= q <= min(upper, q_prev + v_max dt)

(``v_max`` = :attr:`difik.Robot.velocity_limits` unless ``velocity_limits=`` overrides them), so
no step exceeds a joint's velocity limit and the answer never leaves the branch it is on. Inside
the box, a few damped Gauss-Newton iterations solve the task (one or several frames, poses or
positions) to the tolerances when the target is within one tick's motion; otherwise the joints
move as far as the box allows towards it, and ``success`` says that the target was not reached.

Redundancy goes to a posture (``posture=``, default: the start configuration ``q0``): every
tick's first iteration adds, in the null space of the task, the motion

    d = alpha (posture - q) + (limit margin push),      alpha = min(1, posture_gain dt)

so that the joints relax towards the posture with a time constant of ``1 / posture_gain``
seconds (default ``posture_gain = 2`` [1/s]: 2% of the way per tick at 100 Hz) wherever the task
leaves them free; the push moves joints that are within ``limit_margin`` (a fraction of their
range) of a limit back towards the inside, again only in the null space. The posture term makes
the joint motion a function of the recent target path, not of the whole history: a closed path in
the workspace gives a closed path in joint space after a transient of a few time constants (the
minimum-norm rule of ``solve(q0=q_prev, q_ref=q_prev)`` drifts through the null space instead).

The step of an iteration, at ``q`` with weighted task error ``e`` and Jacobian ``J`` (rotation
rows times ``rot_weight``, each frame's rows times its weight)::

    dq = J^T (J J^T + lam I)^-1 (e - J d) + d,          lam = mu |e|^2 + floor

(the damped least-squares step of :func:`difik.ik.solve`, with one step of iterative refinement so
that ``d`` stays in the null space), with joints that sit on a face of the box while the descent
direction pushes them outward held (their columns dropped: the active set of ``solve``), then
scaled uniformly so the free joints stay inside the box (the direction is kept, as in a QP with
velocity limits) and projected into it. With ``rotation="best_effort"`` the rotation rows are a
second priority (the prioritised step of Siciliano and Slotine): position first, the rotation as
close as the joints allow in the position's null space, the posture in what is left. A step is
kept when it lowers ``|e|^2`` (the posture iteration: when ``|e|`` stays within
:data:`POSTURE_BAND`, which the next iterations remove), else ``mu`` grows.

The whole tick (the evaluation at ``q_prev`` and two iterations, the answer's errors) is one CasADi
SX function evaluated by CasADi's virtual machine on preallocated numpy memory (the machinery of
:mod:`difik.ik.sx`), or its compiled C where a C compiler exists (:mod:`difik.jit`: the same
answers, loaded from the disk cache or compiled in the background once the tracker has run a
while); further single iterations run only when the answer is not yet within the tolerances and
the last one made progress (``max_iterations`` in all).

A tick that those iterations leave outside the tolerances but within :data:`BOX_ERROR` of the
target gets the exact box step: Gauss-Newton on the task rows whose every step is the
minimiser of the linearised cost inside the box (bounded-variable least squares,
:func:`_bvls`), from the iterations' answer and then from ``q_prev``, each stopped at once where
that first linear step cannot remove most of the error (the target is out of the tick's reach);
after a box step that fails, the next :data:`BOX_RETRY` candidates skip it, so a target held
out of reach costs the SX tick alone. The projected, uniformly scaled steps above can stop
short of a target that one tick's motion reaches (the posture iteration pushes a joint onto a
face of the box, and the others cannot finish the task without it): on 300 such targets (the
FK of a random step inside 95% of the box, a posture gain of 20/s) they missed 37, the box step
none.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import InputTypeError, InvalidArgumentError, ShapeError
from ..geometry import ORTHONORMAL_TOL, as_target, pose_errors
from ..robot import Robot
from .. import jit
from . import com, support
from .tracker_floating import FloatingState
from .problem import check_frames, judge, layout_of, pack_targets
from .result import IKResult
from .sx import _FLOOR, _MU_MAX, _MU_MIN, frame_kinematics
from .sx_math import _cholesky, _dls, _dot, frame_errors, task_error

#: The posture iteration's step is kept while the task error stays within this [m, or rad times
#: rot_weight] (the tick's next iterations remove it): a null-space motion of ``s`` rad moves
#: the task by ~``s^2`` m (second order).
POSTURE_BAND = 1e-3
#: Gauss-Newton iterations of the exact box step (:meth:`Tracker._box_step`), run on a tick
#: the SX iterations leave outside the tolerances.
BOX_ITERATIONS = 8
#: ... tried where the iterations leave the task error (its weighted rows' norm) within this
#: [m]: a step inside the box that they miss stops them short by millimetres (6.5 mm at most on
#: the 300 targets of the module docs); a target centimetres away is out of the tick's reach.
BOX_ERROR = 0.05
#: ... and which stops at once where its first linearised step, the exact minimiser inside the
#: box, leaves more than this fraction of the squared error (a target out of the tick's reach:
#: the tick's answer stands, and out-of-reach ticks cost little more than the SX tick).
BOX_REACH = 0.25
#: After a box step that does not reach the target (one held just out of reach), it waits this
#: many of the ticks that would run it: a held or slowly moving target beyond reach costs the
#: SX tick alone, but for one tick in BOX_RETRY + 1.
BOX_RETRY = 8


@dataclass(frozen=True)
class TrackerOptions:
    """Options of :class:`Tracker`.

    Attributes:
        pos_tol, rot_tol: tolerances [m, rad]: ``success`` needs every frame within them.
        rot_weight: weight of the rotation rows [m/rad] in the cost (as in :class:`IKOptions`).
        posture_gain: the rate [1/s] at which the joints relax towards the posture in the task's
            null space: each tick takes ``min(1, posture_gain * dt)`` of the way (default 2: a time
            constant of 0.5 s).
        limit_margin: joints within this fraction of their range of a limit are pushed back
            inside, in the null space, when the task allows (0: no push). The limits themselves
            are hard.
        max_iterations: the most iterations per tick (at least 2: the posture iteration and one
            more where the first leaves the answer outside the tolerances).
        damping: the damping factor ``mu`` of ``lam = mu |e|^2 + floor`` at a tick's start.
        manipulability_gain: [1/s] a null-space step along the gradient of
            ``log det(J J^T)`` (away from singularities), 0: none.
        clearance_band: with ``world=``/``self_collision=``: pairs closer than ``margin +
            clearance_band`` [m] are pushed apart in the task's null space, before they touch.
    """

    pos_tol: float = 1e-5
    rot_tol: float = 1e-4
    rot_weight: float = 1.0
    posture_gain: float = 2.0
    limit_margin: float = 0.05
    max_iterations: int = 6
    damping: float = 0.1
    manipulability_gain: float = 0.0
    clearance_band: float = 0.05

    def __post_init__(self):
        for name in ("pos_tol", "rot_tol", "rot_weight", "damping"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
                raise InvalidArgumentError(f"TrackerOptions.{name} must be a finite number > 0, "
                                           f"got {v!r}")
        for name, hi in (("posture_gain", math.inf), ("limit_margin", 0.5),
                         ("manipulability_gain", math.inf), ("clearance_band", math.inf)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < hi:
                raise InvalidArgumentError(f"TrackerOptions.{name} must be a number in "
                                           f"[0, {hi}), got {v!r}")
        v = self.max_iterations
        if isinstance(v, bool) or not isinstance(v, int) or v < 2:
            raise InvalidArgumentError(f"TrackerOptions.max_iterations must be an int >= 2, "
                                       f"got {v!r}")


class _TickSX:
    """The symbolic tick of one target layout (the Tracker's step rule in CasADi SX): the
    constants, the symbols, the task evaluation, one step, a block of steps and the primary rows;
    :class:`_Program` turns them into functions bound to numpy buffers."""

    def __init__(self, tr: "Tracker", frames, kinds, best, weights):
        from ..casadi_kinematics import import_casadi

        ca = import_casadi()
        opt = tr.options
        n = tr.robot.dof
        F = len(frames)
        fkj = [frame_kinematics(tr.robot, f) for f in frames]
        lo, hi, cont = tr._lower, tr._upper, tr._cont
        vdt = tr._vdt
        rw = float(opt.rot_weight)
        alpha = min(1.0, opt.posture_gain * tr.dt)
        margin = [opt.limit_margin * (hi[c] - lo[c]) if math.isfinite(hi[c] - lo[c]) else 0.0
                  for c in range(n)]  # (a free coordinate, a lifted base: no margin)
        floor = _FLOOR
        tiny = float(np.finfo(np.float64).tiny)
        two_pi = 2.0 * math.pi
        band2 = POSTURE_BAND ** 2
        ptol2 = (opt.pos_tol * (1 - 1e-9)) ** 2

        X = ca.SX.sym("X", n + 1)
        q_prev = ca.SX.sym("q_prev", n)
        tgt = ca.SX.sym("target", 12 * F)
        post = ca.SX.sym("posture", n)
        push = ca.SX.sym("push", n)  # a joint motion wanted in the null space (clearance)
        qp = [q_prev[c] for c in range(n)]
        # the box: position limits and one tick of the velocity limits (a hair inside, so the
        # step meets |dq| <= v_max dt after rounding)
        box_lo = [qp[c] - vdt[c] if cont[c] else ca.fmax(lo[c], qp[c] - vdt[c])
                  for c in range(n)]
        box_hi = [qp[c] + vdt[c] if cont[c] else ca.fmin(hi[c], qp[c] + vdt[c])
                  for c in range(n)]
        has_sec = any(best)
        kman = float(opt.manipulability_gain) * tr.dt
        if kman > 0:
            # the gradient of log det(J J^T) over the primary rows: a step along it moves away
            # from singularities (Yoshikawa's manipulability, in its log form)
            qs = ca.SX.sym("qm", n)
            Js = []
            for i in range(F):
                _, _, J = fkj[i](qs)
                Js.append(J[0:3, :])
                if kinds[i] == "pose" and not best[i]:
                    Js.append(rw * J[3:6, :])
            Jm = ca.vertcat(*Js)
            A = ca.mtimes(Jm, Jm.T) + 1e-9 * ca.SX.eye(Jm.shape[0])
            logdet = _logdet(ca, A) if Jm.shape[0] <= n else _logdet(
                ca, ca.mtimes(Jm.T, Jm) + 1e-9 * ca.SX.eye(n))
            manip = ca.Function("manip_grad", [qs], [ca.gradient(logdet, qs)])
        # the constants and symbols the pieces below share
        self.ca, self.n, self.F, self.fkj = ca, n, F, fkj
        self.kinds, self.best, self.weights, self.lo = kinds, best, weights, lo
        self.hi, self.cont, self.rw, self.alpha = hi, cont, rw, alpha
        self.margin, self.floor, self.tiny, self.two_pi = margin, floor, tiny, two_pi
        self.band2, self.ptol2, self.X, self.tgt = band2, ptol2, X, tgt
        self.q_prev, self.post, self.push, self.box_lo = q_prev, post, push, box_lo
        self.box_hi, self.has_sec, self.kman = box_hi, has_sec, kman
        self.manip = manip if kman > 0 else None
        self.m = 0

    def evaluate(self, q):
        """Primary rows (e, J), secondary rows (e, J), per-frame errors, of q (list)."""
        (ca, n, F, fkj, kinds, best, weights, rw, tgt) = (self.ca, self.n, self.F, self.fkj,
            self.kinds, self.best, self.weights, self.rw, self.tgt)
        qv = ca.vertcat(*q)
        eP, JP, eS, JS, perr, rerr = [], [], [], [], [], []
        for i in range(F):
            p, R, J = fkj[i](qv)
            t = tgt[12 * i:12 * i + 12]  # the packed layout (problem.pack_targets)
            pose = kinds[i] == "pose"
            dp, er = task_error(ca, p, R, t, pose)
            pe, re = frame_errors(ca, p, R, t, pose)
            perr.append(pe)
            rerr.append(re)
            w = float(weights[i])
            for r in range(3):
                eP.append(w * dp[r])
                JP.append([w * J[r, c] for c in range(n)])
            if pose:
                e_rows, J_rows = (eS, JS) if best[i] else (eP, JP)
                for r in range(3):
                    e_rows.append(w * rw * er[r])
                    J_rows.append([w * rw * J[3 + r, c] for c in range(n)])
        cost = _dot([x * x for x in eP])
        sec = _dot([x * x for x in eS]) if eS else ca.SX(0.0)
        return eP, JP, eS, JS, cost, sec, perr, rerr

    def step(self, q, ev, mu, posture):
        (ca, n, lo, hi, cont, alpha, margin, floor, tiny, two_pi, band2, ptol2, post, push,
            box_lo, box_hi, has_sec, kman) = (self.ca, self.n, self.lo, self.hi, self.cont,
            self.alpha, self.margin, self.floor, self.tiny, self.two_pi, self.band2, self.ptol2,
            self.post, self.push, self.box_lo, self.box_hi, self.has_sec, self.kman)
        eP, JP, eS, JS, cost, sec, _, _ = ev
        mP = len(eP)
        d = [ca.SX(0.0)] * n
        if posture:
            d = []
            for c in range(n):
                dc = post[c] - q[c]
                if cont[c]:
                    dc = dc - two_pi * ca.floor((dc + math.pi) / two_pi)
                dc = alpha * dc
                if not cont[c] and margin[c] > 0:
                    dc = dc + ca.fmax(lo[c] + margin[c] - q[c], 0.0) \
                        - ca.fmax(q[c] - (hi[c] - margin[c]), 0.0)
                d.append(dc)
            d = [d[c] + push[c] for c in range(n)]
            if kman > 0:
                gm = self.manip(ca.vertcat(*q))
                d = [d[c] + kman * gm[c] for c in range(n)]
        # held joints: on a face of the box, the descent direction pointing out of it
        g = [_dot([JP[i][c] * eP[i] for i in range(mP)]
                  + [JS[i][c] * eS[i] for i in range(len(eS))]) + d[c] for c in range(n)]
        free = [1 - ca.logic_or(ca.logic_and(q[c] <= box_lo[c], g[c] < 0),
                                ca.logic_and(q[c] >= box_hi[c], g[c] > 0))
                for c in range(n)]
        JPh = [[JP[i][c] * free[c] for c in range(n)] for i in range(mP)]
        d = [d[c] * free[c] for c in range(n)]
        lam = mu * cost + floor
        if not has_sec:
            rhs = [eP[i] - _dot([JPh[i][c] * d[c] for c in range(n)]) for i in range(mP)]
            dq = _dls(ca, JPh, rhs, lam, mP, n, refine=ca.SX(1.0))
            dq = [dq[c] + d[c] for c in range(n)]
        else:
            # later iterations: the rotation (second priority) only once the position is
            # well inside its tolerance, so that they polish the position first
            gate = ca.SX(1.0) if posture else cost <= ptol2 * 1e-2
            dq = _prioritised(ca, JPh, eP, [[JS[i][c] * free[c] for c in range(n)]
                                            for i in range(len(eS))], eS, d, lam, n, gate)
        # one scale for the free joints that have room (the direction kept); those on a
        # face are projected
        s = ca.SX(1.0)
        for c in range(n):
            room = ca.if_else(dq[c] > 0, box_hi[c] - q[c], q[c] - box_lo[c])
            a = ca.fabs(dq[c])
            s = ca.if_else(ca.logic_and(room > 1e-12, a > room),
                           ca.fmin(s, room / ca.fmax(a, tiny)), s)
        q_c = [ca.fmin(ca.fmax(q[c] + s * dq[c], box_lo[c]), box_hi[c]) for c in range(n)]
        ev_c = self.evaluate(q_c)
        cost_c, sec_c = ev_c[4], ev_c[5]
        if posture:
            ok_band = cost_c <= ca.fmax(cost, band2)
            acc = ca.logic_or(cost_c < cost, ok_band)
        else:
            acc = ca.logic_or(cost_c < cost, ca.logic_and(
                cost_c <= ca.fmax(cost, ptol2 * 1e-4), sec_c < sec)) if has_sec else \
                cost_c < cost
        q_n = [ca.if_else(acc, q_c[c], q[c]) for c in range(n)]
        ev_n = _select(ca, acc, ev_c, ev)
        mu_n = ca.if_else(acc, ca.fmax(mu / 3.0, _MU_MIN), ca.fmin(mu * 8.0,
                                                                         _MU_MAX))
        return q_n, ev_n, mu_n

    def block(self, iterations, posture_first):
        ca, n, X = self.ca, self.n, self.X
        q = [X[c] for c in range(n)]
        mu = X[n]
        ev = self.evaluate(q)
        for k in range(iterations):
            q, ev, mu = self.step(q, ev, mu, posture_first and k == 0)
        out = [ca.vertcat(*q), mu, ev[4], *ev[6], *ev[7]]
        return ca.vertcat(*out)

    def rows(self):
        """The primary rows at ``X``'s q: ``[e (mP), J (mP x n, row-major), cost, pos_err (F),
        rot_err (F)]`` (the exact box step's linearisation)."""
        ca, n, X = self.ca, self.n, self.X
        q = [X[c] for c in range(n)]
        eP, JP, _, _, cost, _, perr, rerr = self.evaluate(q)
        self.m = len(eP)
        return ca.vertcat(*eP, *[x for r in JP for x in r], cost, *perr, *rerr)


class _Program:
    """The SX tick of one target layout (frames, kinds, best effort, weights), bound to numpy
    buffers: ``tick`` (evaluation at ``q_prev``, the posture iteration, one more) and ``more``
    (one iteration), each ``(X = [q, mu], q_prev, target, posture) -> [q, mu, cost, pos_err (F),
    rot_err (F)]``."""

    def __init__(self, tr: "Tracker", frames, kinds, best, weights):
        opt = tr.options
        n = tr.robot.dof
        F = len(frames)
        self.frames, self.kinds, self.F = frames, kinds, F
        self.best, self.weights = list(best), [float(w) for w in weights]
        sx = _TickSX(tr, frames, kinds, best, weights)
        ca, X, q_prev, tgt, post, push = sx.ca, sx.X, sx.q_prev, sx.tgt, sx.post, sx.push
        ins = [X, q_prev, tgt, post, push]
        self.width = n + 3 + 2 * F
        # dense outputs: a structural zero (a joint that moves no target, the centre of mass's
        # height in "com_xy") must still take its place in the numpy buffer
        self.fn = {"tick": ca.Function("tracker_tick", ins, [ca.densify(sx.block(1, True))]),
                   "more": ca.Function("tracker_more", ins, [ca.densify(sx.block(1, False))]),
                   "rows": ca.Function("tracker_rows", ins, [ca.densify(sx.rows())])}
        self.m = sx.m
        self.X = np.zeros(n + 1)
        self.q_prev = np.zeros(n)
        self.tgt = np.zeros(12 * F)
        self.post = np.zeros(n)
        self.push = np.zeros(n)
        self.out = {k: np.zeros(self.width) for k in ("tick", "more")}
        self.out["rows"] = np.zeros(self.m * (n + 1) + 1 + 2 * F)
        self.ptol, self.rtol = opt.pos_tol, opt.rot_tol
        self.judged = [k == "pose" and not b for k, b in zip(kinds, best)]
        # compiled C where a compiler exists (difik.jit), the VM until it is loaded
        self.jit = jit.Library("tracker", {"tracker_" + k: f for k, f in self.fn.items()})
        self._c, self._force_vm = None, False
        self._bind(self.fn)
        m = jit.mode()
        if m != "off" and (self.jit.start(wait=True) if m == "eager" else self.jit.cached()):
            self.use_backend("c")

    def _bind(self, fns):
        self._bufs = {}
        for k, f in fns.items():
            buf, trig = f.buffer()
            for i, a in enumerate((self.X, self.q_prev, self.tgt, self.post, self.push)):
                buf.set_arg(i, memoryview(a))
            buf.set_res(0, memoryview(self.out[k]))
            self._bufs[k] = (buf, trig)  # the buffer keeps the binding alive

    @property
    def backend(self) -> str:
        """``"c"`` (compiled, :mod:`difik.jit`) or ``"vm"`` (CasADi's virtual machine)."""
        return "vm" if self._c is None else "c"

    def use_backend(self, backend: str) -> bool:
        """Evaluate in ``"vm"`` or ``"c"`` (compiled first, waiting; False where it cannot)."""
        self._force_vm = backend != "c"
        c = self.jit.functions if backend == "c" and self.jit.start(wait=True) else None
        self._c = c
        self._bind(self.fn if c is None else {k: c["tracker_" + k] for k in self.fn})
        return self.backend == backend

    def run(self, which):
        if self._c is not None:
            self._bufs[which][1]()
            return self.out[which]
        t0 = time.perf_counter()
        self._bufs[which][1]()
        lib = self.jit
        lib.spent(time.perf_counter() - t0)  # the VM's time counts towards the compile
        if lib.state == "built" and not self._force_vm and lib.poll() is not None:
            self.use_backend("c")
        return self.out[which]


def _unpacked(t):
    """The float64 ``(4, 4)`` pose of one frame's 12 packed numbers (a position: identity
    rotation)."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.from_numpy(t[:3].copy())
    if t[3:].any():
        T[:3, :3] = torch.from_numpy(t[3:].reshape(3, 3).copy())
    return T


def _bvls(H, g, lo, hi, max_iterations=None):
    """``argmin x^T H x / 2 - g^T x`` over ``lo <= x <= hi`` (H symmetric positive definite,
    ``lo <= 0 <= hi``): bounded-variable least squares in its normal-equations form (Stark and
    Parker's active-set method: the free variables solved exactly, a variable bound when that
    solution leaves the box, freed when the gradient points inside)."""
    n = len(g)
    x = np.clip(np.zeros(n), lo, hi)
    at_bound = (x <= lo) | (x >= hi)
    freed = -1
    for _ in range(max_iterations or 4 * n + 4):
        free = ~at_bound
        if free.any():
            rhs = g[free] - H[np.ix_(free, at_bound)] @ x[at_bound]
            xs = np.linalg.solve(H[np.ix_(free, free)], rhs)
            lf, hf, xf = lo[free], hi[free], x[free]
            if not ((xs >= lf) & (xs <= hf)).all():
                # move towards xs until the first variable meets its bound; bind it
                d = xs - xf
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.where(d > 0, (hf - xf) / d, np.where(d < 0, (lf - xf) / d, np.inf))
                j = int(np.argmin(t))
                jj = np.flatnonzero(free)[j]
                if jj == freed and not t[j] > 0:
                    # the variable just freed goes straight back: its gradient's sign was
                    # rounding (an ill-conditioned H); x is the minimiser to that precision
                    at_bound[jj] = True
                    break
                x[free] = np.clip(xf + max(0.0, float(t[j])) * d, lf, hf)
                x[jj] = hi[jj] if d[j] > 0 else lo[jj]  # exactly on its bound
                at_bound[jj] = True
                continue
            x[free] = xs
        grad = H @ x - g
        out = at_bound & (((x <= lo) & (grad < 0)) | ((x >= hi) & (grad > 0)))
        if not out.any():
            break
        j = np.flatnonzero(out)[int(np.argmax(np.abs(grad[out])))]
        at_bound[j] = False
        freed = j
    return x


def _logdet(ca, A):
    """``log det A`` of a symmetric positive definite SX matrix (an unrolled Cholesky)."""
    k = A.shape[0]
    L = [[None] * k for _ in range(k)]
    out = 0
    for j in range(k):
        s = A[j, j]
        for i in range(j):
            s = s - L[j][i] * L[j][i]
        L[j][j] = ca.sqrt(s)
        out = out + ca.log(s)
        for i in range(j + 1, k):
            t = A[i, j]
            for m in range(j):
                t = t - L[i][m] * L[j][m]
            L[i][j] = t / L[j][j]
    return out


def _select(ca, c, a, b):
    """``if c then a else b`` through nested lists and tuples of SX."""
    if isinstance(a, (list, tuple)):
        return type(a)(_select(ca, c, x, y) for x, y in zip(a, b))
    return ca.if_else(c, a, b)


def _prioritised(ca, JP, eP, JS, eS, d, lam, n, gate):
    """Position first: ``dq1 = JP^+ eP``, the secondary rows in the null space of the primary,
    ``d`` in the null space of both (damped pseudo-inverses, Siciliano-Slotine); ``gate`` (SX
    0/1) switches the lower priorities off."""
    mP, mS = len(eP), len(eS)
    A = [[_dot([JP[i][t] * JP[j][t] for t in range(n)]) + (lam if i == j else 0.0)
          for j in range(i + 1)] for i in range(mP)]
    solve = _cholesky(ca, A, mP)
    Y = [solve([JP[i][c] for i in range(mP)]) for c in range(n)]  # columns of A^-1 JP
    pinv = [[Y[c][i] for i in range(mP)] for c in range(n)]  # (n, mP) = JP^T A^-1
    dq1 = [_dot([pinv[c][i] * eP[i] for i in range(mP)]) for c in range(n)]
    N = [[(1.0 if r == c else 0.0) - _dot([pinv[r][i] * JP[i][c] for i in range(mP)])
          for c in range(n)] for r in range(n)]
    Jt = [[_dot([JS[i][t] * N[t][c] for t in range(n)]) for c in range(n)] for i in range(mS)]
    r = [eS[i] - _dot([JS[i][c] * dq1[c] for c in range(n)]) for i in range(mS)]
    lam_s = 1e-4 + lam
    A2 = [[_dot([Jt[i][t] * Jt[j][t] for t in range(n)]) + (lam_s if i == j else 0.0)
           for j in range(i + 1)] for i in range(mS)]
    solve2 = _cholesky(ca, A2, mS)
    y = solve2(r)
    x = [_dot([Jt[i][c] * y[i] for i in range(mS)]) for c in range(n)]
    z = solve2([_dot([Jt[i][c] * d[c] for c in range(n)]) for i in range(mS)])
    dd = [d[c] - _dot([Jt[i][c] * z[i] for i in range(mS)]) for c in range(n)]
    u = [_dot([N[c][t] * dd[t] for t in range(n)]) for c in range(n)]
    return [dq1[c] + gate * (x[c] + u[c]) for c in range(n)]


def _deprecated(old: str, new: str) -> None:
    warnings.warn(f"{old} is deprecated: use {new} (the name difik.ik.solve uses); the old name "
                  f"goes in the next release", DeprecationWarning, stacklevel=4)


def _renamed(value, old_value, old: str, new: str):
    """``value``, or ``old_value`` given under its deprecated name (with a warning)."""
    if old_value is None:
        return value
    if value is not None:
        raise InvalidArgumentError(f"{old} and {new} name the same thing: pass {new} only")
    _deprecated(old, new)
    return old_value


class Tracker:
    """A stateful IK for control loops and teleoperation (see the module docs for the method).

    Args:
        robot: a :class:`difik.Robot` (chain or tree).
        q0: ``(dof,)`` the configuration the robot is at (projected into the limits).
        dt: the control period [s] (> 0): each step moves every joint by at most
            ``velocity_limits * dt``.
        q_ref: ``(dof,)`` the configuration redundancy relaxes towards (default ``q0``), as
            ``q_ref`` in :func:`difik.ik.solve` (``posture=``, its old name, still works this
            release, with a DeprecationWarning).
        rotation: "full" or "best_effort" (position first), or a dict ``{frame: ...}``, as in
            :func:`difik.ik.solve`.
        weights: several frames: ``{frame: weight}`` scaling a frame's error rows (default 1).
        velocity_limits: ``(dof,)`` [rad/s or m/s] overriding :attr:`Robot.velocity_limits`
            (``inf`` entries: no velocity bound on that joint).
        world, self_collision, margin: keep the robot ``margin`` [m] away from the obstacles of
            a :class:`difik.World` and/or between its self-collision pairs, as in
            :func:`difik.ik.solve`: a tick whose answer comes closer runs the penalty loop of
            :mod:`difik.ik.clearance` inside the same velocity box; ``success`` requires the
            clearance and ``min_distance`` reports it.
        options: :class:`TrackerOptions`; ``**overrides`` set its fields.

    ``step(target)`` takes a pose ``(4, 4)``, a position ``(3,)`` or a dict ``{frame: pose or
    position}`` and returns an :class:`IKResult` (unbatched) whose ``q`` becomes the state.
    ``extra["saturated"]`` is True when the velocity or position box limited the last
    iteration's step.
    """

    def __init__(self, robot, q0, dt: float = 0.01, q_ref=None, *, rotation="full",
                 weights: dict | None = None, velocity_limits=None, world=None,
                 self_collision: bool = False, margin: float = 0.0,
                 options: TrackerOptions | None = None, posture=None, **overrides):
        q_ref = _renamed(q_ref, posture, "Tracker(posture=)", "q_ref=")
        if not isinstance(robot, Robot):
            raise InputTypeError(f"robot must be a difik.Robot (see difik.load), got "
                                 f"{type(robot).__name__}")
        if robot.floating:  # the lifted robot's Tracker, in a chart at each tick's base pose
            def make(L, q0_L, dt_, q_ref_L, v, kw):
                return Tracker(L, q0_L, dt_, q_ref_L, velocity_limits=v, **kw)

            self._floating = FloatingState(
                make, robot, q0, dt, q_ref, velocity_limits, world,
                dict(rotation=rotation, weights=weights, self_collision=self_collision,
                     margin=margin, options=options, **overrides))
            self.robot, self.dt = robot, float(dt)
            self.options = self._floating.inner.options
            self.velocity_limits = self._floating.inner.velocity_limits
            return
        self._floating = None
        from .problem import resolve_options

        opt = resolve_options(options, TrackerOptions(), overrides, "Tracker")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0 < dt < math.inf:
            raise InvalidArgumentError(f"dt must be a finite time step > 0 [s], got {dt!r}")
        self.robot, self.options, self.dt = robot, opt, float(dt)
        self._lower = robot.lower.detach().cpu().double().numpy().copy()
        self._upper = robot.upper.detach().cpu().double().numpy().copy()
        self._cont = robot.continuous.detach().cpu().numpy().astype(bool).tolist()
        v = robot.velocity_limits if velocity_limits is None else velocity_limits
        v = self._vector(v, "velocity_limits", allow_inf=True)
        if not (v > 0).all():
            raise InvalidArgumentError(f"velocity_limits must be > 0 [rad/s or m/s], got "
                                       f"{v.tolist()}")
        self.velocity_limits = v
        self._vdt = (v * self.dt * (1 - 1e-12)).tolist()
        self._vdt_np = v * self.dt * (1 - 1e-9)
        self._cont_np = np.asarray(self._cont, dtype=bool)
        self._any_cont = bool(self._cont_np.any())
        self._convert = robot.dtype != torch.float64 or robot.device.type != "cpu"
        self._last = None  # (program, kind) of the last single-frame target
        self._q = self._clamp(self._vector(q0, "q0"))
        self.q_ref = self._vector(q_ref, "q_ref") if q_ref is not None else self._q.copy()
        self._rotation, self._weights = rotation, weights
        self._programs = {}
        self._dist_fn = None
        if world is not None or self_collision:
            from ..collision import cpu

            self._margin = cpu._check_margin(margin)
            self._robot64 = robot.to(torch.float64, "cpu") if (
                robot.dtype != torch.float64 or robot.device.type != "cpu") else robot
            self._set_world(world, self_collision)
        elif margin != 0.0:
            raise InvalidArgumentError("margin= needs world= or self_collision=True")
        self._mu0 = float(opt.damping)
        self._box_wait = 0  # ticks before the box step is tried again after it failed

    def _set_world(self, world, self_collision):
        """The distances the ticks keep ``margin`` clear (and the verdict that judges them: the
        spheres, the hulls below the margin, as solve judges it) for ``world``; the floating
        Tracker calls it again when it moves its chart."""
        from ..collision import check_request, cpu
        from ..collision.distances import distance_function

        check_request(self.robot, world, self_collision, self._margin)
        self._dist_fn = distance_function(self._robot64, world, self_collision)
        self._measure = cpu.measure_function(self._robot64, world, self_collision, self._margin)

    # ------------------------------------------------------------------ state

    @property
    def q(self) -> torch.Tensor:
        """``(dof,)`` the current configuration (the last answer)."""
        if self._floating is not None:
            return self._floating.q.to(dtype=self.robot.dtype, device=self.robot.device)
        return self._out(self._q)

    def reset(self, q0, q_ref=None, *, posture=None):
        """Start again from ``q0`` (and a new ``q_ref``, default: keep it)."""
        q_ref = _renamed(q_ref, posture, "Tracker.reset(posture=)", "q_ref=")
        if self._floating is not None:
            return self._floating.reset(q0, q_ref)
        self._q = self._clamp(self._vector(q0, "q0"))
        self._box_wait = 0
        if q_ref is not None:
            self.q_ref = self._vector(q_ref, "q_ref")

    def set_q_ref(self, q_ref):
        """Relax towards ``q_ref (dof,)`` from now on."""
        if self._floating is not None:
            return self._floating.set_q_ref(q_ref)
        self.q_ref = self._vector(q_ref, "q_ref")

    def set_posture(self, posture):
        """Deprecated: :meth:`set_q_ref`."""
        _deprecated("Tracker.set_posture()", "set_q_ref()")
        self.set_q_ref(posture)

    @property
    def posture(self) -> np.ndarray:
        """Deprecated: :attr:`q_ref`."""
        _deprecated("Tracker.posture", "Tracker.q_ref")
        return self.q_ref

    def _vector(self, x, name, allow_inf=False):
        n = self.robot.dof
        if isinstance(x, torch.Tensor):
            a = x.detach().cpu().double().numpy()
        else:
            try:
                a = np.asarray(x, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InputTypeError(f"{name} must be a numeric ({n},) tensor or array") from exc
        if a.shape != (n,):
            raise ShapeError(name, tuple(a.shape), f"({n},) for robot {self.robot.name!r} "
                             f"(joints {', '.join(self.robot.joint_names)})")
        bad = np.isnan(a) if allow_inf else ~np.isfinite(a)
        if bad.any():
            raise InvalidArgumentError(f"{name} contains NaN{'' if allow_inf else ' or inf'} "
                                       f"(joint {self.robot.joint_names[int(np.argmax(bad))]!r})")
        return a.copy()

    def _clamp(self, q):
        q = np.clip(q, self._lower, self._upper)
        cont = np.asarray(self._cont)
        if cont.any():
            q = np.where(cont, np.remainder(q + math.pi, 2 * math.pi) - math.pi, q)
        return q

    def _out(self, a):
        return torch.from_numpy(a.copy()).to(dtype=self.robot.dtype, device=self.robot.device)

    # ------------------------------------------------------------------ targets

    def _program(self, target, weights=None):
        """The program of this target's layout (``weights``: the Tracker's own weights, or
        these for this call), its buffer filled with the target."""
        robot = self.robot
        last = self._last
        if last is not None and not isinstance(target, dict) and weights is None:
            a = self._target_array(target, None)
            if a.shape == last[1]:
                prog = last[0]
                pack_targets([a], prog.tgt)
                return prog
        if isinstance(target, dict):
            if not target:
                raise InvalidArgumentError("a dict target needs at least one {frame: target}")
            frames = tuple(target)
            items = [target[f] for f in frames]
        else:
            if robot.ee is None:
                raise InvalidArgumentError(
                    f"robot {robot.name!r} is a tree without a single end effector: pass the "
                    "targets as a dict {frame: pose (4, 4) or position (3,)}, frames from "
                    "robot.frames (e.g. its leaves: " + ", ".join(robot.leaves[:4]) + ")")
            frames = (robot.ee,)
            items = [target]
        arrays = [self._com_array(t, f) if isinstance(target, dict) and com.is_com(robot, f)
                  else self._target_array(t, f if isinstance(target, dict) else None)
                  for t, f in zip(items, frames)]
        kinds = tuple("pose" if a.shape == (4, 4) else "position" for a in arrays)
        key = (frames, kinds) if weights is None else (frames, kinds, tuple(weights.items()))
        prog = self._programs.get(key)
        if prog is None:
            if isinstance(target, dict):
                check_frames(robot, frames)
            lay = layout_of(frames if isinstance(target, dict) else None, kinds, self._rotation,
                            self._weights if weights is None else weights)
            prog = self._programs[key] = _Program(self, list(frames), kinds, list(lay.best),
                                                  list(lay.weights))
        if not isinstance(target, dict):
            self._last = (prog, arrays[0].shape)
        pack_targets(arrays, prog.tgt)
        return prog

    def _com_array(self, t, frame):
        """A centre-of-mass target as a float64 ``(3,)`` position (``"com_xy"``: ``(2,)`` padded
        with a zero height, which its task's zero row matches)."""
        if isinstance(t, np.ndarray) and t.dtype == np.float64 and t.shape == (
                2 if frame == com.COM_XY else 3,) and np.isfinite(t).all():
            return np.append(t, 0.0) if frame == com.COM_XY else t
        tt = com.as_target(t, frame, torch.float64, torch.device("cpu"))
        if tt.dim() != 1:
            raise ShapeError(f"target[{frame!r}]", tuple(tt.shape), "one target per step")
        return tt.numpy()

    def _target_array(self, t, frame):
        """A validated float64 ``(4, 4)`` or ``(3,)`` array of one target (plain-Python checks
        on the common inputs, :func:`difik.geometry.as_target` for everything else)."""
        a = None
        if isinstance(t, torch.Tensor) and t.is_cpu and t.dtype in (torch.float64, torch.float32):
            a = t.detach().numpy()
        elif isinstance(t, np.ndarray) and t.dtype in (np.float64, np.float32):
            a = t
        if a is not None and a.shape in ((4, 4), (3,)):
            v = a.ravel().tolist()
            ok = all(map(math.isfinite, v))
            if ok and a.shape == (4, 4):
                a0, b, c, _, d, e, f, _, g, h, i, _, x, y, z, w = v
                dev = max(abs(a0 * a0 + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0),
                          abs(c * c + f * f + i * i - 1.0), abs(a0 * b + d * e + g * h),
                          abs(a0 * c + d * f + g * i), abs(b * c + e * f + h * i))
                det = a0 * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
                ok = dev <= ORTHONORMAL_TOL and det > 0 and max(abs(x), abs(y), abs(z),
                                                                 abs(w - 1.0)) <= ORTHONORMAL_TOL
            if ok:
                return a if a.dtype == np.float64 else a.astype(np.float64)
        name = "target" if frame is None else f"target[{frame!r}]"
        tt, kind = as_target(t, torch.float64, torch.device("cpu"), name=name)
        if tt.dim() != (2 if kind == "pose" else 1):
            raise ShapeError(name, tuple(tt.shape), "one target per step: (4, 4) or (3,)")
        return tt.numpy()

    # ------------------------------------------------------------------ the tick

    def step(self, target) -> IKResult:
        """One control tick towards ``target`` (pose ``(4, 4)``, position ``(3,)`` or a dict of
        frames); returns the :class:`IKResult` of the new configuration, which becomes the
        state."""
        if self._floating is not None:
            return self._floating.step(target)
        if isinstance(target, dict) and support.COM_SUPPORT in target:
            return support.track(self, target)
        return self._tick(target)

    def _tick(self, target, weights=None) -> IKResult:
        t0 = time.perf_counter()
        prog = self._program(target, weights)
        n, F = self.robot.dof, prog.F
        prog.q_prev[:] = self._q
        prog.X[:n] = self._q
        prog.X[n] = self._mu0
        prog.post[:] = self.q_ref
        if self._dist_fn is not None:
            prog.push[:] = self._repulsion()
        out = prog.run("tick")
        its = 1
        ok = self._within(prog, out)
        while not ok and its < self.options.max_iterations:
            cost = out[n + 1]
            prog.X[:] = out[:n + 1]
            out = prog.run("more")
            its += 1
            ok = self._within(prog, out)
            if not out[n + 1] < cost * 0.999:  # no progress: the box holds it
                break
        if not ok and out[n + 1] <= BOX_ERROR ** 2:
            # the exact box-constrained step, where the iterations stopped short near the target
            if self._box_wait:
                self._box_wait -= 1
            else:
                out, ok, box_its = self._box_step(prog, out)
                its += box_its
                self._box_wait = 0 if ok else BOX_RETRY
        q = out[:n].copy()
        pe, re = out[n + 2:n + 2 + F], out[n + 2 + F:n + 2 + 2 * F]
        dmin = None
        if self._dist_fn is not None:
            q, pe, re, ok, dmin = self._clear(prog, q, pe, re, ok)
        if self._any_cont:
            q = np.where(self._cont_np, np.remainder(q + math.pi, 2 * math.pi) - math.pi, q)
        saturated = bool((np.abs(q - self._q) >= self._vdt_np).any())
        self._q = q
        opt = self.options  # the one judgement of a returned q (and the clearance, in ok)
        success = bool(ok) and bool(judge(q, pe, re, self._lower, self._upper, prog.judged,
                                          opt.pos_tol, opt.rot_tol))
        if F == 1 and not isinstance(target, dict):
            pe, re = pe[0, ...], re[0, ...]
        res = IKResult(q=torch.from_numpy(q.copy()), success=torch.from_numpy(np.array(success)),
                       pos_err=torch.from_numpy(pe.copy()), rot_err=torch.from_numpy(re.copy()),
                       iterations=torch.from_numpy(np.array(its)), pos_tol=self.options.pos_tol,
                       rot_tol=self.options.rot_tol, time_s=0.0,
                       extra={"path": "tracker", "saturated": saturated},
                       min_distance=None if dmin is None else torch.from_numpy(np.array(dmin)))
        if self._convert:
            kw = dict(dtype=self.robot.dtype, device=self.robot.device)
            res.q, res.pos_err, res.rot_err = res.q.to(**kw), res.pos_err.to(**kw), \
                res.rot_err.to(**kw)
            res.success = res.success.to(self.robot.device)
            res.iterations = res.iterations.to(self.robot.device)
            if res.min_distance is not None:
                res.min_distance = res.min_distance.to(**kw)
        res.time_s = time.perf_counter() - t0
        return res

    def _box_step(self, prog, out):
        """Gauss-Newton on the primary rows with each step the exact minimiser of the
        linearised cost inside the velocity and position box (bounded-variable least squares,
        :func:`_bvls`), from the iterations' answer: the projected, uniformly scaled steps of
        the tick can stop short of a target that one tick's motion reaches (a joint pushed onto
        a face of the box by the posture iteration, the others unable to finish without it).
        Returns ``out`` (the better of the two answers by the primary cost), within the
        tolerances, the iterations taken."""
        n = len(self._q)
        m = prog.m
        lo, hi = self._box()
        best = out
        its = 0
        # from the iterations' answer, then from the previous configuration
        for start in (out[:n], self._q):
            q = np.clip(start, lo, hi)
            r = self._rows(prog, q)
            for k in range(BOX_ITERATIONS):
                e, J, c = r[:m], r[m:m + m * n].reshape(m, n), r[m + m * n]
                lam = 1e-3 * c + 1e-12  # Levenberg's damping, vanishing at the solution
                H = J.T @ J
                H[np.diag_indices(n)] += lam
                dq = _bvls(H, J.T @ e, lo - q, hi - q)
                if k == 0:
                    lin = J @ dq - e
                    if lin @ lin > BOX_REACH * c:
                        # the linear model cannot remove the error inside the box: from here
                        # the target is beyond the tick's motion (the next start, or the ticks
                        # ahead)
                        break
                qn = np.clip(q + dq, lo, hi)
                rn = self._rows(prog, qn)
                its += 1
                if not rn[m + m * n] < c:
                    break
                q, r = qn, rn
                if self._errors_within(prog, r[m + m * n + 1:]):
                    break
            if r[m + m * n] < best[n + 1]:
                best = np.concatenate([q, [out[n], r[m + m * n]], r[m + m * n + 1:]])
            if self._within(prog, best):
                return best, True, its
        return best, False, its

    def _box(self):
        """This tick's box: one tick of the velocity limits around the state, inside the
        position limits (continuous joints: the velocity limits alone)."""
        lo, hi = self._q - self._vdt_np, self._q + self._vdt_np
        return (np.where(self._cont_np, lo, np.maximum(self._lower, lo)),
                np.where(self._cont_np, hi, np.minimum(self._upper, hi)))

    def _rows(self, prog, q):
        prog.X[:len(q)] = q
        return prog.run("rows").copy()


    def _repulsion(self):
        """The joint motion [rad] that would take every checked pair back to ``margin +
        clearance_band`` if it were linear (one Gauss-Newton step on the violations' norm, at
        the current configuration), or zeros when every pair is farther: the tick's first
        iteration adds it to the posture motion, in the task's null space."""
        from .clearance_torch import clearance_residual

        band = self.options.clearance_band
        c, g, _ = clearance_residual(self._dist_fn, torch.from_numpy(self._q)[None],
                                     self._margin, band, 1.0)
        c, g = float(c[0]), g[0].numpy()
        gg = float(g @ g)
        if c <= 0 or gg <= 0:
            return np.zeros(len(self._q))
        return -c * g / gg

    def _clear(self, prog, q, pe, re, ok):
        """The tick's answer kept ``margin`` clear (see :mod:`difik.ik.clearance`): where it is
        closer, the penalty loop from it and from the previous configuration, inside the same
        velocity box. Returns ``q, pos_err, rot_err, within tolerances, min distance``."""
        from . import clearance_torch

        dmin = self._clearance(torch.from_numpy(q))
        if dmin >= self._margin:
            return q, pe, re, ok, dmin
        n = len(q)
        box_lo, box_hi = self._box()
        rows = torch.from_numpy(np.stack([q, self._q]))
        lo = torch.from_numpy(box_lo).expand(2, n)
        hi = torch.from_numpy(box_hi).expand(2, n)
        frames, tgts = [], []
        for i, (f, k, b) in enumerate(zip(prog.frames, prog.kinds, prog.best)):
            T = _unpacked(prog.tgt[12 * i:12 * i + 12])
            tgts.append(T.expand(2, 4, 4) if k == "pose" and not b else T[:3, 3].expand(2, 3))
            frames.append(f)
        opt = self.options
        q_rows, _, _ = clearance_torch.solve_rows(
            self._robot64, frames, tgts, prog.weights, rows, lo, hi, self._dist_fn,
            margin=self._margin, pos_tol=opt.pos_tol, rot_tol=opt.rot_tol,
            rot_weight=opt.rot_weight, iterations=12, max_step=float(np.max(self._vdt_np)))
        # the candidates: both penalty answers, and the previous configuration (inside the
        # box by construction): one that meets everything first, else one that keeps the
        # margin (the least task error: a target inside an obstacle is approached, never
        # entered), else the least violation
        cands = [q_rows[0], q_rows[1], torch.from_numpy(self._q.copy())]
        best = None
        for qn in cands:
            pe, re, ok_task = self._errors_at(prog, qn)
            dmin = self._clearance(qn)
            clear = dmin >= self._margin
            key = (not (ok_task and clear), not clear,
                   float(pe.sum()) if clear else -dmin)
            if best is None or key < best[0]:
                best = (key, qn, pe, re, ok_task and clear, dmin)
        _, qn, pe, re, ok, dmin = best
        return qn.numpy().copy(), pe, re, ok, dmin

    def _clearance(self, q) -> float:
        """The least clearance of ``q`` (a tensor) as every solver judges it: the spheres, the
        hulls where the spheres come below the margin (:func:`difik.collision.cpu.
        measure_function`)."""
        with torch.no_grad():
            d = self._dist_fn(q[None])
        dmin = float(d.amin()) if d.numel() else math.inf
        if dmin >= self._margin:
            return dmin
        return float(self._measure(q.numpy()[None])[0])

    def _errors_at(self, prog, q):
        """``(pos_err (F,), rot_err (F,), within the tolerances and the limits)`` of the
        tick's targets at ``q`` (a tensor), by FK, judged by :func:`difik.ik.problem.judge`."""
        opt = self.options
        with torch.no_grad():
            Ts = self._robot64.fk(q, frame=list(prog.frames))
        pe = np.empty(len(prog.frames))
        re = np.empty(len(prog.frames))
        for i, k in enumerate(prog.kinds):
            p_err, r_err = pose_errors(_unpacked(prog.tgt[12 * i:12 * i + 12]), Ts[i])
            pe[i], re[i] = float(p_err), float(r_err) if k == "pose" else 0.0
        qa = q.numpy()
        if self._any_cont:  # (wrapped as the tick's answer is, before its verdict)
            qa = np.where(self._cont_np, np.remainder(qa + math.pi, 2 * math.pi) - math.pi, qa)
        ok = bool(judge(qa, pe, re, self._lower, self._upper, prog.judged, opt.pos_tol,
                        opt.rot_tol))
        return pe, re, ok

    @staticmethod
    def _within(prog, out):
        """The tick's output ``out`` within the tolerances."""
        return Tracker._errors_within(prog, out[len(prog.q_prev) + 2:])

    @staticmethod
    def _errors_within(prog, err):
        """``err = [pos_err (F), rot_err (F)]`` within the tolerances."""
        F = prog.F
        for i in range(F):
            if not err[i] <= prog.ptol:
                return False
            if prog.judged[i] and not err[F + i] <= prog.rtol:
                return False
        return True
