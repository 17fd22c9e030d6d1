"""The CPU IK loop between the SX kernel's blocks (:mod:`difik.ik.sx` builds the kernels, the
step rule): which targets are done, which seeds restart, which targets get more seeds, which
best-effort answers to compare; and the loop of a target of independent groups (two hands),
each group's rows its own kernel's. The rules are described in :mod:`difik.ik.sx`."""

from __future__ import annotations

import math
import time

import numpy as np

from . import seeds
from .sx import (BLOCK, COMPARE_BLOCK, COMPARE_FIRST_SEEDS, FIRST, FIRST_SEEDS, FIRST_WARM,
                 LATE_TABLE, LONG_ROWS, SINGLE_BLOCK, SINGLE_BLOCK_TARGETS, TAIL_ROWS,
                 GroupsKernel, Kernel, _GROW_AFTER, _LONG_AFTER)


def solve(kern: Kernel, tgt, seeds0, q_ref, opt, sample, table=None):
    """The lean loop over N one-frame targets, the kernel doing the iterations.

    Args:
        kern: the :class:`Kernel` (its mode: plain or ``q_ref``).
        tgt: ``(N, 12)`` targets, ``p_t | R_t`` row-major (R_t ignored for positions).
        seeds0: ``(N, S0, n)`` the caller's seeds (inside the limits), S0 may be 0.
        q_ref: ``(N, n)`` or None (plain mode).
        opt: the :class:`difik.ik.IKOptions`.
        sample: function k -> (k, n) random configurations inside the limits.
        table: plain cold starts: the :class:`difik.ik.seeds.SeedTable` (one frame) or a
            :class:`FramesTable` (several frames).

    Returns:
        q (N, n), iterations (N,), extra dict (loop_iterations, evaluations, seeds_used (N,)).
    """
    return _on_kernel(kern, _solve, tgt, seeds0, q_ref, opt, sample, table)


def _on_kernel(kern: Kernel, loop, *args):
    """``loop(kern, *args)`` on the kernel's compiled functions where they are loaded (since the
    last call, too), else in the VM, whose time counts towards the compile; numpy's floating
    point warnings off (rows may overflow before they are restarted)."""
    if kern._c is None:
        kern.jit_poll()  # compiled since the last call?
    if kern._c is None:  # the VM: its time counts towards the compile
        t0 = time.perf_counter()
        with np.errstate(all="ignore"):
            out = loop(kern, *args)
        kern.jit_poll(time.perf_counter() - t0)
        return out
    with np.errstate(all="ignore"):
        return loop(kern, *args)


def _table_seeds(opt, compare: bool):
    """A cold start's seed counts: ``(first, late, table)``: the table's nearest ``first``
    entries run the first block alone, then ``late`` more seeds join a target still open, the
    next of the table's entries (``table`` in all) first and random ones after them."""
    k0 = min(COMPARE_FIRST_SEEDS if compare else FIRST_SEEDS, opt.num_seeds)
    late = max(opt.num_seeds - k0, 1)
    return k0, late, min(k0 + LATE_TABLE, late + k0)


def _rank(cost, near, h, modes: bool):
    """The rows' rank for the answer (lower is better; the numpy loop's): with a mode, a row in
    the tolerances by ``h``, before any row outside them by its cost; else the cost."""
    return np.where(near > 0, -1.0 / (1.0 + h), 1.0 + cost) if modes else cost


def _more_seeds(have, n_open: int, rows_cap: int, opt):
    """Seeds to add to each open target that has ``have`` rows, when ``n_open`` targets share
    ``rows_cap`` rows: up to the cap, at most doubling its rows (at least ``num_seeds``)."""
    cap = min(opt.max_seeds, max(opt.num_seeds, rows_cap // n_open))
    return np.minimum(np.maximum(cap - have, 0), np.maximum(have, opt.num_seeds))


def _first_seeds(kern: Kernel, tgt, seeds0, opt, sample, table):
    """The first rows' seeds ``q (R, n)`` and ``warm`` (given seeds), ``late`` (random seeds that
    join after the table's first block), ``late_table`` (the table's further entries) and
    ``compare`` (best effort compares several answers)."""
    N, S0, n = seeds0.shape
    # best effort from random seeds: several answers (local minima of the rotation error on the
    # position's solutions) are compared (the numpy loop's ``candidates``)
    compare = kern.best and not S0 and opt.candidates > 1
    late, late_table = 0, None
    if S0:
        q = seeds0.reshape(N * S0, n)
        warm = True
    elif table is not None and not kern.ref:
        # the table's nearest seed runs the first block alone; then the other seeds join,
        # random (other branches), where the target is still open
        R_t = tgt[:, 3:].reshape(N, 3, 3) if kern.pose and kern.F == 1 else None
        k0, late, kt = _table_seeds(opt, compare)
        near_q = table.nearest_rows(tgt, kt, opt.rot_weight) if hasattr(
            table, "nearest_rows") else table.nearest(tgt[:, :3], R_t, kt, opt.rot_weight)
        q = near_q[:, :k0].reshape(N * k0, n)
        late_table = near_q[:, k0:]
        warm = False
    else:
        q = sample(N * opt.num_seeds)
        warm = False
    return q, warm, late, late_table, compare


def _compared(kern: Kernel, opt, X, fin, pid, cands, seeds_used, solved, sample, fill):
    """Best effort's comparison of answers: the finished rows ``fin`` count as candidates of
    their targets; a target is solved once it has ``opt.candidates`` of them (or one meets the
    rotation tolerances); the other finished rows restart from random seeds (in place)."""
    L, N = kern.L, len(solved)
    np.add.at(cands, pid[fin], 1)
    met = np.zeros(len(X), bool)
    o = 0
    for (st, is_pose, _, wr), b in zip(kern.row_blocks, kern.best_frames):
        if b:
            es = X[:, L.e.start + st + 3:L.e.start + st + 6]
            ok_ = (es * es).sum(-1) <= (opt.rot_tol * (1 - 1e-9) * wr) ** 2
            met = ok_ if o == 0 else met & ok_
            o += 1
    met &= fin
    full = cands >= opt.candidates
    full[pid[met]] = True
    done_t = np.unique(pid[fin]) if N > 1 else np.zeros(1, np.int64)
    solved[done_t[full[done_t]]] = True
    again = fin & ~solved[pid]
    if again.any():  # a done row restarts from a random seed for another answer
        _reseed(X, again, pid, seeds_used, sample, fill)


def _open_targets(L, modes, X, pid, solved, loop, full_rows):
    """``(targets that get more seeds, rows cap, full_rows)``; targets None where the rows are
    full already (the plain mode)."""
    N = len(solved)
    if modes:
        if N == 1:  # band is 0 or 1: no row of the target in its band
            open_ = np.zeros(int(not solved[0] and X[:, L.band].sum() == 0), np.int64)
        else:
            want = ~solved & (np.bincount(pid, weights=X[:, L.band], minlength=N) == 0)
            open_ = np.nonzero(want)[0]
        return open_, TAIL_ROWS, full_rows
    if loop >= _LONG_AFTER:
        full_rows = max(full_rows, LONG_ROWS)
    if len(X) >= full_rows:
        return None, TAIL_ROWS, full_rows
    open_ = np.nonzero(~solved)[0]
    # targets still open after many iterations (hard or unreachable ones) get many seeds: the
    # best of them is the answer
    return open_, (TAIL_ROWS if loop < _LONG_AFTER else LONG_ROWS), full_rows


def _record_finished(L, X, fin, pid, q_out, iters_out, solved):
    """Each target's first finished row ``fin`` is its answer (in place)."""
    uniq, first = np.unique(pid[fin], return_index=True)
    idx = np.nonzero(fin)[0][first]
    q_out[uniq] = X[idx, L.q]
    iters_out[uniq] = X[idx, L.it].astype(np.int64)
    solved[uniq] = True


def _late_seeds(pid, solved, seeds_used, late, late_table, sample, n):
    """After the table's first block: ``late`` more seeds per open target (the table's further
    entries, then random ones). Returns the rows' targets and the new seeds ``(k, n)``."""
    open_ = np.nonzero(~solved)[0]
    np.add.at(seeds_used, open_, late)
    pid = np.concatenate([pid, np.repeat(open_, late)])
    extra = np.concatenate([late_table[open_], sample(
        len(open_) * (late - late_table.shape[1])).reshape(len(open_), -1, n)], 1)
    return pid, extra.reshape(-1, n)


def _reseed(X, rows, pid, seeds_used, sample, fill):
    """The rows ``rows`` of ``X`` restart from random seeds (in place)."""
    k_ = int(rows.sum())
    np.add.at(seeds_used, pid[rows], 1)
    Xs = X[rows]
    fill(Xs, sample(k_))
    X[rows] = Xs


def _solve(kern: Kernel, tgt, seeds0, q_ref, opt, sample, table):
    L, ref, modes = kern.L, kern.ref, kern.modes
    N, S0, n = seeds0.shape

    fresh_row = kern.fresh_row

    def fill(Xa, q):
        """Fresh rows from seeds ``q`` into the state rows ``Xa`` (in place)."""
        Xa[:] = fresh_row
        Xa[:, L.q] = q

    q, warm, late, late_table, compare = _first_seeds(kern, tgt, seeds0, opt, sample, table)
    first = FIRST if late else FIRST_WARM
    per = len(q) // N
    pid = np.repeat(np.arange(N), per) if N > 1 else np.zeros(len(q), np.int64)
    ws = kern.rows(len(q))
    X = ws.state
    fill(X, q)
    ws.tgt[:] = tgt[pid] if N > 1 else tgt
    if ref:
        ws.q_ref[:] = q_ref[pid] if N > 1 else q_ref
    seeds_used = np.full(N, per, dtype=np.int64)
    solved = np.zeros(N, bool)
    q_out = q[::per].copy()
    iters_out = np.zeros(N, dtype=np.int64)
    best_rank = np.full(N, np.inf)
    full_rows = max(TAIL_ROWS, N * opt.num_seeds) if opt.restarts else 0
    budget = opt.max_iterations + 1  # the seeds' evaluation, then max_iterations steps
    fin_col = L.done if modes else L.near
    cands = np.zeros(N, dtype=np.int64)
    tail = (COMPARE_BLOCK if compare else SINGLE_BLOCK) if N == 1 else \
        SINGLE_BLOCK if N <= SINGLE_BLOCK_TARGETS else BLOCK
    evaluations = done_it = 0

    rank_cols = [L.cost, L.near, L.h] if modes else [L.cost]

    def keep_best(X, sel):
        """Each target's best of the rows ``sel`` into the answers, where better than before
        (the numpy loop's rank: a row in the tolerances by ``h``, else by its cost)."""
        if N == 1:  # one target: best_per_target's choice (the first least rank), in Python
            idx = np.flatnonzero(sel)
            j, best = -1, best_rank[0]
            for r, v in enumerate(X[idx][:, rank_cols].tolist()):  # _rank, in Python
                c = (-1.0 / (1.0 + v[2]) if v[1] > 0 else 1.0 + v[0]) if modes else v[0]
                if c < best:  # (NaN: never)
                    j, best = r, c
            if j >= 0:
                i = idx[j]
                q_out[0], iters_out[0], best_rank[0] = X[i, L.q], int(X[i, L.it]), best
            return
        c = _rank(X[sel, L.cost], X[sel, L.near] if modes else None,
                  X[sel, L.h] if modes else None, modes)
        p, idx, c = seeds.best_per_target(pid[sel], c)
        idx = np.nonzero(sel)[0][idx]
        win = c < best_rank[p]
        q_out[p[win]] = X[idx[win], L.q]
        iters_out[p[win]] = X[idx[win], L.it].astype(np.int64)
        best_rank[p[win]] = c[win]

    def moved(rows, keep=None, extra=None):
        """The workspace for the rows ``X[keep]`` followed by ``extra`` fresh seeds."""
        X = ws.state
        Xk = X if keep is None else X[keep]
        R = len(Xk) + (0 if extra is None else len(extra))
        new = kern.rows(R)
        Xn = new.state
        Xn[:len(Xk)] = Xk
        if extra is not None:
            fill(Xn[len(Xk):], extra)
        new.tgt[:] = tgt[rows]
        if ref:
            new.q_ref[:] = q_ref[rows]
        return new

    while True:
        k = min(tail if done_it else first, budget - done_it)
        X = ws.block(k, first=not done_it)
        evaluations += k * len(X)
        done_it += k
        loop = done_it - 1
        if N == 1 and len(X) == 1 and not compare:  # a warm single call: no array ops
            if X[0, fin_col] > 0:
                q_out[0], iters_out[0] = X[0, L.q], int(X[0, L.it])
                solved[0] = True
                break
            fin = None
        else:
            fin = X[:, fin_col] > 0
        if fin is not None and compare and fin.any():
            keep_best(X, fin)
            _compared(kern, opt, X, fin, pid, cands, seeds_used, solved, sample, fill)
            keep = ~solved[pid]
            if not keep.any():
                break
            if not keep.all():
                pid = pid[keep]
                ws = moved(pid, keep)
                X = ws.state
            fin = None
        if fin is not None and fin.any():
            if N == 1:
                i = int(np.argmax(fin))
                q_out[0], iters_out[0] = X[i, L.q], int(X[i, L.it])
                solved[0] = True
                break
            _record_finished(L, X, fin, pid, q_out, iters_out, solved)
            keep = ~solved[pid]
            if not keep.any():
                break
            pid = pid[keep]
            ws = moved(pid, keep)
            X = ws.state
        if done_it >= budget:
            break
        if late:  # the table's seeds had their block: the random ones join
            pid, extra = _late_seeds(pid, solved, seeds_used, late, late_table, sample, n)
            ws = moved(pid, extra=extra)
            X = ws.state
            late = 0
            continue
        if not opt.restarts:
            continue
        stall = X[:, L.stall] > 0
        if stall.any():
            keep_best(X, stall)
            _reseed(X, stall, pid, seeds_used, sample, fill)
        # more seeds: after the warm start's iterations, and as targets take long
        if warm and loop >= opt.warm_iterations:
            warm = False
        if warm or loop < _GROW_AFTER:
            continue
        open_, rows_cap, full_rows = _open_targets(L, modes, X, pid, solved, loop, full_rows)
        if open_ is None or not len(open_):
            continue
        have = np.bincount(pid, minlength=N)[open_]
        add = _more_seeds(have, len(open_), rows_cap, opt)
        k_ = int(add.sum())
        if k_:
            np.add.at(seeds_used, open_, add)
            pid = np.concatenate([pid, np.repeat(open_, add)])
            ws = moved(pid, extra=sample(k_))
            X = ws.state
        elif not ref:
            full_rows = len(X)

    if not solved.all():
        keep_best(X, ~solved[pid])
    extra = {"loop_iterations": done_it - 1, "evaluations": evaluations,
             "seeds_used": seeds_used}
    return q_out, iters_out, extra


def solve_groups(kern: GroupsKernel, tgt, seeds0, q_ref, opt, sample, table=None):
    """:func:`solve`'s loop for one target of independent groups (:class:`GroupsKernel`), its
    seeding and restart rules applied group by group: a group is done once one row has it in
    the tolerances (its answer is that row's), a row's stalled group restarts from a new random
    seed while its other groups go on, rows are added for every group at once (those of the
    groups done cost their arithmetic only).

    Args:
        kern: the :class:`GroupsKernel`.
        tgt: ``(1, 12 F)`` the target, the groups' frames in the kernel's order.
        seeds0: ``(1, S0, n)`` the caller's seeds (the kernel's coordinates), S0 may be 0.
        q_ref: ``(1, n)`` (the kernel's coordinates) for a ``q_ref`` kernel, else None.
        opt: the :class:`difik.ik.IKOptions`.
        sample: k -> (k, n) random configurations (the kernel's coordinates).
        table: cold starts: ``nearest_rows(tgt, k, w) -> (1, k, n)``, or None.

    Returns:
        q (1, n), iterations (1,) (the most of the groups'), extra dict (loop_iterations,
        evaluations, seeds_used (1,): the most of the groups').
    """
    return _on_kernel(kern, _solve_groups, tgt, seeds0, q_ref, opt, sample, table)


class _GroupsView:
    """The rows of some of a :class:`GroupsKernel`'s groups: the groups' kernel itself (all
    open), or one group's own kernel (the last one open, its rows' arithmetic alone). Columns:
    per group of the view, its ``near, stall, cost, it`` columns, and ``(a, b, qa, qb, qo)``:
    its slice ``a:b`` of the row, ``qa:qb`` of the loop's q, ``qo`` its row's first q column."""

    def __init__(self, kern: GroupsKernel, groups, tgt, q_ref=None):
        self.groups = list(groups)
        if len(self.groups) == len(kern.groups):
            self.kern, self.tgt, self.q_ref = kern, tgt, q_ref
            self.near, self.stall = kern.near_cols, kern.stall_cols
            self.cost, self.it, self.fin = kern.cost_cols, kern.it_cols, kern.fin_cols
            if kern.ref:
                self.band, self.h = kern.band_cols, kern.h_cols
            self.spans = [(o, o + k.L.width, c, c + k.n, o + k.L.q.start)
                          for (o, _, c), k in zip(kern.slices, kern.groups)]
            self.q_cols, self.q_take = kern.q_cols, slice(None)
        else:
            (g,) = self.groups
            k, (_, t, c) = kern.groups[g], kern.slices[g]
            self.kern, self.tgt = k, np.ascontiguousarray(tgt[:, t:t + 12 * k.F])
            self.q_ref = None if q_ref is None else np.ascontiguousarray(q_ref[:, c:c + k.n])
            L = k.L
            self.near, self.stall = np.array([L.near]), np.array([L.stall])
            self.cost, self.it = np.array([L.cost]), np.array([L.it])
            self.fin = np.array([L.done if k.ref else L.near])
            if k.ref:
                self.band, self.h = np.array([L.band]), np.array([L.h])
            self.spans = [(0, L.width, c, c + k.n, L.q.start)]
            self.q_cols, self.q_take = np.arange(L.q.start, L.q.stop), slice(c, c + k.n)
        self.fresh_row = self.kern.fresh_row

    def fill(self, Xa, q):
        """Fresh rows from seeds ``q`` (the loop's coordinates) into ``Xa`` (in place)."""
        Xa[:] = self.fresh_row
        Xa[:, self.q_cols] = q[:, self.q_take]

    def rows(self, X, extra=None):
        """A workspace holding the rows ``X`` (None: none) and ``extra`` fresh seeds."""
        r = 0 if X is None else len(X)
        ws = self.kern.rows(r + (0 if extra is None else len(extra)))
        if X is not None:
            ws.state[:r] = X
        if extra is not None:
            self.fill(ws.state[r:], extra)
        ws.tgt[:] = self.tgt
        if self.q_ref is not None:
            ws.q_ref[:] = self.q_ref
        return ws


def _solve_groups(kern, tgt, seeds0, q_ref, opt, sample, table):
    S0, n = seeds0.shape[1:]
    G = len(kern.groups)
    late = 0
    if S0:
        q, warm = seeds0[0], True
    elif table is not None:  # the table's nearest seed alone first, as in solve
        k0, late, kt = _table_seeds(opt, False)
        near_q = table.nearest_rows(tgt, kt, opt.rot_weight)[0]
        q, late_table, warm = near_q[:k0], near_q[k0:], False
    else:
        q, warm = sample(opt.num_seeds), False
    first = FIRST if late else FIRST_WARM
    modes = kern.ref
    view = _GroupsView(kern, range(G), tgt, q_ref)
    ws = view.rows(None, q)
    seeds_used = [len(q)] * G
    open_ = set(range(G))  # the groups not done yet
    q_out = q[0].copy()
    iters = [0] * G
    best = [math.inf] * G
    full_rows = max(TAIL_ROWS, opt.num_seeds) if opt.restarts else 0
    budget = opt.max_iterations + 1
    evaluations = done_it = 0

    def answer(X, j, i):
        """Group ``view.groups[j]``'s answer from row ``i``."""
        a, b, qa, qb, qo = view.spans[j]
        q_out[qa:qb], iters[view.groups[j]] = X[i, qo:qo + qb - qa], int(X[i, view.it[j]])

    def keep_best(X, j, sel=None):
        """Group ``view.groups[j]``'s best rank among the rows ``sel`` (all: None) into its
        answer, where better than before (:func:`solve`'s rank: a row in the tolerances by
        ``h``, else by its cost)."""
        c = _rank(X[:, view.cost[j]], X[:, view.near[j]] if modes else None,
                  X[:, view.h[j]] if modes else None, modes)
        c = np.where(np.isnan(c) if sel is None else np.isnan(c) | ~sel, np.inf, c)
        i = int(np.argmin(c))
        g = view.groups[j]
        if c[i] < best[g]:
            answer(X, j, i)
            best[g] = c[i]

    while True:
        k = min(SINGLE_BLOCK if done_it else first, budget - done_it)
        X = ws.block(k, first=not done_it)
        evaluations += k * len(X)
        done_it += k
        loop = done_it - 1
        fin = X[:, view.fin] > 0  # (R, groups of the view)
        if fin.any():
            for j, g in enumerate(view.groups):
                if g in open_ and fin[:, j].any():
                    answer(X, j, int(np.argmax(fin[:, j])))
                    open_.discard(g)
            if not open_:
                break
            if len(open_) == 1 and len(view.groups) > 1:
                # one group left: its own kernel, its rows alone
                (g,) = open_
                a, b = view.spans[view.groups.index(g)][:2]
                view = _GroupsView(kern, [g], tgt, q_ref)
                ws = view.rows(X[:, a:b])
                X = ws.state
        if done_it >= budget:
            break
        if late:  # the table's seeds had their block: the random ones join
            seeds_used = [s + late for s in seeds_used]
            ws = view.rows(X, np.concatenate([late_table, sample(late - len(late_table))]))
            late = 0
            continue
        if not opt.restarts:
            continue
        stall = X[:, view.stall] > 0
        if stall.any():
            for j, g in enumerate(view.groups):
                sel = stall[:, j]
                if g not in open_ or not sel.any():
                    continue
                keep_best(X, j, sel)
                a, b, qa, qb, qo = view.spans[j]
                k_ = int(sel.sum())
                seeds_used[g] += k_
                Xs = X[sel, a:b]
                Xs[:] = view.fresh_row[a:b]
                Xs[:, qo - a:qo - a + qb - qa] = sample(k_)[:, qa:qb]
                X[sel, a:b] = Xs
        if warm and loop >= opt.warm_iterations:
            warm = False
        if warm or loop < _GROW_AFTER:
            continue
        R = len(X)
        if modes:  # more seeds only while an open group has no row in its band
            if all((X[:, view.band[j]] > 0).any() for j, g in enumerate(view.groups)
                   if g in open_):
                continue
            rows_cap = TAIL_ROWS
        else:
            if loop >= _LONG_AFTER:
                full_rows = max(full_rows, LONG_ROWS)
            if R >= full_rows:
                continue
            rows_cap = TAIL_ROWS if loop < _LONG_AFTER else LONG_ROWS
        add = int(_more_seeds(R, 1, rows_cap, opt))
        if add:
            seeds_used = [s + add for s in seeds_used]
            ws = view.rows(X, sample(add))
        elif not modes:
            full_rows = R

    for j, g in enumerate(view.groups):  # the groups still open: their best rows
        if g in open_:
            keep_best(X, j)
    extra = {"loop_iterations": done_it - 1, "evaluations": evaluations,
             "seeds_used": np.array([max(seeds_used)], dtype=np.int64)}
    return q_out[None], np.array([max(iters)], dtype=np.int64), extra
