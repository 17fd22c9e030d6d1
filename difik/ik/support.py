"""The centre of mass inside a support region: the target ``"com_support"``.

``difik.ik.solve(robot, {"left_foot": T_l, "right_foot": T_r, "left_hand": p,
"com_support": Support(points, margin=0.02)})`` keeps the horizontal projection of the centre
of mass (:meth:`difik.Robot.com`) inside the convex hull of the contact ``points`` (on the
ground, in the base frame: the world for a floating robot) by at least ``margin`` [m]. It is
an inequality, not a point: where the other targets leave the centre of mass inside, nothing
changes; where they would carry it out, it stops at the region's edge.

The region is the polygon's half-planes ``a_k . c <= b_k`` (``|a_k| = 1``, outward normals),
shrunk by the margin: ``a_k . c <= b_k - margin``. How each solver keeps it:

- :func:`difik.ik.solve` and :class:`difik.ik.Tracker` (an active set of one step): the call
  (or tick) runs with the other targets; where its centre of mass ends outside the shrunk
  region, the same call runs again from that answer with ``"com_xy"`` held at the nearest
  point of the region (``pos_tol / 2`` inside it, its rows weighted :data:`SUPPORT_WEIGHT`),
  so the centre of mass stops where the region's edge crosses its way. The region is the
  constraint and the other targets the task: where they cannot all be met, the answer whose
  centre of mass is nearer the region is kept (the other targets short, flagged). The second solve holds the point, not only the edge, so its
  posture (``q_ref``) is the best one with the centre of mass at that point, a little short
  of the best one with it anywhere on the edge; ``solve_casadi`` gives that optimum.
- :func:`difik.ik.solve_casadi`: hard constraints of the NLP, one per edge.

``success`` is honest: the returned ``q``'s centre of mass is recomputed, and its distance to
the shrunk region (0 inside) is the ``"com_support"`` entry of ``pos_err`` (its ``rot_err``
entry is 0), judged against ``pos_tol`` like every position target. ``extra["com_margin"]``
holds the signed distance of the projection inside the (unshrunk) polygon: ``>= margin``
where the constraint holds. A region that the margin leaves empty cannot be met: every row
is flagged a failure. Gradients through an answer whose centre of mass was stopped at the edge
treat it as held at that point.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .. import jit
from ..errors import InputTypeError, InvalidArgumentError, ShapeError

COM_SUPPORT = "com_support"
#: The weight of the second solve's ``"com_xy"`` rows against the other frames' (1 by default):
#: where the targets cannot all be met with the centre of mass inside, the region wins and the
#: other targets come as close as they can (as ``solve_casadi``'s hard constraint decides).
SUPPORT_WEIGHT = 100.0


class Support:
    """A support region for the centre of mass: the convex hull of contact points on the
    ground, kept ``margin`` [m] inside.

    Args:
        points: ``(K, 2)`` or ``(K, 3)`` contact points [m] in the base frame (the world for a
            floating robot; a third coordinate, the height, is dropped), at least three not on
            one line; or ``(B, K, 2|3)``: one region per row of a batch of B targets.
        margin: how far inside the hull the projection must stay [m] (>= 0).

    Attributes:
        normals: ``(B, E, 2)`` the hull edges' outward unit normals ``a_k`` (padded with
            repeats of the last edge to the largest E of the batch).
        offsets: ``(B, E)`` ``b_k``: the hull is ``a_k . x <= b_k``.
        vertices: per region, its hull's corners ``(E, 2)`` counter-clockwise.
    """

    def __init__(self, points, margin: float = 0.0):
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or \
                not 0 <= margin < math.inf:
            raise InvalidArgumentError(f"Support margin must be a finite distance >= 0 [m], got "
                                       f"{margin!r}")
        self.margin = float(margin)
        p = points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else \
            points
        try:
            p = np.asarray(p, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputTypeError("Support points must be a numeric (K, 2) or (K, 3) array") \
                from exc
        if p.ndim not in (2, 3) or p.shape[-1] not in (2, 3):
            raise ShapeError("Support points", tuple(p.shape), "(K, 2) or (K, 3) contact points "
                             "on the ground (or (B, K, 2|3), one region per target)")
        if not np.isfinite(p).all():
            raise InvalidArgumentError("Support points contain NaN or inf")
        rows = p[..., :2] if p.ndim == 3 else p[None, :, :2]
        self._set([_hull(r) for r in rows], p.ndim == 3)

    def _set(self, vertices, batched):
        """The half-planes of the hulls ``vertices`` (counter-clockwise corners per region)."""
        self.batched, self.vertices = batched, vertices
        self._shrunk, self._moved = {}, None
        E = max(len(v) for v in vertices)
        A = np.zeros((len(vertices), E, 2))
        b = np.zeros((len(vertices), E))
        for i, v in enumerate(vertices):
            edge = np.roll(v, -1, 0) - v
            n = np.stack([edge[:, 1], -edge[:, 0]], -1) / np.linalg.norm(edge, axis=-1)[:, None]
            k = len(v)
            A[i, :k], b[i, :k] = n, (n * v).sum(-1)
            A[i, k:], b[i, k:] = n[-1], b[i, k - 1]
        self.normals, self.offsets = A, b

    @classmethod
    def feet(cls, robot, q, frames, points=None, margin: float = 0.0) -> "Support":
        """The region under the ``frames`` (the feet) at configuration ``q`` ``(nq,)``: the hull
        of their contact points projected on the ground.

        ``points``: ``{frame: (P, 3)}`` contact points in each frame's own coordinates [m];
        default: the centres of the frame's collision spheres
        (:class:`difik.collision.CollisionModel`), which for a sole of spheres are its
        contact points."""
        if isinstance(frames, str):
            frames = [frames]
        q = robot.as_q(q, "q").detach().to(torch.float64)
        if q.dim() != 1:
            raise ShapeError("q", tuple(q.shape), f"({robot.nq},): one configuration")
        out = []
        for f in frames:
            if points is not None:
                if f not in points:
                    raise InvalidArgumentError(f"Support.feet: points has no entry for {f!r}; "
                                               f"it has {sorted(points)}")
                P = np.asarray(points[f], dtype=np.float64).reshape(-1, 3)
            else:
                P = _sphere_points(robot, f)
            T = robot.fk(q, frame=f).detach().cpu().double().numpy()
            out.append(P @ T[:3, :3].T + T[:3, 3])
        return cls(np.concatenate(out), margin=margin)

    # -------------------------------------------------------------------------------------

    def _rows(self, n):
        if self.batched and len(self.vertices) != n:
            raise ShapeError("target['com_support']", (len(self.vertices),),
                             f"one region, or one per target row ({n})")
        A, b = self.normals, self.offsets
        return (A, b) if self.batched else (np.broadcast_to(A, (n,) + A.shape[1:]),
                                            np.broadcast_to(b, (n,) + b.shape[1:]))

    def inside(self, c) -> np.ndarray:
        """``(N,)`` the signed distance [m] of the points ``c (N, 2)`` inside the hull (its
        edges' least ``b_k - a_k . c``; negative outside)."""
        A, b = self._rows(len(c))
        return (b - np.einsum("nkj,nj->nk", A, c)).min(-1)

    def shrunk(self, extra: float = 0.0) -> np.ndarray:
        """``(B, M, 2)`` the corners of each hull shrunk by ``margin + extra``, counter-clockwise
        (padded with repeats of the last; M = 0 where the margin leaves no region), cached."""
        key = float(extra)
        out = self._shrunk.get(key)
        if out is None and self._moved is not None:  # a moved region: its source's, moved
            src, p, R = self._moved
            out = self._shrunk[key] = (src.shrunk(key) - p) @ R
        if out is None:
            corners = [_shrink(A, b - (self.margin + key))
                       for A, b in zip(self.normals, self.offsets)]
            M = max(len(v) for v in corners)
            out = np.zeros((len(corners), M, 2))
            for i, v in enumerate(corners):
                if len(v):
                    out[i, :len(v)], out[i, len(v):] = v, v[-1]
                else:
                    out[i] = np.nan
            out = self._shrunk[key] = out
        return out

    def nearest(self, c, extra: float = 0.0):
        """``(y (N, 2), feasible (N,))``: the point nearest ``c (N, 2)`` of the hull shrunk by
        ``margin + extra`` (``c`` itself inside), and whether that region has any point."""
        A, b = self._rows(len(c))
        V = self.shrunk(extra)
        if not self.batched:
            V = np.broadcast_to(V, (len(c),) + V.shape[1:])
        found = ~np.isnan(V[:, :1, 0]).any(-1) if V.shape[1] else np.zeros(len(c), bool)
        inside = (np.einsum("nkj,nj->nk", A, c) <= b - (self.margin + extra)).all(-1)
        if inside.all() or not V.shape[1]:
            return c.copy(), found | inside
        W = np.roll(V, -1, 1) - V  # the boundary's segments
        L2 = (W * W).sum(-1)
        t = np.clip(((c[:, None, :] - V) * W).sum(-1) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        P = V + t[..., None] * W
        d = ((P - c[:, None, :]) ** 2).sum(-1)
        k = np.nan_to_num(d, nan=np.inf).argmin(-1)
        y = np.where(inside[:, None], c, P[np.arange(len(c)), k])
        return y, found

    def distance(self, c) -> np.ndarray:
        """``(N,)`` the distance [m] of ``c (N, 2)`` to the shrunk region (0 inside, inf where
        the margin leaves no region)."""
        y, found = self.nearest(c)
        return np.where(found, np.sqrt(((y - c) ** 2).sum(-1)), np.inf)

    def measure(self, c):
        """``(distance (N,), inside (N,))`` of ``c (N, 2)``: :meth:`distance` and
        :meth:`inside`."""
        return self.distance(c), self.inside(c)

    def in_frame(self, p0, R0) -> "Support":
        """The same region in the frame ``(p0, R0)`` (a turn about z and a shift; ``(3,)`` and
        ``(3, 3)`` or batched ``(B, 3)``, ``(B, 3, 3)``): the chart of a floating robot."""
        p0 = np.asarray(p0.detach().cpu().double() if isinstance(p0, torch.Tensor) else p0,
                        dtype=np.float64)
        R0 = np.asarray(R0.detach().cpu().double() if isinstance(R0, torch.Tensor) else R0,
                        dtype=np.float64)
        if p0.ndim == 1:
            pts = [(v - p0[:2]) @ R0[:2, :2] for v in self.vertices]
        else:
            p0, R0 = p0.reshape(-1, 3), R0.reshape(-1, 3, 3)
            vs = self.vertices if self.batched else self.vertices * len(p0)
            pts = [(v - p[:2]) @ R[:2, :2] for v, p, R in zip(vs, p0, R0)]
        out = Support.__new__(Support)
        out.margin = self.margin
        out._set(pts, self.batched or p0.ndim > 1)  # a turn and a shift keep the corners' order
        if p0.ndim == 1 and not self.batched:  # the shrunk corners: the source's (cached), moved
            out._moved = (self, p0[:2], R0[:2, :2])
        return out

    def __repr__(self) -> str:
        return (f"Support({len(self.vertices)} region(s), {len(self.vertices[0])} corners, "
                f"margin {self.margin:g} m)")


def _shrink(A, b) -> np.ndarray:
    """``(M, 2)`` the corners of ``{x: A x <= b}`` (a bounded convex polygon's half-planes),
    counter-clockwise: the lines' crossings that meet every half-plane, ``(0, 2)`` for none."""
    i, j = np.triu_indices(len(A), 1)
    a1, a2 = A[i], A[j]
    det = a1[:, 0] * a2[:, 1] - a1[:, 1] * a2[:, 0]
    ok = np.abs(det) > 1e-12
    d = np.where(ok, det, 1.0)
    X = np.stack([(b[i] * a2[:, 1] - b[j] * a1[:, 1]) / d,
                  (a1[:, 0] * b[j] - a2[:, 0] * b[i]) / d], -1)[ok]
    X = X[(X @ A.T - b <= 1e-12 * (1.0 + np.abs(b).max())).all(-1)]
    if not len(X):
        return X
    X = np.unique(np.round(X, 12), axis=0)
    m = X.mean(0)
    return X[np.argsort(np.arctan2(X[:, 1] - m[1], X[:, 0] - m[0]))]


def _hull(pts) -> np.ndarray:
    """The convex hull's corners, counter-clockwise (Andrew's monotone chain); refuses fewer
    than three points not on one line."""
    P = sorted(set(map(tuple, np.asarray(pts).tolist())))

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    hull = []
    for part in (P, P[::-1]):
        start = len(hull)
        for x in part:
            while len(hull) >= start + 2 and cross(hull[-2], hull[-1], x) <= 1e-15:
                hull.pop()
            hull.append(x)
        hull.pop()
    if len(hull) < 3:
        raise InvalidArgumentError(
            f"a support region needs at least three contact points not on one line; got "
            f"{len(P)} distinct point(s) spanning {len(hull)} corner(s)")
    return np.array(hull)


def _sphere_points(robot, frame) -> np.ndarray:
    """``(P, 3)`` the centres of ``frame``'s collision spheres in its own coordinates."""
    model = robot.fixed.collision if getattr(robot, "floating", False) else robot.collision
    if frame not in model.links:
        raise InvalidArgumentError(
            f"Support.feet: {frame!r} has no collision geometry to take contact points from; "
            f"pass points={{{frame!r}: (P, 3) points in its frame}} (links with geometry: "
            f"{', '.join(model.links[:8])}{', ...' if len(model.links) > 8 else ''})")
    c = model.centers[frame].detach().cpu().double().numpy()
    T = model.placement[frame].T_anchor_link
    if model.anchor[frame] != frame:
        raise InvalidArgumentError(f"Support.feet: {frame!r} is not a frame of its own; pass "
                                   "points= in its frame")
    return c @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


def as_support(value) -> Support:
    """A ``"com_support"`` target: a :class:`Support`, or contact points (margin 0)."""
    return value if isinstance(value, Support) else Support(value)


def split(target):
    """``(rest, support, index)``: a dict target without its ``"com_support"`` entry, the
    :class:`Support`, and the entry's place in the dict (None where it has none)."""
    if not isinstance(target, dict) or COM_SUPPORT not in target:
        return target, None, None
    keys = list(target)
    rest = {f: v for f, v in target.items() if f != COM_SUPPORT}
    if not rest:
        raise InvalidArgumentError(
            "'com_support' bounds the centre of mass; it needs at least one other target (the "
            "feet, a hand, ...): e.g. {'left_foot': T_l, 'right_foot': T_r, 'com_support': s}")
    return rest, as_support(target[COM_SUPPORT]), keys.index(COM_SUPPORT)


def checked(target):
    """``target`` with its ``"com_support"`` entry a :class:`Support` (refused, naming what is
    right, where it cannot be one): the entry points check it once, before the floating
    robots' charts, and every later reader takes the region as it is."""
    return {**target, COM_SUPPORT: split(target)[1]}


def _com_xy(robot, q) -> np.ndarray:
    """``(N, 2)`` the centre of mass's horizontal projection at ``q (..., nq)``."""
    with torch.no_grad():
        c = robot.com(q.detach())
    return c.reshape(-1, 3)[:, :2].cpu().double().numpy()


def _pinned(rest) -> bool:
    return any(f in ("com", "com_xy") for f in rest)


def _batch(rest):
    shapes = []
    for f, v in rest.items():
        t = v if isinstance(v, torch.Tensor) else np.asarray(v)
        tail = 2 if f == "com_xy" else (2 if tuple(t.shape[-2:]) == (4, 4) else 1)
        shapes.append(tuple(t.shape[:len(t.shape) - tail]))
    return tuple(torch.broadcast_shapes(*shapes)) if len(set(shapes)) > 1 else shapes[0]


def _rows_of(v, f, batch, idx):
    t = v if isinstance(v, torch.Tensor) else torch.as_tensor(np.asarray(v, dtype=np.float64))
    tail = t.shape[-2:] if tuple(t.shape[-2:]) == (4, 4) and f != "com_xy" else t.shape[-1:]
    n = math.prod(batch)
    return t.expand(*batch, *tail).reshape(n, *tail)[idx]


def _q_rows(q, batch, idx, width):
    if q is None:
        return None
    t = q if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q, dtype=np.float64))
    if t.dim() == 1:
        return t
    if t.dim() == len(batch) + 2:  # (*batch, seeds, nq): the first seed
        t = t[..., 0, :]
    return t.expand(*batch, width).reshape(math.prod(batch), width)[idx]


def _pin_weights(weights, rest) -> dict:
    """The second solve's weights: the caller's per frame, ``"com_xy"`` at
    :data:`SUPPORT_WEIGHT`."""
    w = dict(weights) if isinstance(weights, dict) else (
        {} if weights is None else {f: weights for f in rest})
    return {**w, "com_xy": SUPPORT_WEIGHT}


def _better(ok2, d2, e2, d1, e1, tol) -> np.ndarray:
    """``(R,)`` whether the second answer wins: it succeeds, or its centre of mass is nearer
    the region (by more than ``tol``: the region is the constraint, the other targets the
    task), or as near and it comes closer overall."""
    d1, d2 = np.where(np.isfinite(d1), d1, 0.0), np.where(np.isfinite(d2), d2, 0.0)
    return ok2 | (d2 < d1 - tol) | ((np.abs(d2 - d1) <= tol) & (e2 < e1))


def _total(pos, rot, dist) -> np.ndarray:
    """``(R,)`` a row's errors summed: the frames' position [m] and rotation [rad] errors and
    the distance to the support region [m] (inf where the region is empty: rows compare by
    their frames' errors alone then)."""
    d = np.where(np.isfinite(dist), dist, 0.0)
    return pos.detach().double().sum(-1).cpu().numpy() + rot.detach().double().sum(
        -1).cpu().numpy() + d


def _rows_result(res, rows):
    """A result of ``res``'s batch rows ``rows`` (q, success, errors, iterations, distance)."""
    import copy

    out = copy.copy(res)
    r = torch.as_tensor(rows)
    out.q, out.success = res.q[r], res.success[r]
    out.pos_err, out.rot_err, out.iterations = res.pos_err[r], res.rot_err[r], res.iterations[r]
    if res.min_distance is not None:
        out.min_distance = res.min_distance[r]
    return out


def _merge(res, res2, idx, batch):
    """``res``'s rows ``idx`` replaced by ``res2``'s (without its last, added frame)."""
    n = math.prod(batch)

    def put(a, b):
        flat = a.reshape(n, *a.shape[len(batch):]).clone()
        flat[idx] = b.to(flat.dtype)
        return flat.reshape(a.shape)

    res.q = put(res.q, res2.q)
    res.success = put(res.success, res2.success)
    res.pos_err = put(res.pos_err, res2.pos_err[..., :-1])
    res.rot_err = put(res.rot_err, res2.rot_err[..., :-1])
    res.iterations = put(res.iterations, res.iterations.reshape(n)[idx] + res2.iterations)
    if res.min_distance is not None and res2.min_distance is not None:
        res.min_distance = put(res.min_distance, res2.min_distance)


def finish(robot, res, support, index, pos_tol, measured=None):
    """Insert the ``"com_support"`` entry (at ``index``) into ``res``'s errors, judge it into
    ``success`` and report ``extra["com_margin"]``: the returned ``q``'s centre of mass,
    recomputed (``measured``: :meth:`Support.measure` of it, where the caller has it)."""
    shape = res.success.shape
    dist, inside = support.measure(_com_xy(robot, res.q)) if measured is None else measured
    dist, inside = dist.reshape(shape), inside.reshape(shape)
    kw = dict(dtype=res.pos_err.dtype, device=res.pos_err.device)
    d = torch.as_tensor(dist, **kw)
    res.pos_err = torch.cat([res.pos_err[..., :index], d[..., None],
                             res.pos_err[..., index:]], -1)
    res.rot_err = torch.cat([res.rot_err[..., :index], torch.zeros_like(d)[..., None],
                             res.rot_err[..., index:]], -1)
    ok = torch.as_tensor(dist <= pos_tol, device=res.success.device)
    res.success = res.success & ok
    res.extra["com_margin"] = torch.as_tensor(inside, **kw)
    return res


def solve(solver, robot, target, q0, q_ref, pos_tol, **kwargs):
    """:func:`difik.ik.solve` of a dict ``target`` with a ``"com_support"`` entry (module
    docs): ``solver`` is ``difik.ik.solve``, called once with the other targets and again, for
    the rows whose centre of mass left the region, with ``"com_xy"`` at its nearest point. A
    second solve that fails keeps the first answer unless it comes closer overall (the
    frames' errors and the distance to the region, summed)."""
    rest, support, index = split(target)
    res = solver(robot, rest, q0, q_ref, **kwargs)
    if _pinned(rest):
        return finish(robot, res, support, index, pos_tol)
    batch = tuple(res.success.shape)
    n, width = math.prod(batch), res.q.shape[-1]
    c = _com_xy(robot, res.q)
    d1 = support.distance(c)
    y, found = support.nearest(c, extra=0.5 * pos_tol)
    idx = np.flatnonzero(found & (d1 > 0.0))
    if not len(idx):
        return finish(robot, res, support, index, pos_tol)
    sel = torch.as_tensor(idx)
    kw = dict(kwargs)
    if batch:
        again = {f: _rows_of(v, f, batch, sel) for f, v in rest.items()}
        given = kw.get("kind")  # a few rows of positions (3, 3) would read as ambiguous
        kw["kind"] = {f: (given.get(f) if isinstance(given, dict) else given) or
                      ("pose" if tuple(np.shape(v)[-2:]) == (4, 4) else "position")
                      for f, v in rest.items()}
        start, qr = res.q.detach().reshape(n, width)[sel], _q_rows(q_ref, batch, sel, width)
    else:
        again, start, qr = dict(rest), res.q.detach(), q_ref
    again["com_xy"] = torch.as_tensor(y[idx] if batch else y[0], dtype=res.q.dtype)
    kw["weights"] = _pin_weights(kw.get("weights"), rest)
    res2 = solver(robot, again, start, qr, **kw)
    c_new = c.copy()
    c_new[idx] = _com_xy(robot, res2.q)
    d2 = support.distance(c_new)[idx]
    e1 = _total(res.pos_err.reshape(n, -1)[sel], res.rot_err.reshape(n, -1)[sel], d1[idx])
    e2 = _total(res2.pos_err.reshape(len(idx), -1)[:, :-1],
                res2.rot_err.reshape(len(idx), -1)[:, :-1], d2)
    take = np.flatnonzero(_better(res2.success.reshape(-1).cpu().numpy(), d2, e2, d1[idx], e1,
                                  pos_tol))
    t_first = res.time_s
    if batch and len(take):
        _merge(res, _rows_result(res2, take), sel[torch.as_tensor(take)], batch)
    elif len(take):  # one target: the second answer
        res2.pos_err, res2.rot_err = res2.pos_err[..., :-1], res2.rot_err[..., :-1]
        res2.iterations = res2.iterations + res.iterations
        res2.extra = {**res.extra, **res2.extra}
        res = res2
    res.extra["support_resolved"] = int(len(take))
    res.time_s = t_first + res2.time_s
    return finish(robot, res, support, index, pos_tol)


def _com_xy_function(robot):
    """``q (R, dof) -> (R, 2)`` the centre of mass's horizontal projection (a
    :class:`difik.jit.Mapped` SX function cached on the robot): a tick's check costs
    microseconds, not a torch call."""
    cache = robot.data.ik
    fn = cache.get("com_xy_function")
    if fn is None:
        from ..casadi_kinematics import import_casadi
        from . import com

        ca = import_casadi()
        full = com.symbolic(robot, com.COM)
        q = ca.SX.sym("q", robot.dof)
        p = full(q)[0]
        fn = cache["com_xy_function"] = jit.Mapped(ca.Function("com_xy", [q], [p[0:2]]),
                                                   "com_xy")
    return fn


def track(tracker, target):
    """:meth:`difik.ik.Tracker.step` of a dict ``target`` with a ``"com_support"`` entry (the
    module docs): the tick with the other targets, and where its centre of mass leaves the
    region, the tick again from the same state with ``"com_xy"`` at the region's nearest
    point."""
    import time

    t0 = time.perf_counter()
    rest, support, index = split(target)
    robot, tol = tracker.robot, tracker.options.pos_tol
    fn = _com_xy_function(robot)
    state = (tracker._q.copy(), tracker._box_wait)
    res = tracker._tick(rest)
    c = fn(tracker._q[None])
    measured = support.measure(c)
    if not _pinned(rest) and measured[0][0] > 0.0:
        y, found = support.nearest(c, extra=0.5 * tol)
        if found[0]:
            first = (res, tracker._q.copy(), tracker._box_wait, measured)
            tracker._q, tracker._box_wait = state
            res = tracker._tick({**rest, "com_xy": y[0]},
                                weights=_pin_weights(tracker._weights, rest))
            res.pos_err, res.rot_err = res.pos_err[:-1], res.rot_err[:-1]
            res.iterations = res.iterations + first[0].iterations
            measured = support.measure(fn(tracker._q[None]))
            if _better(np.array([bool(res.success)]), measured[0],
                       _total(res.pos_err[None], res.rot_err[None], measured[0]),
                       first[3][0], _total(first[0].pos_err[None], first[0].rot_err[None],
                                           first[3][0]), tol)[0]:
                res.extra["support_resolved"] = 1
            else:
                res, tracker._q, tracker._box_wait, measured = first  # the first was better
    res = finish(robot, res, support, index, tol, measured)
    res.time_s = time.perf_counter() - t0
    return res
