"""Distances on the CPU for the solvers (float64 numpy): the sphere centres as one compiled SX
function of ``q`` (:class:`SphereKinematics`), every checked sphere pair with a broad phase
(:class:`PairSet`: link pairs, clusters, spheres; in C where a compiler exists,
:mod:`difik.collision.cnear`), and the narrow phase on the convex hulls near contact
(:class:`Narrow`, :mod:`difik.narrow`). :func:`difik.collision.min_distance` with
``hulls_below=`` and every collision-aware solver judge clearance through :func:`measure_function`:
one verdict."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import InvalidArgumentError
from ..jit import Mapped
from ..world import _dot3
from .pairs import self_pairs


def _check_margin(margin):
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or \
            not 0 <= margin < math.inf:
        raise InvalidArgumentError(f"margin must be a finite clearance >= 0 [m], got {margin!r}")
    return float(margin)


class SphereKinematics:
    """The sphere centres of ``robot.collision`` as CasADi SX functions of ``q`` (float64, from
    the robot's own constants through :func:`difik.casadi_kinematics.frame_function`), for the CPU
    path.

    ``positions(q (R, dof)) -> (R, S, 3)`` [m] (the same centres as
    :meth:`difik.collision.CollisionModel.sphere_positions`); :meth:`task` the rows of the
    penalty loop: a target layout's weighted error and Jacobian (as the SX loop's), the centres,
    and the anchors' origins and Jacobians (from which :meth:`PairSet.gradients` builds the
    gradient of any pair's distance)."""

    def __init__(self, robot64, model):
        from ..casadi_kinematics import frame_function, import_casadi

        ca = self._ca = import_casadi()
        self.robot = robot64
        self.n = n = robot64.dof
        self.S = model.num_spheres
        self.A = len(model.anchor_frames)
        self.sphere_anchor = model.sphere_anchor.cpu().numpy()
        q = self._q = ca.SX.sym("q", n)
        fk = [frame_function(robot64, a)(q) for a in model.anchor_frames]
        # per anchor [R | p] row-major (12 numbers): the centres are posed from them in numpy
        # (cheaper than 143 centres in the SX machine)
        self._top = ca.vertcat(*[ca.vec(ca.horzcat(o[1], o[0]).T) for o in fk]) if fk else \
            ca.SX(0, 1)
        self._P = ca.vertcat(*[o[0] for o in fk]) if fk else ca.SX(0, 1)
        self._JA = ca.vertcat(*[ca.vec(o[2].T) for o in fk]) if fk else ca.SX(0, 1)
        self._local1 = np.c_[model._local_np, np.ones(len(model._local_np))]  # (S, 4)
        self._positions = Mapped(ca.Function("difik_anchors", [q], [self._top]),
                                  "clearance_anchors")
        self._tasks: dict = {}  # the IK's task rows per layout (difik.ik.clearance.task_rows)

    def centres(self, top: np.ndarray) -> np.ndarray:
        """``top (R, 12 A)`` (each anchor's ``[R | p]`` row-major) -> centres ``(R, S, 3)``."""
        R = top.shape[0]
        T = top.reshape(R, self.A, 3, 4)[:, self.sphere_anchor]  # (R, S, 3, 4): its anchor's
        return np.ascontiguousarray(np.einsum("rsij,sj->rsi", T, self._local1))

    def positions(self, q: np.ndarray) -> np.ndarray:
        """``q (R, dof)`` -> sphere centres ``(R, S, 3)`` in the base frame [m]."""
        return self.centres(self._positions(q))

    def poses(self, q: np.ndarray):
        """``q (R, dof)`` -> the anchors' ``top (R, 12 A)`` (``[R | p]`` row-major each) and
        the sphere centres ``(R, S, 3)``: one SX call for both (the narrow phase poses the
        hulls with ``top``)."""
        top = self._positions(q)
        return top, self.centres(top)


class PairSet:
    """The sphere pairs behind the checked link pairs, in numpy (float64): every sphere pair of
    the self-collision link pairs (``Ps`` of them: ``I``, ``J``), then every (moving sphere,
    obstacle) pair of the world (pair ``Ps + w O + o`` for the ``w``-th sphere of ``W`` and
    obstacle ``o``). The least value over a link pair's sphere pairs is
    :func:`difik.collision.distances`'s value for it, so ``min`` is
    :func:`difik.collision.min_distance`.

    **Broad phase** (the self pairs: thousands of sphere pairs, of which a few are ever close).
    Each link, and each cluster of about :data:`CLUSTER` of its spheres, has a representative
    sphere and the radius ``B`` around its centre that holds them (they are rigid together),
    so the least distance of a link pair, or of a pair of clusters, lies between a lower bound
    ``|x_a - x_b| - B_a - B_b`` and an upper bound (the representatives' own distance). A level
    (link pairs, their cluster pairs, their sphere pairs) goes on only where its lower bound is
    below the threshold asked for (and, for the exact least distance, below the least upper
    bound found so far): a handful of cluster pairs per configuration on a Panda, and the same
    least distance as the full computation. The world's distances (a sphere per moving link
    sphere and obstacle, ~400 on a Panda in a table scene) are computed in full."""

    def __init__(self, model, world, self_pairs: tuple):
        r = model.sphere_radius.cpu().double().numpy()
        local = model._local_np
        link = model.sphere_link.cpu().numpy()
        self.anchor = model.sphere_anchor.cpu().numpy()
        self.sphere_link = link
        self.links = list(model.links)
        self.world = world if world is not None and len(world) else None
        self.O = len(self.world) if self.world is not None else 0
        cat = (lambda x: np.concatenate(x) if x else np.zeros(0, dtype=np.int64))
        # the world: every sphere of a moving link against every obstacle
        if self.world is not None:
            self.W = np.flatnonzero([model.moving[model.links[li]] for li in link])
        else:
            self.W = np.zeros(0, dtype=np.int64)
        self.rW = r[self.W]
        self.wl = np.unique(link[self.W])  # the moving links; their spheres' places in W:
        self.w_pad = _pad_groups(np.searchsorted(self.wl, link[self.W]), len(self.wl),
                                 len(self.W))
        self.W_ext, self.rW_ext = np.r_[self.W, 0], np.r_[self.rW, -np.inf]
        # clusters of each link's spheres, each with its representative and radius
        clusters = []  # (link index, member spheres)
        for li in range(len(model.links)):
            for m in _clusters(local, np.flatnonzero(link == li)):
                clusters.append((li, m))
        self.rep = np.zeros(len(clusters), dtype=np.int64)
        self.B = np.zeros(len(clusters))
        for c, (_, m) in enumerate(clusters):
            self.rep[c], self.B[c] = _ball(local, r, m)
        self.r_rep = r[self.rep]
        self.cluster_link = np.array([li for li, _ in clusters], dtype=np.int64)
        # the world's clusters: per moving link its clusters, per cluster its places in W
        place = np.full(len(r), len(self.W), dtype=np.int64)
        place[self.W] = np.arange(len(self.W))
        moving_cl = [c for c, (li, _) in enumerate(clusters) if li in set(self.wl.tolist())]
        self.wl_clusters = _pad_groups(
            np.searchsorted(self.wl, self.cluster_link[moving_cl]), len(self.wl), -1)
        self.wl_clusters = np.where(self.wl_clusters >= 0,
                                    np.asarray(moving_cl + [-1])[self.wl_clusters], -1)
        sizes = max([len(m) for _, m in clusters] + [1])
        self.cw_pad = np.full((len(clusters), sizes), len(self.W), dtype=np.int64)
        for c, (_, m) in enumerate(clusters):
            self.cw_pad[c, :len(m)] = place[m]
        of_link: dict[int, list] = {}
        for c, (li, _) in enumerate(clusters):
            of_link.setdefault(li, []).append(c)
        # cluster pairs of every link pair (the groups), their sphere pairs padded
        I, J, seg, ga, gb, parent = [], [], [], [], [], []
        for p_, (a, b) in enumerate(self_pairs):
            for ca in of_link.get(model.link_index(a), []):
                for cb in of_link.get(model.link_index(b), []):
                    ma, mb = clusters[ca][1], clusters[cb][1]
                    I.append(np.repeat(ma, len(mb)))
                    J.append(np.tile(mb, len(ma)))
                    seg.append(np.full(len(ma) * len(mb), len(ga)))
                    ga.append(ca)
                    gb.append(cb)
                    parent.append(p_)
        self.I, self.J, seg = cat(I), cat(J), cat(seg)
        self.rsum = r[self.I] + r[self.J]
        self.Ps = len(self.I)
        self.ga, self.gb = np.array(ga, dtype=np.int64), np.array(gb, dtype=np.int64)
        self.Gs = len(ga)
        self.I_ext, self.J_ext = np.r_[self.I, 0], np.r_[self.J, 0]
        self.rsum_ext = np.r_[self.rsum, -np.inf]  # the padding pair: +inf
        self.self_pad = _pad_groups(seg, self.Gs, self.Ps)
        self.P = self.Ps + len(self.W) * self.O
        # the level above: a ball per link, the link pairs and their cluster pairs
        L = len(model.links)
        self.rep_L, self.B_L = np.zeros(L, dtype=np.int64), np.zeros(L)
        for li in range(L):
            mine = np.flatnonzero(link == li)
            if len(mine):
                self.rep_L[li], self.B_L[li] = _ball(local, r, mine)
        self.r_rep_L = r[self.rep_L]
        self.la = np.array([model.link_index(a) for a, _ in self_pairs], dtype=np.int64)
        self.lb = np.array([model.link_index(b) for _, b in self_pairs], dtype=np.int64)
        self.Gls = len(self_pairs)
        self.self_names = tuple(self_pairs)
        parent = np.array(parent, dtype=np.int64)
        self.child_pad = _pad_groups(parent, self.Gls, -1)
        # link-level ids (the narrow phase's unit): the self link pairs, then (moving link,
        # obstacle) as Gls + w O + o for the w-th link of wl; each sphere pair's id, and where
        # each id's sphere pairs start (they are contiguous: pairs in order, spheres by link)
        self.sp_link = parent[seg] if len(seg) else np.zeros(0, dtype=np.int64)
        self.sp_cluster = seg if len(seg) else np.zeros(0, dtype=np.int64)  # its cluster pair
        self.cp_link = parent  # (Gs,) each cluster pair's link pair
        self.self_starts = np.flatnonzero(np.r_[True, np.diff(self.sp_link) != 0]) \
            if self.Ps else np.zeros(0, dtype=np.int64)
        self.w_starts = np.flatnonzero(np.r_[True, np.diff(link[self.W]) != 0]) \
            if len(self.W) else np.zeros(0, dtype=np.int64)
        self.W_rank = np.searchsorted(self.wl, link[self.W])  # (|W|,) place of its link in wl
        self.G = self.Gls + len(self.wl) * self.O

    # ------------------------------------------------------------------ all pairs

    def world_values(self, X: np.ndarray) -> np.ndarray:
        """``(R, |W| O)`` the world pairs' signed distances [m]."""
        R = X.shape[0]
        if not self.O or not len(self.W):
            return np.zeros((R, 0))
        d = self.world.signed_distance_numpy(X[:, self.W].reshape(-1, 3))
        return (d.reshape(R, len(self.W), self.O) - self.rW[:, None]).reshape(R, -1)

    def values(self, X: np.ndarray) -> np.ndarray:
        """``X (R, S, 3)`` -> ``(R, P)`` signed distances [m] of every sphere pair (no broad
        phase)."""
        diff = X[:, self.I] - X[:, self.J]
        own = np.sqrt(_dot3(diff, diff)) - self.rsum
        return np.concatenate([own, self.world_values(X)], 1)

    # ------------------------------------------------------------------ broad phase

    def near(self, X: np.ndarray, thr: float = -math.inf, exact: bool = True):
        """The least distance ``(R,)`` of every row (+inf when nothing is checked) and the
        sphere pairs closer than ``thr``: ``(rows, pairs, distances)``, sorted by row. With
        ``exact=False`` only what may be closer than ``thr`` is computed, and the least
        distance is exact only where it is below ``thr`` (else ``thr``). In C where a compiler
        exists (:mod:`difik.collision.cnear`: the same pairs and distances), else in numpy."""
        c = self.compiled()
        if c is not None:
            return c.near(X, thr, exact)
        return self.near_numpy(X, thr, exact)

    def compiled(self):
        """The :class:`difik.collision.cnear.CNear` of this set (built on first use), or None where
        the numpy code runs."""
        c = self.__dict__.get("_c", False)
        if c is False:
            from . import cnear

            c = self._c = cnear.make(self)
        return c

    def near_numpy(self, X: np.ndarray, thr: float = -math.inf, exact: bool = True):
        """:meth:`near` in numpy."""
        R = X.shape[0]
        rows, ks, ds = [], [], []
        best = np.full(R, math.inf if exact else float(thr))
        lim = None
        if self.O and len(self.wl):
            # (link, obstacle) bounds from the links' balls, then their spheres
            x = X[:, self.rep_L[self.wl]].reshape(-1, 3)
            sd = self.world.signed_distance_numpy(x).reshape(R, len(self.wl), self.O)
            lbw = (sd - self.B_L[self.wl][:, None]).reshape(R, -1)
            if exact:
                best = (sd - self.r_rep_L[self.wl][:, None]).reshape(R, -1).min(1)
                ri, gw = np.nonzero(lbw < np.maximum(best, thr)[:, None])
            else:
                ri, gw = np.nonzero(lbw < thr)
            if len(ri):  # the links' clusters, then the clusters' spheres
                ch = self.wl_clusters[gw // self.O]  # (C, K) cluster ids (pad: -1)
                m = ch >= 0
                ri = np.broadcast_to(ri[:, None], ch.shape)[m]
                o = np.broadcast_to((gw % self.O)[:, None], ch.shape)[m]
                cl = ch[m]
                sdc = self.world.signed_distance_numpy_one(X[ri, self.rep[cl]], o)
                if exact:
                    np.minimum.at(best, ri, sdc - self.r_rep[cl])
                    keep = sdc - self.B[cl] < np.maximum(best, thr)[ri]
                else:
                    keep = sdc - self.B[cl] < thr
                ri, o = ri[keep], o[keep]
                ww = self.cw_pad[cl[keep]]  # (C, N) places in W (pad: len(W))
            if len(ri):
                C, N = ww.shape
                d = self.world.signed_distance_numpy_one(
                    X[ri[:, None], self.W_ext[ww]].reshape(-1, 3), np.repeat(o, N)
                ).reshape(C, N) - self.rW_ext[ww]
                np.minimum.at(best, ri, d.min(1))
                ci, pj = np.nonzero(d < thr)
                if len(ci):
                    rows.append(ri[ci])
                    ks.append(self.Ps + ww[ci, pj] * self.O + o[ci])
                    ds.append(d[ci, pj])
        del lim
        if self.Gls:
            # link pairs
            xr = X[:, self.rep_L]
            dv = xr[:, self.la] - xr[:, self.lb]
            n = np.sqrt(_dot3(dv, dv))
            lbL = n - (self.B_L[self.la] + self.B_L[self.lb])
            if exact:
                np.minimum(best, (n - (self.r_rep_L[self.la] + self.r_rep_L[self.lb])).min(1),
                           out=best)
                ri, gl = np.nonzero(lbL < np.maximum(best, thr)[:, None])
            else:
                ri, gl = np.nonzero(lbL < thr)
            # their cluster pairs
            ch = self.child_pad[gl]
            m = ch >= 0
            ri, gi = np.broadcast_to(ri[:, None], ch.shape)[m], ch[m]
            a, b = self.ga[gi], self.gb[gi]
            dv = X[ri, self.rep[a]] - X[ri, self.rep[b]]
            n = np.sqrt(_dot3(dv, dv))
            if exact:
                np.minimum.at(best, ri, n - (self.r_rep[a] + self.r_rep[b]))
                keep = n - (self.B[a] + self.B[b]) < np.maximum(best, thr)[ri]
            else:
                keep = n - (self.B[a] + self.B[b]) < thr
            # their sphere pairs
            r_, kk = ri[keep], self.self_pad[gi[keep]]  # (C, K)
            if len(r_):
                dv = X[r_[:, None], self.I_ext[kk]] - X[r_[:, None], self.J_ext[kk]]
                d = np.sqrt(_dot3(dv, dv)) - self.rsum_ext[kk]
                np.minimum.at(best, r_, d.min(1))
                ci, pj = np.nonzero(d < thr)
                if len(ci):
                    rows.append(r_[ci])
                    ks.append(kk[ci, pj])
                    ds.append(d[ci, pj])
        e = np.zeros(0, dtype=np.int64)
        if not rows:
            return best, e, e, np.zeros(0)
        rows, ks, ds = np.concatenate(rows), np.concatenate(ks), np.concatenate(ds)
        order = np.argsort(rows, kind="stable")
        return best, rows[order], ks[order], ds[order]

    def min(self, X: np.ndarray) -> np.ndarray:
        """``(R,)`` the least distance [m] (+inf when nothing is checked)."""
        return self.near(X)[0]

    # ------------------------------------------------------------------ link level

    def link_values(self, X: np.ndarray) -> np.ndarray:
        """``(R, G)`` the least sphere distance [m] of every link-level id (a self link pair,
        then a moving link against an obstacle; no broad phase)."""
        R = X.shape[0]
        out = np.full((R, self.G), math.inf)
        if self.Ps:
            diff = X[:, self.I] - X[:, self.J]
            own = np.sqrt(_dot3(diff, diff)) - self.rsum
            out[:, self.sp_link[self.self_starts]] = np.minimum.reduceat(
                own, self.self_starts, 1)
        if self.O and len(self.W):
            w = self.world_values(X).reshape(R, len(self.W), self.O)
            out[:, self.Gls:] = np.minimum.reduceat(w, self.w_starts, 1).reshape(R, -1)
        return out

    def link_of_pairs(self, k: np.ndarray) -> np.ndarray:
        """``(K,)`` the link-level id of sphere pairs ``k``."""
        k = np.asarray(k, dtype=np.int64)
        out = np.empty(len(k), dtype=np.int64)
        s = k < self.Ps
        out[s] = self.sp_link[k[s]]
        kk = k[~s] - self.Ps
        out[~s] = self.Gls + self.W_rank[kk // self.O] * self.O + kk % self.O
        return out

    def describe(self, g: int):
        """Link-level id ``g`` as ``(link a, link b, None)`` or ``(link, None, obstacle
        index)``."""
        if g < self.Gls:
            return self.links[self.la[g]], self.links[self.lb[g]], None
        w, o = divmod(g - self.Gls, self.O)
        return self.links[self.wl[w]], None, o

    def pinned_min(self, X: np.ndarray, pinned: set, fixed: set) -> np.ndarray:
        """``(R,)`` the least distance over the pairs that a target pins: a sphere of a link of
        ``pinned`` (rigid with a frame whose pose is the target) against an obstacle, or
        against a link of ``pinned`` or of ``fixed`` (rigid with the base); +inf when there is
        none."""
        R = X.shape[0]
        out = np.full(R, math.inf)
        if not pinned:
            return out
        link_of = np.array([self.links[li] for li in self.cluster_link])
        pin = np.isin(link_of, list(pinned))
        still = pin | np.isin(link_of, list(fixed))
        g = np.flatnonzero((pin[self.ga] & still[self.gb]) | (still[self.ga] & pin[self.gb]))
        if len(g):
            kk = self.self_pad[g].reshape(-1)
            dv = X[:, self.I_ext[kk]] - X[:, self.J_ext[kk]]
            d = np.sqrt(_dot3(dv, dv)) - self.rsum_ext[kk]
            out = np.minimum(out, d.min(1))
        sphere_pin = np.isin(np.array(self.links)[self.sphere_link], list(pinned))
        if self.O and sphere_pin[self.W].any():
            w = np.flatnonzero(sphere_pin[self.W])
            sd = self.world.signed_distance_numpy(X[:, self.W[w]].reshape(-1, 3))
            d = sd.reshape(R, len(w), self.O) - self.rW[w][None, :, None]
            out = np.minimum(out, d.reshape(R, -1).min(1))
        return out

    # ------------------------------------------------------------------ gradients

    def gradients(self, ri, k, X, P, JA) -> np.ndarray:
        """``(K, dof)`` the gradient in ``q`` of sphere pairs ``k`` of rows ``ri``: a pair's
        distance moves with the unit direction ``u`` between its spheres (or the obstacle's
        gradient), which acts on each sphere's anchor as the wrench ``[u; (x - p_a) x u]``
        against the anchor's Jacobian ``[v; w]``."""
        K = len(ri)
        g = np.zeros((K, JA.shape[-1]))
        self_ = k < self.Ps
        if self_.any():
            r_, kk = ri[self_], k[self_]
            i, j = self.I[kk], self.J[kk]
            diff = X[r_, i] - X[r_, j]
            nrm = np.sqrt(_dot3(diff, diff))[:, None]
            u = diff / np.where(nrm > 0, nrm, 1.0)
            g[self_] = self._pull(r_, i, u, X, P, JA) - self._pull(r_, j, u, X, P, JA)
        if (~self_).any():
            r_, kk = ri[~self_], k[~self_] - self.Ps
            s, o = self.W[kk // self.O], kk % self.O
            x = X[r_, s]
            u = self.world.signed_distance_numpy(x, gradient=True)[1][np.arange(len(o)), o]
            g[~self_] = self._pull(r_, s, u, X, P, JA)
        return g

    def _pull(self, rows, spheres, u, X, P, JA):
        a = self.anchor[spheres]
        return point_pull(u, X[rows, spheres], P[rows, a], JA[rows, a])


class Narrow:
    """The narrow phase of a :class:`PairSet` (:mod:`difik.narrow`): coal's distances between
    the convex hulls of the links' collision elements, and of the obstacles, for the link-level
    ids the spheres put too close. The hulls contain the meshes and the spheres contain them
    too, so the larger of the two distances is still a lower bound of the meshes' own."""

    def __init__(self, kin: "SphereKinematics", pairs: PairSet):
        from .. import narrow

        model = kin.robot.collision
        self.kin, self.pairs = kin, pairs
        self.hulls = narrow.hulls(model)
        self.frames = list(model.anchor_frames)
        self.anchor = [self.frames.index(model.anchor[n]) for n in pairs.links]
        self.anchor_of = {n: a for n, a in zip(pairs.links, self.anchor)}
        obs = [narrow.obstacle_shape(o) for o in pairs.world] if pairs.O else []
        self.obstacles = obs
        # ids the hulls can decide (a point cloud has no shape: its spheres stand)
        self.has = np.ones(pairs.G, dtype=bool)
        for g in range(pairs.Gls, pairs.G):
            self.has[g] = obs[(g - pairs.Gls) % pairs.O] is not None

    def values(self, top: np.ndarray, rows: np.ndarray, ids: np.ndarray, points: bool = False):
        """``(K,)`` the hull distances [m] of link-level ids ``ids`` at rows ``rows`` of the
        anchor poses ``top (R, 12 A)`` (each anchor's ``[R | p]`` row-major, as
        :class:`SphereKinematics` gives them). With ``points``, also the nearest points
        ``p_a, p_b (K, 3)`` (base frame) and the anchors ``a, b (K,)`` of the two links
        (``b = -1`` for an obstacle)."""
        K = len(rows)
        out = np.empty(K)
        p, h = self.pairs, self.hulls
        tf = _AnchorTransforms(top.reshape(len(top), -1, 3, 4))
        if points:
            pa, pb = np.zeros((K, 3)), np.zeros((K, 3))
            ia, ib = np.zeros(K, dtype=np.int64), np.full(K, -1, dtype=np.int64)
        for i, (r, g) in enumerate(zip(rows.tolist(), ids.tolist())):
            a, b, o = p.describe(g)
            Ta = tf(r, self.anchor_of[a])
            if b is not None:
                res = h.link_link(a, b, Ta, tf(r, self.anchor_of[b]), points=points)
            else:
                res = h.link_obstacle(a, self.obstacles[o], Ta, points=points)
            if not points:
                out[i] = res
                continue
            out[i], x, y = res
            if x is not None:
                pa[i], pb[i] = x, y
            ia[i] = self.anchor_of[a]
            if b is not None:
                ib[i] = self.anchor_of[b]
        return (out, pa, pb, ia, ib) if points else out

    def link_values(self, top: np.ndarray, X: np.ndarray, below: float) -> np.ndarray:
        """``(R, G)`` per link-level id the sphere distance, raised to the hull distance where
        the spheres are below ``below`` [m] (and the hulls can decide); ``top`` and ``X`` from
        :meth:`SphereKinematics.poses`."""
        V = self.pairs.link_values(X)
        ri, g = np.nonzero((V < below) & self.has[None, :])
        if len(ri):
            V[ri, g] = np.maximum(V[ri, g], self.values(top, ri, g))
        return V

    def min_full(self, top: np.ndarray, X: np.ndarray, below: float) -> np.ndarray:
        """:meth:`min` from every sphere pair (no broad phase; the reference of the tests)."""
        if not self.pairs.G:
            return np.full(len(X), math.inf)
        return self.link_values(top, X, below).min(1)

    def min(self, top: np.ndarray, X: np.ndarray, below: float) -> np.ndarray:
        """``(R,)`` the least distance [m], the hulls' where the spheres are below ``below``
        (+inf when nothing is checked): per link-level id the spheres' least distance, raised
        to the hulls' where it is below ``below``, and the least of those. Two passes of the
        broad phase (:meth:`PairSet.near`) instead of every sphere pair: the ids below
        ``below`` (raised), then every sphere pair below the least raised value ``m`` of its row,
        whose id was not raised (any id not listed is at least ``below``, and only a pair
        below ``m`` can lower the answer)."""
        p = self.pairs
        R = len(X)
        if not p.G:
            return np.full(R, math.inf)
        _, ri, k, d = p.near(X, below, exact=False)
        out = np.full(R, math.inf)
        uk = np.zeros(0, dtype=np.int64)
        if len(ri):
            key = ri * p.G + p.link_of_pairs(k)
            uk, inv = np.unique(key, return_inverse=True)
            val = np.full(len(uk), math.inf)
            np.minimum.at(val, inv, d)
            r_u, g_u = uk // p.G, uk % p.G
            h = self.has[g_u]
            if h.any():
                val[h] = np.maximum(val[h], self.values(top, r_u[h], g_u[h]))
            np.minimum.at(out, r_u, val)
        top = out[np.isfinite(out)]
        rest = ~np.isfinite(out)  # rows with nothing below `below`: their least distance
        if rest.any():
            out[rest] = p.near(X[rest])[0]
        if len(top):
            _, ri2, k2, d2 = p.near(X, float(top.max()), exact=False)
            if len(ri2):
                fresh = ~np.isin(ri2 * p.G + p.link_of_pairs(k2), uk)
                np.minimum.at(out, ri2[fresh], d2[fresh])
        return out


class _AnchorTransforms:
    """``(row, anchor) -> coal transform`` of poses ``T (R, A, 3 or 4, 4)``, made once each."""

    def __init__(self, T):
        from ..narrow import transform

        self.T, self.transform, self.made = T, transform, {}

    def __call__(self, r: int, a: int):
        key = (r, a)
        t = self.made.get(key)
        if t is None:
            t = self.made[key] = self.transform(self.T[r, a])
        return t


def _narrow(robot, kin, pairs) -> "Narrow | None":
    """The :class:`Narrow` of a :class:`PairSet` (cached on it), None without coal or when
    ``DIFIK_NARROW=0``."""
    import os

    from .. import narrow

    if not narrow.available() or os.environ.get("DIFIK_NARROW", "1") == "0":
        return None
    nar = pairs.__dict__.get("_narrow")
    if nar is None:
        nar = pairs.__dict__["_narrow"] = Narrow(kin, pairs)
    return nar


def point_pull(u, p, origin, JA) -> np.ndarray:
    """``(K, dof)`` the rate of ``u . p`` for points ``p (K, 3)`` rigid with anchors at
    ``origin (K, 3)`` whose Jacobians are ``JA (K, 6, dof)`` (rows ``[v; w]``): the wrench
    ``[u; (p - o) x u]`` against the Jacobian (``u (K, 3)``; written out: ``np.cross`` costs
    several times the six products)."""
    v = p - origin
    f = np.empty((len(u), 6))
    f[:, :3] = u
    f[:, 3] = v[:, 1] * u[:, 2] - v[:, 2] * u[:, 1]
    f[:, 4] = v[:, 2] * u[:, 0] - v[:, 0] * u[:, 2]
    f[:, 5] = v[:, 0] * u[:, 1] - v[:, 1] * u[:, 0]
    return (f[:, None, :] @ JA)[:, 0]


#: Spheres per cluster of the broad phase (a link's spheres are split into groups this size).
CLUSTER = 4


def _clusters(local: np.ndarray, members: np.ndarray) -> list:
    """A link's spheres ``members`` split into about ``len / CLUSTER`` groups of nearby centres
    (k-means from farthest-point seeds; deterministic)."""
    k = max(1, round(len(members) / CLUSTER))
    if len(members) == 0:
        return []
    if k == 1:
        return [members]
    c = local[members]
    seeds = [0]
    for _ in range(k - 1):
        d = np.linalg.norm(c[:, None] - c[seeds][None], axis=-1).min(1)
        seeds.append(int(d.argmax()))
    cent = c[seeds]
    for _ in range(10):
        lab = np.linalg.norm(c[:, None] - cent[None], axis=-1).argmin(1)
        cent = np.array([c[lab == j].mean(0) if (lab == j).any() else cent[j] for j in range(k)])
    return [members[lab == j] for j in range(k) if (lab == j).any()]


def _ball(local, r, members) -> tuple[int, float]:
    """The member sphere whose centre needs the smallest ball around it to hold every member
    sphere, and that ball's radius (the members are rigid together)."""
    c = local[members]
    need = (np.linalg.norm(c[:, None] - c[None], axis=-1) + r[members][None]).max(1)
    k = int(need.argmin())
    return int(members[k]), float(need[k])


def _pad_groups(seg: np.ndarray, G: int, pad: int) -> np.ndarray:
    """``(G, K)`` the members of each group (``seg`` gives each member's group), padded with
    ``pad``."""
    counts = np.bincount(seg, minlength=G) if len(seg) else np.zeros(G, dtype=np.int64)
    out = np.full((G, max(int(counts.max()) if G else 0, 1)), pad, dtype=np.int64)
    for g in range(G):
        m = np.flatnonzero(seg == g)
        out[g, :len(m)] = m
    return out


def _kinematics(robot) -> SphereKinematics:
    """The robot's :class:`SphereKinematics` (cached on it; built from a float64 CPU copy)."""
    cache = robot.data.ik
    kin = cache.get("clearance_spheres")
    if kin is None:
        r64 = robot if (robot.dtype == torch.float64 and robot.device.type == "cpu") else \
            robot.to(torch.float64, "cpu")
        kin = cache["clearance_spheres"] = SphereKinematics(r64, r64.collision)
    return kin


def _pair_set(robot, world, self_collision: bool) -> PairSet:
    """The :class:`PairSet` of a world and the robot's pairs (cached on the robot while the
    world is unchanged)."""
    cache = robot.data.ik
    sets = cache.setdefault("clearance_pairs", {})
    key = (id(world), None if world is None else world._version, bool(self_collision))
    hit = sets.get(key)
    if hit is not None and hit[0] is world:
        return hit[1]
    model = _kinematics(robot).robot.collision
    pairs = tuple(self_pairs(robot, model=model).pairs) if self_collision else ()
    ps = PairSet(model, world, pairs)
    sets[key] = (world, ps)
    while len(sets) > 8:
        sets.pop(next(iter(sets)))
    return ps


def _measure(pairs, nar, kin, margin):
    """``q (k, dof) -> (k,)`` the least distance that ``success`` judges: the spheres', and
    where they are closer than ``margin`` the narrow phase's (when there is one)."""
    def measure(q):
        if not len(q):
            return np.zeros(0)
        top, X = kin.poses(q)
        d = pairs.min(X)
        low = ~(d >= margin)
        if nar is not None and low.any():
            d = d.copy()
            d[low] = nar.min(top[low], X[low], margin)
        return d

    return measure


def measure_function(robot, world, self_collision: bool, margin: float):
    """:func:`_measure` of the robot's pairs with ``world`` (float64 numpy rows)."""
    kin = _kinematics(robot)
    pairs = _pair_set(robot, world, self_collision)
    return _measure(pairs, _narrow(robot, kin, pairs), kin, margin)
