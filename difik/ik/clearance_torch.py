"""The collision-aware solve on the torch sphere model (autograd): the penalty loop of a robot
off the CPU (CUDA), which :func:`difik.ik.clearance.solve` hands over to, and the rows the
:class:`difik.ik.Tracker` repairs inside its velocity box. Judged by the same verdict as the CPU
path (:func:`difik.collision.cpu.measure_function`). The method is described in
:mod:`difik.ik.clearance`."""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ..collision.cpu import measure_function
from ..collision.distances import distance_function
from . import lm, numerical
from .result import IKResult, evaluate

#: Default weight of the clearance row [task units per m] and the band above the margin [m].
CLEARANCE_WEIGHT = 1.0
BAND = 0.001


def clearance_residual(dist_fn, q, margin: float, band: float, weight: float):
    """``c (R,)`` and its gradient ``(R, dof)`` at ``q (R, dof)``; ``dist_fn(q) -> (R, P)``."""
    with torch.enable_grad():
        qg = q.detach().requires_grad_(True)
        d = dist_fn(qg)
        v = torch.clamp(margin + band - d, min=0.0)
        c2 = (v * v).sum(-1)
        c = weight * torch.sqrt(c2 + 1e-300)
        (g,) = torch.autograd.grad(c.sum(), qg)
    active = c2 > 0
    return torch.where(active, c, 0.0).detach(), torch.where(active[:, None], g, 0.0), d.detach()


def solve_rows(robot, frames, targets, weights, q_rows, lower, upper, dist_fn, *, margin,
               pos_tol, rot_tol, rot_weight, iterations=40, band=BAND,
               weight=CLEARANCE_WEIGHT, damping=0.1, max_step=0.5, pid=None):
    """The penalty loop over rows ``q_rows (R, dof)`` (each with its own targets, the per-row
    bounds ``lower``/``upper (R, dof)``; ``pid (R,)`` the target of each row: a target's rows
    leave once one of them is done). Returns ``q (R, dof)``, ``ok (R,)`` (task within the
    tolerances and every checked distance >= margin) and the residual ``|r| (R,)``."""
    R, dof = q_rows.shape
    dev, dt = q_rows.device, q_rows.dtype
    floor = math.sqrt(torch.finfo(dt).eps) * 1e-2
    pid = torch.arange(R, device=dev) if pid is None else pid
    q_out, ok_out = q_rows.clone(), torch.zeros(R, dtype=torch.bool, device=dev)
    res_out = torch.full((R,), math.inf, dtype=dt, device=dev)
    live = torch.arange(R, device=dev)  # the rows still iterating

    def residual(idx, q):
        e, J = lm.task_rows(robot, q, frames, [t[idx] for t in targets], weights, rot_weight)
        c, gc, d = clearance_residual(dist_fn, q, margin, band, weight)
        r = torch.cat([e, c[:, None]], -1)
        A = torch.cat([J, -gc[:, None, :]], -2)  # d(c)/dq enters with r = target - model
        return r, A, e, d

    def meets(e, d):
        """Every frame within the tolerances (errors unweighted) and every distance >= margin."""
        ok = torch.ones(len(e), dtype=torch.bool, device=dev)
        o = 0
        for t, w in zip(targets, weights):
            pose = not (t.shape[-1] == 3 and t.dim() == 2)
            ok &= e[:, o:o + 3].norm(dim=-1) <= w * pos_tol * (1 - 1e-9)
            if pose:
                ok &= e[:, o + 3:o + 6].norm(dim=-1) <= w * rot_weight * rot_tol * (1 - 1e-9)
            o += 6 if pose else 3
        if d.shape[-1]:
            ok &= d.amin(-1) >= margin
        return ok

    q = q_rows.clone()
    lo, hi = lower, upper
    mu = torch.full((R,), damping, dtype=dt, device=dev)
    r, A, e, d = residual(live, q)
    cost = (r * r).sum(-1)
    for it in range(iterations + 1):
        done = meets(e, d)
        res_out[live] = cost.sqrt()
        q_out[live] = q
        if bool(done.any()):
            ok_out[live[done]] = True
            solved = torch.zeros(int(pid.max()) + 1, dtype=torch.bool, device=dev)
            solved[pid[live[done]]] = True
            keep = ~solved[pid[live]]
            if not bool(keep.any()):
                break
            live, q, r, A, e, d = live[keep], q[keep], r[keep], A[keep], e[keep], d[keep]
            cost, mu, lo, hi = cost[keep], mu[keep], lo[keep], hi[keep]
        if it == iterations:
            break
        lam = mu * cost + floor
        dq = lm.step(A, r, lam, q, lo, hi, max_step)
        q_c = torch.minimum(torch.maximum(q + dq, lo), hi)
        r_c, A_c, e_c, d_c = residual(live, q_c)
        cost_c = (r_c * r_c).sum(-1)
        acc = cost_c < cost
        a = acc[:, None]
        q = torch.where(a, q_c, q)
        r, e, d = torch.where(a, r_c, r), torch.where(a, e_c, e), torch.where(a, d_c, d)
        A = torch.where(a[..., None], A_c, A)
        cost = torch.where(acc, cost_c, cost)
        mu = lm.damping_update(acc, mu)
    return q_out, ok_out, res_out


#: Random seeds per target that join the answer of the plain solve in the penalty loop.
REPAIR_SEEDS = 7


#: Seed-table entries nearest each target that the seeds are chosen from, by their clearance.
_TORCH_CANDIDATES = 64


def _clear_seeds(robot, problem, bad, q, dist_fn, generator):
    """``(k, 1 + REPAIR_SEEDS, dof)`` rows for the targets ``bad``: the plain answer, then the
    seed table's entries nearest each target (on float64 CPU robots) that are farthest from any
    collision, then random configurations (the collision-free seeding of cuRobo and others:
    a clear start near the target converges to a clear answer)."""
    from .seeds import fk_function, frames_table, seed_table

    k, dof = int(bad.numel()), robot.dof
    S = 1 + REPAIR_SEEDS
    rows = robot.sample(k * S, generator).reshape(k, S, dof)
    rows[:, 0] = q[bad]
    try:
        n = problem.n
        if problem.frames is None:
            table = seed_table(robot, fk_function(robot))
            p_t = problem.p_target.reshape(n, 3)[bad].detach().cpu().double().numpy()
            R_t = None if problem.R_target is None else \
                problem.R_target.reshape(n, 3, 3)[bad].detach().cpu().double().numpy()
            near = table.nearest(p_t, R_t, _TORCH_CANDIDATES)
        else:
            tgt = np.zeros((k, 12 * len(problem.frames)))
            for i, (f, kd) in enumerate(zip(problem.frames, problem.kinds)):
                t = problem.target[f].reshape(n, *problem.target[f].shape[len(problem.batch):])
                t = t[bad].detach().cpu().double().numpy()
                if kd == "pose":
                    tgt[:, 12 * i:12 * i + 3] = t[:, :3, 3]
                    tgt[:, 12 * i + 3:12 * i + 12] = t[:, :3, :3].reshape(k, 9)
                else:
                    tgt[:, 12 * i:12 * i + 3] = t
            near = frames_table(robot, problem.frames, problem.kinds).nearest_rows(
                tgt, _TORCH_CANDIDATES)
    except Exception:  # no table for this robot (a float32/CUDA robot is fine: random seeds)
        return rows
    cand = torch.as_tensor(near, dtype=robot.dtype, device=robot.device)  # (k, C, dof)
    with torch.no_grad():
        d = dist_fn(cand.reshape(-1, dof))
    clear = d.amin(-1).reshape(k, -1) if d.shape[-1] else torch.zeros(k, cand.shape[1])
    best = clear.argsort(-1, descending=True)[:, :S - 1 - S // 2]
    pick = torch.gather(cand, 1, best[..., None].expand(-1, -1, dof))
    rows[:, 1:1 + pick.shape[1]] = pick.to(rows.dtype)
    return rows


def _solve_torch(robot, target, q0, q_ref, opt, generator, *, kind, rotation, weights, world,
                 self_collision, margin, t_start):
    """The collision-aware solve of a robot off the CPU (CUDA): the plain solve, then
    :func:`solve_rows` (the sphere model through autograd) for the answers closer than
    ``margin``, from the answer, seed-table entries and random seeds."""
    problem = numerical.build_problem(robot, target, q0, q_ref=q_ref, kind=kind,
                                      rotation=rotation, weights=weights)
    plain = numerical.solve_problem(robot, problem, opt, generator, t_start)
    N, dof, batch = problem.n, robot.dof, problem.batch
    dist_fn = distance_function(robot, world, self_collision)
    # the verdict is solve's on the CPU (spheres, then the hulls below the margin): one measure
    # (its float64 CPU copy and pair set are built once and cached on the robot)
    measure = measure_function(robot, world, self_collision, margin)
    q = plain.q.reshape(N, dof).detach().clone()
    dmin = torch.from_numpy(measure(q.cpu().double().numpy())).to(q.device)
    bad = (~(dmin >= margin)).nonzero().squeeze(-1)
    repaired = 0
    if bad.numel():
        k = int(bad.numel())
        S = 1 + REPAIR_SEEDS
        pid = bad.repeat_interleave(S)
        rows = _clear_seeds(robot, problem, bad, q, dist_fn, generator).to(q.dtype)
        rows = rows.reshape(k * S, dof)
        if problem.frames is None:
            frames = [None]
            t = problem.target.reshape(N, *problem.target.shape[len(batch):])
            tgts = [t[:, :3, 3] if problem.best[0] else t]
        else:
            frames = list(problem.frames)
            tgts = []
            for f, kd, b in zip(problem.frames, problem.kinds, problem.best):
                t = problem.target[f].reshape(N, *problem.target[f].shape[len(batch):])
                tgts.append(t[:, :3, 3] if kd == "pose" and b else t)
        tgts = [t[pid] for t in tgts]
        lo = robot.lower.expand(len(pid), dof)
        hi = robot.upper.expand(len(pid), dof)
        q_rows, ok, resid = solve_rows(
            robot, frames, tgts, problem.weights, rows, lo, hi, dist_fn, margin=margin,
            pos_tol=opt.pos_tol, rot_tol=opt.rot_tol, rot_weight=opt.rot_weight, pid=pid)
        rank = torch.where(ok, -1.0 / (1.0 + resid), resid).reshape(k, S)
        # an ok row ranks by its residual too (-1 / (1 + |r|) < 0 <= any residual)
        best = rank.argmin(-1)
        q_new = q_rows.reshape(k, S, dof)[torch.arange(k), best]
        q[bad] = q_new
        repaired = int(ok.reshape(k, S).any(-1).sum())
    q_out = q.reshape(*batch, dof)
    if bad.numel():  # the repaired answers' flags and clearance, from the returned q
        pos_err, rot_err, success = evaluate(
            robot, problem.target, problem.kind, q_out, opt.pos_tol, opt.rot_tol,
            frames=problem.frames, kinds=problem.kinds, best=problem.best)
        dmin[bad] = torch.from_numpy(measure(q[bad].cpu().double().numpy())).to(q.device)
    else:  # the plain answers stand: their flags were recomputed by the plain solve
        pos_err, rot_err, success = plain.pos_err, plain.rot_err, plain.success
    dmin = dmin.reshape(batch)
    extra = dict(plain.extra)
    extra.update(in_collision_before=int(bad.numel()), repaired=repaired)
    return IKResult(q=q_out, success=success & (dmin >= margin), pos_err=pos_err,
                    rot_err=rot_err, iterations=plain.iterations, pos_tol=opt.pos_tol,
                    rot_tol=opt.rot_tol, time_s=time.perf_counter() - t_start, extra=extra,
                    min_distance=dmin.to(robot.dtype))
