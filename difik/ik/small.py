"""The lean IK loop: float64 numpy, few array ops per iteration, for small batches and the modes.

:func:`difik.ik.solve` runs this loop for trees, several frames and ``rotation="best_effort"``,
and for ``q_ref`` batches above :data:`difik.ik.numerical.LEAN_MAX_TARGETS` targets (where eager
PyTorch's few microseconds per op, times ~80 ops per iteration, would be the whole cost). Single
targets and small batches on serial chains run :mod:`difik.ik.sx`, the same arithmetic as one
CasADi SX function per iteration; the large-batch plain pose/position case keeps the PyTorch
loop of :mod:`difik.ik.numerical`, whose structure-of-arrays kernel is faster there. All share the
step, the safeguard and the damping rule; this module adds the prioritised (position-first) step.
It also holds what the SX loop reuses: :class:`SeedTable`, the constants, :class:`ChainFK`.

One row is one seed of one target. At ``q`` with task error ``e`` and Jacobian ``J``:

- *Full pose / position*: ``dq = J^T (J J^T + lam I)^-1 (e - J d) + d`` with
  ``d = gain (q_ref - q)`` once the row meets the tolerances (``d = 0`` without ``q_ref``). For a
  small ``lam`` this is the minimum-norm correction of ``e`` plus the projection of ``d`` onto the
  null space of ``J``: the task is kept and, among its solutions, ``|q - q_ref|`` decreases.
  Its fixed points with ``e = 0`` are those where ``q - q_ref`` lies in the row space of ``J``:
  the first-order conditions of ``min 1/2 |q - q_ref|^2 s.t. FK(q) = target``.
- *Best effort* (position first): with ``Jp, Jr`` the position and rotation rows,
  ``dq1 = Jp^T (Jp Jp^T + lam I)^-1 ep``, ``Np = I - Jp^+ Jp``, ``Jh = Jr Np``,
  ``dq = dq1 + Jh^T (Jh Jh^T + lam_r I)^-1 (er - Jr dq1)``: the rotation step lives in the null
  space of the position task (task priority, Siciliano-Slotine), so it never trades position for
  rotation; ``q_ref`` comes third, projected into the null space of both.

A step is accepted when it lowers the primary cost ``|e|^2``. Within 100 times the tolerances
(the band) a row's steps must lower the merit ``h + 10 |e|`` (``h`` the secondary objective:
``|q - q_ref|^2``, or the rotation cost in best-effort mode; an exact penalty), and the primary
step runs undamped so that the null-space term stays in the null space. A row is done when it
meets its tolerances and ``h`` has stopped changing (relative ``1e-6``, in best-effort mode
``1e-9`` or 1e-7 rad; at most ``pos_tol / 10`` [m] relative), or after six rejected steps; a row that can lower the merit no further
outside the tolerances polishes the primary task alone.
"""

from __future__ import annotations

import math

import numpy as np
import torch

#: A step "makes progress" when it lowers the cost by this fraction; see numerical._PROGRESS.
_PROGRESS = 0.05
_PATIENCE = 6
_MU_MIN, _MU_MAX = 1e-12, 1e3
#: Damping of the null-space projectors (nearly exact projections, kept SPD).
_LAM0 = 1e-10
#: The secondary objective is stationary when one step lowers it by less than this fraction.
_STATIONARY = 1e-6
_STATIONARY_ROT = 1e-9
_NEAR_REJECTS = 6
#: The secondary phase (null-space steps towards q_ref, best-effort rotation) starts within this
#: many times the tolerances, so that its curvature can move the primary error a little.
_BAND = 100.0
#: ... and at least this wide [m, rad], so that very tight tolerances still leave room.
_BAND_MIN = (1e-4, 1e-3)
#: The merit's weight of the primary error [objective / m]: above the multipliers of the
#: secondary problems (|q - q_ref|^2 over a few radians, rotation errors of a few degrees).
_NU = 10.0

_TINY = np.finfo(np.float64).tiny
_EPS64 = float(np.finfo(np.float64).eps)
_FLOOR = math.sqrt(np.finfo(np.float64).eps) * 1e-2


#: Levi-Civita as a (9, 3) matrix: the cross products of (z_k, d_k) pairs are one matmul of
#: their outer products.
_EPS = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_j, _k, _i], _EPS[_k, _j, _i] = 1.0, -1.0
_EPS = _EPS.reshape(9, 3)

try:  # the batched LAPACK solve without np.linalg.solve's Python checks (~10 us a call)
    from numpy.linalg import _umath_linalg as _ul

    def _solve_vec(A, b):
        return _ul.solve1(A, b)
except Exception:  # pragma: no cover - other numpy layouts
    def _solve_vec(A, b):
        return np.linalg.solve(A, b[..., None])[..., 0]


_VEE = np.array([7, 2, 3])  # (2,1), (0,2), (1,0) of a flattened 3x3


class ChainFK:
    """FK and Jacobian of a serial chain in float64 numpy (the kernel's arithmetic, few ops)."""

    def __init__(self, spec):
        from ..kinematics import Kernel

        k = Kernel(spec, torch.float64, torch.device("cpu"))
        self.A = k.A.numpy()
        self.B = k.B.numpy()
        self.C = k.C.numpy()
        self.P_last = k.P_last.numpy()
        self.rev = np.asarray(spec.is_revolute, dtype=bool)
        self.all_rev = bool(self.rev.all())
        self.n = spec.dof

    def joint_transforms(self, q):
        """q (R, n) -> G (n, R, 4, 4): each joint's ``P[i-1] Z_i(q_i)``, joints first, so that
        every product reads contiguous (R, 4, 4) blocks."""
        if self.all_rev:
            f, g = np.cos(q), np.sin(q)
        else:
            f = np.where(self.rev, np.cos(q), q)
            g = np.where(self.rev, np.sin(q), 0.0)
        G = self.A[:, None] + f.T[:, :, None, None] * self.B[:, None]
        G += g.T[:, :, None, None] * self.C[:, None]
        return G

    def __call__(self, q):
        """q (R, n) -> T (R, 4, 4), J (R, 6, n)."""
        R, n = q.shape
        G = self.joint_transforms(q)
        Tp = np.empty((n, R, 4, 4))
        Tp[0] = G[0]
        for i in range(1, n):
            np.matmul(Tp[i - 1], G[i], out=Tp[i])
        T = Tp[-1] @ self.P_last
        z = Tp[:, :, :3, 2].transpose(1, 0, 2)  # (R, n, 3)
        d = T[:, None, :3, 3] - Tp[:, :, :3, 3].transpose(1, 0, 2)
        v = (z[..., :, None] * d[..., None, :]).reshape(R, n, 9) @ _EPS  # z x d
        J = np.empty((R, 6, n))
        if self.all_rev:
            J[:, :3] = v.transpose(0, 2, 1)
            J[:, 3:] = z.transpose(0, 2, 1)
        else:
            rev = self.rev[:, None]
            J[:, :3] = np.where(rev, v, z).transpose(0, 2, 1)
            J[:, 3:] = np.where(rev, z, 0.0).transpose(0, 2, 1)
        return T, J

    def fk(self, q):
        """q (R, n) -> T (R, 4, 4) only."""
        n = q.shape[1]
        G = self.joint_transforms(q)
        T = G[0]
        for i in range(1, n):
            T = T @ G[i]
        return T @ self.P_last


class TorchFK:
    """FK and Jacobian through the robot's own torch kernel (any robot, any frames)."""

    def __init__(self, robot, frames=None):
        self.robot = robot.to(torch.float64, "cpu") if (
            robot.dtype != torch.float64 or robot.device.type != "cpu") else robot
        self.frames = frames

    def __call__(self, q):
        with torch.no_grad():
            qt = torch.from_numpy(q)
            if self.frames is None:
                T, J = self.robot.fk_and_jacobian(qt)
            else:
                T, J = self.robot.fk_and_jacobian(qt, frame=self.frames)
        return T.numpy(), np.ascontiguousarray(J.numpy())


def fk_function(robot, frames=None):
    """The fastest float64 numpy FK + Jacobian function for ``robot`` (cached on it): the chain
    kernel in numpy for a serial chain whose joints are the coordinates, else the robot's torch
    kernel (trees, several frames, mimic joints)."""
    key = ("_difik_ik_fk", None if frames is None else tuple(frames))
    cache = robot.__dict__.setdefault("_difik_ik_fk_cache", {})
    fn = cache.get(key)
    if fn is not None:
        return fn
    fn = None
    if frames is None:
        try:
            fn = ChainFK(robot.spec)
        except Exception:  # a tree, or a chain with mimic joints: the torch kernel
            fn = None
    if fn is None:
        fn = TorchFK(robot, frames)
    cache[key] = fn
    return fn


def sampler(robot, generator, lower=None, upper=None):
    """k -> (k, dof) float64 numpy configurations uniform inside the limits (``robot.sample``'s
    distribution and generator stream, without its per-call tensor conversions); ``lower``,
    ``upper``: the limits as float64 numpy arrays when the caller has them already."""
    lo = robot.lower.detach().cpu().double().numpy() if lower is None else lower
    span = (robot.upper.detach().cpu().double().numpy() if upper is None else upper) - lo
    dof = len(lo)

    def sample(k):
        u = torch.rand(int(k), dof, generator=generator, dtype=torch.float64).numpy()
        return lo + u * span

    return sample


def best_per_target(pid, rank):
    """For rows of targets ``pid`` ranked by ``rank`` (lower is better; NaN last): each target's
    best row, as ``(targets, rows, ranks)``."""
    rank = np.where(np.isnan(rank), np.inf, rank)
    order = np.lexsort((rank, pid))
    p = pid[order]
    first = np.ones(len(p), bool)
    first[1:] = p[1:] != p[:-1]
    return p[first], order[first], rank[order][first]


def evaluate(fkc: ChainFK, p_t, R_t, q, lower, upper, pos_tol, rot_tol, judge_rotation=True):
    """:func:`difik.ik.result.evaluate` in float64 numpy for one chain frame: FK of the returned
    ``q (N, dof)`` -> ``pos_err (N,)``, ``rot_err (N,)`` (the stable angle of ``R_t^T R``) and
    ``success (N,)``."""
    T = fkc.fk(q)
    dp = T[:, :3, 3] - p_t
    pos = np.sqrt(np.einsum("ij,ij->i", dp, dp))
    if R_t is None:
        rot = np.zeros_like(pos)
    else:
        E = R_t.transpose(0, 2, 1) @ T[:, :3, :3]
        vee = (E.reshape(-1, 9) - E.transpose(0, 2, 1).reshape(-1, 9))[:, _VEE]
        rot = np.arctan2(np.sqrt(np.einsum("ij,ij->i", vee, vee)),
                         E[:, 0, 0] + E[:, 1, 1] + E[:, 2, 2] - 1.0)
    ok = (pos <= pos_tol) & ((q >= lower) & (q <= upper)).all(-1) & np.isfinite(q).all(-1)
    if judge_rotation:
        ok &= rot <= rot_tol
    return pos, rot, ok


def log_so3(M):
    """Rotation vectors (R, 3) of rotation matrices (R, 3, 3), stable near 0 and pi."""
    R = M.shape[0]
    Mf = M.reshape(R, 9)
    K = Mf - M.transpose(0, 2, 1).reshape(R, 9)
    vee = K[:, _VEE]  # 2 sin(theta) axis
    s = np.sqrt(np.einsum("ij,ij->i", vee, vee))
    c = Mf[:, 0] + Mf[:, 4] + Mf[:, 8] - 1.0
    theta = np.arctan2(s, c)
    # theta / (2 sin theta) = theta / s -> 1/2 at 0; 0 / tiny = 0 where s = 0 (vee = 0 anyway).
    w = vee * (theta / (s + 1e-300))[:, None]
    if c.min() < -2.0 + 1e-6:  # near pi the axis comes from the symmetric part
        from ..geometry import log_so3 as log_t

        near_pi = c < -2.0 + 1e-6
        w[near_pi] = log_t(torch.from_numpy(np.ascontiguousarray(M[near_pi]))).numpy()
    return w


def _solve_spd(A, b):
    """Batched ``A x = b`` for SPD ``A (R, k, k)``, ``b (R, k)`` or ``(R, k, c)``."""
    if b.ndim == A.ndim - 1:
        return np.linalg.solve(A, b[..., None])[..., 0]
    return np.linalg.solve(A, b)


def _dls(J, r, lam):
    """``J^T (J J^T + lam I)^-1 r`` for ``J (R, m, n)``, ``r (R, m)``, ``lam (R,)``; the
    ``(J^T J + lam I)^-1 J^T r`` form when m > n (the same vector)."""
    R, m, n = J.shape
    Jt = J.transpose(0, 2, 1)
    lam = lam[:, None, None]
    if m <= n:
        y = _solve_vec(J @ Jt + lam * np.eye(m), r)
        return (Jt @ y[..., None])[..., 0]
    return _solve_vec(Jt @ J + lam * np.eye(n), (Jt @ r[..., None])[..., 0])


def _null(J, d):
    """``d - J^+ J d``: ``d (R, n)`` projected onto the null space of ``J (R, m, n)``."""
    R = J.shape[0]
    return d - _dls(J, (J @ d[..., None])[..., 0], np.full(R, _LAM0))


class Problem:
    """What the lean loop solves (all numpy float64, flattened to N targets).

    fk: function q (R, dof) -> T (R, [F,] 4, 4), J (R, [F,] 6, dof).
    p_t (N, F, 3), R_t (N, F, 3, 3) or None (no frame has a rotation target); pose (F,) bool: the
    frame has a rotation target; best (F,) bool: its rotation is best effort; wp, wr (F,):
    position and rotation weights; multi: fk returns a frame axis.
    """

    def __init__(self, fk, p_t, R_t, pose, best, wp, wr, multi, lower, upper, continuous):
        self.fk, self.p_t, self.R_t, self.multi = fk, p_t, R_t, multi
        self.pose, self.best = np.asarray(pose, bool), np.asarray(best, bool)
        self.wp, self.wr = np.asarray(wp, float), np.asarray(wr, float)
        self.lower, self.upper, self.cont = lower, upper, continuous
        self.F = F = len(self.pose)
        # The stacked task: per frame 3 position rows, then 3 rotation rows for a pose frame;
        # best-effort rotation rows form the secondary task, the rest the primary one.
        prim, sec = [], []
        for f in range(F):
            prim += [6 * f, 6 * f + 1, 6 * f + 2]
            if self.pose[f]:
                (sec if self.best[f] else prim).extend([6 * f + 3, 6 * f + 4, 6 * f + 5])
        w = np.repeat(np.stack([self.wp, self.wr], 1), 3, axis=1).reshape(-1)  # (6F,)
        self.prim, self.sec = np.array(prim), np.array(sec, dtype=int)
        self.w_prim, self.w_sec = w[self.prim], w[self.sec]
        self.all_prim = len(prim) == 6 * F  # no row dropped or moved: skip the gathers
        self.unit = bool((w == 1).all())
        self.fr_pose = np.nonzero(self.pose)[0]
        self.judged = self.pose & ~self.best  # frames whose rotation tolerance counts

    def targets(self, pid):
        """Per-row target positions ``(R, F, 3)`` and rotations ``(R, F', 3, 3)`` (pose frames)."""
        Rt = None if self.R_t is None else self.R_t[pid][:, self.fr_pose]
        return self.p_t[pid], Rt

    def errors(self, q, pt, Rt):
        """Rows' stacked errors ``(R, 6F)`` (unweighted ``[p_t - p; log(R_t R^T)]`` per frame,
        zeros for a position frame's rotation) and Jacobians ``(R, 6F, dof)``."""
        T, J = self.fk(q)
        R = q.shape[0]
        if not self.multi:
            e = np.zeros((R, 6))
            e[:, :3] = pt[:, 0] - T[:, :3, 3]
            if Rt is not None:
                e[:, 3:] = log_so3(Rt[:, 0] @ T[:, :3, :3].transpose(0, 2, 1))
            return e, J
        e = np.zeros((R, self.F, 6))
        e[..., :3] = pt - T[..., :3, 3]
        if Rt is not None:
            M = Rt @ T[:, self.fr_pose, :3, :3].transpose(0, 1, 3, 2)
            e[:, self.fr_pose, 3:] = log_so3(M.reshape(-1, 3, 3)).reshape(R, -1, 3)
        return e.reshape(R, 6 * self.F), J.reshape(R, 6 * self.F, -1)


def solve_rows(*args, **kw):
    """:func:`_solve_rows` with numpy's floating-point warnings off."""
    with np.errstate(all="ignore"):
        return _solve_rows(*args, **kw)


def _solve_rows(prob: Problem, seeds0, q_ref, opt, sample, *, warm_iterations=8):
    """The lean loop over N targets.

    Args:
        prob: the :class:`Problem`.
        seeds0: ``(N, S0, dof)`` the caller's seeds (inside the limits), S0 may be 0.
        q_ref: ``(N, dof)`` or None.
        opt: the :class:`difik.ik.IKOptions`.
        sample: function k -> (k, dof) numpy random configurations inside the limits.
        warm_iterations: with seeds from ``q0``, iterations they run alone before random seeds
            join a target that is still open.

    Returns:
        q (N, dof), iterations (N,), extra dict (loop_iterations, evaluations, seeds_used (N,)).
    """
    N, S0, dof = seeds0.shape
    F = prob.F
    lower, upper, cont = prob.lower, prob.upper, prob.cont
    bounded = ~cont
    any_cont = bool(cont.any())
    ptol, rtol = opt.pos_tol * (1 - 1e-9), opt.rot_tol * (1 - 1e-9)
    ptol2, rtol2 = ptol * ptol, rtol * rtol
    gain = opt.ref_gain
    has_ref = q_ref is not None
    has_sec = prob.sec.size > 0
    modes = has_ref or has_sec
    # Best effort: the rotation's optimum to ~1e-5 rad; q_ref: a relative 1e-6 of the distance.
    # (tighter with tighter tolerances: the answer's precision follows what was asked)
    stationary = min(_STATIONARY_ROT if has_sec else _STATIONARY, 0.1 * opt.pos_tol)
    judged = prob.judged
    any_judged = bool(judged.any())
    tiny = np.finfo(float).tiny
    max_step = opt.max_step if math.isfinite(opt.max_step) else None

    def clamp(q):
        out = np.minimum(np.maximum(q, lower), upper)
        if any_cont:
            out = np.where(cont, np.remainder(q + math.pi, 2 * math.pi) - math.pi, out)
        return out

    def within(e, p2, r2):
        """(R,) bool: every frame's squared position error within ``p2`` (and rotation
        within ``r2`` where judged)."""
        if F == 1:
            ok = (e[:, :3] ** 2).sum(-1) <= p2
            if any_judged:
                ok &= (e[:, 3:] ** 2).sum(-1) <= r2
            return ok
        ee = (e.reshape(-1, F, 2, 3) ** 2).sum(-1)
        ok = (ee[..., 0] <= p2).all(-1)
        if any_judged:
            ok &= (ee[:, judged, 1] <= r2).all(-1)
        return ok

    # the tolerances, and the band of the secondary phase (_BAND times them)
    bp2 = max(ptol2 * _BAND ** 2, _BAND_MIN[0] ** 2)
    br2 = max(rtol2 * _BAND ** 2, _BAND_MIN[1] ** 2)

    def refd(q, pid):
        d = q_ref[pid] - q
        if any_cont:
            d = np.where(cont, np.remainder(d + math.pi, 2 * math.pi) - math.pi, d)
        return d

    def secondary(e, q, pid):
        h = np.zeros(q.shape[0])
        if has_sec:
            es = e[:, prob.sec] * prob.w_sec
            h = h + (es * es).sum(-1)
        if has_ref:
            d = refd(q, pid)
            h = h + (1e-9 if has_sec else 1.0) * (d * d).sum(-1)
        return h

    def primary(e, J):
        if prob.all_prim:
            return (e, J) if prob.unit else (e * prob.w_prim, J * prob.w_prim[:, None])
        return e[:, prob.prim] * prob.w_prim, J[:, prob.prim] * prob.w_prim[:, None]

    class S:  # the rows' state (a namespace)
        pass

    st = S()
    if S0:
        q0 = seeds0.reshape(N * S0, dof).copy()
        pid0 = np.repeat(np.arange(N), S0)
        warm = True
    else:
        q0 = sample(N * opt.num_seeds)
        pid0 = np.repeat(np.arange(N), opt.num_seeds)
        warm = False
    seeds_used = np.full(N, S0 if S0 else opt.num_seeds, dtype=np.int64)
    solved = np.zeros(N, bool)
    q_out = q0[np.searchsorted(pid0, np.arange(N))].copy()
    iters_out = np.zeros(N, dtype=np.int64)
    best_rank = np.full(N, np.inf)  # keep_best's order: (near) -1 / (1 + h) < (far) 1 + cost
    evaluations = 0
    names = ("q", "pid", "pt", "Rt", "e", "J", "cost", "h", "near", "band", "polish", "mu", "nu",
             "mu_r", "gn",
             "it", "slow", "fresh")

    def new_rows(q, pid):
        k = len(q)
        pt, Rt = prob.targets(pid)
        return dict(q=q, pid=pid, pt=pt, Rt=Rt, e=np.zeros((k, 6 * F)),
                    J=np.zeros((k, 6 * F, dof)), cost=np.full(k, np.inf), h=np.full(k, np.inf),
                    near=np.zeros(k, bool), band=np.zeros(k, bool), polish=np.zeros(k, bool),
                    mu=np.full(k, opt.damping), nu=np.full(k, 2.0),
                    mu_r=np.full(k, opt.damping), gn=np.full(k, gain),
                    it=np.zeros(k, np.int64), slow=np.zeros(k, np.int64),
                    fresh=np.ones(k, bool))

    for k_, v in new_rows(q0, pid0).items():
        setattr(st, k_, v)

    def select(keep):
        for k_ in names:
            v = getattr(st, k_)
            if v is not None:
                setattr(st, k_, v[keep])

    def extend(d):
        for k_ in names:
            v = getattr(st, k_)
            if v is not None:
                setattr(st, k_, np.concatenate([v, d[k_]]))

    def keep_best(sel):
        if not sel.any():
            return
        rk = np.where(st.near[sel], -1.0 / (1.0 + st.h[sel]), 1.0 + st.cost[sel])
        p, idx, rk = best_per_target(st.pid[sel], rk)
        idx = np.nonzero(sel)[0][idx]
        win = rk < best_rank[p]
        q_out[p[win]] = st.q[idx[win]]
        iters_out[p[win]] = st.it[idx[win]]
        best_rank[p[win]] = rk[win]

    cands = np.zeros(N, dtype=np.int64)
    compare = has_sec and not S0 and opt.candidates > 1

    def finish(done):
        if compare:
            # Best effort from random seeds: several answers (local minima of the rotation error
            # on the position's solutions) are compared; a done row records its answer and
            # restarts, until the target has ``candidates`` of them or a rotation that is met.
            keep_best(done)
            np.add.at(cands, st.pid[done], 1)
            es_now = (st.e[:, prob.sec] * prob.w_sec).reshape(len(st.q), -1, 3)
            met = done & ((es_now ** 2).sum(-1) <= rtol2).all(-1)
            full = (cands >= opt.candidates)
            full[st.pid[met]] = True
            solved[np.unique(st.pid[done])[full[np.unique(st.pid[done])]]] = True
            again = done & ~solved[st.pid]
            if again.any():
                k = int(again.sum())
                np.add.at(seeds_used, st.pid[again], 1)
                st.q = st.q.copy()
                st.q[again] = sample(k)
                st.cost = np.where(again, np.inf, st.cost)
                st.near = np.where(again, False, st.near)
                st.band = np.where(again, False, st.band)
                st.polish = np.where(again, False, st.polish)
                st.h = np.where(again, np.inf, st.h)
                st.fresh = st.fresh | again
            select(~solved[st.pid])
            return
        p = st.pid[done]
        uniq, first = np.unique(p, return_index=True)
        idx = np.nonzero(done)[0][first]
        q_out[uniq] = st.q[idx]
        iters_out[uniq] = st.it[idx]
        solved[uniq] = True
        select(~solved[st.pid])

    loop = 0
    for loop in range(opt.max_iterations + 1):
        R = len(st.q)
        q, e, J, cost, near, band = st.q, st.e, st.J, st.cost, st.near, st.band
        fresh = st.fresh
        any_fresh = bool(fresh.any())
        # ---- 1. the candidate step of every row (a fresh row's candidate is its seed)
        if loop == 0:
            q_c, pred = q, None
        else:
            ep, Jp = primary(e, J)
            g = (Jp.transpose(0, 2, 1) @ ep[..., None])[..., 0]
            if has_sec:
                Js = J[:, prob.sec] * prob.w_sec[:, None]
                es = e[:, prob.sec] * prob.w_sec
                g = g + (Js.transpose(0, 2, 1) @ es[..., None])[..., 0]
            if has_ref:
                dref = refd(q, st.pid) * (st.gn * (band & ~st.polish))[:, None]
                g = g + dref
            # Held joints: on a bound, with the descent direction pointing outward.
            at = (q <= lower) | (q >= upper)
            if at.any():
                held = bounded & at & (((q <= lower) & (g < 0)) | ((q >= upper) & (g > 0)))
                free = (~held).astype(float)[:, None, :]
                Jp = Jp * free
                if has_sec:
                    Js = Js * free
                if has_ref:
                    dref = np.where(held, 0.0, dref)
            lam = st.mu * np.where(np.isfinite(cost), cost, 0.0) + _FLOOR
            if modes:  # the secondary phase: undamped, so that its null-space term stays there
                lam = np.where(band & ~st.polish, _FLOOR, lam)
            if not has_sec:
                rhs = ep if not has_ref else ep - (Jp @ dref[..., None])[..., 0]
                dq = _dls(Jp, rhs, lam)
                if has_ref:
                    # one step of iterative refinement in the secondary phase: the undamped
                    # step's leak into the task (``lam`` times a step whose ``|J d|`` is not
                    # small) drops to ``lam^2`` (as in difik.ik.sx)
                    res = rhs - (Jp @ dq[..., None])[..., 0]
                    dq = dq + _dls(Jp, res, lam) * (band & ~st.polish)[:, None] + dref
            else:
                dq1 = _dls(Jp, ep, lam)
                m = Jp.shape[1]
                A0 = Jp @ Jp.transpose(0, 2, 1)
                A0[:, range(m), range(m)] += _LAM0
                Np = np.eye(dof) - Jp.transpose(0, 2, 1) @ np.linalg.solve(A0, Jp)
                Jh = Js @ Np
                r2 = es - (Js @ dq1[..., None])[..., 0]
                lam_r = st.mu_r * (es * es).sum(-1) + _FLOOR
                dq = dq1 + _dls(Jh, r2, lam_r) * ~st.polish[:, None]
                if has_ref:
                    dq = dq + _null(Jh, (Np @ dref[..., None])[..., 0])
            if max_step is not None:
                big = np.abs(dq).max(-1, keepdims=True)
                dq = dq * (max_step / np.maximum(big, max_step))
            q_c = clamp(q + dq)
            dq_p = np.where(cont, dq, q_c - q) if any_cont else q_c - q
            if any_fresh:
                q_c = np.where(fresh[:, None], q, q_c)
                dq_p = np.where(fresh[:, None], 0.0, dq_p)
            r = ep - (Jp @ dq_p[..., None])[..., 0]
            pred = cost - (r * r).sum(-1)

        # ---- 2. one FK + Jacobian pass; accept the candidates that improve
        e_c, J_c = prob.errors(q_c, st.pt, st.Rt)
        evaluations += R
        ep_c = primary(e_c, J_c)[0] if not prob.unit or not prob.all_prim else e_c
        cost_c = (ep_c * ep_c).sum(-1)
        near_c = within(e_c, ptol2, rtol2)
        band_c = within(e_c, bp2, br2) if modes else near_c
        if modes:
            h_c = secondary(e_c, q_c, st.pid)
            # In the band: lower the merit of the secondary objective and the primary error; a
            # row that can lower it no further polishes the primary task alone.
            sec = band & ~st.polish
            # The merit h + nu |e|: an exact penalty for nu above the multipliers, so its
            # minimisers on the band are the constrained ones.
            # (equal within rounding counts: near the end the decrease of h is below eps h)
            acc = np.where(sec, band_c & (h_c + _NU * np.sqrt(cost_c) <= st.h + _NU * np.sqrt(
                cost) + 8 * _EPS64 * st.h), cost_c < cost)
        else:
            acc = cost_c < cost  # NaN is never accepted, a fresh row (cost inf) always is
        if pred is not None:
            rho = (cost - cost_c) / np.maximum(pred, tiny)
            shrink = np.maximum(1 - (2 * np.clip(rho, -1.0, 2.0) - 1) ** 3, 1 / 3)
            upd = ~sec if modes else None  # the primary damping follows the primary task
            mu = np.where(acc, st.mu * shrink, st.mu * st.nu)
            nu = np.where(acc, 2.0, st.nu * 2)
            if modes:
                mu, nu = np.where(upd, mu, st.mu), np.where(upd, nu, st.nu)
            st.mu, st.nu = np.clip(mu, _MU_MIN, _MU_MAX), nu
            progress = acc & (cost_c <= (1 - _PROGRESS) * cost)
            st.slow = np.where(progress, 0, st.slow + 1)
            st.it = st.it + 1
            if modes:
                ok_n, bad_n = sec & acc, sec & ~acc
                st.mu_r = np.where(ok_n, np.maximum(st.mu_r / 3, _MU_MIN),
                                   np.where(bad_n, st.mu_r * 4, st.mu_r))
                st.gn = np.where(ok_n, np.minimum(st.gn * 2, gain),
                                 np.where(bad_n, st.gn * 0.5, st.gn))
                # stationary: |q - q_ref| changes by < 1e-6 of itself, the rotation error by
                # < 1e-7 rad (h = theta^2: dh = 2 theta dtheta)
                stat = ok_n & (np.abs(st.h - h_c) <= stationary * st.h + (
                    2e-7 * np.sqrt(st.h) if has_sec else 0.0) + 1e-30)
                if has_ref and not has_sec:  # and the step itself has vanished
                    stat &= np.abs(dq_p).max(-1) <= max(opt.pos_tol, 1e-12)
                st.slow = np.where(ok_n, 0, st.slow)
            if any_fresh:
                for k_, v in (("mu", opt.damping), ("nu", 2.0), ("mu_r", opt.damping),
                              ("gn", gain), ("slow", 0), ("it", 0)):
                    setattr(st, k_, np.where(fresh, v, getattr(st, k_)))
        was_band = band
        a = acc[:, None]
        st.q = np.where(a, q_c, q)
        st.e = np.where(a, e_c, e)
        st.J = np.where(a[..., None], J_c, J)
        st.cost = np.where(acc, cost_c, cost)
        st.near = np.where(acc, near_c, near)
        st.band = np.where(acc, band_c, band)
        if modes:
            st.h = np.where(acc, h_c, st.h)
        if any_fresh:
            st.fresh = np.zeros(R, bool)

        # ---- 3. done rows finish their target, whose other rows leave
        if modes:
            if pred is None:
                done = np.zeros(R, bool)
            else:
                stuck = was_band & ~st.polish & (st.slow >= _NEAR_REJECTS)
                done = st.near & (stat | stuck | st.polish)
                # The secondary objective can go no further: polish the primary task alone.
                st.polish = st.polish | (stuck & ~st.near)
                st.slow = np.where(stuck & ~st.near, 0, st.slow)
            if has_sec and not has_ref:
                es_now = (st.e[:, prob.sec] * prob.w_sec).reshape(R, -1, 3)
                done |= st.near & ((es_now ** 2).sum(-1) <= rtol2).all(-1)
        else:
            done = st.near
        if done.any():
            finish(done)
            if len(st.q) == 0:
                break
        if loop == opt.max_iterations:
            break

        if opt.restarts:
            # ---- 4. stalled rows (outside the tolerances) restart from a random seed
            stall = ~st.fresh & ~st.band & (
                (st.slow >= _PATIENCE) | (st.mu >= _MU_MAX) | (st.it >= opt.seed_iterations)
                | ~np.isfinite(st.cost))
            if modes:  # best effort: stuck in the band without meeting the tolerances
                if not has_ref:
                    stall |= ~st.fresh & st.band & ~st.near & (st.slow >= 2 * _NEAR_REJECTS)
            if loop and stall.any():
                keep_best(stall)
                k = int(stall.sum())
                np.add.at(seeds_used, st.pid[stall], 1)
                st.q = st.q.copy()
                st.q[stall] = sample(k)
                st.cost = np.where(stall, np.inf, st.cost)
                st.h = np.where(stall, np.inf, st.h)
                st.near = st.near & ~stall
                st.band = st.band & ~stall
                st.polish = st.polish & ~stall
                st.fresh = st.fresh | stall
            # ---- 5. seeds join: after the warm start's iterations, and as targets take long
            if warm and loop >= warm_iterations:
                warm = False
            if not warm and loop >= _GROW_AFTER:
                want = ~solved
                if modes:  # a target with a row in the band keeps its (warm) rows alone
                    want &= np.bincount(st.pid, weights=st.band, minlength=N) == 0
                open_ = np.nonzero(want)[0]
                have = np.bincount(st.pid, minlength=N)[open_]
                cap = min(opt.max_seeds, max(opt.num_seeds, _TAIL_ROWS // max(len(open_), 1)))
                add = np.minimum(np.maximum(cap - have, 0), np.maximum(have, opt.num_seeds))
                k = int(add.sum())
                if k:
                    np.add.at(seeds_used, open_, add)
                    extend(new_rows(sample(k), np.repeat(open_, add)))
                    st.fresh = np.concatenate([st.fresh[:len(st.fresh) - k],
                                               np.ones(k, bool)])

    if len(st.q):
        keep_best(np.ones(len(st.q), bool))
    extra = {"loop_iterations": loop, "evaluations": evaluations, "seeds_used": seeds_used}
    return q_out, iters_out, extra


#: Rows the lean loop grows to (over all open targets) once a target takes longer than
#: ``_GROW_AFTER`` iterations: more seeds in parallel cost little at these sizes.
_TAIL_ROWS = 64
_GROW_AFTER = 8
#: ... and after ``_LONG_AFTER`` iterations (the SX loop's own row counts: difik.ik.sx).
_LONG_AFTER = 20


class SeedTable:
    """Configurations with their end-effector poses, for the first seed of cold starts: the
    table's nearest pose to a target (position distance plus ``w^2 / 2`` times the squared
    Frobenius distance of the rotations) starts closer than a random configuration, so a target
    converges in fewer iterations (Panda: 67% of targets within 5 steps from it, 2% from a random
    seed). Built once per robot from a fixed-seed draw (results do not depend on the caller's
    generator through it); restarts stay random.

    The search is local: the table is bucketed by position on a grid of ``CELLS`` cells along
    the longest side of its workspace's bounding box, and a target is compared with the entries
    of its own cell (a few hundred), or with the whole table where its cell is empty."""

    SIZE = 65536
    CELLS = 7

    def __init__(self, robot, fkc: ChainFK):
        g = torch.Generator().manual_seed(0x5EED)
        lo = robot.lower.detach().cpu().double().numpy()
        hi = robot.upper.detach().cpu().double().numpy()
        u = torch.rand(self.SIZE, robot.dof, generator=g, dtype=torch.float64).numpy()
        self.q = lo + u * (hi - lo)
        T = fkc.fk(self.q)
        p = T[:, :3, 3]
        # |p - p_t|^2 + w^2/2 |R - R_t|^2 = |p_t|^2 + 3 w^2 + [|p|^2, p, R] . [1, -2 p_t, -w^2 R_t]
        self.features = np.concatenate([(p * p).sum(-1, keepdims=True), p,
                                        T[:, :3, :3].reshape(-1, 9)], 1)
        self.origin = p.min(0)
        self.h = max(float((p.max(0) - self.origin).max()) / self.CELLS, 1e-9)
        keys = self._keys(p)
        order = np.lexsort(keys.T[::-1])
        ks = keys[order]
        cut = np.nonzero((ks[1:] != ks[:-1]).any(-1))[0] + 1
        self.cells = {tuple(int(v) for v in ks[i]): (self.features[grp], self.q[grp])
                      for i, grp in zip(np.concatenate([[0], cut]), np.split(order, cut))}

    def _keys(self, p):
        return np.floor((p - self.origin) / self.h).astype(np.int64)

    def nearest(self, p_t, R_t, k, w=1.0):
        """``(N, k, dof)``: the k nearest configurations of each target (in its cell)."""
        N = len(p_t)
        v = np.empty((N, 13))
        v[:, 0] = 1.0
        v[:, 1:4] = p_t
        v[:, 1:4] *= -2.0
        if R_t is None:
            v[:, 4:] = 0.0
        else:
            v[:, 4:] = R_t.reshape(N, 9)
            v[:, 4:] *= -(w * w)
        out = np.empty((N, k, self.q.shape[1]))
        o, h = self.origin.tolist(), self.h
        for i, p in enumerate(p_t.tolist()):
            key = (math.floor((p[0] - o[0]) / h), math.floor((p[1] - o[1]) / h),
                   math.floor((p[2] - o[2]) / h))
            F, Q = self.cells.get(key, (None, None))
            if F is None or len(F) < k:
                F, Q = self.features, self.q
            d = F @ v[i]
            if k == 1:
                out[i, 0] = Q[d.argmin()]
            else:
                idx = np.argpartition(d, k - 1)[:k]
                out[i] = Q[idx[np.argsort(d[idx])]]
        return out


def seed_table(robot, fkc):
    """The robot's :class:`SeedTable` (cached on it)."""
    cache = robot.__dict__.setdefault("_difik_ik_fk_cache", {})
    t = cache.get("seed_table")
    if t is None:
        t = cache["seed_table"] = SeedTable(robot, fkc)
    return t
