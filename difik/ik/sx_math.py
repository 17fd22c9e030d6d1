"""Linear algebra written in CasADi SX for the kernels of :mod:`difik.ik.sx`: a Cholesky
solve unrolled for a fixed size, damped least squares with optional iterative refinement, and
the rotation log (the pose error's rotation part)."""

from __future__ import annotations



def _cholesky(ca, A, k):
    """The solver ``b -> A^-1 b`` of a symmetric positive definite ``k x k`` ``A`` (nested
    lists of SX, only ``A[i][j]`` with ``i >= j`` read): one Cholesky factor, unrolled."""
    L = [[None] * k for _ in range(k)]
    for j in range(k):
        s = A[j][j]
        for i in range(j):
            s = s - L[j][i] * L[j][i]
        L[j][j] = ca.sqrt(s)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, k):
            s = A[i][j]
            for t in range(j):
                s = s - L[i][t] * L[j][t]
            L[i][j] = s * inv

    def solve(b):
        y = [None] * k
        for i in range(k):
            s = b[i]
            for t in range(i):
                s = s - L[i][t] * y[t]
            y[i] = s / L[i][i]
        x = [None] * k
        for i in reversed(range(k)):
            s = y[i]
            for t in range(i + 1, k):
                s = s - L[t][i] * x[t]
            x[i] = s / L[i][i]
        return x

    return solve


def _dot(terms):
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _dls(ca, J, r, lam, m, n, refine=None):
    """``J^T (J J^T + lam I)^-1 r`` (or ``(J^T J + lam I)^-1 J^T r`` when m > n: the same
    vector) for ``J`` (m lists of n SX), ``r`` (m,): the Gram matrix's lower triangle only.

    ``refine`` (an SX 0/1): one step of iterative refinement towards ``J^+ r``: the damped
    step leaves ``J dq - r = -lam y``; solving again for that residual with the same factor
    leaves ``lam^2`` instead of ``lam`` (the null-space steps towards ``q_ref`` must not leak
    into the task: their ``|J d|`` is not small)."""
    if m <= n:
        A = [[_dot([J[i][t] * J[j][t] for t in range(n)]) + (lam if i == j else 0.0)
              for j in range(i + 1)] for i in range(m)]
        solve = _cholesky(ca, A, m)
        y = solve(r)
        if refine is not None:
            y2 = solve([lam * v for v in y])
            y = [a + refine * b for a, b in zip(y, y2)]
        return [_dot([J[i][c] * y[i] for i in range(m)]) for c in range(n)]
    A = [[_dot([J[t][i] * J[t][j] for t in range(m)]) + (lam if i == j else 0.0)
          for j in range(i + 1)] for i in range(n)]
    solve = _cholesky(ca, A, n)
    x = solve([_dot([J[t][c] * r[t] for t in range(m)]) for c in range(n)])
    if refine is not None:
        x2 = solve([lam * v for v in x])
        x = [a + refine * b for a, b in zip(x, x2)]
    return x


def _log3(ca, M):
    """The rotation vector of the SX rotation ``M (3, 3)``: :func:`difik.geometry.log_so3`."""
    vee = ca.vertcat(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1])
    s = ca.sqrt(ca.dot(vee, vee))
    c = M[0, 0] + M[1, 1] + M[2, 2] - 1.0
    th = ca.atan2(s, c)
    small_s = s < 1e-7
    w = vee * ca.if_else(small_s, 0.5 + th * th / 12.0, th / ca.if_else(small_s, 1.0, s))
    # near pi: the axis from the symmetric part (its column with the largest diagonal)
    cos_t = 0.5 * c
    S = 0.5 * (M + M.T)
    aa = (S - cos_t * ca.SX.eye(3)) / ca.fmax(1.0 - cos_t, 1e-12)
    d0, d1, d2 = aa[0, 0], aa[1, 1], aa[2, 2]
    col = ca.if_else(ca.logic_and(d0 >= d1, d0 >= d2), aa[:, 0],
                     ca.if_else(d1 >= d2, aa[:, 1], aa[:, 2]))
    axis = col / ca.fmax(ca.sqrt(ca.dot(col, col)), 1e-300)
    sign = ca.if_else(ca.dot(axis, vee) < 0, -1.0, 1.0)
    return ca.if_else(c < -2.0 + 1e-6, axis * sign * th, w)


# --------------------------------------------------------------------------------------------
# The task error in SX (the torch one: difik.ik.lm.pose_error)
# --------------------------------------------------------------------------------------------


def unpack_target(ca, t):
    """``(p_t (3,), R_t (3, 3))`` of one frame's 12 packed numbers
    (:func:`difik.ik.problem.pack_targets`: ``p_t`` then ``R_t`` row-major)."""
    return t[0:3], ca.reshape(t[3:12], 3, 3).T


def task_error(ca, p, R, t, pose: bool):
    """One frame's task error in SX against its packed target ``t``: ``p_t - p`` and, for a
    pose, ``log(R_t R^T)`` (None for a position): the residual in the Jacobian's convention
    (rows ``[v; w]``, base-aligned)."""
    p_t, R_t = unpack_target(ca, t)
    return p_t - p, (_log3(ca, ca.mtimes(R_t, R.T)) if pose else None)


def frame_errors(ca, p, R, t, pose: bool):
    """``(|p_t - p|, angle of R_t^T R)`` [m, rad] of one frame (0 for a position's rotation),
    the angle computed stably (``atan2`` of the sine and cosine parts)."""
    p_t, R_t = unpack_target(ca, t)
    dp = p_t - p
    if not pose:
        return ca.sqrt(ca.dot(dp, dp)), ca.SX(0.0)
    E = ca.mtimes(R_t.T, R)
    v = ca.vertcat(E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1])
    return (ca.sqrt(ca.dot(dp, dp)),
            ca.atan2(ca.sqrt(ca.dot(v, v)), E[0, 0] + E[1, 1] + E[2, 2] - 1.0))
