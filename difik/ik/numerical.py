"""Batched numerical IK: projected Levenberg-Marquardt over many targets and seeds at once.

Every target gets several *seeds* (random configurations inside the limits, plus ``q0`` when
given). The seeds of all targets form one flat batch of *rows*; an iteration is one batched
FK + Jacobian pass (:meth:`difik.Robot.fk_and_jacobian`) over the rows still running and one
batched small linear solve.

The step of a row at ``q``, with error ``e`` and Jacobian ``J`` (both weighted, rotation rows by
``rot_weight``)::

    dq = argmin |e - J dq|^2 + lambda |dq|^2 over the free joints,      q+ = Pi(q + dq)

with ``e = [p_target - p; log(R_target R^T)]`` in the base frame, which matches the Jacobian's
convention (rows ``[v; w]``, base-aligned at the end-effector origin), so ``e(q + dq) ~ e - J dq``;
position targets use the first three rows only. The smaller of the two equivalent systems is
solved: ``(J J^T + lambda I) y = e, dq = J^T y`` (6 x 6 for a 7-joint arm) or
``(J^T J + lambda I) dq = J^T e``.

- *Joint limits inside the iteration*: ``Pi`` clamps bounded joints and wraps continuous ones to
  [-pi, pi). A bounded joint that sits on a bound while the descent direction ``J^T e`` pushes it
  outward is held (its column dropped from ``J``), so the free joints take up the motion instead
  of the step being cut by the clamp: a projected, active-set LM step.
- *Safeguard and damping*: a candidate is accepted only if it lowers the cost ``|e|^2``, so a
  row's cost never increases and its current ``q`` is its best. ``lambda = mu |e|^2 + floor``
  vanishes with the error, which gives quadratic convergence near a solution (Yamashita and
  Fukushima's LM; Sugihara's for IK); ``mu`` follows Nielsen's rule from the gain ratio (actual
  over predicted decrease of the projected step): smaller after a good step, doubled and growing
  after a rejected one.
- *Restarts*: a row that stalls (no 5% decrease of its cost for several iterations in a row, its
  damping run away, or ``seed_iterations`` used) is re-seeded with a new random configuration:
  random-restart LM, the strategy behind TRAC-IK's KDL-RR.
- *Early stop and a cheap tail*: a target is done when any of its rows meets both tolerances; its
  rows leave the batch, so late iterations pay only for the targets still open, and the loop ends
  when every target is done or after ``max_iterations``. When few rows are left, the targets still
  open get more seeds in parallel (up to ``max_seeds``), since a batch of a few hundred rows costs
  about as much per iteration as a batch of a few.

The returned ``q`` is the converged row's, or the lowest-cost row seen for a target that did not
converge: finite and inside the limits, so an unreachable target fails honestly, without an
exception. ``success`` and the errors are recomputed from that ``q`` by
:func:`difik.ik.result.evaluate`.

Two loops implement this method. The PyTorch loop below runs large plain batches of a robot
on CUDA (one frame, rotation in full, no ``q_ref``: more than :data:`LEAN_MAX_TARGETS`
targets), where its structure-of-arrays kernel streams over thousands of rows. Everything else,
every batch of a CPU robot included (:data:`CPU_LEAN_MAX_TARGETS`), runs the CPU loop of
:mod:`difik.ik.sx`: each iteration of every row is one CasADi SX function
evaluated by CasADi's virtual machine (a few microseconds per row and iteration, one call per
block of iterations; a single Panda call ~0.2 ms), for chains and trees, one frame or several,
``q_ref`` and ``rotation="best_effort"``. ``extra["path"]`` says which loop ran ("batched" or
"lean").
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch

from ..errors import InputTypeError, InvalidArgumentError
from ..geometry import ORTHONORMAL_TOL, nearest_turn
from ..robot import Robot
from ..threads import torch_threads
from . import implicit, lm, sx, sx_solve
from .com import COM_XY, is_com
from .lm import MU_MAX as _MU_MAX
from .lm import MU_MIN as _MU_MIN
from .lm import PATIENCE as _PATIENCE
from .lm import PROGRESS as _PROGRESS
from .problem import (IKOptions, IKProblem, build_problem, judge, layout_of, pack_targets,
                      problem_targets, resolve_options)
from .result import IKResult, evaluate
from .seeds import draw_bounds, fk_function, frames_table, sampler, seed_table


# ------------------------------------------------------------------------------------------------
# Solving
# ------------------------------------------------------------------------------------------------


def solve(robot, target, q0=None, q_ref=None, options: IKOptions | None = None,
          generator: torch.Generator | None = None, *, kind: str | None = None,
          rotation="full", weights: dict | None = None, world=None, self_collision: bool = False,
          margin: float = 0.0, **overrides) -> IKResult:
    """The plain numerical solve behind :func:`difik.ik.solve` (no collisions; arguments and
    result as there)."""
    if getattr(robot, "floating", False):  # the solvers see a fixed-base lifted robot
        from . import floating

        return floating.solve(solve, robot, target, q0, q_ref, options, generator, kind=kind,
                              rotation=rotation, weights=weights, world=world,
                              self_collision=self_collision, margin=margin, **overrides)
    t_start = time.perf_counter()
    opt = solve_options(options, overrides, generator, q0, q_ref)
    if world is not None or self_collision:
        raise InvalidArgumentError("difik.ik.numerical.solve is the plain solve: "
                                   "difik.ik.solve takes world= and self_collision=")
    if margin != 0.0:
        raise InvalidArgumentError("margin= needs world= or self_collision=True (the clearance "
                                   "it keeps is from obstacles or between links)")
    result = _solve_plain(robot, target, q0, q_ref, opt, generator, kind, rotation, weights,
                        t_start)
    if result is not None:  # (its unused coordinates held already)
        return result
    problem = build_problem(robot, target, q0, q_ref=q_ref, kind=kind, rotation=rotation,
                            weights=weights)
    result = solve_problem(robot, problem, opt, generator, t_start)
    _hold_unused(robot, result, problem.seeds[:, 0] if problem.seeds.shape[1] else None,
                 frames=problem.frames, batch=problem.batch)
    terms, q_ref_t = _gradient_inputs(problem, opt)
    if torch.is_grad_enabled() and (any(t[2].requires_grad for t in terms) or (
            q_ref_t is not None and q_ref_t.requires_grad)):  # implicit gradient (implicit.py)
        if any(problem.best):
            raise InvalidArgumentError("gradients through rotation='best_effort' are not "
                                       "implemented: pass targets that do not require grad")
        result.q = implicit.attach(robot, result.q, terms, result.success, q_ref=q_ref_t)
    return result


_DEFAULT_OPTIONS = IKOptions()


def solve_options(options, overrides: dict, generator, q0, q_ref) -> IKOptions:
    """The options of one solve (``options`` or the defaults, with ``overrides``), checked with
    its ``generator``."""
    opt = resolve_options(options, _DEFAULT_OPTIONS, overrides, "IK")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise InputTypeError(f"generator must be a torch.Generator, got "
                             f"{type(generator).__name__}")
    if q0 is None and q_ref is not None and opt.warm_iterations < opt.seed_iterations:
        # q_ref is the first seed (build_problem): from farther than a tracking start, it runs
        # a seed's iterations alone before random seeds join (and the first to finish wins)
        opt = dataclasses.replace(opt, warm_iterations=opt.seed_iterations)
    return opt


def unused_coordinates(robot, frames) -> np.ndarray:
    """``(dof,)`` bool: the coordinates that move none of ``frames`` (None: the end effector)."""
    key = tuple(frames) if frames is not None else (robot.ee,)
    cache = robot.data.memo.setdefault("unused_coords", {})
    hit = cache.get(key)
    if hit is None:
        from .com import is_com

        hit = np.ones(robot.dof, dtype=bool)
        for f in key:
            if is_com(robot, f):  # the centre of mass: every coordinate may move it
                hit[:] = False
                break
            hit[robot.chain(f).coord] = False
        cache[key] = hit
    return hit


def _unused_np(robot, frames):
    """``(mask, neutral)`` as numpy of the coordinates that move none of ``frames`` (None: the
    end effector) and the neutral configuration, or None when every coordinate moves one
    (cached on the robot)."""
    held = robot.data.memo.setdefault("unused_held_np", {})
    key = tuple(frames) if frames is not None else None
    if key not in held:
        unused = unused_coordinates(robot, frames)
        held[key] = (unused, robot.neutral().detach().cpu().double().numpy()) \
            if unused.any() else None
    return held[key]


def _hold_unused(robot, result, start, frames, batch):
    """Coordinates that no target depends on keep their start: ``start`` (the problem's first
    seeds, ``(N, dof)``: ``q0``, else ``q_ref``, clamped into the limits), else the neutral
    configuration (0 clamped into the limits), instead of whatever value a random seed left
    them at (a two-hand solve must not move the feet). Exact: those coordinates move none of
    the targets, so the errors and ``success`` stand. (:func:`_solve_plain` holds them the
    same way, in numpy.)"""
    held = robot.data.memo.setdefault("unused_held", {})
    key = (tuple(frames) if frames is not None else None, result.q.dtype, result.q.device)
    if key not in held:  # _unused_np's mask and neutral posture, as tensors once
        h = _unused_np(robot, frames)
        held[key] = None if h is None else (
            torch.as_tensor(h[0], device=result.q.device),
            torch.as_tensor(h[1], dtype=result.q.dtype, device=result.q.device))
    if held[key] is None:  # (a chain: every coordinate moves the end effector)
        return
    mask, neutral = held[key]
    start = neutral if start is None else start.reshape(*batch, robot.dof).to(
        dtype=result.q.dtype, device=result.q.device)
    result.q = torch.where(mask, start, result.q)


def solve_problem(robot, problem: IKProblem, opt: IKOptions, generator, t_start: float):
    """The :class:`IKResult` of a built problem (no gradient attached): the loops and the
    flags recomputed from the answers."""
    if problem.seeds.shape[1] == 0 and opt.num_seeds == 0:
        raise InvalidArgumentError("num_seeds = 0 needs seeds from q0")
    with torch.no_grad():
        q, iterations, extra = _solve(robot, problem, opt, generator)
    return _result(robot, problem, opt, q, iterations, extra, t_start)


def _plain_array(x, shapes=None):
    """``x`` as a float64 numpy array when it is a CPU float tensor or array (of one of
    ``shapes``, where given) that no gradient is asked of, else None."""
    if isinstance(x, torch.Tensor):
        if not x.is_cpu or x.dtype not in (torch.float64, torch.float32):
            return None
        if x.requires_grad:
            if torch.is_grad_enabled():
                return None
            x = x.detach()
        a = x.numpy()  # a view: only read
    elif isinstance(x, np.ndarray) and x.dtype in (np.float64, np.float32):
        a = x
    else:
        return None
    if shapes is not None and a.shape not in shapes:
        return None
    return a if a.dtype == np.float64 else a.astype(np.float64)


def _plain_target(x, kind):
    """A float64 numpy ``(4, 4)`` pose or ``(3,)`` position that passes :func:`as_target`'s
    checks (finite, orthonormal rotation, bottom row), from plain-Python arithmetic on its 16
    numbers; None where anything differs (the general path then decides, or raises)."""
    t = _plain_array(x, ((4, 4), (3,)))
    if t is None:
        return None
    pose = t.shape == (4, 4)
    if kind not in (None, "pose" if pose else "position"):
        return None
    v = t.ravel().tolist()
    if not all(map(math.isfinite, v)):
        return None
    if pose:
        a, b, c, _, d, e, f, _, g, h, i, _, x, y, z, w = v
        dev = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0),
                  abs(c * c + f * f + i * i - 1.0), abs(a * b + d * e + g * h),
                  abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        if dev > ORTHONORMAL_TOL or det < 0 or max(abs(x), abs(y), abs(z), abs(w - 1.0)) > \
                ORTHONORMAL_TOL:
            return None
    return t


def _plain_targets(x, kind):
    """``(targets (N, 4, 4) | (N, 3), batched)``: an unbatched target (:func:`_plain_target`,
    N = 1, batched False) or a 1-D batch of them that passes :func:`as_target`'s checks
    (numpy, a few array operations); None where anything differs."""
    t = _plain_array(x)
    if t is None:
        return None
    if t.shape in ((4, 4), (3,)):
        t = _plain_target(t, kind)
        return None if t is None else (t[None], False)
    pose = t.ndim == 3 and t.shape[1:] == (4, 4)
    if not (pose or t.ndim == 2 and t.shape[1] == 3) or not len(t) or \
            kind not in (None, "pose" if pose else "position") or \
            kind is None and t.shape == (3, 3):  # ambiguous: as_target asks for kind=
        return None
    if len(t) == 1:  # a batch of one: the plain-Python checks
        return None if _plain_target(t[0], kind) is None else (t, True)
    if not np.isfinite(t).all():
        return None
    if pose:
        R = t[:, :3, :3]
        dev = np.abs(np.matmul(R.transpose(0, 2, 1), R) - np.eye(3)).max()
        bottom = np.abs(t[:, 3] - (0.0, 0.0, 0.0, 1.0)).max()
        if dev > ORTHONORMAL_TOL or bottom > ORTHONORMAL_TOL or np.linalg.det(R).min() < 0:
            return None
    return t, True


def _plain_com(x, frame):
    """A centre-of-mass target as ``(positions (N, 3), batched)`` (``"com_xy"``'s ``(2,)`` /
    ``(N, 2)`` padded with a zero height, as :func:`difik.ik.com.as_target` does); None where
    anything differs."""
    a = _plain_array(x)
    want = 2 if frame == COM_XY else 3
    if a is None or a.ndim not in (1, 2) or a.shape[-1] != want or not len(a) or \
            not np.isfinite(a).all():
        return None
    batched = a.ndim == 2
    a = a.reshape(-1, want)
    if want == 2:
        a = np.concatenate([a, np.zeros((len(a), 1))], 1)
    return a, batched


def _plain_q(x, n, N, batched):
    """``q0``/``q_ref`` as float64 numpy ``(N, n)``: ``(n,)`` (every target's), ``(N, n)`` of
    a batch (``(1, n)`` of a batch of one); None for anything else (the general path
    broadcasts, or raises), NaN and inf included."""
    a = _plain_array(x)
    if a is None:
        return None
    if a.shape == (n,):
        a = a[None]
    elif not (batched and a.shape == (N, n)):
        return None
    if not np.isfinite(a).all():
        return None
    return np.broadcast_to(a, (N, n))


def _solve_plain(robot, target, q0, q_ref, opt, generator, kind, rotation, weights, t_start):
    """Plain targets on a float64 CPU robot, without gradients: a ``(4, 4)`` pose, a ``(3,)``
    position, a 1-D batch of them (``(N, 4, 4)``, ``(N, 3)``), or a dict of such (one batch
    size); ``q0`` and ``q_ref`` of shape ``(dof,)`` or ``(N, dof)``. :func:`build_problem`'s
    checks in plain Python or a few numpy operations, and the SX loop, without the torch
    front end (a single call's overhead is most of its cost, and the torch checks cost ~0.5 ms
    a frame). None where anything differs: the general path then solves it (or raises)."""
    if not isinstance(robot, Robot) or robot.dtype != torch.float64 or \
            robot.device.type != "cpu":
        return None
    if isinstance(target, dict):
        if not target or isinstance(kind, str) and kind is not None:
            return None
        frames = list(target)
        known = robot._frame_index
        if not all(isinstance(f, str) and (f in known or is_com(robot, f)) for f in frames):
            return None
        kinds_in = kind if isinstance(kind, dict) else {}
        ts = [_plain_com(target[f], f) if is_com(robot, f) else
              _plain_targets(target[f], kinds_in.get(f)) for f in frames]
        if any(t is None for t in ts) or len({(len(t), b) for t, b in ts}) != 1:
            return None
        batched = ts[0][1]
        ts = [t for t, _ in ts]
    else:
        if robot.ee is None or weights is not None or isinstance(rotation, dict) or \
                isinstance(kind, dict):
            return None
        t = _plain_targets(target, kind)
        if t is None or rotation not in ("full", "best_effort", None):
            return None
        (t, batched), frames = t, None
        ts, rotation = [t], rotation or "full"
    N = len(ts[0])
    kinds = ["pose" if t.ndim == 3 else "position" for t in ts]
    try:
        lay = layout_of(frames, kinds, rotation, weights)
    except InvalidArgumentError:
        return None  # the general path raises
    best, wts = list(lay.best), list(lay.weights)
    n = robot.dof
    qs = []
    for x in (q0, q_ref):
        a = None if x is None else _plain_q(x, n, N, batched)
        if x is not None and a is None:
            return None
        qs.append(a)
    q0_np, q_ref_np = qs
    if q0_np is None and q_ref_np is not None:  # build_problem's rule: q_ref seeds first
        q0_np = q_ref_np
    if q0_np is None and opt.num_seeds == 0:
        return None  # refused by the general path
    if CPU_LEAN_MAX_TARGETS is not None and N > CPU_LEAN_MAX_TARGETS and frames is None and \
            not best[0] and q_ref_np is None:
        return None  # the PyTorch loop's batch (_solve)
    lo_, hi_, cont, any_cont, bounds = _limits_np(robot)
    tgt = pack_targets(ts)
    if q0_np is None:
        seeds = np.empty((N, 0, n))
    else:  # robot.clamp: bounded joints clamped, continuous ones wrapped
        seeds = np.clip(q0_np, lo_, hi_)
        if any_cont:
            seeds = np.where(cont, np.remainder(q0_np + math.pi, 2 * math.pi) - math.pi, seeds)
        seeds = seeds[:, None]
    q, it, extra, pos, rot_e = _lean(
        robot, opt, frames, kinds, wts, best, tgt, seeds,
        None if q_ref_np is None else np.ascontiguousarray(q_ref_np),
        sampler(None, generator, bounds=bounds),
        opt.seed_table and q_ref_np is None and q0_np is None and _bounded(robot))
    held = _unused_np(robot, frames)
    if held is not None:  # _hold_unused's rule: the first seeds (q0, else q_ref), else neutral
        mask, neutral = held
        q[:, mask] = (seeds[:, 0] if q0_np is not None else neutral)[..., mask]
    judged = lay.judged
    if N == 1:  # one target
        q, pos, rot_e, it = q[0], pos[0, ...], rot_e[0, ...], it[0, ...].copy()
        extra["seeds_used"] = torch.from_numpy(extra["seeds_used"][0, ...].copy())
    else:
        extra["seeds_used"] = torch.from_numpy(np.asarray(extra["seeds_used"], np.int64))
    ok = judge(q, pos, rot_e, lo_, hi_, judged, opt.pos_tol, opt.rot_tol)
    extra["path"] = "lean"
    # tensors from numpy (torch.tensor of a Python number costs a few times as much)
    res = IKResult(q=torch.from_numpy(q), success=torch.from_numpy(ok),
                   pos_err=torch.from_numpy(np.asarray(pos)),
                   rot_err=torch.from_numpy(np.asarray(rot_e)),
                   iterations=torch.from_numpy(np.asarray(it, np.int64)), pos_tol=opt.pos_tol,
                   rot_tol=opt.rot_tol, time_s=0.0, extra=extra)
    if N == 1 and batched:  # a batch of one keeps its batch axis
        res.q, res.success, res.pos_err, res.rot_err, res.iterations = (
            v[None] for v in (res.q, res.success, res.pos_err, res.rot_err, res.iterations))
        extra["seeds_used"] = extra["seeds_used"].reshape(1)
    res.time_s = time.perf_counter() - t_start
    return res


def frame_groups(robot, frames) -> list | None:
    """The frames of a several-frame target in groups that share no coordinate (a bimanual
    robot's two hands, a hand's fingertips): ``(indices into frames, their coordinates, their
    columns of the (N, 12 F) target layout)`` per group, in the order of their first frame, or
    None when they form one group (or a centre-of-mass target ties every coordinate together). The
    groups' problems are independent: their least-squares costs, ``q_ref`` distances and
    best-effort rotations add up over disjoint coordinates, so each is solved alone
    (a target whose one hand is solved keeps that hand while the other restarts)."""
    cache = robot.data.memo.setdefault("frame_groups", {})
    key = tuple(frames)
    if key in cache:
        return cache[key]
    from .com import is_com

    out = None
    if len(frames) > 1 and not any(is_com(robot, f) for f in frames):
        groups = []  # (frame indices, coordinates)
        for i, f in enumerate(frames):
            c = set(np.asarray(robot.chain(f).coord).tolist())
            joined = [g for g in groups if g[1] & c]
            for g in joined:
                groups.remove(g)
            groups.append(([i] + [j for g in joined for j in g[0]],
                           c.union(*[g[1] for g in joined])))
        if len(groups) > 1:
            out = [(sorted(i), np.array(sorted(c), dtype=np.int64))
                   for i, c in sorted(groups, key=lambda g: min(g[0]))]
            # each group's columns of the (N, 12 F) target layout
            out = [(i, c, np.concatenate([np.arange(12 * j, 12 * j + 12) for j in i]))
                   for i, c in out]
    cache[key] = out
    return out


def _limits_np(robot):
    """``lower, upper, continuous, any continuous, the seeds' draw bounds``
    (:func:`difik.ik.seeds.draw_bounds`) of a CPU robot as numpy (cached on it)."""
    v = robot.data.memo.get("limits_np")
    if v is None:
        cont = robot.continuous.detach().cpu().numpy().astype(bool)
        lo = robot.lower.detach().cpu().double().numpy()
        hi = robot.upper.detach().cpu().double().numpy()
        v = robot.data.memo["limits_np"] = (lo, hi, cont, bool(cont.any()),
                                                  draw_bounds(lo, hi))
    return v


def _bounded(robot) -> bool:
    """Every coordinate has finite limits: the seed table samples inside them (a lifted
    floating robot's base coordinates have none: its cold starts take random seeds, which
    hold unbounded coordinates at 0)."""
    lo, hi = _limits_np(robot)[:2]
    return bool(np.isfinite(lo).all() and np.isfinite(hi).all())


def _turns(robot):
    """``(mask, lower, upper)`` (numpy, over the coordinates) of the revolute joints whose range
    spans more than a turn (UR5, xArm: +-2 pi) and that no mimic joint follows: FK is 2
    pi-periodic in each of them. None where there are none (cached on the robot)."""
    v = robot.data.memo.get("turns", False)
    if v is False:
        lo, hi = _limits_np(robot)[:2]
        followed = {m.master for m in robot.mimic}
        mask = np.array([t == "revolute" and b - a > 2 * math.pi and name not in followed
                         for t, a, b, name in zip(robot.joint_types, lo.tolist(), hi.tolist(),
                                                  robot.joint_names)])
        v = robot.data.memo["turns"] = (mask, lo, hi) if mask.any() else None
    return v


def _nearest_turns(robot, q, q_ref, coords=None):
    """``q (N, n)`` in place: each joint of :func:`_turns` (of ``coords``, the loop's
    coordinates; None: all) moved by the multiple of 2 pi that brings it nearest ``q_ref``
    inside its limits (:func:`difik.geometry.nearest_turn`, as ``solve_casadi``'s ``q_ref``
    mode does). Exact: no pose changes (the
    errors are taken after it)."""
    t = _turns(robot)
    if t is None:
        return
    mask, lo, hi = t
    if coords is not None:
        mask, lo, hi = mask[coords], lo[coords], hi[coords]
        if not mask.any():
            return
    q[:, mask] = nearest_turn(q[:, mask], q_ref[:, mask], lo[mask], hi[mask])


def _lean(robot, opt, frames, kinds, weights, best, tgt, seeds, q_ref, sample, use_table,
          coords=None):
    """The SX loop on targets ``tgt (N, 12 F)`` (one frame: ``frames`` None): ``q (N, dof)``,
    ``iterations (N,)``, ``extra``, ``pos_err``, ``rot_err`` (``(N,)`` for one frame, ``(N, F)``
    for several). ``coords``: the frames move only these coordinates;
    the loop runs on them alone and ``q`` is ``(N, len(coords))``.

    Several frames in independent groups (:func:`frame_groups`) with a full pose among them are
    solved group by group, each on its own coordinates, and merged: a seed that solves one
    arm's pose keeps it while the other arm restarts, and an iteration costs one arm's
    arithmetic (Baxter's two grippers, 100 targets in a batch: 0.40-0.45 ms a target, against
    0.93-0.95 in one loop over the whole robot). Targets of positions only stay in one loop: a
    fingertip's seeds rarely fail, and a loop per finger costs its own overhead (Allegro's four
    tips: 0.46 ms a target in one loop, 0.55 in four). One target (plain or with ``q_ref``) runs
    its groups side by side in one loop (:func:`difik.ik.sx_solve.solve_groups`: one trip through
    Python a block for all of them, the last group open on its own kernel): Baxter's two
    grippers, one call 1.14-1.22 ms against 1.49-1.56 group after group, 2.5x a Panda call
    instead of 2.9-3.1x; a tracking call (``q0 = q_ref``) 2.1x a Panda one instead of 2.4x."""
    groups = None if frames is None or coords is not None else frame_groups(robot, frames)
    if groups is not None and not any(k == "pose" and not b for k, b in zip(kinds, best)):
        groups = None  # positions only (fingertips): one loop is cheaper
    if groups is None:
        ref = q_ref is not None
        if frames is None and not best[0]:
            kern = sx.kernel(robot, kinds[0] == "pose", opt, ref=ref)
        else:  # several frames, or best effort: the kernel's stacked task
            kern = sx.kernel(robot, True, opt, ref=ref, frames=frames or [robot.ee],
                             kinds=kinds, weights=weights, best=best, coords=coords)
        table = None
        if use_table:
            table = seed_table(robot, fk_function(robot)) if frames is None else \
                frames_table(robot, frames, kinds)
        if coords is not None:  # the loop sees its coordinates only
            seeds = np.ascontiguousarray(seeds[..., coords])
            q_ref = None if q_ref is None else np.ascontiguousarray(q_ref[:, coords])
            table = None if table is None else _Columns(table, coords)
            sample = _columns_sampler(sample, coords)
        q, it, extra = sx_solve.solve(kern, tgt, seeds, q_ref, opt, sample, table=table)
        if q_ref is not None:
            _nearest_turns(robot, q, q_ref, coords)
        pos, rot = kern.errors(q, tgt)
        if frames is not None:  # (N, F), one frame too
            pos, rot = pos.reshape(len(q), -1), rot.reshape(len(q), -1)
        return q, it, extra, pos, rot
    N, F = tgt.shape[0], len(frames)
    pos, rot = np.empty((N, F)), np.empty((N, F))
    # the coordinates no group moves: the first seed, else the neutral posture (the caller
    # holds them where its rule says)
    lo, hi = _limits_np(robot)[:2]
    q = seeds[:, 0].copy() if seeds.shape[1] else np.tile(np.clip(0.0, lo, hi), (N, 1))
    if N == 1 and not any(best):
        # one target: the groups side by side in one loop (sx.solve_groups); a batch runs a
        # loop per group (measured on Baxter: the same at 2 targets, 0.53 against 0.71 ms a
        # target at 8, 0.23 against 0.27 at 512: the rows of a group that is done cost
        # their arithmetic in the joint loop)
        kern = sx.groups_kernel(robot, opt, groups, frames, kinds, weights,
                                ref=q_ref is not None)
        coords, order = kern.coords, kern.order
        tgt_g = tgt if order is None else tgt[:, kern.tgt_cols]
        qg, it, extra = sx_solve.solve_groups(
            kern, tgt_g, np.ascontiguousarray(seeds[..., coords]) if seeds.shape[1] else
            np.empty((1, 0, len(coords))),
            None if q_ref is None else np.ascontiguousarray(q_ref[:, coords]), opt,
            _columns_sampler(sample, coords), kern.table if use_table else None)
        if q_ref is not None:
            _nearest_turns(robot, qg, q_ref[:, coords], coords)
        q[:, coords] = qg
        if order is None:  # the frames in the kernel's order
            pos, rot = kern.errors(qg, tgt_g)
        else:
            pos[:, order], rot[:, order] = kern.errors(qg, tgt_g)
        return q, it, extra, pos, rot
    it = extra = None
    for g, cg, cols in groups:
        qg, itg, exg, pg, rg = _lean(
            robot, opt, [frames[i] for i in g], [kinds[i] for i in g], [weights[i] for i in g],
            [best[i] for i in g], np.ascontiguousarray(tgt[:, cols]), seeds, q_ref, sample,
            use_table, coords=cg)
        pos[:, g], rot[:, g] = pg, rg
        q[:, cg] = qg
        if it is None:
            it, extra = itg.copy(), dict(exg)
            continue
        it = np.maximum(it, itg)
        for k in ("loop_iterations", "evaluations"):
            extra[k] = extra[k] + exg[k]
        extra["seeds_used"] = np.maximum(extra["seeds_used"], exg["seeds_used"])
    return q, it, extra, pos, rot


class _Columns:
    """A seed table's rows restricted to coordinates ``coords``."""

    def __init__(self, table, coords):
        self.table, self.coords = table, coords

    def nearest_rows(self, tgt, k, w=1.0):
        return np.ascontiguousarray(self.table.nearest_rows(tgt, k, w)[..., self.coords])


def _columns_sampler(sample, coords):
    """``sample`` (k -> (k, dof)) restricted to ``coords``."""
    return lambda k: np.ascontiguousarray(sample(k)[:, coords])


def _gradient_inputs(problem, opt):
    """The implicit gradient's terms (one per frame, weighted like the solver's rows) and
    ``q_ref`` ``(*batch, dof)`` (or None)."""
    if problem.frames is None:
        terms = [(None, problem.kind, problem.target, (1.0, opt.rot_weight))]
    else:
        terms = [(f, k, problem.target[f], (w, w * opt.rot_weight))
                 for f, k, w in zip(problem.frames, problem.kinds, problem.weights)]
    q_ref = None if problem.q_ref is None else problem.q_ref.reshape(*problem.batch, -1)
    return terms, q_ref


#: Plain problems (one frame, rotation in full, no q_ref) of a robot off the CPU (CUDA) with
#: more than this many targets run the PyTorch loop; everything else runs the SX loop.
LEAN_MAX_TARGETS = 1024
#: The same limit for robots on the CPU (None: none). The SX loop's cost per target holds as
#: the batch grows (a row costs its arithmetic); measured interleaved on a Panda (one thread,
#: load ~3), it stays below the PyTorch loop's at every size to 8192 targets, compiled
#: (0.17-0.24 ms against 0.53-1.0 ms a target) and in CasADi's VM (0.52-0.64 against
#: 0.59-0.96), so a CPU batch never hands over: no cliff.
CPU_LEAN_MAX_TARGETS = None


def _solve(robot, problem, opt, generator):
    """``q (N, dof)``, ``iterations (N,)``, ``extra``, in the robot's dtype and device."""
    n = problem.n
    if n == 0:
        q = problem.seeds[:, :0].reshape(0, robot.dof)
        iterations = torch.zeros(0, dtype=torch.long, device=robot.device)
        return q, iterations, {"loop_iterations": 0, "evaluations": 0,
                               "seeds_used": iterations, "path": "none"}
    limit = LEAN_MAX_TARGETS if robot.device.type != "cpu" else CPU_LEAN_MAX_TARGETS
    if problem.plain and limit is not None and n > limit:
        with torch_threads(opt.threads):
            q, it, extra = _solve_problem(problem, opt, generator)
        extra["path"] = "batched"
        return q, it, extra
    seeds = problem.seeds.detach().cpu().double().numpy()
    q_ref = None if problem.q_ref is None else problem.q_ref.detach().cpu().double().numpy()
    tgt = pack_targets(problem_targets(problem))
    kinds = [problem.kind] if problem.frames is None else list(problem.kinds)
    q, it, extra, pos, rot = _lean(
        robot, opt, problem.frames, kinds, problem.weights, problem.best, tgt, seeds, q_ref,
        sampler(robot, generator), opt.seed_table and q_ref is None and not seeds.shape[1]
        and _bounded(robot))
    extra["seeds_used"] = torch.as_tensor(extra["seeds_used"], device=robot.device)
    extra["path"] = "lean"
    if robot.dtype == torch.float64:  # judged here, from the returned q, by the same FK
        lo, hi = _limits_np(robot)[:2]
        extra["_errors"] = (pos, rot, judge(q, pos, rot, lo, hi, problem.layout.judged,
                                            opt.pos_tol, opt.rot_tol))
    return (torch.as_tensor(q, dtype=robot.dtype, device=robot.device),
            torch.as_tensor(it, device=robot.device), extra)


def _result(robot, problem, opt, q, iterations, extra, t_start):
    """The IKResult of ``q (N, dof)``: errors and success recomputed from it by FK."""
    q = q.reshape(*problem.batch, robot.dof)
    errors = extra.pop("_errors", None)
    if errors is None:
        pos_err, rot_err, success = evaluate(robot, problem.target, problem.kind, q, opt.pos_tol,
                                             opt.rot_tol, frames=problem.frames,
                                             kinds=problem.kinds, best=problem.best)
    else:
        F = () if problem.frames is None else (len(problem.frames),)
        pos_err, rot_err, success = (torch.as_tensor(v, device=robot.device).reshape(
            tuple(problem.batch) + f) for v, f in zip(errors, (F, F, ())))
    extra["seeds_used"] = extra["seeds_used"].reshape(problem.batch)
    return IKResult(q=q, success=success, pos_err=pos_err, rot_err=rot_err,
                    iterations=iterations.reshape(problem.batch), pos_tol=opt.pos_tol,
                    rot_tol=opt.rot_tol, time_s=time.perf_counter() - t_start, extra=extra)


#: When fewer rows than this are left, the open targets get extra seeds (up to ``max_seeds``):
#: an iteration over a few hundred rows costs about the same as over a few.
TAIL_ROWS = 512


class _Rows:
    """The running rows, one seed of one target each, compacted as targets finish.

    q (R, dof); pid (R,) target index; ew (R, m), Jw (R, m, dof): weighted error and Jacobian at
    q; cost (R,) = |ew|^2; mu (R,) damping factor and nu (R,) its growth (Nielsen); it (R,)
    iterations since the seed; slow (R,) iterations in a row without progress; fresh (R,) a new
    seed whose FK has not been evaluated yet.
    """

    __slots__ = ("q", "pid", "ew", "Jw", "cost", "mu", "nu", "it", "slow", "fresh")

    def __init__(self, q, pid, m, damping):
        k, dof = q.shape
        kw = dict(dtype=q.dtype, device=q.device)
        self.q, self.pid = q, pid
        self.ew = torch.zeros(k, m, **kw)
        self.Jw = torch.zeros(k, m, dof, **kw)
        self.cost = torch.full((k,), math.inf, **kw)
        self.mu = torch.full((k,), damping, **kw)
        self.nu = torch.full((k,), 2.0, **kw)
        self.it = torch.zeros(k, dtype=torch.long, device=q.device)
        self.slow = torch.zeros(k, dtype=torch.long, device=q.device)
        self.fresh = torch.ones(k, dtype=torch.bool, device=q.device)

    def __len__(self):
        return self.pid.shape[0]

    def select(self, keep):
        """Keep the rows where the bool mask ``keep`` is True."""
        idx = keep.nonzero().squeeze(-1)  # once, rather than once per field
        for name in self.__slots__:
            setattr(self, name, getattr(self, name).index_select(0, idx))

    def extend(self, other: "_Rows"):
        for name in self.__slots__:
            setattr(self, name, torch.cat([getattr(self, name), getattr(other, name)]))


def _solve_problem(problem: IKProblem, opt: IKOptions, generator):
    """The LM loop. Returns ``q (N, dof)``, ``iterations (N,)`` and the ``extra`` dict."""
    robot = problem.robot
    dt, dev = robot.dtype, robot.device
    n, dof = problem.n, robot.dof
    pose = problem.kind == "pose"
    m = 6 if pose else 3
    cont = robot.continuous
    any_cont = bool(cont.any())
    lo_free = torch.where(cont, -math.inf, robot.lower)  # the box a step is held on
    hi_free = torch.where(cont, math.inf, robot.upper)
    w = torch.ones(m, dtype=dt, device=dev)  # error weights (square roots of the cost's)
    if pose:
        w[3:] = opt.rot_weight
    weighted = pose and opt.rot_weight != 1.0
    # lambda = mu * cost + floor: the damping vanishes with the error (quadratic convergence, as in
    # the LM methods of Yamashita-Fukushima and Sugihara) and the floor keeps the system SPD.
    floor = math.sqrt(torch.finfo(dt).eps) * 1e-2
    # Converged is tested a hair inside the tolerances, so that evaluate(), which recomputes FK
    # (maybe on the kernel's other code path), agrees to the last bit.
    ptol, rtol = opt.pos_tol * (1 - 1e-9), opt.rot_tol * opt.rot_weight * (1 - 1e-9)

    seeds = problem.seeds
    if opt.num_seeds:
        rand = robot.sample(n * opt.num_seeds, generator).reshape(n, opt.num_seeds, dof)
        seeds = torch.cat([seeds, rand], 1)
    S = seeds.shape[1]
    rows = _Rows(seeds.reshape(n * S, dof), torch.arange(n, device=dev).repeat_interleave(S),
                 m, opt.damping)

    solved = torch.zeros(n, dtype=torch.bool, device=dev)
    q_out = seeds[:, 0].clone()
    best_cost = torch.full((n,), math.inf, dtype=dt, device=dev)
    iters_out = torch.zeros(n, dtype=torch.long, device=dev)
    seeds_used = torch.full((n,), S, dtype=torch.long, device=dev)
    evaluations = 0

    def keep_best(sel):
        """Record rows ``sel`` (bool mask) as their target's best where they beat it."""
        pid, cost = rows.pid[sel], rows.cost[sel]
        if pid.numel() == 0:
            return
        cost = torch.where(torch.isnan(cost), math.inf, cost)
        mins = best_cost.scatter_reduce(0, pid, cost, reduce="amin", include_self=True)
        win = (cost <= mins[pid]) & (cost < best_cost[pid])
        q_out[pid[win]] = rows.q[sel][win]
        iters_out[pid[win]] = rows.it[sel][win]
        best_cost.copy_(mins)

    loop = 0
    for loop in range(opt.max_iterations + 1):
        # 1. Candidates: one projected LM step per row (a fresh row's candidate is its seed).
        fresh = rows.fresh
        any_fresh = bool(fresh.any())
        if loop == 0:
            q_c, pred = rows.q, None
        else:
            # (A fresh row's cost is inf and its step is discarded: keep its lambda finite.)
            lam = rows.mu * torch.nan_to_num(rows.cost, posinf=0.0) + floor
            dq = lm.step(rows.Jw, rows.ew, lam, rows.q, lo_free, hi_free, opt.max_step)
            q_c = robot.clamp(rows.q + dq)
            # The step taken: a wrapped continuous joint moved by dq, not by dq - 2 pi.
            dq_p = torch.where(cont, dq, q_c - rows.q) if any_cont else q_c - rows.q
            if any_fresh:
                q_c = torch.where(fresh[:, None], rows.q, q_c)
                dq_p = torch.where(fresh[:, None], 0.0, dq_p)
            # Predicted decrease of the cost: |ew|^2 - |ew - Jw dq|^2.
            r = rows.ew - (rows.Jw @ dq_p.unsqueeze(-1)).squeeze(-1)
            pred = rows.cost - (r * r).sum(-1)

        # 2. One FK + Jacobian pass over every row; accept the candidates that lower the cost.
        T, J = robot.fk_and_jacobian(q_c)
        evaluations += q_c.shape[0]
        ew = lm.pose_error(T, problem.p_target[rows.pid],
                           None if problem.R_target is None else problem.R_target[rows.pid])
        Jw = J if pose else J[:, :3]
        if weighted:
            ew, Jw = ew * w, J * w[:, None]
        cost = (ew * ew).sum(-1)
        accept = cost < rows.cost  # NaN is never accepted, a fresh row (cost inf) always is
        if pred is not None:
            # Nielsen's damping update from the gain ratio rho = actual / predicted decrease.
            rho = (rows.cost - cost) / pred.clamp_min(torch.finfo(dt).tiny)
            shrink = torch.clamp(1 - (2 * rho - 1) ** 3, min=1 / 3)
            mu = torch.where(accept, rows.mu * shrink, rows.mu * rows.nu)
            rows.nu = torch.where(accept, 2.0, rows.nu * 2)
            rows.mu = mu.clamp(_MU_MIN, _MU_MAX)
            progress = accept & (cost <= (1 - _PROGRESS) * rows.cost)
            rows.slow = torch.where(progress, 0, rows.slow + 1)
            rows.it = rows.it + 1
            if any_fresh:
                rows.mu = torch.where(fresh, opt.damping, rows.mu)
                rows.nu = torch.where(fresh, 2.0, rows.nu)
                rows.slow = torch.where(fresh, 0, rows.slow)
                rows.it = torch.where(fresh, 0, rows.it)
        a = accept[:, None]
        rows.q = torch.where(a, q_c, rows.q)
        rows.ew = torch.where(a, ew, rows.ew)
        rows.Jw = torch.where(a[..., None], Jw, rows.Jw)
        rows.cost = torch.where(accept, cost, rows.cost)
        if any_fresh:
            rows.fresh = torch.zeros_like(fresh)

        # 3. A row inside both tolerances finishes its target: the target's rows leave.
        conv = accept & (ew[:, :3].norm(dim=-1) <= ptol)
        if pose:
            conv &= ew[:, 3:].norm(dim=-1) <= rtol
        if bool(conv.any()):
            pid = rows.pid[conv]
            q_out[pid] = rows.q[conv]
            iters_out[pid] = rows.it[conv]
            solved[pid] = True
            rows.select(~solved[rows.pid])
            if len(rows) == 0:
                break
        if loop == opt.max_iterations:
            break

        if opt.restarts:
            # 4. Stalled rows (no progress for a while, damping run away, out of iterations)
            # start again from a new random seed.
            stall = (rows.slow >= _PATIENCE) | (rows.mu >= _MU_MAX) | \
                (rows.it >= opt.seed_iterations) | ~torch.isfinite(rows.cost)
            k = int(stall.sum())
            if k:
                keep_best(stall)
                seeds_used.index_add_(0, rows.pid[stall], torch.ones_like(rows.pid[stall]))
                rows.q = rows.q.clone()
                rows.q[stall] = robot.sample(k, generator)
                rows.cost = torch.where(stall, math.inf, rows.cost)
                rows.fresh = stall
            # 5. The tail: the few targets still open get more seeds.
            if len(rows) < TAIL_ROWS:
                open_ = (~solved).nonzero().squeeze(-1)
                have = torch.bincount(rows.pid, minlength=n)[open_]
                want = -(-(TAIL_ROWS - len(rows)) // open_.numel())
                # At most doubling per iteration: an easy target is done before it grows large.
                add = torch.minimum((opt.max_seeds - have).clamp(0, want), have)
                k = int(add.sum())
                if k:
                    seeds_used.index_add_(0, open_, add)
                    rows.extend(_Rows(robot.sample(k, generator), open_.repeat_interleave(add),
                                      m, opt.damping))

    keep_best(torch.ones(len(rows), dtype=torch.bool, device=dev))  # targets still open
    extra = {"loop_iterations": loop, "evaluations": evaluations,
             "seeds_used": seeds_used.reshape(problem.batch)}
    return q_out, iters_out, extra

