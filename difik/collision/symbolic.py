"""The distances in CasADi SX: the sphere model's centres posed by the symbolic FK of their
anchor frames, the self pairs' and the world's sphere distances, and one smooth lower bound
per checked pair (the hard constraints of :func:`difik.ik.solve_casadi`). The same spheres,
pairs and obstacle fields as the torch distances (:mod:`difik.collision.distances`) and the
CPU ones (:mod:`difik.collision.cpu`); ``tests/test_ik_casadi.py`` pins them together."""

from __future__ import annotations

import numpy as np


def soft_min(ca, v, tau: float):
    """``m - tau log sum exp((m - v_k) / tau)`` with ``m = min v``: a smooth lower bound of
    ``min v`` (within ``tau log len(v)`` of it). The shift ``m`` cancels exactly in value and in
    every derivative (the expression's derivative in ``m`` is identically zero), so the
    non-smooth ``mmin`` only keeps the exponentials <= 1."""
    if v.numel() == 1:
        return v
    m = ca.mmin(v)
    return m - tau * ca.log(ca.sum1(ca.exp((m - v) / tau)))


def sphere_centres(ca, robot64, q):
    """``(3, S)`` SX: the centres of ``robot64.collision``'s spheres at the SX ``q`` (float64
    constants), each posed by its anchor frame's symbolic FK."""
    from ..casadi_kinematics import symbolic_kinematics as sym_fk

    model = robot64.collision
    poses = []
    for a in model.anchor_frames:
        sk = sym_fk(robot64, frame=a, name=f"anchor_{len(poses)}")
        poses.append(ca.Function(f"difik_anchor_{len(poses)}", [sk.q], [sk.p, sk.R])(q))
    local = model._local_np
    anchor = model.sphere_anchor.cpu().numpy()
    return ca.horzcat(*[poses[a][0] + ca.mtimes(poses[a][1], ca.DM(local[i]))
                        for i, a in enumerate(anchor.tolist())])


def clearances(ca, robot64, q, self_pairs, world, tau: float, world_pairs=None):
    """``(g, names)``: per checked link pair (``self_pairs``, then each moving link against each
    obstacle of ``world``) the soft minimum (:func:`soft_min`, length ``tau``) of its sphere
    distances ``|c_i - c_j| - r_i - r_j`` or ``sdf(c_i) - r_i``: SX lower bounds of the
    sphere model's distances, with exact first and second derivatives. ``world_pairs``: the
    ``(link, obstacle)`` pairs to keep (default: all)."""
    model = robot64.collision
    X = sphere_centres(ca, robot64, q)  # (3, S)
    r = model.sphere_radius.cpu().double().numpy()
    link = model.sphere_link.cpu().numpy()
    g, names = [], []
    if self_pairs:  # every sphere pair at once, then a soft minimum per link pair
        I, J, seg = model.self_sphere_pairs(self_pairs)
        D = X[:, I.tolist()] - X[:, J.tolist()]
        d = ca.sqrt(ca.sum1(D * D)) - ca.DM(r[I] + r[J]).T  # (1, pairs)
        for k, pair in enumerate(self_pairs):
            g.append(soft_min(ca, d[0, np.flatnonzero(seg == k).tolist()].T, tau))
            names.append(tuple(pair))
    if world is not None and len(world):
        checked = [n for n in model.links if model.moving[n]]
        W = np.concatenate([np.flatnonzero(link == model.link_index(n)) for n in checked])
        sd = world.signed_distance_casadi(X[:, W.tolist()])  # per obstacle (rows, |W|)
        rW = ca.DM(r[W]).T
        for o, name in zip(sd, world.names):
            o = o - ca.repmat(rW, o.shape[0], 1)
            for n in checked:
                if world_pairs is not None and (n, name) not in world_pairs:
                    continue
                cols = np.flatnonzero(link[W] == model.link_index(n)).tolist()
                g.append(soft_min(ca, ca.vec(o[:, cols]), tau))
                names.append((n, name))
    return g, names
