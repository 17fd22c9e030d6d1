"""Newton's method on the path problem's optimality conditions, by its block structure: the
refinement :func:`difik.ik.solve_path` runs before IPOPT, for the paths whose optimum leaves
the velocity rows inactive (the common case: a reachable path inside the limits), joint limits
held where the optimum needs them.

The problem is :mod:`difik.ik.path_nlp`'s: ``min f(Q) = 1/2 sum_k c_k |q_k - q_{k-1}|^2 + 1/2
w_ref sum_k |q_k - q_ref|^2`` subject to every waypoint's equality rows ``h_k(q_k) = 0`` (the
same rows, :func:`difik.ik.path_nlp.waypoint_rows`). Its Lagrangian's Hessian is
block-tridiagonal (``f``'s: ``(c_k + c_{k+1} + w_ref) I`` on the diagonal, ``-c_{k+1} I`` beside
it, plus each waypoint's ``sum_i lambda_ki d2 h_ki``), its constraint Jacobian block-diagonal
(``A_k = dh_k/dq_k``). Each Newton step, from the dynamic programme's path (already exact):

1. per waypoint, ``A_k^T = [Y_k Z_k] [R_k; 0]`` (a QR): ``dq_k = Y_k a_k + Z_k b_k`` with
   ``a_k = -R_k^-T h_k`` meeting the rows to first order, ``Z_k`` the self-motion;
2. the reduced system ``Z^T W Z b = -Z^T (g + W Y a)`` is block-tridiagonal with blocks of the
   self-motion's size (one for a 7-joint arm's pose): one pass down and one up (block Thomas),
   refused where a pivot is not positive definite (not a minimum there);
3. the multipliers ``lambda_k = -R_k^-1 Y_k^T (g + W dq)_k``.

**Joint limits** are an active set updated every step (a primal-dual active set): a joint a
step carries past its limit is held there from the next step on (a row ``e_j`` of its
waypoint's Jacobian: its QR is that waypoint's own, its self-motion smaller, a lost direction's
block an identity), and a held joint whose multiplier pulls inwards is released.

The first multipliers are the least-squares ones at the start. A step longer than
:data:`MAX_STEP` is shortened, and where the reduced system is not positive definite its
diagonal is raised until it is (a damped step); near the answer the steps are full Newton
steps (quadratic convergence), and it stops when a full undamped step and the rows' residual
are below ``tol``. Its answer is returned only when it converged with a settled active set, every held
limit's multiplier pushing outwards and every other inequality of the NLP strictly met (the
velocity rows, the other joint limits, ``trace(R_t^T R) >= 1``): then it is the NLP's KKT point,
the one IPOPT reaches from the same start (``tests/test_path.py`` compares them), with
multipliers laid out as IPOPT's (``lam_x`` for the held limits) for the implicit gradient.
Anything else (no convergence, an indefinite pivot, a velocity row met or broken, out of reach
waypoints, best-effort rotations, clearance rows, more rows than joints) is IPOPT's.
"""

from __future__ import annotations

import numpy as np

from .. import jit
from ..casadi_kinematics import import_casadi
from .path_nlp import VELOCITY_SLACK, waypoint_rows

#: Newton steps before the refinement gives the path to IPOPT.
MAX_STEPS = 40
#: The largest change of one joint in one step [rad or m]: a longer step is shortened (the
#: next step's first part returns to the rows), so a first step from far cannot leave the
#: region where the Hessian describes the problem.
MAX_STEP = 0.2
#: A broken velocity row is held on its bound only once the steps are this short [rad or m].
NEAR = 1e-2


class PathNewton:
    """The per-waypoint rows, their Jacobian and the Hessian of ``lambda . h`` of one layout
    (one compiled map over the waypoints: :class:`difik.jit.Mapped`)."""

    def __init__(self, robot, frames, kinds, best):
        ca = import_casadi()
        n, F = robot.dof, len(frames)
        q = ca.SX.sym("q", n)
        t = ca.SX.sym("t", 12 * F)
        eq, ineq, _, _ = waypoint_rows(ca, robot, frames, kinds, best, [1.0] * F, q, t)
        h = ca.vertcat(*eq)
        self.n, self.m, self.mi = n, int(h.shape[0]), len(ineq)
        lam = ca.SX.sym("lam", self.m)
        A = ca.jacobian(h, q)
        H = ca.hessian(ca.dot(lam, h), q)[0]
        gi = ca.vertcat(*ineq) if ineq else ca.SX(0, 1)
        # one output: h (m) | A row-major (m n) | H (n n) | the inequality rows (mi)
        out = ca.densify(ca.vertcat(h, ca.vec(A.T), ca.vec(H), gi))
        self.fn = jit.Mapped(ca.Function("path_newton", [q, t, lam], [out]), "path_newton")

    def evaluate(self, Q, T, L):
        """``(h (N, m), A (N, m, n), H (N, n, n), ineq (N, mi))`` at ``Q (N, n)``."""
        N, n, m = len(Q), self.n, self.m
        out = self.fn(Q, T, L)
        h = out[:, :m]
        A = out[:, m:m + m * n].reshape(N, m, n)
        H = out[:, m + m * n:m + m * n + n * n].reshape(N, n, n)
        return h, A, H, out[:, m + m * n + n * n:]


def _newton(robot, frames, kinds, best):
    cache = robot.data.ik.setdefault("path_newton", {})
    key = (tuple(frames), tuple(kinds), tuple(best))
    nw = cache.get(key)
    if nw is None:
        nw = cache[key] = PathNewton(robot, frames, kinds, best)
    return nw


def _damped_thomas(Dg, Off, rhs):
    """:func:`_thomas`, the diagonal blocks raised by ``mu I`` (``mu`` from 0, then 1e-6 of
    their scale, times 100) until every pivot is positive definite: ``(b, mu)``, or None."""
    scale = float(np.abs(Dg).max()) or 1.0
    eye = np.eye(Dg.shape[-1])
    for mu in (0.0, 1e-6, 1e-4, 1e-2, 1.0):
        b = _thomas(Dg + (mu * scale) * eye, Off, rhs)
        if b is not None:
            return b, mu
    return None


def _thomas(Dg, Off, rhs):
    """Solve the symmetric block-tridiagonal ``S b = rhs`` (``Dg (N, r, r)`` diagonal blocks,
    ``Off (N-1, r, r)`` the blocks ``S_{k, k+1}``): a Cholesky pass down and one up; None where
    a pivot is not positive definite."""
    N, r = rhs.shape[:2]
    if r == 1:  # a scalar tridiagonal system (a 7-joint arm's pose): plain floats
        f = rhs[:, 0].tolist() if rhs.ndim == 2 else rhs[:, 0]
        b = _thomas_scalar(Dg[:, 0, 0].tolist(), Off[:, 0, 0].tolist(), f)
        return None if b is None else (b if rhs.ndim == 2 else b[:, None, :])
    Lc = np.empty_like(Dg)
    G = np.empty_like(Off)  # L_{k+1, k}^T
    y = np.empty_like(rhs)
    prev_G = None
    for k in range(N):
        P = Dg[k] if prev_G is None else Dg[k] - prev_G.T @ prev_G
        try:
            Lk = np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            return None
        Lc[k] = Lk
        v = rhs[k] if prev_G is None else rhs[k] - prev_G.T @ y[k - 1]
        y[k] = np.linalg.solve(Lk, v)
        if k < N - 1:
            G[k] = np.linalg.solve(Lk, Off[k])  # L_k^-1 S_{k,k+1}: the next one's coupling
            prev_G = G[k]
    b = np.empty_like(rhs)
    for k in range(N - 1, -1, -1):
        v = y[k] if k == N - 1 else y[k] - G[k] @ b[k + 1]
        b[k] = np.linalg.solve(Lc[k].T, v)
    return b


def _scalar_factor(d, e):
    """The Cholesky factor of the tridiagonal ``S`` (``d`` its diagonal, ``e`` beside it, lists):
    ``(l_kk, l_{k+1,k})`` lists, or None where a pivot is not positive."""
    N = len(d)
    lk, g = [0.0] * N, [0.0] * max(N - 1, 0)
    gp = None
    for k in range(N):
        piv = d[k] if gp is None else d[k] - gp * gp
        if not piv > 0.0:
            return None
        lk[k] = piv ** 0.5
        if k < N - 1:
            gp = g[k] = e[k] / lk[k]
    return lk, g


def _thomas_scalar(d, e, f):
    """:func:`_thomas` for 1 x 1 blocks: ``d`` the diagonal, ``e`` beside it, ``f`` the right
    side (a list: ``(N, 1)``; or ``(N, p)`` columns: ``(N, p)``), or None."""
    fac = _scalar_factor(d, e)
    if fac is None:
        return None
    lk, g = fac
    N = len(d)
    rows = not isinstance(f, list)  # several right sides: the same passes on rows
    y = np.empty_like(f) if rows else [0.0] * N
    for k in range(N):
        y[k] = (f[k] if k == 0 else f[k] - g[k - 1] * y[k - 1]) / lk[k]
    b = np.empty_like(f) if rows else [0.0] * N
    for k in range(N - 1, -1, -1):
        b[k] = (y[k] if k == N - 1 else y[k] - g[k] * b[k + 1]) / lk[k]
    return b if rows else np.array(b)[:, None]


class _Refine:
    """One run of :func:`refine`: the problem's data, the active set, the step."""

    def __init__(self, nw, X0, tgt, c, q0, q_ref, w_ref, lower, upper, vdt):
        self.nw = nw
        self.N, self.n = N, n = X0.shape
        self.m, self.r = nw.m, n - nw.m
        self.q0, self.q_ref, self.w_ref = q0, q_ref, w_ref
        self.has_q0 = q0 is not None
        cs = np.asarray(c, dtype=np.float64).copy()
        if not self.has_q0:
            cs[0] = 0.0  # no step into the first waypoint
        self.cs = cs
        up = np.append(cs[1:], 0.0)  # the weight of the step out of each waypoint
        self.diag = cs + up + w_ref  # f's Hessian: diag(...) I, -c_{k+1} I beside it
        self.T = np.ascontiguousarray(tgt)
        self.lo_b, self.hi_b = np.broadcast_to(lower, (N, n)), np.broadcast_to(upper, (N, n))
        self.held: dict = {}  # waypoint -> {joint: its bound}: the joint limits held
        self.vel: list = []  # (k, j, side): the velocity rows held on their bound (+1 / -1)
        self.vlim = vdt * (1 - VELOCITY_SLACK)

    def grad(self, X):
        D = np.diff(X, axis=0, prepend=(self.q0[None] if self.has_q0 else X[:1]))
        g = self.cs[:, None] * D
        g[:-1] -= self.cs[1:, None] * D[1:]
        if self.w_ref:
            g += self.w_ref * (X - self.q_ref[None])
        return g

    def times_W(self, H, V):
        """``(grad^2 f + blockdiag(H)) V``."""
        cs = self.cs
        out = self.diag[:, None] * V + np.einsum("kij,kj->ki", H, V)
        out[1:] -= cs[1:, None] * V[:-1]
        out[:-1] -= cs[1:, None] * V[1:]
        return out

    def factor(self, A):
        """``A^T = [Y Z] [R1; 0]``; None where the rows lose rank (a singularity)."""
        m = self.m
        Qf, Rf = np.linalg.qr(np.transpose(A, (0, 2, 1)), mode="complete")
        R1 = Rf[:, :m, :]
        if np.abs(np.diagonal(R1, axis1=1, axis2=2)).min() < 1e-10:
            return None
        return Qf[:, :, :m], Qf[:, :, m:], R1

    @staticmethod
    def multipliers(Y, R1, v):
        """``A^T lam = -v`` in the least-squares sense."""
        return -np.linalg.solve(R1, np.einsum("kji,kj->ki", Y, v)[..., None])[..., 0]

    def rows(self, X):
        """The velocity rows ``x_k - x_{k-1}`` (``x_0 - q0`` first, 0 without ``q0``)."""
        return X - np.concatenate([self.q0[None] if self.has_q0 else X[:1], X[:-1]])

    def _held_waypoints(self, h, A, X, Ya, Z):
        """The waypoints with held joints: their own factor of ``[A_k; E_k]`` (written into
        ``Ya``, ``Z``): ``{k: (joints, Y_k, R_k)}``, or None."""
        n, own = self.n, {}
        for k, hk in self.held.items():
            js = sorted(hk)
            Ab = np.vstack([A[k], np.eye(n)[js]])
            if len(Ab) > n:
                return None
            Qk, Rk = np.linalg.qr(Ab.T, mode="complete")
            Rk = Rk[:len(Ab)]
            if np.abs(np.diag(Rk)).min() < 1e-10:
                return None
            ak = -np.linalg.solve(Rk.T, np.concatenate([h[k], X[k, js] - [hk[j] for j in js]]))
            Ya[k] = Qk[:, :len(Ab)] @ ak
            Z[k] = 0.0
            Z[k, :, :n - len(Ab)] = Qk[:, len(Ab):]
            own[k] = (js, Qk[:, :len(Ab)], Rk)
        return own

    def _reduced(self, H, X, Ya, Z, g, own):
        """The self-motion's step ``b`` (the held velocity rows bordering the reduced system):
        ``(b, mu, nu_v)``, or None."""
        N, n, r, cs, vel = self.N, self.n, self.r, self.cs, self.vel
        rhs = -np.einsum("kji,kj->ki", Z, g + self.times_W(H, Ya))
        WZ_d = np.einsum("kji,kjl,klm->kim", Z, self.diag[:, None, None] * np.eye(n) + H, Z)
        for k in own:  # a self-motion the held joints took away: its b is 0
            for c_ in range(r):
                if not np.any(Z[k, :, c_]):
                    WZ_d[k, c_, :] = 0.0
                    WZ_d[k, :, c_] = 0.0
                    WZ_d[k, c_, c_] = 1.0
        off = -cs[1:, None, None] * np.einsum("kji,kjl->kil", Z[:-1], Z[1:])
        # the held velocity rows (x_kj - x_{k-1,j} on its bound): rows on the self-motion's b,
        # the system bordered by them (its Schur complement)
        nv = len(vel)
        Cz = np.zeros((nv, N, r))
        dd = np.zeros(nv)
        D = self.rows(X)
        for i, (k, j, sgn) in enumerate(vel):
            Cz[i, k] = Z[k, j]
            rY = Ya[k, j]
            if k > 0:
                Cz[i, k - 1] -= Z[k - 1, j]
                rY -= Ya[k - 1, j]
            dd[i] = sgn * self.vlim[k, j] - D[k, j] - rY
        cols = np.concatenate([rhs[:, :, None], np.transpose(Cz, (1, 2, 0))], 2)
        sol = _damped_thomas(WZ_d, off, cols if nv else rhs)
        if sol is None:
            return None
        bb, mu = sol
        if not nv:
            return bb, mu, np.zeros(0)
        b0, B = bb[:, :, 0], bb[:, :, 1:]
        try:
            nuv = np.linalg.solve(np.einsum("aki,kib->ab", Cz, B),
                                  np.einsum("aki,ki->a", Cz, b0) - dd)
        except np.linalg.LinAlgError:
            return None
        return b0 - np.einsum("kia,a->ki", B, nuv), mu, nuv

    def step(self, h, A, H, X):
        """The Newton step with the held limits: ``(dX, mu, L, nu, nu_v)`` (``nu``: per
        waypoint with held joints, those joints and their multipliers; ``nu_v``: the held
        velocity rows'), or None."""
        fac = self.factor(A)
        if fac is None:
            return None
        Y, Z, R1 = fac
        a = -np.linalg.solve(np.transpose(R1, (0, 2, 1)), h[..., None])[..., 0]
        Ya = np.einsum("kij,kj->ki", Y, a)
        Z = Z.copy()
        own = self._held_waypoints(h, A, X, Ya, Z)
        if own is None:
            return None
        g = self.grad(X)
        if self.r:
            red = self._reduced(H, X, Ya, Z, g, own)
            if red is None:
                return None
            bb, mu, nuv = red
            dX = Ya + np.einsum("kij,kj->ki", Z, bb)
        else:
            if self.vel:
                return None
            dX, mu, nuv = Ya, 0.0, np.zeros(0)
        v = g + self.times_W(H, dX)
        for (k, j, _), val in zip(self.vel, nuv):  # the velocity rows' share of the gradient
            v[k, j] += val
            if k > 0:
                v[k - 1, j] -= val
        L = self.multipliers(Y, R1, v)
        nu = {}
        for k, (js, Qk, Rk) in own.items():
            both = -np.linalg.solve(Rk, Qk.T @ v[k])
            L[k], nu[k] = both[:self.m], (js, both[self.m:])
        return dX, mu, L, nu, nuv

    def update(self, X, nu, nuv, big) -> bool:
        """The active set after a step (a primal-dual active set): a joint the step carried
        past its limit is held there, a velocity row broken once the steps are short is held
        on its bound, a held one whose multiplier pulls inwards is released. Whether it
        changed."""
        held, lo_b, hi_b = self.held, self.lo_b, self.hi_b
        changed = False
        for k, (js, vals) in nu.items():
            for j, val in zip(js, vals):
                if (-val if held[k][j] == hi_b[k, j] else val) > 1e-9:
                    del held[k][j]
                    changed = True
            if not held[k]:
                del held[k]
        for k, j in np.argwhere((X < lo_b) | (X > hi_b)).tolist():
            if j not in held.get(k, {}):
                held.setdefault(k, {})[j] = float(lo_b[k, j] if X[k, j] < lo_b[k, j] else
                                                  hi_b[k, j])
                changed = True
        keep = [row for row, val in zip(self.vel, nuv) if row[2] * val >= -1e-9]
        changed = changed or len(keep) != len(self.vel)
        D = self.rows(X)
        on = {(k, j) for k, j, _ in keep}
        for k, j in (np.argwhere(np.abs(D) > self.vlim).tolist() if big <= NEAR else ()):
            # (only once the steps are short: the programme's start may break a row that the
            # first, long steps mend)
            if (k, j) not in on and (self.has_q0 or k > 0):
                keep.append((k, j, 1 if D[k, j] > 0 else -1))
                changed = True
        self.vel = keep
        return changed

    def inside(self, X, gi) -> bool:
        """Every inequality not held strictly met (then the held set is IPOPT's active set)."""
        N, n, vlim = self.N, self.n, self.vlim
        D = self.rows(X)
        vfree = np.ones((N, n), dtype=bool)
        for k, j, _ in self.vel:
            vfree[k, j] = False
        if not self.has_q0:
            vfree[0] = False
        free = np.ones((N, n), dtype=bool)
        for k, hk in self.held.items():
            free[k, list(hk)] = False
        return not ((np.abs(D[vfree]) >= vlim[vfree]).any() or
                    (np.abs(D) > vlim * (1 + 1e-9)).any() or
                    (X[free] <= self.lo_b[free]).any() or (X[free] >= self.hi_b[free]).any()
                    or (gi.size and (gi <= 1.0).any()))

    def layout(self, L, nu, nuv):
        """``(lam_g, lam_x)`` in IPOPT's layout of :class:`difik.ik.path_nlp.PathNLP`."""
        N, n = self.N, self.n
        lam_x = np.zeros((N, n))
        for k, (js, vals) in nu.items():
            lam_x[k, js] = vals
        lam_v = np.zeros((N, n))
        for (k, j, _), val in zip(self.vel, nuv):
            lam_v[k, j] = val
        lam_v = lam_v.reshape(-1) if self.has_q0 else lam_v[1:].reshape(-1)
        return np.concatenate([L.reshape(-1), np.zeros(self.nw.mi * N), lam_v]), lam_x


def refine(robot, layout, X0, tgt, c, q0, q_ref, w_ref, lower, upper, vdt, tol):
    """Newton's method from ``X0 (N, n)`` (module docs): ``(Q, iterations, lam_g, lam_x)`` in
    IPOPT's layout for :class:`difik.ik.path_nlp.PathNLP`, or None where the answer must come
    from IPOPT."""
    frames = [None] if layout.frames is None else list(layout.frames)
    if any(layout.best):
        return None
    nw = _newton(robot, frames, list(layout.kinds), list(layout.best))
    if nw.m > X0.shape[1]:
        return None
    run = _Refine(nw, X0, tgt, c, q0, q_ref, w_ref, lower, upper, vdt)
    X, T = X0.copy(), run.T
    L = np.zeros((run.N, run.m))
    # the first multipliers: least squares at the start, so the first step's Hessian already
    # holds the rows' curvature
    _, A, _, _ = nw.evaluate(X, T, L)
    f0 = run.factor(A)
    if f0 is None:
        return None
    L = run.multipliers(f0[0], f0[2], run.grad(X))
    for it in range(1, MAX_STEPS + 1):
        h, A, H, gi = nw.evaluate(X, T, L)
        out = run.step(h, A, H, X)
        if out is None:
            return None
        dX, mu, L, nu, nuv = out
        big = float(np.abs(dX).max())
        X = X + (dX if big <= MAX_STEP else (MAX_STEP / big) * dX)
        changed = run.update(X, nu, nuv, big)
        if big <= tol and mu == 0.0 and np.abs(h).max() <= tol and not changed:
            break
    else:
        return None
    h, _, _, gi = nw.evaluate(X, T, L)
    if np.abs(h).max() > tol or not run.inside(X, gi):
        return None
    lam_g, lam_x = run.layout(L, nu, nuv)
    return X, it, lam_g, lam_x
