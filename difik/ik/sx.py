"""The CPU IK loop: its iterations as one CasADi SX function per robot and problem kind.

One Panda target per call is a few hundred floating-point operations per seed and iteration; in
numpy or eager PyTorch each of the ~40 array operations of an iteration costs microseconds of
dispatch, which is the whole cost of a single solve. Here the whole per-row update (FK, the
geometric Jacobian, the pose error, the projected Levenberg-Marquardt step with its damping rule,
the acceptance test, with ``q_ref`` the null-space step towards it and its stopping rule, with
``rotation="best_effort"`` the prioritised step) is written once in CasADi's SX for one row, over
the robot's own float64 constants (:func:`difik.casadi_kinematics.symbolic_kinematics`: one
symbolic chain per target frame, stacked for several frames, trees and mimic joints included),
unrolled over a block of iterations and mapped over the rows. CasADi evaluates it in its SX
virtual machine (the PyPI wheel alone), through its buffer interface on numpy memory: ~2000
instructions, 3-10 us (the machine's phase) per row and iteration on Panda, one call per block.
Where a C compiler exists, :mod:`difik.jit` compiles the single iteration, the seeds'
evaluation and the errors (CasADi's code generation, a disk cache, in the background once a
kernel has been used for a while) and the blocks chain the compiled iteration: the same
operations in the same order, 3-7x faster a row (:attr:`Kernel.backend` says which runs).
Python decides between blocks: which targets are done, which seeds restart, which targets get
more seeds, which best-effort answers to compare.

This loop and the PyTorch loop of :mod:`difik.ik.numerical` (large plain batches, CUDA) are the
two implementations of one step rule: same step, damping rule, safeguards and constants
(``tests/test_ik_sx.py`` pins them to the same answers). What differs: rows are looked at after
each block, so a row that meets its tolerances is frozen until then instead of leaving at once;
the seed table's nearest entry runs alone first; the rows grow less (:data:`TAIL_ROWS`), since
here a row costs its arithmetic; and the modes (``q_ref``, best effort) exist here only. One
target of frames in independent groups (two hands) runs the groups side by side
(:class:`GroupsKernel`, :func:`difik.ik.sx_solve.solve_groups`), each group's rows its own
kernel's. This module builds the kernels (the step rule); :mod:`difik.ik.sx_solve` runs them
(the loop between blocks), :mod:`difik.ik.seeds` holds the seed tables.

- ``q_ref``: within the band (100x the tolerances), ``dq = J^+ (e - J d) + d`` with
  ``d = gain (q_ref - q)``, undamped, with one step of iterative refinement; steps must lower the
  merit ``|q - q_ref|^2 + 10 |e|``; a row is done when it meets the tolerances and the merit is
  stationary (relative 1e-6), or after six rejected steps; a row in the band that has not met
  the tolerances after ``seed_iterations`` (a limit holding it off them) is restarted.
- Best effort (position first): ``dq1 = Jp^+ ep``, ``Np = I - Jp^+ Jp``, ``Jh = Jr Np``,
  ``dq = dq1 + Jh^+ (er - Jr dq1)`` (Siciliano-Slotine), the rotation's damping ``mu_r`` of its
  own; ``h`` is the rotation cost, stationary at a relative 1e-9 or 1e-6 rad; a done row of a
  cold start records its answer and restarts until ``candidates`` answers are compared.

Row state, one float64 row of ``X (R, width)`` per seed (see :class:`Layout`):
``q | e | J | cost | mu | nu | slow | it | near | fresh | stall`` and, with ``q_ref`` or best
effort, ``h | band | polish | gn | done`` (and ``mu_r``). ``e`` and ``J`` are the weighted task
error ``[p_t - p; w log(R_t R^T)]`` per frame and Jacobian at ``q`` (``J`` row-major),
``cost = |e|^2`` over the primary rows, ``it`` the row's iterations since its seed, ``fresh`` a
seed whose FK has not been evaluated yet, ``stall`` a row that the loop restarts from a new seed
(with restarts), ``done`` a row of a mode that has finished.
"""

from __future__ import annotations

import math
import threading
import types

import numpy as np

from ..errors import InvalidArgumentError
from .. import jit
from . import seeds
from .lm import MU_MAX as _MU_MAX  # the step rule's constants, the array backends' own
from .lm import MU_MIN as _MU_MIN
from .lm import PATIENCE as _PATIENCE
from .lm import PROGRESS as _PROGRESS
from .sx_math import _cholesky, _dls, _dot, frame_errors, task_error

#: Damping of the null-space projectors (nearly exact projections, kept SPD).
_LAM0 = 1e-10
#: The secondary objective is stationary when one step lowers it by less than this fraction.
_STATIONARY = 1e-6
_STATIONARY_ROT = 1e-9
#: ... or when one step changes its rotation error by less than this [rad]: 100x below the
#: benchmark's 1e-4 rad judgement against CasADi's optimum. SO-101, 300 targets 0.05 rad off
#: reachable ones, 3 generators: 93.3% within 1e-4 rad of CasADi's optimum at 1e-6 and 93.7%
#: at 1e-7 (one target in 300), in 8.1 iterations instead of 15.0, 0.84 ms a target instead
#: of 1.27.
_STATIONARY_ROT_RAD = 1e-6
_NEAR_REJECTS = 6
#: The secondary phase (null-space steps towards q_ref, best-effort rotation) starts within this
#: many times the tolerances, so that its curvature can move the primary error a little.
_BAND = 100.0
#: ... and at least this wide [m, rad], so that very tight tolerances still leave room.
_BAND_MIN = (1e-4, 1e-3)
#: The merit's weight of the primary error [objective / m]: above the multipliers of the
#: secondary problems (|q - q_ref|^2 over a few radians, rotation errors of a few degrees).
_NU = 10.0
_EPS64 = float(np.finfo(np.float64).eps)
_FLOOR = math.sqrt(np.finfo(np.float64).eps) * 1e-2
#: Targets still open after this many iterations get more seeds, and many more after
#: ``_LONG_AFTER``.
_GROW_AFTER = 8
_LONG_AFTER = 20

#: Iterations per call of the kernel: the loop looks at the rows every BLOCK iterations, the
#: first time after FIRST from the seed table (the seed's evaluation and six steps: 66% of
#: Panda targets are solved by then) or FIRST_WARM from ``q0`` (tracking: a row has met the
#: tolerances and the stationarity of ``|q - q_ref|`` after four steps).
BLOCK = 2
FIRST = 7
FIRST_WARM = 5
#: Cold starts: the table's nearest FIRST_SEEDS entries run the first block alone; then the
#: next LATE_TABLE nearest and random seeds (``num_seeds`` in all) join a target still open.
FIRST_SEEDS = 1
LATE_TABLE = 2
#: ... except best effort's answers, several compared (``IKOptions.candidates``): that many of
#: the table's entries start together.
COMPARE_FIRST_SEEDS = 4
#: One target's rows (a single call) after the first block: fewer, longer trips through Python
#: (a row costs ~2 us an iteration, a trip tens of us; best effort's answers converge linearly,
#: over tens of iterations). SO-101 best effort, one call: 3.6x a Panda call's time instead of
#: 6.5x with this and COMPARE_FIRST_SEEDS (interleaved, medians of 5 rounds of 50 calls).
SINGLE_BLOCK = FIRST_WARM
#: ... and of batches of up to this many targets (Panda, 2 targets: 0.43 against 0.65 ms a
#: target with blocks of BLOCK, interleaved means; 4: 0.30 against 0.33).
SINGLE_BLOCK_TARGETS = 4
#: ... and of a single call's compared best-effort answers, which converge linearly (SO-101,
#: one call: 3.4-3.5x a Panda call instead of 4.0-4.7x with SINGLE_BLOCK, alternating
#: processes; 97% of the benchmark's targets within 1e-4 rad of CasADi's optimum, as before).
COMPARE_BLOCK = 10
#: Rows the loop grows to (over all open targets) once a target takes longer than
#: ``_GROW_AFTER`` iterations, and after ``_LONG_AFTER``. A row costs its share of
#: the kernel's time here (in numpy the per-op overhead dominated, and rows were nearly free).
TAIL_ROWS = 8
LONG_ROWS = 64


class Layout:
    """Column offsets of the row state."""

    def __init__(self, n: int, m: int, ref: bool, best: bool = False):
        self.n, self.m, self.ref = n, m, ref
        o = 0
        self.q = slice(o, o + n)
        o += n
        self.e = slice(o, o + m)
        o += m
        self.J = slice(o, o + m * n)
        o += m * n
        names = ["cost", "mu", "nu", "slow", "it", "near", "fresh", "stall"]
        if ref or best:
            names += ["h", "band", "polish", "gn", "done"]
        if best:
            names += ["mu_r"]
        for name in names:
            setattr(self, name, o)
            o += 1
        self.width = o


class Kernel:
    """The row update of one chain robot for one kind of problem, as mapped SX functions.

    Args:
        robot: a :class:`difik.Robot` whose ``spec`` is a serial chain (its joints the
            coordinates).
        pose: pose targets (6 error rows) or positions (3).
        opt: the :class:`difik.ik.IKOptions` (tolerances, weight, damping, step cap, gain,
            seed iterations).
        ref: the ``q_ref`` mode (null-space steps towards ``q_ref`` once in the band).
        frames, kinds, weights, best: several frames (or one of a tree), their target kinds,
            row weights and best-effort rotations.
        coords: the loop on these coordinates alone (the frames move no other; their chains
            see the others at zero): rows, seeds and answers ``(len(coords),)`` wide.
    """

    def __init__(self, robot, pose: bool, opt, ref: bool, frames=None, kinds=None,
                 weights=None, best=None, coords=None):
        from ..casadi_kinematics import import_casadi

        ca = self.ca = import_casadi()
        n = robot.dof if coords is None else len(coords)
        self.coords = None if coords is None else np.asarray(coords, dtype=np.int64)
        if frames is None:  # the end effector
            frames, kinds, weights = [robot.ee], ["pose" if pose else "position"], [1.0]
        F = len(frames)
        best = [False] * F if best is None else [bool(b) and k == "pose"
                                                 for b, k in zip(best, kinds)]
        self.best_frames = best
        self.best = any(best)
        self.modes = ref or self.best
        fkjs = [frame_kinematics(robot, f) for f in frames]
        if coords is not None:  # the frames' own coordinates: the others held at zero
            fkjs = [_restricted(ca, fk, robot.dof, self.coords) for fk in fkjs]
        rows = [6 if k == "pose" else 3 for k in kinds]
        m = sum(rows)
        self.n, self.m, self.pose, self.ref = n, m, pose, ref
        self.F, self.frames, self.kinds = F, list(frames), list(kinds)
        self.L = L = Layout(n, m, ref, self.best)
        lo = robot.lower.detach().cpu().double().numpy()
        hi = robot.upper.detach().cpu().double().numpy()
        cont = robot.continuous.detach().cpu().numpy().astype(bool)
        if coords is not None:
            lo, hi, cont = lo[self.coords], hi[self.coords], cont[self.coords]
        self.lower, self.upper, self.cont = lo, hi, cont
        self.lower_list, self.upper_list = lo.tolist(), hi.tolist()
        self.any_cont = bool(cont.any())
        w = float(opt.rot_weight)
        ptol2 = (opt.pos_tol * (1 - 1e-9)) ** 2
        rtol2 = (opt.rot_tol * (1 - 1e-9)) ** 2
        max_step = float(opt.max_step) if math.isfinite(opt.max_step) else None
        damping, gain = float(opt.damping), float(opt.ref_gain)
        self.fresh_row = np.zeros(L.width)  # a seed's row before its evaluation
        self.fresh_row[L.cost] = np.inf
        self.fresh_row[L.mu], self.fresh_row[L.nu], self.fresh_row[L.fresh] = damping, 2.0, 1.0
        if self.modes:
            self.fresh_row[L.h], self.fresh_row[L.gn] = np.inf, gain
        if self.best:
            self.fresh_row[L.mu_r] = damping
        seed_its = float(opt.seed_iterations)
        stationary = min(_STATIONARY, 0.1 * opt.pos_tol)
        step_tol = max(opt.pos_tol, 1e-12)
        bp2 = max(ptol2 * _BAND ** 2, _BAND_MIN[0] ** 2)
        br2 = max(rtol2 * _BAND ** 2, _BAND_MIN[1] ** 2)
        tiny = float(np.finfo(np.float64).tiny)
        eps64 = _EPS64
        two_pi = 2.0 * math.pi

        X = ca.SX.sym("X", L.width)
        tgt = ca.SX.sym("target", 12 * F)  # per frame: p_t (3) | R_t row-major (9)
        qref = ca.SX.sym("q_ref", n) if ref else None
        # each frame's rows: (start, pose?, weight of its position rows, of its rotation rows)
        self.row_blocks = []
        o = 0
        for i in range(F):
            wf = float(weights[i])
            self.row_blocks.append((o, kinds[i] == "pose", wf, wf * w))
            o += rows[i]

        # -- the pieces both iterations (plain / q_ref, and best effort) are made of

        # best effort: the rows of the primary task (positions, judged rotations) and of the
        # secondary one (best-effort rotations)
        prim, secr = [], []
        for (o, is_pose, _, _), b in zip(self.row_blocks, best):
            prim += [o, o + 1, o + 2]
            if is_pose:
                (secr if b else prim).extend([o + 3, o + 4, o + 5])
        lam0 = _LAM0
        stationary_rot = min(_STATIONARY_ROT, 0.1 * opt.pos_tol)
        rtol2_sec = [rtol2 * self.row_blocks[i][3] ** 2 for i in range(F) if best[i]]

        self._sx = types.SimpleNamespace(**{k: v for k, v in locals().items() if k != "self"})
        step = self._sx_iteration_best if self.best else self._sx_iteration
        ins = [X, tgt] + ([qref] if ref else [])
        one = ca.Function("ik_iteration", ins, [step(X)])
        # the first block of a solve: every row a fresh seed, so its first iteration is the
        # seeds' evaluation alone
        evaluate = ca.Function("ik_evaluate", ins, [step(X, fresh_seeds=True)])
        # the returned configuration's errors, for the result: (pos_err, rot_err) per frame
        q = ca.SX.sym("q", n)
        outs = []
        for i in range(F):
            p, R, _ = fkjs[i](q)
            outs.extend(frame_errors(ca, p, R, tgt[12 * i:12 * i + 12], kinds[i] == "pose"))
        self._build(ins, one, evaluate, ca.Function("ik_errors", [q, tgt], [ca.vertcat(*outs)]))
        del self._sx  # (the symbolic pieces are only needed while the functions are built)

    def _sx_task(self, q):
        """Weighted error (m,) and Jacobian (m, n), the frames' rows stacked, at q."""
        sx = self._sx
        (F, fkjs, tgt, ca) = (sx.F, sx.fkjs, sx.tgt, sx.ca)
        es, Js = [], []
        for i in range(F):
            p, R, J = fkjs[i](q)
            _, is_pose, wp, wr = self.row_blocks[i]
            e, er = task_error(ca, p, R, tgt[12 * i:12 * i + 12], is_pose)
            es.append(e if wp == 1.0 else wp * e)
            Js.append(J[0:3, :] if wp == 1.0 else wp * J[0:3, :])
            if is_pose:
                es.append(er if wr == 1.0 else wr * er)
                Js.append(J[3:6, :] if wr == 1.0 else wr * J[3:6, :])
        return ca.vertcat(*es), ca.vertcat(*Js)

    def _sx_within(self, e, p2, r2):
        """Every frame's squared position error within ``p2`` and its rotation's within
        ``r2`` (``e`` weighted; best-effort rotations are not judged)."""
        sx = self._sx
        (best, ca) = (sx.best, sx.ca)
        ok = None
        for (o, is_pose, wp, wr), b in zip(self.row_blocks, best):
            c = ca.dot(e[o:o + 3], e[o:o + 3]) <= p2 * wp * wp
            if is_pose and not b:
                c = ca.logic_and(c, ca.dot(e[o + 3:o + 6], e[o + 3:o + 6]) <= r2 * wr * wr)
            ok = c if ok is None else ca.logic_and(ok, c)
        return ok

    def _sx_wrap(self, x):
        sx = self._sx
        (two_pi, ca) = (sx.two_pi, sx.ca)
        return x - two_pi * ca.floor((x + math.pi) / two_pi)

    def _sx_unpack(self, x, fresh_seeds):
        """The row's ``q, e, J, cost, mu, nu, slow, it, near, fresh`` (lists of SX)."""
        sx = self._sx
        (n, L, m, ca) = (sx.n, sx.L, sx.m, sx.ca)
        q = [x[i] for i in range(n)]
        e = [x[L.e.start + i] for i in range(m)]
        J = [[x[L.J.start + i * n + c] for c in range(n)] for i in range(m)]
        fresh = ca.SX(1.0) if fresh_seeds else x[L.fresh]
        return (q, e, J, x[L.cost], x[L.mu], x[L.nu], x[L.slow], x[L.it], x[L.near],
                fresh)

    def _sx_towards_ref(self, q, gn, sec):
        """``gn sec (q_ref - q)``, continuous joints the short way round."""
        sx = self._sx
        (qref, n, cont) = (sx.qref, sx.n, sx.cont)
        d = [qref[c] - q[c] for c in range(n)]
        return [(self._sx_wrap(v) if cont[c] else v) * (gn * sec) for c, v in enumerate(d)]

    def _sx_free_joints(self, q, g):
        """Per joint ``1 - held`` (on a bound with the descent direction ``g`` pointing
        outward: its column drops out of the step), None for a continuous joint."""
        sx = self._sx
        (n, cont, ca, lo, hi) = (sx.n, sx.cont, sx.ca, sx.lo, sx.hi)
        free = []
        for c in range(n):
            if cont[c]:
                free.append(None)
            else:
                held = ca.logic_or(ca.logic_and(q[c] <= lo[c], g[c] < 0),
                                   ca.logic_and(q[c] >= hi[c], g[c] > 0))
                free.append(1 - held)
        return free

    def _sx_masked(self, v, free):
        """A joint vector (or, row by row, a matrix) with the held joints' entries zero."""
        if v and isinstance(v[0], list):
            return [self._sx_masked(r, free) for r in v]
        return [a if f is None else a * f for a, f in zip(v, free)]

    def _sx_candidate(self, q, dq, fresh):
        """The step capped at ``max_step`` and projected (bounded joints clamped,
        continuous ones wrapped): ``q_c`` and the step taken ``dq_p`` (zero for a fresh
        row, whose candidate is its seed)."""
        sx = self._sx
        (max_step, ca, n, cont, lo, hi) = (sx.max_step, sx.ca, sx.n, sx.cont, sx.lo,
            sx.hi)
        if max_step is not None:
            big = ca.fabs(dq[0])
            for c in range(1, n):
                big = ca.fmax(big, ca.fabs(dq[c]))
            scale = max_step / ca.fmax(big, max_step)
            dq = [d * scale for d in dq]
        q_c, dq_p = [], []
        for c in range(n):
            if cont[c]:
                qc = self._sx_wrap(q[c] + dq[c])
                dp = dq[c]
            else:
                qc = ca.fmin(ca.fmax(q[c] + dq[c], lo[c]), hi[c])
                dp = qc - q[c]
            q_c.append(ca.if_else(fresh, q[c], qc))
            dq_p.append(dp * (1 - fresh))
        return q_c, dq_p

    def _sx_secondary_damping(self, sec, acc, rho, mu, nu):
        """Nielsen's rule on the primary damping, frozen in the secondary phase."""
        sx = self._sx
        ca = sx.ca
        shrink = ca.fmax(1 - (2 * ca.fmin(ca.fmax(rho, -1.0), 2.0) - 1) ** 3, 1 / 3)
        mu_n = ca.if_else(sec, mu, ca.if_else(acc, mu * shrink, mu * nu))
        nu_n = ca.if_else(sec, nu, ca.if_else(acc, 2.0, 2 * nu))
        return ca.fmin(ca.fmax(mu_n, _MU_MIN), _MU_MAX), nu_n

    def _sx_finish_mode(self, near_n, fresh, slow_n, band, polish, stat):
        """The modes' end of an iteration: ``done`` (in the tolerances and stationary,
        stuck, or polished), rows that can lower the merit no further polish the primary
        task alone; returns ``done, polish_n, slow_n``."""
        sx = self._sx
        ca = sx.ca
        stuck = band * (1 - polish) * (slow_n >= _NEAR_REJECTS)
        done = near_n * ca.fmin(stat + stuck + polish, 1.0) * (1 - fresh)
        unstick = stuck * (1 - near_n) * (1 - fresh)
        return done, ca.fmin(polish + unstick, 1.0), ca.if_else(unstick, 0.0, slow_n)

    def _sx_band_late(self, band_n, polish_n, near_n, it_n):
        """A ``q_ref`` row in the band that has not met the tolerances after its seed's
        iterations polishes the primary task alone from there (its null-space steps
        towards ``q_ref`` keep it off them: a reference posture near a singularity, where
        the secondary steps move the primary error by as much as they gain)."""
        sx = self._sx
        (ca, seed_its) = (sx.ca, sx.seed_its)
        return ca.fmin(polish_n + band_n * (1 - near_n) * (it_n >= seed_its), 1.0)

    def _sx_band_stuck(self, band_n, polish_n, near_n, slow_n):
        """A ``q_ref`` row in the band that polishes the primary task alone without
        progress (a limit holds it off the tolerances): stalled, so that other seeds get
        their turn instead of it spending the budget."""
        return band_n * (1 - near_n) * polish_n * (slow_n >= _PATIENCE)

    def _sx_row(self, take, stop, q, q_c, e, e_c, J, J_c, cost_n, mu, nu, slow, it, new,
                near_n, stall, tail):
        """The next row state: the candidate where taken, the counters ``new = (mu_n,
        nu_n, slow_n, it_n)`` (kept where the row has stopped), ``tail`` (the modes'
        columns)."""
        sx = self._sx
        (ca, n, m) = (sx.ca, sx.n, sx.m)
        counters = [ca.if_else(stop, old, n_) for old, n_ in zip((mu, nu, slow, it), new)]
        out = ([ca.if_else(take, q_c[c], q[c]) for c in range(n)]
               + [ca.if_else(take, e_c[i], e[i]) for i in range(m)]
               + [ca.if_else(take, J_c[i, c], J[i][c]) for i in range(m) for c in range(n)]
               + [cost_n] + counters + [near_n, 0.0, stall * (1 - stop)] + tail)
        return ca.vertcat(*out)

    def _sx_restarted(self, fresh, mu_n, nu_n, slow_n, it):
        """A fresh row: its seed evaluated, its counters (re)started."""
        sx = self._sx
        (ca, damping) = (sx.ca, sx.damping)
        return (ca.if_else(fresh, damping, mu_n), ca.if_else(fresh, 2.0, nu_n),
                ca.if_else(fresh, 0.0, slow_n), ca.if_else(fresh, 0.0, it + 1))

    def _sx_iteration(self, x, fresh_seeds=False):
        """One iteration of a row; ``fresh_seeds``: of rows known to be fresh seeds (their
        evaluation alone: the step's arithmetic folds away)."""
        sx = self._sx
        (m, n, ref, L, ca, ptol2, rtol2, tiny, bp2, br2, qref, cont, eps64, gain,
            stationary, step_tol, seed_its) = (sx.m, sx.n, sx.ref, sx.L, sx.ca,
            sx.ptol2, sx.rtol2, sx.tiny, sx.bp2, sx.br2, sx.qref, sx.cont, sx.eps64,
            sx.gain, sx.stationary, sx.step_tol, sx.seed_its)
        q, e, J, cost, mu, nu, slow, it, near, fresh = self._sx_unpack(x, fresh_seeds)
        g = [_dot([J[i][c] * e[i] for i in range(m)]) for c in range(n)]
        if ref:
            band, polish, gn, h = x[L.band], x[L.polish], x[L.gn], x[L.h]
            sec = band * (1 - polish)
            dref = self._sx_towards_ref(q, gn, sec)
            g = [g[c] + dref[c] for c in range(n)]
            # finished rows stay as they are until the loop looks at them
            stop = x[L.done]
        else:
            stop = near * (1 - fresh)
        free = self._sx_free_joints(q, g)
        Jh = self._sx_masked(J, free)
        if ref:
            dref = self._sx_masked(dref, free)
            lam = ca.if_else(sec, _FLOOR,
                             mu * ca.if_else(cost < np.inf, cost, 0.0) + _FLOOR)
            rhs = [e[i] - _dot([Jh[i][c] * dref[c] for c in range(n)]) for i in range(m)]
            dq = _dls(ca, Jh, rhs, lam, m, n, refine=sec)
            dq = [dq[c] + dref[c] for c in range(n)]
        else:
            lam = mu * ca.fmin(cost, 1e100) + _FLOOR
            dq = _dls(ca, Jh, e, lam, m, n)
        q_c, dq_p = self._sx_candidate(q, dq, fresh)
        e_c, J_c = self._sx_task(ca.vertcat(*q_c))
        cost_c = ca.dot(e_c, e_c)
        near_c = self._sx_within(e_c, ptol2, rtol2)
        r = [e[i] - _dot([Jh[i][c] * dq_p[c] for c in range(n)]) for i in range(m)]
        pred = cost - _dot([ri * ri for ri in r])
        rho = (cost - cost_c) / ca.fmax(pred, tiny)
        if ref:
            band_c = self._sx_within(e_c, bp2, br2)
            d_c = [qref[c] - q_c[c] for c in range(n)]
            d_c = [self._sx_wrap(d) if cont[c] else d for c, d in enumerate(d_c)]
            h_c = _dot([d * d for d in d_c])
            merit_ok = (h_c + _NU * ca.sqrt(cost_c)
                        <= h + _NU * ca.sqrt(cost) + 8 * eps64 * h)
            acc = ca.if_else(sec, ca.logic_and(band_c, merit_ok), cost_c < cost)
            mu_n, nu_n = self._sx_secondary_damping(sec, acc, rho, mu, nu)
        else:
            acc = cost_c < cost
            shrink = ca.fmax(1 - (2 * ca.fmin(ca.fmax(rho, 0.0), 1.0) - 1) ** 3, 1 / 3)
            mu_n = ca.if_else(acc, mu * shrink, mu * nu)
            nu_n = ca.if_else(acc, 2.0, 2 * nu)
        progress = ca.logic_and(acc, cost_c <= (1 - _PROGRESS) * cost)
        slow_n = ca.if_else(progress, 0.0, slow + 1)
        if ref:
            ok_n = sec * acc
            bad_n = sec * (1 - acc)
            gn_n = ca.if_else(ok_n, ca.fmin(gn * 2, gain), ca.if_else(bad_n, gn * 0.5, gn))
            step = ca.fabs(dq_p[0])
            for c in range(1, n):
                step = ca.fmax(step, ca.fabs(dq_p[c]))
            stat = ok_n * (ca.fabs(h - h_c) <= stationary * h + 1e-30) * (step <= step_tol)
            slow_n = ca.if_else(ok_n, 0.0, slow_n)
        mu_n, nu_n, slow_n, it_n = self._sx_restarted(fresh, mu_n, nu_n, slow_n, it)
        take = acc * (1 - stop)
        near_n = ca.if_else(take, near_c, near)
        cost_n = ca.if_else(take, cost_c, cost)
        if ref:
            gn_n = ca.if_else(fresh, gain, gn_n)
            band_n = ca.if_else(take, band_c, band)
            done, polish_n, slow_n = self._sx_finish_mode(near_n, fresh, slow_n, band, polish,
                                                 stat)
            polish_n = self._sx_band_late(band_n, polish_n, near_n, it_n)
            stall = (1 - band_n) * ca.fmin(
                (slow_n >= _PATIENCE) + (mu_n >= _MU_MAX) + (it_n >= seed_its)
                + (1 - (cost_n < np.inf)), 1.0)
            stall = ca.fmin(stall + self._sx_band_stuck(band_n, polish_n, near_n, slow_n), 1.0)
            tail = [ca.if_else(take, h_c, h), band_n, polish_n, gn_n, done]
            keep = [h, band, polish, gn, x[L.done]]
            tail = [ca.if_else(stop, k_, t_) for k_, t_ in zip(keep, tail)]
        else:
            stall = (1 - near_n) * ca.fmin((slow_n >= _PATIENCE) + (it_n >= seed_its),
                                           1.0)
            tail = []
        return self._sx_row(take, stop, q, q_c, e, e_c, J, J_c, cost_n, mu, nu, slow, it,
                   (mu_n, nu_n, slow_n, it_n), near_n, stall, tail)

    def _sx_iteration_best(self, x, fresh_seeds=False):
        """One iteration of a best-effort row (the numpy loop's prioritised step: the
        position first, the rotation in its null space, ``q_ref`` in what is left)."""
        sx = self._sx
        (L, prim, secr, n, ref, ca, lam0, ptol2, rtol2, bp2, br2, tiny, eps64, gain,
            stationary_rot, damping, rtol2_sec, seed_its) = (sx.L, sx.prim, sx.secr,
            sx.n, sx.ref, sx.ca, sx.lam0, sx.ptol2, sx.rtol2, sx.bp2, sx.br2,
            sx.tiny, sx.eps64, sx.gain, sx.stationary_rot, sx.damping, sx.rtol2_sec,
            sx.seed_its)
        q, e, J, cost, mu, nu, slow, it, near, fresh = self._sx_unpack(x, fresh_seeds)
        band, polish, gn, h, mu_r = x[L.band], x[L.polish], x[L.gn], x[L.h], x[L.mu_r]
        stop = x[L.done]
        sec = band * (1 - polish)
        eP, JP = [e[i] for i in prim], [J[i] for i in prim]
        eS, JS = [e[i] for i in secr], [J[i] for i in secr]
        mP, mS = len(eP), len(eS)
        g = [_dot([JP[i][c] * eP[i] for i in range(mP)] + [JS[i][c] * eS[i]
                                                            for i in range(mS)])
             for c in range(n)]
        if ref:
            dref = self._sx_towards_ref(q, gn, sec)
            g = [g[c] + dref[c] for c in range(n)]
        free = self._sx_free_joints(q, g)
        JPh, JSh = self._sx_masked(JP, free), self._sx_masked(JS, free)
        lam = ca.if_else(sec, _FLOOR,
                         mu * ca.if_else(cost < np.inf, cost, 0.0) + _FLOOR)
        dq1 = _dls(ca, JPh, eP, lam, mP, n)
        # Np = I - JPh^T (JPh JPh^T + lam0 I)^-1 JPh
        A0 = [[_dot([JPh[i][t] * JPh[j][t] for t in range(n)]) + (lam0 if i == j else 0.0)
               for j in range(i + 1)] for i in range(mP)]
        solve0 = _cholesky(ca, A0, mP)
        Y = [solve0([JPh[i][c] for i in range(mP)]) for c in range(n)]
        Np = [[(1.0 if r == c else 0.0) - _dot([JPh[i][r] * Y[c][i] for i in range(mP)])
               for c in range(n)] for r in range(n)]
        Jh = [[_dot([JSh[i][t] * Np[t][c] for t in range(n)]) for c in range(n)]
              for i in range(mS)]
        r2 = [eS[i] - _dot([JSh[i][c] * dq1[c] for c in range(n)]) for i in range(mS)]
        lam_r = mu_r * _dot([v * v for v in eS]) + _FLOOR
        dq2 = _dls(ca, Jh, r2, lam_r, mS, n)
        dq = [dq1[c] + dq2[c] * (1 - polish) for c in range(n)]
        if ref:
            dref = self._sx_masked(dref, free)
            t_ = [_dot([Np[c][k] * dref[k] for k in range(n)]) for c in range(n)]
            z = _dls(ca, Jh, [_dot([Jh[i][c] * t_[c] for c in range(n)]) for i in range(mS)],
                     ca.SX(lam0), mS, n)
            dq = [dq[c] + t_[c] - z[c] for c in range(n)]
        q_c, dq_p = self._sx_candidate(q, dq, fresh)
        e_c, J_c = self._sx_task(ca.vertcat(*q_c))
        eP_c = [e_c[i] for i in prim]
        eS_c = [e_c[i] for i in secr]
        cost_c = _dot([v * v for v in eP_c])
        h_c = _dot([v * v for v in eS_c])
        if ref:
            d_c = self._sx_towards_ref(q_c, 1.0, 1.0)
            h_c = h_c + 1e-9 * _dot([d * d for d in d_c])
        near_c = self._sx_within(e_c, ptol2, rtol2)
        band_c = self._sx_within(e_c, bp2, br2)
        r = [eP[i] - _dot([JPh[i][c] * dq_p[c] for c in range(n)]) for i in range(mP)]
        pred = cost - _dot([ri * ri for ri in r])
        rho = (cost - cost_c) / ca.fmax(pred, tiny)
        merit_ok = (h_c + _NU * ca.sqrt(cost_c)
                    <= h + _NU * ca.sqrt(cost) + 8 * eps64 * h)
        acc = ca.if_else(sec, ca.logic_and(band_c, merit_ok), cost_c < cost)
        mu_n, nu_n = self._sx_secondary_damping(sec, acc, rho, mu, nu)
        progress = ca.logic_and(acc, cost_c <= (1 - _PROGRESS) * cost)
        slow_n = ca.if_else(progress, 0.0, slow + 1)
        ok_n = sec * acc
        bad_n = sec * (1 - acc)
        mu_r_n = ca.if_else(ok_n, ca.fmax(mu_r / 3, _MU_MIN),
                            ca.if_else(bad_n, mu_r * 4, mu_r))
        gn_n = ca.if_else(ok_n, ca.fmin(gn * 2, gain), ca.if_else(bad_n, gn * 0.5, gn))
        hh = ca.if_else(h < np.inf, h, 0.0)
        stat = ok_n * (ca.fabs(h - h_c) <= stationary_rot * hh
                       + 2 * _STATIONARY_ROT_RAD * ca.sqrt(hh) + 1e-30)
        slow_n = ca.if_else(ok_n, 0.0, slow_n)
        mu_n, nu_n, slow_n, it_n = self._sx_restarted(fresh, mu_n, nu_n, slow_n, it)
        mu_r_n = ca.if_else(fresh, damping, mu_r_n)
        gn_n = ca.if_else(fresh, gain, gn_n)
        take = acc * (1 - stop)
        near_n = ca.if_else(take, near_c, near)
        cost_n = ca.if_else(take, cost_c, cost)
        band_n = ca.if_else(take, band_c, band)
        h_n = ca.if_else(take, h_c, h)
        done, polish_n, slow_n = self._sx_finish_mode(near_n, fresh, slow_n, band, polish, stat)
        if not ref:  # the rotation met as well: nothing left to improve
            eS_n = [ca.if_else(take, a, b) for a, b in zip(eS_c, eS)]
            met, o = None, 0
            for r2tol in rtol2_sec:
                c_ = _dot([v * v for v in eS_n[o:o + 3]]) <= r2tol
                met = c_ if met is None else ca.logic_and(met, c_)
                o += 3
            done = ca.fmin(done + near_n * met * (1 - fresh), 1.0)
        stall = (1 - band_n) * ca.fmin(
            (slow_n >= _PATIENCE) + (mu_n >= _MU_MAX) + (it_n >= seed_its)
            + (1 - (cost_n < np.inf)), 1.0)
        if not ref:
            stall = ca.fmin(stall + band_n * (1 - near_n) *
                            (slow_n >= 2 * _NEAR_REJECTS), 1.0)
        else:
            polish_n = self._sx_band_late(band_n, polish_n, near_n, it_n)
            stall = ca.fmin(stall + self._sx_band_stuck(band_n, polish_n, near_n, slow_n), 1.0)
        tail = [h_n, band_n, polish_n, gn_n, done, mu_r_n]
        keep = [h, band, polish, gn, x[L.done], mu_r]
        tail = [ca.if_else(stop, k_, t_) for k_, t_ in zip(keep, tail)]
        return self._sx_row(take, stop, q, q_c, e, e_c, J, J_c, cost_n, mu, nu, slow, it,
                   (mu_n, nu_n, slow_n, it_n), near_n, stall, tail)


    def _build(self, ins, one, evaluate, errors):
        """The blocks of iterations from ``one`` (an iteration) and ``evaluate`` (the seeds'
        evaluation), the answer's ``errors``, and their compiled library."""
        ca = self.ca
        X = ins[0]
        self._one, self._evaluate, self._errors = one, evaluate, errors
        x, self._blocks = X, {1: one}
        sizes = (BLOCK, FIRST, FIRST_WARM) + ((COMPARE_BLOCK,) if self.best else ())
        for i in range(1, max(sizes) + 1):
            x = one(x, *ins[1:])  # i iterations
            if i in sizes:
                self._blocks[i] = ca.Function(f"ik_block{i}", ins, [x])
        x = evaluate(X, *ins[1:])
        for i in range(2, max(FIRST, FIRST_WARM) + 1):
            x = one(x, *ins[1:])
            if i in (FIRST, FIRST_WARM):
                self._blocks["first", i] = ca.Function(f"ik_first{i}", ins, [x])
        self._maps = {}
        self._local = threading.local()
        # compiled C where a compiler exists (difik.jit): the iteration, the seeds'
        # evaluation and the errors; the blocks chain them (the same operations as the VM's
        # unrolled blocks, in the same order)
        self.jit = jit.Library("ik", {"ik_iteration": self._one, "ik_evaluate": self._evaluate,
                                      "ik_errors": self._errors})
        self._c = None  # the compiled functions in use (None: the VM)
        self._gen = 0  # bumped when the functions in use change: workspaces rebind
        self._force_vm = False
        m = jit.mode()
        if m != "off":
            self._use_c(self.jit.start(wait=True) if m == "eager" else self.jit.cached())

    def _use_c(self, ready: bool):
        c = self.jit.functions if ready and not self._force_vm else None
        if c is not self._c:
            self._c = c
            self._gen += 1

    def jit_poll(self, vm_s: float = 0.0):
        """Between solves: switch to the compiled functions once they are loaded; count
        ``vm_s`` seconds spent in the VM towards the compile (:meth:`difik.jit.Library.spent`)."""
        lib = self.jit
        if self._c is None and not self._force_vm:
            if vm_s:
                lib.spent(vm_s)
            if lib.state == "built":
                self._use_c(lib.poll() is not None)

    @property
    def backend(self) -> str:
        """``"c"`` (compiled, :mod:`difik.jit`) or ``"vm"`` (CasADi's virtual machine)."""
        return "vm" if self._c is None else "c"

    def use_backend(self, backend: str) -> bool:
        """Evaluate in ``"vm"`` or ``"c"`` from now on (``"c"`` compiles first, waiting; False
        where it cannot: no compiler, ``DIFIK_SX_JIT=0``, a compile error). Tests, benchmarks."""
        if backend not in ("vm", "c"):
            raise InvalidArgumentError(f"backend must be 'vm' or 'c', got {backend!r}")
        self._force_vm = backend == "vm"
        ready = not self._force_vm and self.jit.start(wait=True)
        self._use_c(ready)
        return self.backend == backend

    def _mapped(self, which: str, rows: int):
        c = self._c
        key = (which, rows, c is not None)
        fm = self._maps.get(key)
        if fm is None:
            if c is not None:
                fm = self._maps[key] = self._chained(c, which, rows)
            else:
                f = self._errors if which == "errors" else self._blocks[which]
                fm = self._maps[key] = f.map(rows) if rows > 1 else f
            if len(self._maps) > 96:  # a bounded cache of row counts
                self._maps.pop(next(iter(self._maps)))
        return fm

    def _chained(self, c, which, rows: int):
        """The compiled block ``which`` over ``rows`` rows: the mapped iteration (the seeds'
        evaluation first for a first block) called that many times, in CasADi's MX."""
        ca = self.ca
        if which == "errors":
            return c["ik_errors"].map(rows) if rows > 1 else c["ik_errors"]
        one, ev = c["ik_iteration"], c["ik_evaluate"]
        if rows > 1:
            one, ev = one.map(rows), ev.map(rows)
        if which == 1:
            return one
        ins = [ca.MX.sym(one.name_in(i), one.size1_in(i), one.size2_in(i))
               for i in range(one.n_in())]
        x, k = ins[0], which
        if isinstance(which, tuple):  # ("first", k): the evaluation, then k - 1 iterations
            x, k = ev(x, *ins[1:]), which[1] - 1
        for _ in range(k):
            x = one(x, *ins[1:])
        return ca.Function("ik_block", ins, [x])

    def sampler(self, generator):
        """k -> (k, n) configurations uniform inside the limits (:func:`difik.ik.seeds.sampler` over
        the kernel's own bounds)."""
        return seeds.sampler(None, generator, self.lower, self.upper)

    def rows(self, R: int) -> Rows:
        """This thread's :class:`Rows` workspace for ``R`` rows (reused across solves)."""
        cache = self._local.__dict__.setdefault("rows", {})
        ws = cache.get(R)
        if ws is None:
            ws = cache[R] = Rows(self, R)
            if len(cache) > 16:
                cache.pop(next(iter(cache)))
        return ws

    def errors(self, q, tgt):
        """``pos_err (N,)``, ``rot_err (N,)`` of configurations ``q (N, n)`` for ``tgt (N, 12)``
        (``(N, F)`` each for several frames, ``tgt (N, 12 F)``)."""
        N = q.shape[0]
        cache = self._local.__dict__.setdefault("errors", {})
        if cache.get("gen") != self._gen:
            cache.clear()
            cache["gen"] = self._gen
        ws = cache.get(N)
        if ws is None:
            ws = np.empty((N, self.n)), np.empty((N, 12 * self.F)), np.empty((N, 2 * self.F))
            buf, trigger = self._mapped("errors", N).buffer()
            for i, a in enumerate(ws[:2]):
                buf.set_arg(i, memoryview(a))
            buf.set_res(0, memoryview(ws[2]))
            ws = cache[N] = ws + (buf, trigger)
            if len(cache) > 17:
                cache.pop(next(k for k in cache if k != "gen"))
        ws[0][:] = q
        ws[1][:] = tgt
        ws[4]()
        out = ws[2].copy()
        if self.F == 1:
            return out[:, 0], out[:, 1]
        return out[:, 0::2], out[:, 1::2]


class GroupsKernel(Kernel):
    """Independent problems side by side in one row: several frames in groups that share no
    coordinate (:func:`difik.ik.numerical.frame_groups`: a bimanual robot's two hands), each
    group a :class:`Kernel` on its own coordinates. A row is the groups' rows one after the
    other, and its iteration theirs (the same SX, each group with its own damping, acceptance,
    counters and stopping rule), so one call of a block advances every group: a single
    target's loop (:func:`solve_groups`) goes through Python once per block for all the groups,
    instead of once per block per group. Plain problems and ``q_ref`` (no best effort).

    Args:
        kerns: the groups' kernels (plain, or all with ``q_ref``).
        coords: their coordinates (into the robot's), the row's ``q`` in this order.
    """

    def __init__(self, kerns, coords):
        ca = self.ca = kerns[0].ca
        self.groups = list(kerns)
        self.group_coords = [np.asarray(c, dtype=np.int64) for c in coords]
        self.coords = np.concatenate(self.group_coords)
        self.n = len(self.coords)
        self.F = sum(k.F for k in kerns)
        self.frames = [f for k in kerns for f in k.frames]
        self.kinds = [x for k in kerns for x in k.kinds]
        self.ref = kerns[0].ref  # q_ref (every group's kernel the same mode)
        self.best, self.modes, self.pose = False, self.ref, True
        self.lower = np.concatenate([k.lower for k in kerns])
        self.upper = np.concatenate([k.upper for k in kerns])
        # each group's slice of the row, of the targets and of q; its Layout's columns
        self.slices, o, t, c = [], 0, 0, 0
        for k in kerns:
            self.slices.append((o, t, c))
            o, t, c = o + k.L.width, t + 12 * k.F, c + k.n
        width = o
        self.L = types.SimpleNamespace(width=width)  # (the groups' Layouts hold the columns)
        self.fresh_row = np.concatenate([k.fresh_row for k in kerns])
        # per group: its q columns, its near, stall, cost and it columns in the row
        self.q_cols = np.concatenate([o + np.arange(k.L.q.start, k.L.q.stop)
                                      for (o, _, _), k in zip(self.slices, kerns)])
        self.near_cols = np.array([o + k.L.near for (o, _, _), k in zip(self.slices, kerns)])
        self.stall_cols = np.array([o + k.L.stall for (o, _, _), k in zip(self.slices, kerns)])
        self.cost_cols = np.array([o + k.L.cost for (o, _, _), k in zip(self.slices, kerns)])
        self.it_cols = np.array([o + k.L.it for (o, _, _), k in zip(self.slices, kerns)])
        # with q_ref: the modes' columns (a row of a group is finished when its ``done`` is set)
        self.fin_cols = self.near_cols if not self.ref else np.array(
            [o + k.L.done for (o, _, _), k in zip(self.slices, kerns)])
        if self.ref:
            self.band_cols = np.array([o + k.L.band for (o, _, _), k in zip(self.slices, kerns)])
            self.h_cols = np.array([o + k.L.h for (o, _, _), k in zip(self.slices, kerns)])
        X = ca.SX.sym("X", width)
        tgt = ca.SX.sym("target", 12 * self.F)
        q = ca.SX.sym("q", self.n)  # (the answer's errors, and q_ref)
        qr = ca.SX.sym("q_ref", self.n)

        def side_by_side(name, fs, args):
            outs = []
            for (o, t, c), k, f in zip(self.slices, kerns, fs):
                a = [X[o:o + k.L.width] if v == "X" else tgt[t:t + 12 * k.F] if v == "t"
                     else qr[c:c + k.n] if v == "r" else q[c:c + k.n] for v in args]
                outs.append(f(*a))
            ins = [{"X": X, "t": tgt, "r": qr, "q": q}[v] for v in args]
            return ca.Function(name, ins, [ca.vertcat(*outs)])

        it = "Xtr" if self.ref else "Xt"
        self._build([X, tgt] + ([qr] if self.ref else []),
                    side_by_side("ik_iteration", [k._one for k in kerns], it),
                    side_by_side("ik_evaluate", [k._evaluate for k in kerns], it),
                    side_by_side("ik_errors", [k._errors for k in kerns], ["q", "t"]))


def groups_kernel(robot, opt, groups, frames, kinds, weights, ref=False) -> GroupsKernel:
    """The robot's :class:`GroupsKernel` for these ``groups`` (:func:`difik.ik.numerical.
    frame_groups`' ``(indices into frames, coordinates, columns)``), target layout and mode
    (``ref``: with ``q_ref``), cached on it."""
    # (the groups follow from the frames)
    key = ("sx", "groups", ref, opt.pos_tol, opt.rot_tol, opt.rot_weight, opt.damping,
           opt.max_step, opt.ref_gain, opt.seed_iterations, tuple(frames), tuple(kinds),
           tuple(weights))
    cache = robot.data.ik
    k = cache.get(key)
    if k is None:
        kerns = [kernel(robot, True, opt, ref=ref, frames=[frames[i] for i in g],
                        kinds=[kinds[i] for i in g], weights=[weights[i] for i in g],
                        coords=c) for g, c, _ in groups]
        k = cache[key] = GroupsKernel(kerns, [c for _, c, _ in groups])
        order = [i for g, _, _ in groups for i in g]
        # the kernel's frames in frames (None: the same order)
        k.order = None if order == sorted(order) else np.array(order, dtype=np.int64)
        k.tgt_cols = np.concatenate([np.arange(12 * i, 12 * i + 12) for i in order])
        k.table = seeds.GroupsTable(robot, k, [frames[i] for i in order], [kinds[i] for i in order])
    return k


class Rows:
    """Row state bound to the kernel's mapped functions: two state arrays that the kernel
    writes into in turn, and the rows' targets (and ``q_ref``); a call is one trigger. Each
    block's buffers are bound on its first use."""

    def __init__(self, kern: Kernel, R: int):
        self.kern, self.R = kern, R
        self.X = [np.zeros((R, kern.L.width)), np.zeros((R, kern.L.width))]
        self.tgt = np.zeros((R, 12 * kern.F))
        self.q_ref = np.zeros((R, kern.n)) if kern.ref else None
        self.cur = 0
        self._trig = {}
        self._gen = kern._gen

    def _bind(self, which, a):
        buf, trigger = self.kern._mapped(which, self.R).buffer()
        buf.set_arg(0, memoryview(self.X[a]))
        buf.set_arg(1, memoryview(self.tgt))
        if self.q_ref is not None:
            buf.set_arg(2, memoryview(self.q_ref))
        buf.set_res(0, memoryview(self.X[1 - a]))
        self._trig[which, a] = (buf, trigger)  # the buffer keeps the binding alive
        return trigger

    @property
    def state(self):
        return self.X[self.cur]

    def run(self, iterations):
        """Advance the rows by ``iterations`` (a key of the kernel's blocks: 1, BLOCK, FIRST,
        ``("first", k)``); returns the new state."""
        if self._gen != self.kern._gen:  # the kernel changed backends: bind anew
            self._trig.clear()
            self._gen = self.kern._gen
        entry = self._trig.get((iterations, self.cur))
        (entry[1] if entry is not None else self._bind(iterations, self.cur))()
        self.cur = 1 - self.cur
        return self.X[self.cur]

    def block(self, k: int, first: bool = False):
        """Advance the rows by ``k`` iterations (``first``: a solve's first block, the seeds'
        evaluation first) in one call where the kernel has that block, else one at a time."""
        blocks = self.kern._blocks
        if first and ("first", k) in blocks:
            return self.run(("first", k))
        if k in blocks:
            return self.run(k)
        for _ in range(k):
            X = self.run(1)
        return X


def _restricted(ca, fk, dof: int, coords):
    """``fk (q (dof,) -> p, R, J)`` as a function of ``q[coords]`` alone, the other coordinates
    zero (they move none of the frame), ``J`` its columns ``coords``."""
    qs = ca.SX.sym("q", len(coords))
    full = [ca.SX(0.0)] * dof
    for i, c in enumerate(coords.tolist()):
        full[c] = qs[i]
    p, R, J = fk(ca.vertcat(*full))
    return ca.Function("fkj", [qs], [p, R, J[:, coords.tolist()]])


def frame_kinematics(robot, frame):
    """``casadi.Function q -> (p, R, J)`` of ``frame`` over the robot's coordinates: the centre
    of mass (:mod:`difik.ik.com`), or a link (:func:`difik.casadi_kinematics.frame_function`)."""
    from ..casadi_kinematics import frame_function
    from . import com

    if com.is_com(robot, frame):
        return com.symbolic(robot, frame)
    return frame_function(robot, frame)


def kernels(robot) -> list:
    """The :class:`Kernel` objects built for ``robot`` so far (a floating robot's are its lifted
    robot's): e.g. ``for k in kernels(robot): k.use_backend("c")`` before timing."""
    from . import floating

    if getattr(robot, "floating", False):
        robot = floating.lifted(robot)
    cache = robot.data.ik
    return [k for key, k in cache.items() if isinstance(key, tuple) and key and key[0] == "sx"]


def kernel(robot, pose: bool, opt, ref: bool, frames=None, kinds=None, weights=None,
           best=None, coords=None) -> Kernel:
    """The robot's :class:`Kernel` for these options and target layout (cached on it): one
    frame (the end effector, ``pose`` or position) or several (``frames``, ``kinds``,
    ``weights``), on a chain or a tree."""
    layout = None if frames is None else (tuple(frames), tuple(kinds), tuple(weights))
    best = None if best is None or not any(best) else tuple(bool(b) for b in best)
    key = ("sx", pose, ref, opt.pos_tol, opt.rot_tol, opt.rot_weight, opt.damping, opt.max_step,
           opt.ref_gain, opt.seed_iterations, layout, best,
           None if coords is None else tuple(np.asarray(coords).tolist()))
    cache = robot.data.ik
    k = cache.get(key)
    if k is None:
        k = cache[key] = Kernel(robot, pose, opt, ref, frames, kinds, weights, best, coords)
        n_sx = sum(1 for c in cache if isinstance(c, tuple) and c and c[0] == "sx")
        if n_sx > 32:  # a bounded cache of layouts
            cache.pop(next(c for c in cache if isinstance(c, tuple) and c and c[0] == "sx"))
    return k
