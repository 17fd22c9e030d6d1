"""Collision-aware IK: clearance as more residuals of the damped least-squares step.

:func:`difik.ik.solve` with ``world=`` or ``self_collision=True`` first solves the targets as
usual (the SX loop or the PyTorch loop), then measures every answer's clearance with the
robot's sphere model (:mod:`difik.collision`, conservative: a positive sphere distance is a true
clearance of the URDF's collision geometry). Where the spheres put a link pair (or a link and an
obstacle) closer than ``margin``, the **narrow phase** (:class:`Narrow`, :mod:`difik.narrow`:
coal on the convex hulls of the collision elements, also conservative and far tighter) measures
that pair again, and the larger value stands (:func:`_measure`; what ``min_distance`` reports and
``success`` requires). Most answers are clear and stand as they are; the ones still closer than
``margin`` go to the penalty loop below.

Each row of the loop minimises the stacked residual ``r(q) = [e(q); w_c v(q)]``: ``e`` the
weighted task error of :func:`difik.ik.solve` and

    v_k(q) = max(0, margin + band - d_k(q))           d_k = a sphere pair's signed distance

one hinge per sphere pair (robot-robot over the self-collision link pairs, robot-obstacle over
the moving links' spheres), active only where the pair is closer than ``margin + band``
(``band`` [m] keeps the exit off the margin; ``w_c`` weighs clearance against the task). A
configuration with ``r = 0`` meets the target and keeps every pair at least ``margin + band``
apart, so the Gauss-Newton iteration on ``r`` (projected onto the joint limits, damping
``mu |r|^2 + floor`` as in the plain loop, a step kept only when it lowers ``|r|^2``) is a
penalty method whose exit is verified: ``success`` is recomputed from the returned ``q``, by FK
for the task and by the sphere model for the clearance, and a target no row clears fails
honestly with the row of least residual. A row that stalls while clear (a pair held between
``margin`` and ``margin + band`` by a target that needs it there) takes steps on the task alone,
each kept only if it lowers the task error and stays ``margin`` clear; a stalled row that is not
clear leaves.

The rows of a target come in two stages (:data:`STAGES`): first the plain answer itself (on
the target already: the loop mostly moves it through the null space and the task's slack) and
the seed table's entries nearest the target, those clear by 1 cm first; then, for the targets
still open, their rows carried on with more of those entries. A target leaves once one of its
rows meets everything.

**Targets out of reach.** Some targets cannot be met with the clearance on difik's model at
all. With the narrow phase (the default on the CPU), the pairs pinned by a pose target are judged
on the hulls once (:func:`_pinned_hulls`): the loop leaves out the ones clear there and skips
targets where one touches. Without it (no coal, ``DIFIK_NARROW=0``), the spheres enclose the
meshes by ~1 cm, so a hand pose a few mm over a table can be clear for the meshes and not for
the spheres, and two cheap proofs on the spheres skip the loop (they fail, with the plain
answer): (1) the spheres rigid with a pose target's frame (a Panda's hand,
fingers and ``panda_link7``) sit where the target puts them, within ``pos_tol + rot_tol |x -
p_frame|`` for any answer within the tolerances: if there they are closer than ``margin`` to an
obstacle, or to a link that stands still with them, by more than twice that, nothing reaches
it (:func:`_pinned_out`); (2) with the frame on its target, the links between the chain's last
two joints (``panda_link6``) are a function of the last joint alone: an interval sweep of its
range rules every value out (:func:`_swept_out`) or leaves the target to the loop.
``IKResult.extra["infeasible"]`` counts them.

**The CPU path** (every robot on the CPU, any dtype: the arithmetic runs in float64): the sphere
centres, the task error and Jacobian, and the sphere anchors' origins and Jacobians of a row are
one CasADi SX function of ``q`` (:class:`SphereKinematics`, from the robot's own constants,
mapped over the rows through its buffer interface as the SX loop does); the distances of every
sphere pair and the gradients of the active ones are numpy (:class:`PairSet`: a pair's
gradient is its unit direction applied as a wrench ``[u; r x u]`` to each sphere's anchor
Jacobian), so a check is one SX call and a few array operations, without autograd. A robot on
CUDA runs :func:`solve_rows` instead, the same loop on the torch sphere model through autograd
(the :class:`difik.ik.Tracker` uses it too, inside its velocity box).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ..collision.cpu import (PairSet, SphereKinematics, _check_margin, _kinematics, _measure,
                            _narrow, _pair_set, point_pull)
from ..jit import Mapped
from ..world import _dot3
from . import lm
from .problem import pack_targets, problem_targets
from .sx_math import task_error
from .clearance_torch import BAND, CLEARANCE_WEIGHT, _solve_torch


# --------------------------------------------------------------------------------------------
# The CPU path: sphere centres and task rows in CasADi SX, distances and the step in numpy
# --------------------------------------------------------------------------------------------


def task_rows(kin, frames, kinds, weights, rot_weight: float) -> "_TaskRows":
    """The :class:`_TaskRows` of a target layout for ``kin`` (a
    :class:`difik.collision.cpu.SphereKinematics`; cached on it): ``frames`` (None: the end
    effector), ``kinds`` "pose" / "position" per frame, ``weights`` per frame."""
    key = (tuple(frames), tuple(kinds), tuple(float(w) for w in weights), float(rot_weight))
    t = kin._tasks.get(key)
    if t is None:
        t = kin._tasks[key] = _TaskRows(kin, *key)
    return t


class _TaskRows:
    """``(q (R, dof), tgt (R, 12 F)) -> e (R, m), J (R, m, dof), X (R, S, 3), P (R, A, 3),
    JA (R, A, 6, dof)``: the weighted task error ``[w (p_t - p); w w_r log(R_t R^T)]`` per frame
    and its Jacobian (the SX loop's rows, ``tgt`` in its layout: ``p_t | R_t`` row-major per
    frame), the sphere centres, the anchors' origins and Jacobians (rows ``[v; w]``)."""

    def __init__(self, kin: "SphereKinematics", frames, kinds, weights, rot_weight):
        from . import sx

        ca, q = kin._ca, kin._q
        self.kin, self.F = kin, len(frames)
        tgt = ca.SX.sym("target", 12 * self.F)
        es, Js = [], []
        self.blocks = []  # (offset, pose?, position weight, rotation weight)
        o = 0
        for i, (f, k, w) in enumerate(zip(frames, kinds, weights)):
            p, R, J = sx.frame_kinematics(kin.robot, kin.robot.ee if f is None else f)(q)
            e, er = task_error(ca, p, R, tgt[12 * i:12 * i + 12], k == "pose")
            es.append(w * e)
            Js.append(w * J[0:3, :])
            if k == "pose":
                es.append(w * rot_weight * er)
                Js.append(w * rot_weight * J[3:6, :])
            self.blocks.append((o, k == "pose", w, w * rot_weight))
            o += 6 if k == "pose" else 3
        self.m = o
        e, J = ca.vertcat(*es), ca.vertcat(*Js)
        out = ca.vertcat(e, ca.vec(J.T), kin._top, kin._JA)
        self._f = Mapped(ca.Function("difik_clearance_rows", [q, tgt], [out]),
                          "clearance_rows")

    def __call__(self, q, tgt):
        kin, m, n = self.kin, self.m, self.kin.n
        out = self._f(q, tgt)
        R = out.shape[0]
        o = 0
        e = out[:, o:o + m]
        o += m
        J = out[:, o:o + m * n].reshape(R, m, n)
        o += m * n
        top = out[:, o:o + 12 * kin.A]
        o += 12 * kin.A
        X = kin.centres(top)
        P = top.reshape(R, kin.A, 3, 4)[:, :, :, 3]
        JA = out[:, o:].reshape(R, kin.A, 6, n)
        self.last_top = top  # the anchors' [R | p] of the last call (the narrow phase's poses)
        self.last_out = (out, m + m * n, m + m * n + 12 * kin.A)  # (and where top, JA start)
        return e, J, X, P, JA

    def within(self, e, pos_tol, rot_tol):
        """``(R,)`` every frame within the tolerances (errors unweighted; a hair inside them,
        so that the final check by FK agrees)."""
        ok = np.ones(len(e), dtype=bool)
        for o, pose, wp, wr in self.blocks:
            ok &= (e[:, o:o + 3] ** 2).sum(-1) <= (wp * pos_tol * (1 - 1e-9)) ** 2
            if pose:
                ok &= (e[:, o + 3:o + 6] ** 2).sum(-1) <= (wr * rot_tol * (1 - 1e-9)) ** 2
        return ok


def _rigid_with(robot, frame) -> set:
    """The collision links rigid with ``frame`` (no coordinate moves them relative to it: the
    links past the last joint of a chain), found numerically over a few configurations (cached
    on the robot)."""
    cache = robot.data.ik
    key = ("clearance_rigid", frame)
    hit = cache.get(key)
    if hit is None:
        kin = _kinematics(robot)
        r64, model = kin.robot, kin.robot.collision
        q = r64.sample(4, torch.Generator().manual_seed(0))
        with torch.no_grad():
            Tf = r64.fk(q, frame=frame)  # (4, 4, 4)
            Ta = r64.fk(q, frame=model.anchor_frames)  # (4, A, 4, 4)
        rel = torch.linalg.solve(Tf[:, None], Ta)  # T_frame_anchor
        still = (rel - rel[:1]).abs().amax((0, 2, 3)) < 1e-9
        hit = {n for n in model.links if bool(still[model.anchor_frames.index(model.anchor[n])])}
        cache[key] = hit
    return hit


def _pose_frames(robot, problem):
    """The frames whose target is a full pose (None: the end effector), their rows of the
    targets' layout."""
    if problem.frames is None:
        return [(robot.ee, 0)] if problem.kind == "pose" and not problem.best[0] else []
    return [(f, i) for i, (f, k, b) in enumerate(zip(problem.frames, problem.kinds,
                                                     problem.best)) if k == "pose" and not b]


def _slack(opt, X, tgt, frames) -> np.ndarray:
    """``(k,)`` how far an answer within the tolerances can have a sphere rigid with a pose
    frame from where an answer ``X (k, S, 3)`` on the target has it: ``pos_tol + rot_tol
    |x - p_frame|`` (twice that between two answers), over every sphere and pose frame."""
    reach = np.zeros(len(X))
    for _, i in frames:
        p_t = tgt[:, 12 * i:12 * i + 3]
        reach = np.maximum(reach, np.linalg.norm(X - p_t[:, None], axis=-1).max(1))
    return opt.pos_tol + opt.rot_tol * (reach + opt.pos_tol) + 1e-9


def _pinned_out(robot, problem, opt, q, tgt, on, kin, pairs, margin) -> np.ndarray:
    """``(k,)``: targets no configuration meets with the clearance because of the spheres
    rigid with a pose target's frame (:func:`_rigid_with`): any answer within the tolerances
    has them within ``slack`` (:func:`_slack`) of where the plain answer ``q (k, dof)`` (on
    the target where ``on``) has them, and there they are closer than ``margin - 2 slack`` to
    an obstacle or to a link that stands still with them (rigid with the frame or the
    base)."""
    frames = _pose_frames(robot, problem)
    out = np.zeros(len(q), dtype=bool)
    if not frames or not on.any():
        return out
    pinned = set()
    for f, _ in frames:
        pinned |= _rigid_with(robot, f)
    X = kin.positions(q)
    fixed = {n for n in pairs.links if not kin.robot.collision.moving[n]}
    slack = _slack(opt, X, tgt, frames)
    return on & (pairs.pinned_min(X, pinned, fixed) + 2 * slack < margin)


def _branches(robot, problem, opt, generator, tgt, q_plain, hold, measure, margin, sample,
              sphere_min):
    """The plain solve of targets ``tgt (k, 12)`` (the SX layout; one frame, a pose or a
    position, not best effort) from :data:`BRANCHES` random starts each: the answers on their
    target that are clear (``measure(q) >= margin``), best first. Returns ``q (k, 1 +
    BRANCH_ROWS, dof)`` (per target the clearest answer, then the next ones as seeds; answers
    off the target rank last) and ``clear (k,)`` whether the first is on its target and clear;
    None for other problems. Coordinates of ``hold`` keep ``q_plain``'s values."""
    from . import numerical

    if problem.frames is not None or problem.best[0]:
        return None
    k, M, dof = len(tgt), BRANCHES, robot.dof
    if problem.R_target is not None:
        T = np.tile(np.eye(4), (k, 1, 1))
        T[:, :3, 3] = tgt[:, :3]
        T[:, :3, :3] = tgt[:, 3:12].reshape(k, 3, 3)
    else:
        T = tgt[:, :3].copy()
    q0 = sample(k * M).reshape(k, M, dof)
    if hold.any():
        q0[:, :, hold] = q_plain[:, None, hold]
    r64 = _kinematics(robot).robot
    res = numerical.solve(r64, torch.from_numpy(np.repeat(T, M, 0)),
                          q0=torch.from_numpy(q0.reshape(k * M, dof)), options=opt,
                          generator=generator)
    q = res.q.numpy().reshape(k, M, dof)
    on = res.success.numpy().reshape(k, M)
    d = np.full((k, M), -np.inf)
    if on.any():  # the spheres first; the hulls for targets with no answer clear on them,
        # their answers clearest first, BRANCH_ASK at a time, until one is clear
        d[on] = sphere_min(q[on])
        ranked = np.argsort(-d, 1, kind="stable")
        for s in range(0, M, BRANCH_ASK):
            need = np.flatnonzero(~(d >= margin).any(1))
            if not len(need):
                break
            cols = ranked[need, s:s + BRANCH_ASK]
            t = np.repeat(need, cols.shape[1])
            c = cols.reshape(-1)
            ask = on[t, c] & (d[t, c] > margin - HULL_ASK)
            if not ask.any():
                continue
            t, c = t[ask], c[ask]
            d[t, c] = measure(q[t, c])
    order = np.argsort(-d, 1, kind="stable")[:, :1 + BRANCH_ROWS]
    q = np.take_along_axis(q, order[..., None], 1)
    clear = np.take_along_axis(d, order[:, :1], 1)[:, 0] >= margin
    return q, clear


def _pinned_hulls(robot, problem, opt, q, tgt, on, kin, pairs, nar, margin, band):
    """:func:`_pinned_out` on the narrow phase: the pinned pairs (a link rigid with a pose
    target's frame against an obstacle or a link that stands still with it) of the plain
    answers ``q (k, dof)`` on their targets (``on``), judged on the hulls where the spheres are
    within ``margin + band + 2 slack``. Returns ``out (k,)`` (a pinned pair closer than
    ``margin - 2 slack``: no answer within the tolerances clears it on difik's model) and
    ``exempt (k, G)`` (pinned pairs clear by ``2 slack`` above ``margin``: every answer on the
    target keeps them clear, so the loop leaves them out)."""
    k = len(q)
    out = np.zeros(k, dtype=bool)
    exempt = np.zeros((k, pairs.G), dtype=bool)
    frames = _pose_frames(robot, problem)
    if not frames or not on.any() or not pairs.G:
        return out, exempt
    pinned = set()
    for f, _ in frames:
        pinned |= _rigid_with(robot, f)
    fixed = {n for n in pairs.links if not kin.robot.collision.moving[n]}
    still = pinned | fixed
    ids = np.zeros(pairs.G, dtype=bool)
    for g in range(pairs.G):
        a, b, _ = pairs.describe(g)
        ids[g] = (a in pinned and (b is None or b in still)) or (b in pinned and a in still)
    if not ids.any():
        return out, exempt
    rows = np.flatnonzero(on)
    top, X = kin.poses(q[rows])
    slack = _slack(opt, X, tgt[rows], frames)
    V = nar.link_values(top, X, margin + band + 2 * float(slack.max()))
    V = np.where(ids[None, :], V, np.inf)
    out[rows] = (V + 2 * slack[:, None] < margin).any(1)
    exempt[rows] = ids[None, :] & (V - 2 * slack[:, None] >= margin)
    return out, exempt


#: The sweep of :func:`_swept_out`: intervals of the last joint's range at the start, and how
#: many times an undecided interval is halved at most.
SWEEP_START, SWEEP_LEVELS = 16, 8


def _swing(robot, frame):
    """The last joint of ``frame``'s chain and the collision links whose pose relative to
    ``frame`` depends on that joint alone while their pose in the base frame does not (the
    links between the chain's last two joints), found numerically (cached): ``(coordinate,
    scale, offset, revolute, P_last, links)`` (the joint takes ``scale q + offset``, ``P_last``
    the chain's constant transform after it), or None."""
    cache = robot.data.ik
    key = ("clearance_swing", frame)
    if key in cache:
        return cache[key]
    kin = _kinematics(robot)
    r64, model = kin.robot, kin.robot.collision
    ch = r64.chain(frame)
    out = None
    if ch.spec is not None and len(ch.coord):
        j = int(ch.coord[-1])
        g = torch.Generator().manual_seed(1)
        q = r64.sample(4, g)
        q2 = r64.sample(4, g)
        q2[:, j] = q[:, j]  # every coordinate but j moved
        q3 = q.clone()
        q3[:, j] = r64.sample(4, g)[:, j]  # j alone moved
        with torch.no_grad():
            def rel(x):
                return torch.linalg.solve(r64.fk(x, frame=frame)[:, None],
                                          r64.fk(x, frame=model.anchor_frames))
            Ta, Ta3 = r64.fk(q, frame=model.anchor_frames), r64.fk(q3, frame=model.anchor_frames)
            only_j = (rel(q) - rel(q2)).abs().amax((0, 2, 3)) < 1e-9
            base_still = (Ta - Ta3).abs().amax((0, 2, 3)) < 1e-9
            moved = (rel(q) - rel(q3)).abs().amax((0, 2, 3)) > 1e-9
        ok = only_j & base_still & moved
        links = [n for n in model.links if bool(ok[model.anchor_frames.index(model.anchor[n])])]
        if links:
            out = (j, float(ch.scale[-1]), float(ch.offset[-1]), bool(ch.spec.is_revolute[-1]),
                   np.asarray(ch.spec.P[-1], dtype=np.float64), links)
    cache[key] = out
    return out


def _swept_out(robot, problem, opt, q, tgt, kin, pairs, margin) -> np.ndarray:
    """``(k,)``: pose targets ``T_t (k, 4, 4)`` of ``frame`` that no configuration meets with
    the clearance because of the links its chain's last joint swings about it
    (:func:`_swing`). With the frame on its target those links' spheres are a function of the
    joint's value alone (``T_t P_last^-1 Z(theta)^-1 T_pre^-1 x``, ``Z`` the joint's motion
    along its z axis, ``T_pre`` the joint's frame); the joint's range is cut into intervals,
    and an interval is ruled out when at its middle a swung sphere is closer than ``margin``
    to an obstacle or to a sphere of ``still`` (rigid with the frame or the base) by more than
    the sphere can move within the interval (``rho w / 2``, ``rho`` its distance from the axis)
    and the tolerances' ``slack``; an undecided interval is halved, up to
    :data:`SWEEP_LEVELS` times. Every interval ruled out: the target is out of reach.
    ``q (k, dof)`` are configurations on the targets ``tgt (k, 12)`` (the layout of
    :func:`_target_rows`)."""
    k = len(q)
    out = np.zeros(k, dtype=bool)
    frames = _pose_frames(robot, problem)
    if problem.frames is not None or not frames or k == 0:
        return out
    frame = robot.ee
    sw = _swing(robot, frame)
    if sw is None:
        return out
    X = kin.positions(q)
    slack = _slack(opt, X, tgt, frames)
    T_t = np.zeros((k, 4, 4))
    T_t[:, :3, 3] = tgt[:, :3]
    T_t[:, :3, :3] = tgt[:, 3:12].reshape(k, 3, 3)
    T_t[:, 3, 3] = 1.0
    still = _rigid_with(robot, frame) | {n for n in pairs.links
                                          if not kin.robot.collision.moving[n]}
    j, scale, offset, revolute, P_last, links = sw
    r64, model = kin.robot, kin.robot.collision
    lo, hi = float(r64.lower[j]), float(r64.upper[j])
    if not (math.isfinite(lo) and math.isfinite(hi)):
        lo, hi = -math.pi, math.pi
    link_of = model.sphere_link.cpu().numpy()
    r = model.sphere_radius.cpu().double().numpy()
    swung = np.flatnonzero(np.isin(link_of, [pairs.links.index(n) for n in links]))
    still_idx = np.flatnonzero(np.isin(link_of, [pairs.links.index(n) for n in still]))
    sel = (np.isin(pairs.I, swung) & np.isin(pairs.J, still_idx)) | \
        (np.isin(pairs.J, swung) & np.isin(pairs.I, still_idx))
    I, J, rs = pairs.I[sel], pairs.J[sel], pairs.rsum[sel]
    where = {s_: i for i, s_ in enumerate(swung.tolist())}
    a_sw = np.isin(I, swung)
    sw_end = np.where(a_sw, I, J)
    st_end = np.where(a_sw, J, I)
    sw_col = np.array([where[s_] for s_ in sw_end.tolist()], dtype=np.int64)
    in_w = np.isin(swung, pairs.W)
    # the swung spheres in the joint's own frame, fixed: T_pre^-1 x with T_pre = T_f(q)
    # P_last^-1 Z(theta_q)^-1
    with torch.no_grad():
        Tf = r64.fk(torch.from_numpy(q), frame=frame).numpy()  # (k, 4, 4)
    P_inv = np.linalg.inv(P_last)
    th_q = scale * q[:, j] + offset

    def Z(th):  # (..., 4, 4) the joint's motion
        T = np.zeros((*np.shape(th), 4, 4))
        T[..., :, :] = np.eye(4)
        if revolute:
            c, s_ = np.cos(th), np.sin(th)
            T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s_, s_, c
        else:
            T[..., 2, 3] = th
        return T

    T_pre = Tf @ P_inv @ np.linalg.inv(Z(th_q))
    Y = np.einsum("kij,ksj->ksi", np.linalg.inv(T_pre)[:, :3, :3], X[:, swung]) + \
        np.linalg.inv(T_pre)[:, None, :3, 3]  # (k, n1, 3)
    A = T_t @ P_inv  # (k, 4, 4)
    rho = np.linalg.norm(Y[..., :2], axis=-1).max(1) if revolute else np.zeros(k)
    # intervals (target, centre, width) still open
    width = (hi - lo) / SWEEP_START
    tb = np.repeat(np.arange(k), SWEEP_START)
    c = np.tile(lo + width * (np.arange(SWEEP_START) + 0.5), k)
    alive = np.ones(k, dtype=bool)  # no interval found that may hold an answer
    for level in range(SWEEP_LEVELS + 1):
        if not len(tb):
            break
        M = A[tb] @ np.linalg.inv(Z(scale * c + offset))  # (n, 4, 4)
        Xs = np.einsum("nij,nsj->nsi", M[:, :3, :3], Y[tb]) + M[:, None, :3, 3]  # (n, n1, 3)
        d = np.full(len(tb), math.inf)
        if pairs.O and in_w.any():
            sd = pairs.world.signed_distance_numpy(Xs[:, in_w].reshape(-1, 3))
            sd = sd.reshape(len(tb), -1, pairs.O) - r[swung[in_w]][None, :, None]
            d = np.minimum(d, sd.reshape(len(tb), -1).min(1))
        if len(I):
            dv = Xs[:, sw_col] - X[tb][:, st_end]
            d = np.minimum(d, (np.sqrt(_dot3(dv, dv)) - rs).min(1))
        move = (rho[tb] * abs(scale) * width / 2) if revolute else abs(scale) * width / 2
        ruled_out = d + move + 3 * slack[tb] < margin
        undecided = ~ruled_out
        # a middle that is clear itself no halving rules out: its target may be reachable
        hopeful = d + 3 * slack[tb] >= margin
        alive[tb[hopeful]] = False
        if level == SWEEP_LEVELS:
            alive[tb[undecided]] = False
            break
        undecided &= alive[tb]
        tb, c = tb[undecided], c[undecided]
        width /= 2
        tb, c = np.repeat(tb, 2), (c[:, None] + np.array([-width / 2, width / 2])).reshape(-1)
    return alive


#: The penalty loop's stages for a target whose plain answer is too close: seed-table entries
#: added per target (the clear ones near the target first) and the stage's iterations. The
#: plain answer is the first row; a target leaves once one of its rows meets everything, and
#: the next stage carries on the open targets' rows with more seeds (after the sweep of
#: :func:`_swept_out`, which takes out targets shown to be out of reach).
STAGES = ((3, 10), (8, 16))
#: Seed-table entries nearest each target whose clearance is measured to pick the seeds from.
TABLE_CANDIDATES = 12
#: A row that lowered its cost by less than this fraction for PATIENCE steps in a row is stalled:
#: it tries the task alone (if it is clear), then leaves.
PROGRESS, PATIENCE = 1e-3, 5
#: A row on its target whose spheres are within this of ``margin`` [m] asks the narrow phase
#: whether its hulls are clear (the spheres stick out of the Panda's meshes by 1-2 cm).
HULL_ASK = 0.03
#: From this stage on (0: the first), the loop's hinges of a link pair the hulls can decide are
#: the hulls' own distance, with its gradient from the nearest points, where they are apart
#: (:meth:`_Repair._hulls`); before it, the spheres' (cheaper, and most targets end there).
HULL_STAGE = 1
#: Before this stage, the targets still open get :data:`BRANCHES` plain solves from random
#: starts (other IK branches: an answer among them may be clear as it is), and the clearest of
#: them join the loop's rows (:func:`_branches`; the CPU path with the narrow phase).
BRANCH_STAGE, BRANCHES, BRANCH_ROWS = 1, 16, 3
#: A target whose branch answers are all too close on the spheres has them judged on the hulls
#: this many at a time, clearest first, until one is clear (the hulls cost ~0.1 ms a pair).
BRANCH_ASK = 4


class _Repair:
    """The penalty loop of the CPU path over rows of several targets (see the module docs)."""

    def __init__(self, task: _TaskRows, pairs: PairSet, opt, margin, band, weight, lower,
                 upper):
        self.task, self.pairs, self.opt = task, pairs, opt
        self.margin, self.thr, self.w2 = margin, margin + band, weight * weight
        self.lower, self.upper = lower, upper
        self.floor = math.sqrt(np.finfo(np.float64).eps) * 1e-2
        self.measure = None  # the narrow phase's judge of rows on the target (or None)
        self.nar = None  # the narrow phase (Narrow), whose hulls stand in for their spheres

    def evaluate(self, q, tgt, exempt=None):
        """Per row: task cost, hinge cost, their normal-equation pieces ``(H, b)`` each, the
        task error and the least distance (over the pairs not ``exempt (R, G)``)."""
        e, J, X, P, JA = self.task(q, tgt)
        dmin, ri, k, d = self.pairs.near(X, self.thr, exact=False)  # exact below thr
        if exempt is not None and len(ri):
            keep = ~exempt[ri, self.pairs.link_of_pairs(k)]
            if not keep.all():
                ri, k, d = ri[keep], k[keep], d[keep]
                dmin = np.full(len(q), self.thr)
                np.minimum.at(dmin, ri, d)
        hull = None
        if self.nar is not None and len(ri):  # the hulls stand in for their spheres
            ri, k, d, dmin, hull = self._hulls(ri, k, d, X, P, JA)
        R, n = q.shape
        Hh = np.zeros((R, n, n))
        bh = np.zeros((R, n))
        ch = np.zeros(R)
        c = self.pairs.compiled()
        if len(ri) and c is not None:  # in C (difik.collision.cnear), the hull pairs (k = -1) here
            out, o_top, o_JA = self.task.last_out
            c.hinges(ri, k, d, self.thr, X, out, o_top, o_JA, n, Hh, bh, ch)
            if hull is not None:
                places, g = hull
                r_, vv = ri[places], self.thr - d[places]
                np.add.at(Hh, r_, g[:, :, None] * g[:, None, :])
                np.add.at(bh, r_, g * vv[:, None])
                np.add.at(ch, r_, vv * vv)
        elif len(ri):
            g = self.pairs.gradients(ri, k, X, P, JA)
            if hull is not None:  # (k = -1: a hull pair, its gradient from its nearest points)
                g[hull[0]] = hull[1]
            vv = self.thr - d
            starts = np.flatnonzero(np.r_[True, ri[1:] != ri[:-1]])
            rows = ri[starts]
            Hh[rows] = np.add.reduceat(g[:, :, None] * g[:, None, :], starts, 0)
            bh[rows] = np.add.reduceat(g * vv[:, None], starts, 0)
            ch[rows] = np.add.reduceat(vv * vv, starts)
        Jt = J.transpose(0, 2, 1)
        Ht = Jt @ J
        bt = (Jt @ e[:, :, None])[:, :, 0]
        ct = (e * e).sum(1)
        return [ct, ch, Ht, Hh, bt, bh, e, dmin]

    def _hulls(self, ri, k, d, X, P, JA):
        """Replace the sphere pairs of every (row, link-level id) the hulls can decide by one
        pair on the hulls (:class:`Narrow`) where the hulls are apart: its distance, and its
        gradient from the nearest points (each a point of its link's anchor, the direction
        between them as in :meth:`PairSet._pull`). Where the hulls touch, the spheres stay
        (they push the links apart). Returns the new ``(ri, k, d)`` (hull pairs with ``k =
        -1``), the least distance per row and ``(places, gradients)`` of the hull pairs."""
        pairs, nar = self.pairs, self.nar
        g = pairs.link_of_pairs(k)
        cand = nar.has[g]
        R = X.shape[0]
        dmin = np.full(R, self.thr)
        if not cand.any():
            np.minimum.at(dmin, ri, d)
            return ri, k, d, dmin, None
        key = ri[cand] * pairs.G + g[cand]
        uk = np.unique(key)
        r_u = uk // pairs.G
        dh, pa, pb, ia, ib = nar.values(self.task.last_top, r_u, uk % pairs.G, points=True)
        apart = dh > 1e-9
        grad = np.zeros((len(uk), JA.shape[-1]))
        if apart.any():
            r, a, b = r_u[apart], ia[apart], ib[apart]
            u = (pa[apart] - pb[apart]) / dh[apart, None]  # moving p_a along u opens the gap
            gr = point_pull(u, pa[apart], P[r, a], JA[r, a])
            two = b >= 0  # a link pair: p_b moves with its own link
            gr[two] -= point_pull(u[two], pb[apart][two], P[r[two], b[two]],
                                  JA[r[two], b[two]])
            grad[apart] = gr
        decided = np.zeros(len(ri), dtype=bool)
        pos = np.searchsorted(uk, key)
        decided[np.flatnonzero(cand)[apart[pos]]] = True
        ri_s, k_s, d_s = ri[~decided], k[~decided], d[~decided]
        act = apart & (dh < self.thr)  # the hull pairs whose hinge is active
        ri_h = uk[act] // pairs.G
        ri = np.concatenate([ri_s, ri_h])
        k = np.concatenate([k_s, np.full(len(ri_h), -1, dtype=np.int64)])
        d = np.concatenate([d_s, dh[act]])
        order = np.argsort(ri, kind="stable")
        ri, k, d = ri[order], k[order], d[order]
        np.minimum.at(dmin, ri, d)
        places = np.flatnonzero(order >= len(ri_s))  # where the hull pairs went
        return ri, k, d, dmin, (places, grad[act][order[places] - len(ri_s)])

    def run(self, q, tgt, pid, iterations, exempt=None):
        """Rows ``q (R, dof)`` with targets ``tgt (R, 12 F)`` of targets ``pid (R,)``: returns
        ``q (R, dof)``, ``ok (R,)`` and the penalty cost ``(R,)`` of each row's last point.
        ``exempt (R, G)``: the link-level ids each row leaves out (judged elsewhere)."""
        opt, w2 = self.opt, self.w2
        R, n = q.shape
        q = q.copy()
        q_out, ok_out, cost_out = q.copy(), np.zeros(R, dtype=bool), np.full(R, np.inf)
        live = np.arange(R)
        st = self.evaluate(q, tgt, exempt)
        mu = np.full(R, float(opt.damping))
        slow = np.zeros(R, dtype=np.int64)
        polish = np.zeros(R, dtype=bool)  # the task alone, kept clear
        lo, hi = self.lower, self.upper
        for it in range(iterations + 1):
            ct, ch, Ht, Hh, bt, bh, e, dmin = st
            cost = np.where(polish, ct, ct + w2 * ch)
            on = self.task.within(e, opt.pos_tol, opt.rot_tol)
            done = on & (dmin >= self.margin)
            if self.measure is not None:  # on the target and near: clear for the hulls?
                ask = np.flatnonzero(on & ~done & (dmin > self.margin - HULL_ASK))
                if len(ask):
                    done[ask] = self.measure(q[ask]) >= self.margin
            q_out[live], cost_out[live] = q, ct + w2 * ch
            ok_out[live[done]] = True
            leave = np.isin(pid[live], pid[live[done]]) | (slow >= PATIENCE) & polish
            # a stalled row that is clear tries the task alone; one that is not leaves
            stalled = (slow >= PATIENCE) & ~polish
            go_polish = stalled & (dmin >= self.margin)
            leave |= stalled & ~go_polish
            polish = polish | go_polish
            slow[go_polish] = 0
            if it == iterations or leave.all():
                break
            if leave.any():
                keep = ~leave
                live, q, mu, slow, polish = live[keep], q[keep], mu[keep], slow[keep], polish[keep]
                st = [a[keep] for a in st]
                ct, ch, Ht, Hh, bt, bh, e, dmin = st
                cost = cost[keep]
            pm = polish[:, None, None]
            H = np.where(pm, Ht, Ht + w2 * Hh)
            b = np.where(polish[:, None], bt, bt + w2 * bh)
            lam = mu * cost + self.floor
            dq = lm.step_normal(H, b, lam, q, lo, hi, opt.max_step)
            q_c = np.minimum(np.maximum(q + dq, lo), hi)
            sc = self.evaluate(q_c, tgt[live], None if exempt is None else exempt[live])
            cost_c = np.where(polish, sc[0], sc[0] + w2 * sc[1])
            acc = cost_c < cost
            acc &= ~polish | (sc[7] >= self.margin)
            q = np.where(acc[:, None], q_c, q)
            st = [np.where(acc.reshape(-1, *([1] * (a.ndim - 1))), c, a) for a, c in zip(st, sc)]
            gain = np.where(acc, cost - cost_c, 0.0)
            slow = np.where(gain > PROGRESS * cost, 0, slow + 1)
            mu = lm.damping_update(acc, mu)
        ct, ch = st[0], st[1]
        q_out[live], cost_out[live] = q, ct + w2 * ch
        return q_out, ok_out, cost_out


def _table_seeds(robot, problem, bad, tgt_bad, kin, pairs, margin, count):
    """``(k, count, dof)`` seed-table entries near each target of ``bad`` (float64 numpy):
    of the :data:`TABLE_CANDIDATES` nearest, the ones clear by 1 cm above ``margin`` first
    (nearest first), then the others (nearest first); None when the robot has no table."""
    from .seeds import fk_function, frames_table, seed_table

    k = len(bad)
    try:
        if problem.frames is None:
            table = seed_table(robot, fk_function(robot))
            R_t = None if problem.R_target is None else tgt_bad[:, 3:12].reshape(k, 3, 3)
            near = table.nearest(np.ascontiguousarray(tgt_bad[:, :3]), R_t, TABLE_CANDIDATES)
        else:
            near = frames_table(robot, problem.frames, problem.kinds).nearest_rows(
                tgt_bad, TABLE_CANDIDATES)
    except Exception:  # no table for this robot: random seeds only
        return None
    C = near.shape[1]
    lim = margin + 0.01
    d = pairs.near(kin.positions(near.reshape(-1, near.shape[-1])), lim, exact=False)[0]
    key = np.where(d.reshape(k, C) >= lim, 0, C) + np.arange(C)[None, :]
    order = np.argsort(key, 1)[:, :count]
    return np.take_along_axis(near, order[..., None], 1)


def _target_rows(problem, idx):
    """``(k, 12 F)`` the targets ``idx`` in the packed layout (:func:`pack_targets`), the
    frames, their kinds for the penalty loop (a best-effort pose is a position there) and
    weights."""
    tgt = pack_targets([t[idx] for t in problem_targets(problem)])
    if problem.frames is None:
        pose = problem.R_target is not None and not problem.best[0]
        return tgt, [None], ["pose" if pose else "position"], [1.0]
    kinds = ["position" if k == "position" or b else "pose"
             for k, b in zip(problem.kinds, problem.best)]
    return tgt, list(problem.frames), kinds, list(problem.weights)


def _repair(robot, problem, opt, generator, q, bad, kin, pairs, margin, band, weight,
            nar=None):
    """The penalty loop for targets ``bad`` (indices into ``q (N, dof)``, the plain answers):
    returns their new rows ``(k, dof)``, whether each met everything, and which were shown to
    be out of reach (module docs). With a narrow phase ``nar`` (:class:`Narrow`) the pinned
    pairs are judged on the hulls once (exempt from the loop where they are clear) and the
    sphere sweep is not used (it is a proof on the spheres alone)."""
    from .seeds import sampler

    k, dof = len(bad), robot.dof
    tgt_all, frames, kinds, weights = _target_rows(problem, bad)
    task = task_rows(kin, frames, kinds, weights, opt.rot_weight)
    lower = kin.robot.lower.cpu().numpy()
    upper = kin.robot.upper.cpu().numpy()
    best_q = q[bad].copy()
    ok = np.zeros(k, dtype=bool)
    # the plain answers on their targets whose pinned spheres collide: out of reach
    e = task(best_q, tgt_all)[0]
    on = task.within(e, opt.pos_tol, opt.rot_tol)
    exempt = None
    if nar is None:
        out = _pinned_out(robot, problem, opt, best_q, tgt_all, on, kin, pairs, margin)
    else:
        out, exempt = _pinned_hulls(robot, problem, opt, best_q, tgt_all, on, kin, pairs, nar,
                                    margin, band)
    open_ = np.flatnonzero(~out)
    if not len(open_):
        return best_q, ok, out
    from .numerical import unused_coordinates

    # coordinates that move no target start where the plain answer holds them (q0, q_ref or
    # the neutral posture) in every row, and move only as far as clearance asks (no task
    # row pulls on them; a two-hand solve moves a finger off the other finger, not the feet)
    hold = unused_coordinates(robot, problem.frames)
    loop = _Repair(task, pairs, opt, margin, band, weight, lower, upper)
    measure = _measure(pairs, nar, kin, margin)
    if nar is not None:
        loop.measure = measure
    sample = sampler(kin.robot, generator, lower, upper)
    n_table = sum(st[0] for st in STAGES)
    table = _table_seeds(robot, problem, open_, tgt_all[open_], kin, pairs, margin, n_table)
    if table is None:
        table = sample(len(open_) * n_table).reshape(len(open_), n_table, dof)
    elif table.shape[1] < n_table:  # the later stages past the table's candidates: random
        more = n_table - table.shape[1]
        table = np.concatenate([table, sample(len(open_) * more).reshape(len(open_), more, dof)],
                               1)
    if hold.any():  # the seeds keep the held coordinates where the plain answers have them
        table[:, :, hold] = best_q[open_][:, None, hold]
    where = np.full(k, -1, dtype=np.int64)
    where[open_] = np.arange(len(open_))
    rows = best_q[open_][:, None]  # the rows carried into the next stage, per open target
    used = 0
    for s_, (n_new, iterations) in enumerate(STAGES):
        if nar is not None:  # the hull hinges from HULL_STAGE on (they cost ~0.1 ms a pair)
            loop.nar = nar if s_ >= HULL_STAGE else None
        if s_ == 1 and nar is None:  # targets the first stage left open that a sweep shows
            # out of reach
            sw = np.zeros(len(open_), dtype=bool)
            at = np.flatnonzero(on[open_])  # (its premise: the plain answer on the target)
            sw[at] = _swept_out(robot, problem, opt, q[bad][open_[at]], tgt_all[open_[at]],
                                kin, pairs, margin)
            out[open_[sw]] = True
            rows, open_ = rows[~sw], open_[~sw]
        if not len(open_):
            break
        if s_ == BRANCH_STAGE and nar is not None:  # other IK branches of the plain solve
            br = _branches(robot, problem, opt, generator, tgt_all[open_], best_q[open_], hold,
                           measure, margin, sample, lambda q: pairs.min(kin.positions(q)))
            if br is not None:
                q_b, clear_b = br
                best_q[open_[clear_b]] = q_b[clear_b, 0]
                ok[open_[clear_b]] = True
                rows = np.concatenate([rows, q_b[:, 1:]], 1)[~clear_b]
                open_ = open_[~clear_b]
                if not len(open_):
                    break
        rows = np.concatenate([rows, table[where[open_], used:used + n_new]], 1)
        used += n_new
        S = rows.shape[1]
        pid = np.repeat(open_, S)
        q_r, ok_r, cost_r = loop.run(rows.reshape(-1, dof), tgt_all[pid], pid, iterations,
                                     None if exempt is None else exempt[pid])
        q_r, ok_r, cost_r = (a.reshape(len(open_), S, *a.shape[1:]) for a in (q_r, ok_r, cost_r))
        # per target: a row that met everything (least cost), else the least cost
        rank = np.where(ok_r, -1.0 / (1.0 + cost_r), cost_r)
        j = rank.argmin(1)
        ar = np.arange(len(open_))
        best_q[open_] = q_r[ar, j]
        done = ok_r[ar, j]
        if nar is not None and not done.all():  # on the target, and clear for the hulls?
            t = np.flatnonzero(~done)
            e_t = task(best_q[open_[t]], tgt_all[open_[t]])[0]
            t = t[task.within(e_t, opt.pos_tol, opt.rot_tol)]
            if len(t):
                done[t] = measure(best_q[open_[t]]) >= margin
        ok[open_[done]] = True
        rows, open_ = q_r[~done], open_[~done]
    return best_q, ok, out


def solve(robot, target, q0, q_ref, opt, generator, *, kind, rotation, weights, world,
          self_collision, margin, t_start):
    """:func:`difik.ik.solve` with clearance: the plain solve, the answers' clearance measured
    on the sphere model, then the penalty loop for the answers closer than ``margin`` (see the
    module docs)."""

    from ..errors import InputTypeError, InvalidArgumentError
    from . import numerical
    from .result import IKResult, evaluate

    margin = _check_margin(margin)
    if world is not None:
        from ..collision import World

        if not isinstance(world, World):
            raise InputTypeError(f"world must be a difik.World, got {type(world).__name__}")
    if not isinstance(self_collision, bool):
        raise InputTypeError(f"self_collision must be a bool, got {self_collision!r}")
    from ..collision import check_request

    check_request(robot, world, self_collision, margin)
    grads = [t for t in (target.values() if isinstance(target, dict) else [target])
             if isinstance(t, torch.Tensor) and t.requires_grad] + [
        t for t in (q_ref,) if isinstance(t, torch.Tensor) and t.requires_grad]
    if grads and torch.is_grad_enabled():
        raise InvalidArgumentError("gradients through the collision-aware solve are not "
                                   "implemented: pass targets that do not require grad (or "
                                   "solve without world=/self_collision=)")
    if robot.device.type != "cpu":
        return _solve_torch(robot, target, q0, q_ref, opt, generator, kind=kind,
                            rotation=rotation, weights=weights, world=world,
                            self_collision=self_collision, margin=margin, t_start=t_start)
    problem = None
    plain = numerical._solve_plain(robot, target, q0, q_ref, opt, generator, kind, rotation,
                                 weights, t_start)
    if plain is None:
        problem = numerical.build_problem(robot, target, q0, q_ref=q_ref, kind=kind,
                                          rotation=rotation, weights=weights)
        plain = numerical.solve_problem(robot, problem, opt, generator, t_start)
        numerical._hold_unused(robot, plain, problem.seeds[:, 0] if problem.seeds.shape[1]
                               else None, frames=problem.frames, batch=problem.batch)
        batch = tuple(problem.batch)
    else:  # (its unused coordinates held already)
        batch = tuple(plain.success.shape)
    dof = robot.dof
    kin = _kinematics(robot)
    pairs = _pair_set(robot, world, self_collision)
    q = plain.q.detach().reshape(-1, dof).cpu().double().numpy()
    N = q.shape[0]
    frames = list(target.keys()) if isinstance(target, dict) else None
    q = _clear_hold(robot, frames, q, pairs, margin)
    nar = _narrow(robot, kin, pairs)
    measure = _measure(pairs, nar, kin, margin)
    dmin = pairs.min(kin.positions(q)) if N else np.zeros(0)
    bad = np.flatnonzero(~(dmin >= margin))
    n_close, repaired, n_hopeless = len(bad), 0, 0
    if len(bad) and nar is not None:  # the hulls clear some of what the spheres do not
        dmin = dmin.copy()
        dmin[bad] = measure(q[bad])
        bad = bad[~(dmin[bad] >= margin)]
    if len(bad):
        if problem is None:
            problem = numerical.build_problem(robot, target, q0, q_ref=q_ref, kind=kind,
                                              rotation=rotation, weights=weights)
        q_new, ok, hopeless = _repair(robot, problem, opt, generator, q, bad, kin, pairs,
                                      margin, BAND, CLEARANCE_WEIGHT, nar)
        n_hopeless = int(hopeless.sum())
        q = q.copy()
        q[bad] = q_new
        dmin = dmin.copy()
        dmin[bad] = measure(q_new)  # measured on the returned q
        q_out = torch.as_tensor(q, dtype=robot.dtype).reshape(*batch, dof)
        if robot.dtype != torch.float64:  # measured on the q returned, in its dtype
            dmin[bad] = measure(q_out.reshape(-1, dof)[bad].double().numpy())
        pos_err, rot_err, success = evaluate(
            robot, problem.target, problem.kind, q_out, opt.pos_tol, opt.rot_tol,
            frames=problem.frames, kinds=problem.kinds, best=problem.best)
        repaired = int((success.reshape(-1)[torch.from_numpy(bad)].numpy()
                        & (dmin[bad] >= margin)).sum())
    else:  # the plain answers stand: their flags were recomputed by the plain solve
        q_out = plain.q
        pos_err, rot_err, success = plain.pos_err, plain.rot_err, plain.success
    dmin = np.asarray(dmin, dtype=np.float64).reshape(batch)
    clear = torch.from_numpy(np.asarray(dmin >= margin))  # judged in float64
    dmin_t = torch.from_numpy(dmin)
    if robot.dtype != torch.float64:
        dmin_t = dmin_t.to(robot.dtype)
    extra = dict(plain.extra)
    extra.update(in_collision_before=n_close, repaired=repaired, infeasible=n_hopeless)
    return IKResult(q=q_out, success=success & clear, pos_err=pos_err,
                    rot_err=rot_err, iterations=plain.iterations, pos_tol=opt.pos_tol,
                    rot_tol=opt.rot_tol, time_s=time.perf_counter() - t_start, extra=extra,
                    min_distance=dmin_t)


#: Values per coordinate the clear hold tries (:func:`_clear_hold`), and the largest group.
HOLD_GRID, HOLD_MAX_COORDS = 65, 2


def _internal_groups(robot, frames, pairs: "PairSet") -> list:
    """The self pairs whose two links move relative to each other only through coordinates
    that move no target (a gripper's fingers against each other): ``[(coords, pair names)]``,
    grouped by those coordinates (at most :data:`HOLD_MAX_COORDS` of them)."""
    from . import numerical

    unused = numerical.unused_coordinates(robot, frames)
    if not unused.any() or not pairs.Gls:
        return []
    model, t = robot.collision, robot.tree
    path = {}
    groups: dict = {}
    for a, b in pairs.self_names:
        for n in (a, b):
            if n not in path:
                path[n] = set(t.joint_path(t.frame_names.index(model.anchor[n])))
        coords = frozenset(int(t.joint_coord[j]) for j in path[a] ^ path[b])
        if coords and len(coords) <= HOLD_MAX_COORDS and all(unused[c] for c in coords):
            groups.setdefault(coords, []).append((a, b))
    return [(np.array(sorted(c)), tuple(p)) for c, p in groups.items()]


def _clear_hold(robot, frames, q: np.ndarray, pairs: "PairSet", margin: float) -> np.ndarray:
    """``q`` with the coordinates that move no target changed where they alone put two links
    closer than ``margin`` (the fingers of a closed gripper, on the spheres): set to the values
    nearest the held ones that clear those pairs on the spheres by ``margin + 1 mm``, found
    once per robot, targets' frames, pairs and margin on a grid of the group's range. Such
    pairs depend on nothing else, so the targets' errors are unchanged and the repair loop
    does not have to open every answer's gripper itself."""
    from .. import collision

    if not len(q):
        return q
    cache = robot.data.ik.setdefault("clear_hold", {})
    key = (tuple(frames) if frames is not None else None, id(pairs), float(margin))
    plan = cache.get(key)
    if plan is None:
        plan = []
        lo, hi = robot.lower.cpu().double().numpy(), robot.upper.cpu().double().numpy()
        for coords, names in _internal_groups(robot, frames, pairs):
            axes = np.meshgrid(*[np.linspace(lo[c], hi[c], HOLD_GRID) for c in coords],
                               indexing="ij")
            grid = np.stack([a.ravel() for a in axes], -1)
            Q = np.repeat(q[:1], len(grid), 0)
            Q[:, coords] = grid
            d = collision.distances(robot, torch.as_tensor(Q, dtype=robot.dtype),
                                    self_collision=list(names)).min
            plan.append((coords, names, grid[d.cpu().double().numpy() >= margin + 1e-3]))
        cache[key] = plan
        while len(cache) > 16:
            cache.pop(next(iter(cache)))
    if not plan:
        return q
    out = None
    for coords, names, clear in plan:
        if not len(clear):
            continue
        d = collision.distances(robot, torch.as_tensor(q, dtype=robot.dtype),
                                self_collision=list(names)).min.cpu().double().numpy()
        rows = np.flatnonzero(~(d >= margin))
        if not len(rows):
            continue
        out = q.copy() if out is None else out
        gap = ((q[rows][:, None, coords] - clear[None]) ** 2).sum(-1)
        out[np.ix_(rows, coords)] = clear[gap.argmin(1)]
    return q if out is None else out
