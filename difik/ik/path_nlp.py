"""The path problem of :func:`difik.ik.solve_path` as one sparse NLP for IPOPT (CasADi SX):
the whole joint path at once, the waypoints' poses as equality constraints, the joint limits
as bounds, the velocity limits as linear inequalities between neighbours.

Variables ``X (n, N)``: the path's configurations. Parameters (one layout, any values): the
targets packed per waypoint (:func:`difik.ik.problem.pack_targets`: 12 numbers a frame),
``q0``, the speed weights ``c_k = (dt_mean / dt_k)^2``, ``q_ref`` and its weight, and per
waypoint ``s_k`` (1: out of reach, its task a least-squares term instead of constraints)::

    min  1/2 sum_k c_k |q_k - q_{k-1}|^2 + 1/2 w_ref |q_k - q_ref|^2
         + 1/2 w_rot sum_(best-effort frames) |R - R_t|_F^2 + 1/2 W sum_k s_k |r_k|^2
    s.t. p_f(q_k) - p_t = 0,  vee(R_t^T R_f(q_k)) / 2 = 0,  trace(R_t^T R_f) >= 1   (each frame)
         -v dt_k <= q_k - q_{k-1} <= v dt_k,      lower <= q_k <= upper

``vee(R_t^T R) = 0`` with ``trace >= 1`` is ``R = R_t`` (the other root, a half turn, has trace
-1), as in :func:`difik.ik.solve_casadi`'s ``q_ref`` mode. The NLP of a layout (frames, kinds,
best effort, N, with or without ``q0``) is built once and cached; a new path of the same
layout only sets parameters.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from ..casadi_kinematics import import_casadi
from .com import COM_XY
from .sx_math import unpack_target

_CACHE: "OrderedDict[tuple, PathNLP]" = OrderedDict()

#: The weight of an out-of-reach waypoint's least-squares task term (against the path's speed).
SOFT_WEIGHT = 1e6
#: The velocity rows' bound is ``v dt (1 - VELOCITY_SLACK)``: IPOPT meets inequalities to its
#: constraint tolerance, the verdict judges ``|dq| <= v dt`` itself.
VELOCITY_SLACK = 1e-6
#: Added to ``margin`` in the clearance rows [m] (as in solve_casadi).
CLEARANCE_SLACK = 1e-6


def waypoint_rows(ca, robot, frames, kinds, best, weights, q1, t1):
    """One waypoint's rows at ``q1`` for the packed targets ``t1``: ``(eq, ineq, soft, be)``,
    lists of SX: the equality rows (``p - p_t``; ``vee(R_t^T R) / 2`` for a full pose), the
    inequality rows (``trace(R_t^T R)``, kept >= 1), the weighted least-squares residuals of an
    out-of-reach waypoint, and the best-effort rotations' ``|R - R_t|_F^2``. The one definition
    of the path's constraints (IPOPT's NLP and the Newton refinement,
    :mod:`difik.ik.path_newton`)."""
    from .sx import frame_kinematics

    eq, ineq, soft, be = [], [], [], []
    for i, (f, k, b, w) in enumerate(zip(frames, kinds, best, weights)):
        p, R, _ = frame_kinematics(robot, robot.ee if f is None else f)(q1)
        p_t, R_t = unpack_target(ca, t1[12 * i:12 * i + 12])
        e = (p - p_t)[0:2] if f == COM_XY else p - p_t  # (com_xy's height row is 0 = 0)
        eq.append(e)
        soft.append(w * e)
        if k == "pose":
            if b:
                be.append(ca.sumsqr(R - R_t))
            else:
                E = ca.mtimes(R_t.T, R)
                eq.append(0.5 * ca.vertcat(E[2, 1] - E[1, 2], E[0, 2] - E[2, 0],
                                           E[1, 0] - E[0, 1]))
                ineq.append(E[0, 0] + E[1, 1] + E[2, 2])
                soft.append(w * math.sqrt(0.5) * ca.vec(R - R_t))
    return eq, ineq, soft, be


class PathNLP:
    """The cached NLP of one layout (module docs)."""

    def __init__(self, robot, frames, kinds, best, weights, N: int, has_q0: bool,
                 tol: float, max_iter: int, world=None, clear_sel=None, tau: float = 1e-3):
        ca = import_casadi()
        n = robot.dof
        F = len(frames)
        self.N, self.n, self.F, self.has_q0 = N, n, F, has_q0
        q1 = ca.SX.sym("q", n)
        t1 = ca.SX.sym("t", 12 * F)
        s1 = ca.SX.sym("s")
        eq, ineq, soft, be = waypoint_rows(ca, robot, frames, kinds, best, weights, q1, t1)
        self.m = int(sum(e.shape[0] for e in eq))
        self.mi = len(ineq)
        local = ca.Function("path_waypoint", [q1, t1, s1], [
            ca.vertcat(*eq), ca.vertcat(*ineq) if ineq else ca.SX(0, 1),
            0.5 * s1 * SOFT_WEIGHT * ca.sumsqr(ca.vertcat(*soft)),
            (0.5 * sum(be)) if be else ca.SX(0)])
        X = ca.SX.sym("X", n, N)
        T = ca.SX.sym("T", 12 * F, N)
        S = ca.SX.sym("S", 1, N)
        c = ca.SX.sym("c", 1, N)
        q0 = ca.SX.sym("q0", n)
        q_ref = ca.SX.sym("q_ref", n)
        w_ref = ca.SX.sym("w_ref")
        w_rot = ca.SX.sym("w_rot")
        G, GI, SOFT, BE = local.map(N)(X, T, S)
        CL = self._clearance_rows(ca, robot, X, world, clear_sel, tau)
        D = ca.horzcat(X[:, 0] - q0, X[:, 1:] - X[:, :-1]) if has_q0 else X[:, 1:] - X[:, :-1]
        cD = c if has_q0 else c[:, 1:]
        f = 0.5 * ca.sum2(cD * ca.sum1(D * D)) + 0.5 * w_ref * ca.sumsqr(
            X - ca.repmat(q_ref, 1, N)) + ca.sum2(SOFT) + w_rot * ca.sum2(BE)
        g = ca.vertcat(ca.vec(G), ca.vec(GI), ca.vec(D), CL)
        self.n_vel = int(D.numel())
        p = ca.vertcat(ca.vec(T), ca.vec(S), ca.vec(c), q0, q_ref, w_ref, w_rot)
        self._sym = (ca.vec(X), p, f, g)  # for the sensitivities (adjoint)
        self._adjoint = None
        self.solver = ca.nlpsol("difik_path", "ipopt", {"x": ca.vec(X), "p": p, "f": f, "g": g},
                                {"print_time": False, "error_on_fail": False,
                                 "ipopt.print_level": 0, "ipopt.sb": "yes",
                                 "ipopt.tol": float(tol), "ipopt.constr_viol_tol": float(tol),
                                 "ipopt.max_iter": int(max_iter),
                                 "ipopt.mu_strategy": "adaptive",
                                 "ipopt.bound_relax_factor": 0.0})

    def _clearance_rows(self, ca, robot, X, world, clear_sel, tau):
        """The clearance rows of the selected ``(waypoint, pairs)``: ``clear_sel`` a list of
        ``(k, self_pairs, world_pairs)`` (:func:`difik.collision.symbolic.clearances`)."""
        self.mc = 0
        if not clear_sel:
            return ca.SX(0, 1)
        from ..collision.cpu import _kinematics
        from ..collision.symbolic import clearances

        r64 = _kinematics(robot).robot
        q1 = ca.SX.sym("q", self.n)
        fns, rows = {}, []
        for k, sp, wp in clear_sel:
            key = (tuple(sp), tuple(sorted(wp)))
            if key not in fns:
                g = clearances(ca, r64, q1, list(sp), world if wp else None, tau,
                               world_pairs=set(wp))[0]
                fns[key] = ca.Function(f"path_clear_{len(fns)}", [q1], [ca.vertcat(*g)])
            rows.append(fns[key](X[:, k]))
        CL = ca.vertcat(*rows)
        self.mc = int(CL.shape[0])
        return CL

    def params(self, tgt, soft, c, q0, q_ref, w_ref, w_rot) -> np.ndarray:
        n = self.n
        return np.concatenate([tgt.reshape(-1), np.asarray(soft, dtype=np.float64), c,
                               np.zeros(n) if q0 is None else q0,
                               np.zeros(n) if q_ref is None else q_ref, [w_ref, w_rot]])

    def adjoint(self, x, p, lam_g, lam_x, gx, soft, active_tol: float = 1e-7):
        """``dl/dp`` for the loss gradient ``gx (N n,)`` at the optimum ``x`` with multipliers
        ``lam_g``, ``lam_x`` (``soft (N,)``: the waypoints whose task rows were relaxed): the
        implicit function theorem on the KKT conditions with the
        active set fixed (the equality rows; the velocity rows and bounds whose multipliers are
        nonzero). The Hessian of the Lagrangian, the constraint Jacobian and the parameter
        derivatives are CasADi's own, of the same expressions IPOPT solved."""
        ca = import_casadi()
        if self._adjoint is None:
            xs, ps, f, g = self._sym
            lg = ca.SX.sym("lam_g", g.shape[0])
            u = ca.SX.sym("u", xs.shape[0])
            w = ca.SX.sym("w", g.shape[0])
            lag = f + ca.dot(lg, g)
            grad = ca.gradient(lag, xs)
            H = ca.hessian(lag, xs)[0]
            self._adjoint = (
                ca.Function("path_kkt", [xs, ps, lg], [H, ca.jacobian(g, xs)]),
                ca.Function("path_sens", [xs, ps, lg, u, w],
                            [ca.gradient(ca.dot(u, grad) + ca.dot(w, g), ps)]))
        kkt, sens = self._adjoint
        H, A = kkt(x, p, lam_g)
        H, A = H.sparse(), A.sparse()
        nx, ng = H.shape[0], A.shape[0]
        scale = 1.0 + float(np.abs(lam_g).max(initial=0.0)) + float(np.abs(lam_x).max(initial=0.0))
        m_eq = self.m * self.N
        rows = np.zeros(ng, dtype=bool)
        rows[:m_eq] = np.repeat(~np.asarray(soft, dtype=bool), self.m)  # the hard task rows
        rows[m_eq + self.mi * self.N:] = np.abs(lam_g[m_eq + self.mi * self.N:]) > \
            active_tol * scale
        rows[m_eq:m_eq + self.mi * self.N] = np.abs(lam_g[m_eq:m_eq + self.mi * self.N]) > \
            active_tol * scale
        bound = np.abs(lam_x.reshape(-1)) > active_tol * scale
        idx = np.flatnonzero(rows)
        B = ca.DM(A)[idx.tolist(), :] if len(idx) else ca.DM(0, nx)
        E = ca.DM.eye(nx)[np.flatnonzero(bound).tolist(), :] if bound.any() else ca.DM(0, nx)
        C = ca.vertcat(B, E)
        K = ca.vertcat(ca.horzcat(ca.DM(H), C.T), ca.horzcat(C, ca.DM(C.shape[0], C.shape[0])))
        rhs = np.concatenate([gx, np.zeros(C.shape[0])])
        sol = np.asarray(ca.solve(K, ca.DM(rhs), "qr")).ravel()
        u = sol[:nx]
        w = np.zeros(ng)
        w[idx] = sol[nx:nx + len(idx)]
        return -np.asarray(sens(x, p, lam_g, u, w)).ravel()

    def solve(self, X0, tgt, soft, c, q0, q_ref, w_ref, w_rot, lower, upper, vdt,
              margin: float = 0.0):
        """``X0 (N, n)`` the start, ``tgt (N, 12 F)`` packed targets, ``soft (N,)``, ``c (N,)``,
        ``vdt (N, n)`` the velocity bounds: ``(Q (N, n), status, iterations, lam_g, lam_x)``."""
        N, n = self.N, self.n
        soft = np.asarray(soft, dtype=np.float64)
        p = self.params(tgt, soft, c, q0, q_ref, w_ref, w_rot)
        # the task rows of a waypoint out of reach are free
        lbg_eq = np.where(np.repeat(soft[:, None] > 0, self.m, 1), -np.inf, 0.0).reshape(-1)
        ubg_eq = -lbg_eq
        lbg_in = np.where(np.repeat(soft[:, None] > 0, self.mi, 1), -np.inf, 1.0).reshape(-1)
        v = vdt * (1 - VELOCITY_SLACK)
        v = v if self.has_q0 else v[1:]
        nc = self.mc
        lbg = np.concatenate([lbg_eq, lbg_in, -v.reshape(-1),
                              np.full(nc, margin + CLEARANCE_SLACK)])
        ubg = np.concatenate([ubg_eq, np.full(lbg_in.shape, np.inf), v.reshape(-1),
                              np.full(nc, np.inf)])
        x0 = np.clip(X0, lower, upper).reshape(-1)
        sol = self.solver(x0=x0, p=p, lbx=np.tile(lower, N), ubx=np.tile(upper, N), lbg=lbg,
                          ubg=ubg)
        st = self.solver.stats()
        Q = np.asarray(sol["x"], dtype=np.float64).reshape(N, n)
        return (Q, str(st.get("return_status", "unknown")), int(st.get("iter_count", 0)),
                np.asarray(sol["lam_g"], dtype=np.float64).ravel(),
                np.asarray(sol["lam_x"], dtype=np.float64).reshape(N, n))


def build(robot, layout, N: int, has_q0: bool, tol: float, max_iter: int, world=None,
          clear_sel=None) -> PathNLP:
    """The cached :class:`PathNLP` of ``robot`` for ``layout`` (:class:`difik.ik.problem.Layout`),
    ``N`` waypoints and, where given, the clearance rows ``clear_sel`` of ``world`` (as it is
    now)."""
    frames = [None] if layout.frames is None else list(layout.frames)
    sel = None if not clear_sel else tuple((k, tuple(sp), tuple(sorted(wp)))
                                           for k, sp, wp in clear_sel)
    key = (robot.fingerprint, tuple(frames), layout.kinds, layout.best, layout.weights, N,
           bool(has_q0), float(tol), int(max_iter), id(world),
           None if world is None else world._version, sel)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is world:
        _CACHE.move_to_end(key)
        return hit[1]
    nlp = PathNLP(robot, frames, list(layout.kinds), list(layout.best), list(layout.weights), N,
                  has_q0, tol, max_iter, world=world, clear_sel=clear_sel)
    _CACHE[key] = (world, nlp)
    while len(_CACHE) > 8:
        _CACHE.popitem(last=False)
    return nlp
