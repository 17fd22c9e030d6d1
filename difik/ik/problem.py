"""The IK problem, built once from a call's arguments and solved by every loop: the options
(:class:`IKOptions`, :func:`resolve_options`), the targets packed per frame with their kinds,
weights and best-effort rotations, the seeds (``q0``, ``q_ref``, the seed table's entries) and
the limits (:class:`IKProblem`, :func:`build_problem`)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import InputTypeError, InvalidArgumentError, ShapeError
from ..geometry import as_target
from ..robot import Robot


@dataclass(frozen=True)
class IKOptions:
    """Options of :func:`solve`; the defaults work for 5-8 joint arms and the planar arms.

    Attributes:
        pos_tol: position tolerance [m]: success needs ``pos_err <= pos_tol``.
        rot_tol: rotation tolerance [rad]: success needs ``rot_err <= rot_tol`` (pose targets).
        num_seeds: random seeds per target at the start, in addition to ``q0``'s.
        max_seeds: the most seeds one target runs at once; targets still open when few rows are
            left get extra seeds up to this number.
        max_iterations: iterations of the batched loop: the most any target can get.
        seed_iterations: iterations one seed may run before it is replaced by a new one.
        restarts: replace stalled seeds by new random ones (False: each seed runs to the end).
        rot_weight: weight of the rotation error [m/rad] against the position error in the cost
            ``|p_t - p|^2 + rot_weight^2 |log(R_t R^T)|^2`` (> 0). To put the position first and
            reach the rotation only as far as the joints allow, use ``rotation="best_effort"``
            (not a weight: a prioritised step); to ignore the rotation, pass the position
            ``target[..., :3, 3]``.
        ref_gain: with ``q_ref``: the fraction ``(0, 1]`` of the null-space step towards
            ``q_ref`` taken per iteration once a row meets the tolerances (1: the full
            projected step, ``dq = J^+ e + (I - J^+ J)(q_ref - q)``). It costs no accuracy: the
            answer still meets the tolerances and is a local minimiser of ``1/2 |q - q_ref|^2``
            over the solutions; a smaller gain only takes more iterations.
        seed_table: small cold-start problems (no ``q0``, no ``q_ref``) on a serial chain start
            from a fixed 65536-entry table of configurations (built once per robot, ~0.3 s):
            the entry whose pose is nearest the target runs the first block of iterations
            alone, then the next two nearest and random ones, ``num_seeds`` in all, join a
            target still open (Panda, one target per call: 66% solved by the first seed within 6
            steps, against 2% of random seeds within 5); restarts are random.
        warm_iterations: with ``q0``: iterations its seeds run alone before ``num_seeds`` random
            seeds join a target still open (a warm start converges in a few). ``q_ref``
            without ``q0`` (its first seed, farther than a tracking start) runs at least
            ``seed_iterations`` alone.
        candidates: ``rotation="best_effort"`` without ``q0``: answers from different seeds
            (each a local minimum of the rotation error over the position's solutions; the
            seeds are the seed table's nearest entries first, then random) compared before the
            least rotation error is returned; 1: the first answer (measured on 40 SO-101
            targets 0.05 rad off a reachable pose: within 1e-4 rad of CasADi's optimum on 95%
            / 97.5% / 100% with 1 / 2 / 4, at 1 / 1.6 / 2.4 times the time). With ``q0`` the
            answer reached from ``q0`` is kept (continuity when tracking).
        damping: initial LM damping factor ``mu`` of a seed: ``lambda = mu * cost + floor``.
        max_step: the largest change of one joint in one step [rad or m] (``inf``: no cap).
        threads: torch's intra-op threads during the solve (restored afterwards), or None to keep
            torch's setting. The solve's tensors are small (thousands of rows), so threading
            costs more than it gains; on a loaded machine much more (1000 Panda targets: 0.15 s
            on one thread, 1.7-5.7 s on two, on a 2-core machine at load 4).
    """

    pos_tol: float = 1e-5
    rot_tol: float = 1e-4
    num_seeds: int = 4
    max_seeds: int = 256
    max_iterations: int = 200
    seed_iterations: int = 40
    restarts: bool = True
    rot_weight: float = 1.0
    damping: float = 0.1
    max_step: float = 1.0
    threads: int | None = 1
    ref_gain: float = 1.0
    warm_iterations: int = 8
    seed_table: bool = True
    candidates: int = 4

    def __post_init__(self):
        if isinstance(self.rot_weight, (int, float)) and not isinstance(self.rot_weight, bool) \
                and self.rot_weight == 0:
            raise InvalidArgumentError(
                "IKOptions.rot_weight must be > 0; for position first with the rotation as close "
                "as the joints allow use solve(..., rotation='best_effort'); to ignore the "
                "rotation pass the position target[..., :3, 3]")
        for name in ("pos_tol", "rot_tol", "rot_weight", "damping", "max_step"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or (
                    math.isinf(v) and name != "max_step"):
                raise InvalidArgumentError(
                    f"IKOptions.{name} must be a finite number > 0"
                    f"{' (or inf)' if name == 'max_step' else ''}, got {v!r}")
        if isinstance(self.ref_gain, bool) or not isinstance(self.ref_gain, (int, float)) or \
                not 0 < self.ref_gain <= 1:
            raise InvalidArgumentError(f"IKOptions.ref_gain must be in (0, 1], got "
                                       f"{self.ref_gain!r}")
        for name, least in (("num_seeds", 0), ("max_seeds", 1), ("max_iterations", 1),
                            ("seed_iterations", 1), ("warm_iterations", 0), ("candidates", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise InvalidArgumentError(f"IKOptions.{name} must be an int >= {least}, got {v!r}")
        if self.threads is not None and (isinstance(self.threads, bool) or
                                         not isinstance(self.threads, int) or self.threads < 1):
            raise InvalidArgumentError(f"IKOptions.threads must be None or an int >= 1, got "
                                       f"{self.threads!r}")
        if not isinstance(self.seed_table, bool):
            raise InvalidArgumentError(f"IKOptions.seed_table must be a bool, got "
                                       f"{self.seed_table!r}")
        if not isinstance(self.restarts, bool):
            raise InvalidArgumentError(f"IKOptions.restarts must be a bool, got {self.restarts!r}")


# ------------------------------------------------------------------------------------------------
# Building the problem
# ------------------------------------------------------------------------------------------------


@dataclass
class IKProblem:
    """A validated, flattened batch of IK problems (what :func:`solve` iterates on).

    Attributes:
        robot: the robot.
        kind: ``"pose"`` or ``"position"`` (one frame), ``"frames"`` (a dict of targets).
        target: the validated target, ``(*batch, 4, 4)`` or ``(*batch, 3)``, or for several
            frames the dict ``{frame: tensor}`` (each broadcast to ``batch``).
        batch: the batch shape ``(*batch)``.
        p_target: ``(N, 3)`` target positions [m], N = prod(batch) (one frame; None for several).
        R_target: ``(N, 3, 3)`` target rotations, or None for position targets or several frames.
        seeds: ``(N, S0, dof)`` the caller's seeds (``q0``), inside the limits, S0 may be 0.
        frames: None (the end effector) or the frame names, in the dict's order.
        kinds: ``(F,)`` "pose" or "position" per frame.
        best: ``(F,)`` bool: the frame's rotation is best effort (``rotation="best_effort"``).
        weights: ``(F,)`` per-frame weights of the error rows.
        q_ref: ``(N, dof)`` reference posture or None.
    """

    robot: object
    kind: str
    target: object
    batch: tuple
    p_target: torch.Tensor | None
    R_target: torch.Tensor | None
    seeds: torch.Tensor
    frames: list | None = None
    kinds: list = dataclasses.field(default_factory=list)
    best: list = dataclasses.field(default_factory=list)
    weights: list = dataclasses.field(default_factory=list)
    q_ref: torch.Tensor | None = None

    @property
    def n(self) -> int:
        return math.prod(self.batch)

    @property
    def layout(self) -> Layout:
        return Layout(None if self.frames is None else tuple(self.frames), tuple(self.kinds),
                      tuple(self.best), tuple(self.weights))

    @property
    def plain(self) -> bool:
        """One frame, rotation in full (or a position), no q_ref: the PyTorch loop's case."""
        return self.frames is None and not any(self.best) and self.q_ref is None


_ROTATIONS = ("full", "best_effort")


def check_frames(robot, frames) -> None:
    """Refuse a frame name the robot does not have (a :class:`difik.errors.UnknownLinkError`
    naming the ones it has and the centre of mass's) or a key that is not a string."""
    for f in frames:
        if not isinstance(f, str):
            raise InputTypeError(f"dict target keys must be frame names, got {f!r}")
    known = getattr(robot, "frames", None)
    if known is None:
        raise InvalidArgumentError("several frames need a robot with named frames "
                                   "(robot.frames); this one has only its end effector")
    from . import com

    missing = [f for f in frames if f not in known and not com.is_com(robot, f)]
    if missing:
        from ..errors import UnknownLinkError
        raise UnknownLinkError(missing[0], list(known) + [com.COM, com.COM_XY, "com_support"])


def layout_of(frames, kinds, rotation, weights):
    """The :class:`Layout` of targets of ``kinds`` on ``frames`` (None: the end effector), from
    the ``rotation`` and ``weights`` options (one value, or a dict per frame; refused where
    they do not fit): what :func:`build_problem`, the plain front end of :func:`solve` and the
    Tracker each read from their arguments."""
    if frames is None:
        if weights is not None:
            raise InvalidArgumentError("weights= is for several frames (a dict target); for one "
                                       "frame use rot_weight")
        if isinstance(rotation, dict):
            raise InvalidArgumentError("a rotation dict is for several frames; pass 'full' or "
                                       "'best_effort'")
        rot, wts = [_check_rotation(rotation)], [1.0]
    else:
        rot = _per_frame(rotation, list(frames), "rotation", _check_rotation)
        wts = _per_frame(weights, list(frames), "weights", _check_weight)
    best = [r == "best_effort" and k == "pose" for r, k in zip(rot, kinds)]
    return Layout(None if frames is None else tuple(frames), tuple(kinds), tuple(best),
                  tuple(wts))


@dataclass(frozen=True)
class Layout:
    """What a target asks apart from its values, and the key of every kernel compiled for it:
    the frames (None: the end effector), each one's kind ("pose" / "position"), whether its
    rotation is best effort (position first, the rotation as close as the joints allow) and
    its weight. Two calls whose targets differ only in value share a layout, hence their
    compiled kernels."""

    frames: tuple | None
    kinds: tuple
    best: tuple
    weights: tuple

    @property
    def judged(self) -> list:
        """Per frame: a rotation success needs (a pose in full)."""
        return [k == "pose" and not b for k, b in zip(self.kinds, self.best)]


def _per_frame(value, frames, name, check):
    """A per-frame option: one value for every frame, or a dict {frame: value}."""
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(frames))
        if unknown:
            raise InvalidArgumentError(f"{name} names frame(s) {unknown} that are not targets; "
                                       f"the target frames are {frames}")
        return [check(value.get(f, None)) for f in frames]
    return [check(value)] * len(frames)


def _check_rotation(r):
    r = "full" if r is None else r
    if r not in _ROTATIONS:
        raise InvalidArgumentError(f"rotation must be 'full' or 'best_effort', got {r!r}")
    return r


def _check_weight(w):
    w = 1.0 if w is None else w
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not (0 < w < math.inf):
        raise InvalidArgumentError(f"a frame weight must be a finite number > 0, got {w!r}")
    return float(w)


def _as_seeds(robot, value, name, batch, n, per_row_extra_axis=True):
    """``q0``/``q_ref`` validated and broadcast: ``(N, S, dof)`` (or ``(N, dof)`` when
    ``per_row_extra_axis`` is False)."""
    dof = robot.dof
    q = robot.as_q(value, name=name)
    if not bool(torch.isfinite(q).all()):
        raise InvalidArgumentError(f"{name} contains NaN or inf")
    if per_row_extra_axis and q.dim() == len(batch) + 2:  # (*batch, seeds, dof)
        lead, s0 = q.shape[:-2], q.shape[-2]
    elif q.dim() <= len(batch) + 1:  # (*batch, dof), leading axes broadcast
        lead, s0 = q.shape[:-1], 1
        q = q.unsqueeze(-2)
    else:
        want = f"(*batch, {dof})" + (f" or (*batch, seeds, {dof})" if per_row_extra_axis else "")
        raise ShapeError(name, tuple(q.shape), f"{want} with batch = {batch}")
    if tuple(lead) == batch:  # the common case, without broadcasting's cost
        shape = batch
    else:
        try:
            shape = torch.broadcast_shapes(tuple(lead), batch)
        except RuntimeError:
            shape = None
    if shape != batch:
        want = f"(*batch, {dof})" + (f" or (*batch, seeds, {dof})" if per_row_extra_axis else "")
        raise ShapeError(name, tuple(q.shape),
                         f"{want} with batch = {batch} (leading axes broadcastable to the "
                         "target's)")
    out = q.expand(*batch, s0, dof).reshape(n, s0, dof)
    return out if per_row_extra_axis else out[:, 0]


def build_problem(robot, target, q0=None, q_ref=None, kind=None, rotation="full",
                  weights=None) -> IKProblem:
    """Validate ``target`` (and ``q0``, ``q_ref``) for ``robot`` and flatten them into an
    :class:`IKProblem`.

    Args:
        target: ``(*batch, 4, 4)`` poses ``T_base_ee`` or ``(*batch, 3)`` positions [m], or a dict
            ``{frame: pose or position}`` (batch shapes broadcast together).
        q0: optional seeds, ``(*batch, dof)`` (one per target) or ``(*batch, seeds, dof)``;
            leading axes broadcast against ``batch``. Seeds outside the limits are projected in.
        q_ref: optional reference posture ``(dof,)`` or ``(*batch, dof)``.
        kind: None (from the shape), "pose" or "position"; needed for a ``(..., 3, 3)`` target.
        rotation: "full" or "best_effort", or a dict ``{frame: ...}`` for several frames.
        weights: several frames only: a dict ``{frame: weight}`` (default 1 each).

    Raises:
        ShapeError: a target of another shape (or an ambiguous ``(..., 3, 3)`` one without
            ``kind``), or ``q0``/``q_ref`` of the wrong width or batch shape.
        InvalidTargetError: NaN/inf in the target (the message names the batch index), a
            rotation that is not orthonormal (to :data:`difik.geometry.ORTHONORMAL_TOL`) or a
            reflection, a bad bottom row.
        InvalidArgumentError: NaN/inf in ``q0`` or ``q_ref``, a bad ``rotation``/``weights``.
        InputTypeError: a non-numeric target or ``q0``, a float16/bfloat16 target (use
            float32 or float64), or ``robot`` not a :class:`difik.Robot`.
    """
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot must be a difik.Robot (see difik.load), got "
                             f"{type(robot).__name__}")
    dof = robot.dof
    if isinstance(target, dict):
        if not target:
            raise InvalidArgumentError("a dict target needs at least one {frame: target}")
        frames = list(target)
        check_frames(robot, frames)
        from . import com

        layout_of(frames, ["pose"] * len(frames), rotation, weights)  # the options' checks
        kind_of = kind if isinstance(kind, dict) else {f: kind for f in frames}
        ts, kinds = {}, []
        for f in frames:
            if com.is_com(robot, f):  # the centre of mass: a point
                t, k = com.as_target(target[f], f, robot.dtype, robot.device), "position"
            else:
                t, k = as_target(target[f], robot.dtype, robot.device, name=f"target[{f!r}]",
                                 kind=kind_of.get(f))
            ts[f], _ = t, kinds.append(k)
        shapes = [tuple(ts[f].shape[:-2] if k == "pose" else ts[f].shape[:-1])
                  for f, k in zip(frames, kinds)]
        try:  # (torch.broadcast_shapes imports sympy on its first call: ~1 s)
            batch = shapes[0] if len(set(shapes)) == 1 else tuple(
                torch.broadcast_shapes(*shapes))
        except RuntimeError as exc:
            raise ShapeError("target", tuple(len(t.shape) for t in ts.values()),
                             "per-frame targets with broadcastable batch shapes") from exc
        for f, k in zip(frames, kinds):
            ts[f] = ts[f].expand(*batch, *((4, 4) if k == "pose" else (3,)))
        p_target = R_target = None
        kind_all = "frames"
        t_all = ts
    else:
        if robot.ee is None:
            raise InvalidArgumentError(
                f"robot {robot.name!r} is a tree without a single end effector: pass the targets "
                "as a dict {frame: pose (*batch, 4, 4) or position (*batch, 3)}, frames from "
                "robot.frames (e.g. its leaves: " + ", ".join(robot.leaves[:4]) + ")")
        layout_of(None, ["pose"], rotation, weights)  # the options' checks, first
        t, kind_all = as_target(target, robot.dtype, robot.device, kind=kind)
        batch = tuple(t.shape[:-2]) if kind_all == "pose" else tuple(t.shape[:-1])
        n = math.prod(batch)
        if kind_all == "pose":
            flat = t.reshape(n, 4, 4)
            p_target, R_target = flat[:, :3, 3].contiguous(), flat[:, :3, :3].contiguous()
        else:
            p_target, R_target = t.reshape(n, 3), None
        frames, kinds = None, [kind_all]
        t_all = t
    lay = layout_of(frames, kinds, rotation, weights)
    best, wts = list(lay.best), list(lay.weights)
    n = math.prod(batch)
    qr = None if q_ref is None else _as_seeds(robot, q_ref, "q_ref", batch, n,
                                              per_row_extra_axis=False)
    if q0 is not None:
        seeds = robot.clamp(_as_seeds(robot, q0, "q0", batch, n))
    elif qr is not None:  # q_ref without q0: its own descent first (clamped into the limits)
        seeds = robot.clamp(qr.detach())[:, None]
    else:
        seeds = torch.empty(n, 0, dof, dtype=robot.dtype, device=robot.device)
    return IKProblem(robot=robot, kind=kind_all, target=t_all, batch=batch, p_target=p_target,
                     R_target=R_target, seeds=seeds, frames=frames, kinds=kinds, best=best,
                     weights=wts, q_ref=qr)


# --------------------------------------------------------------------------------------------
# The targets' one packed layout, and the one judgement of a returned q
# --------------------------------------------------------------------------------------------


def pack_targets(ts, out=None) -> np.ndarray:
    """The targets of every frame in the one layout every CPU loop reads (the SX kernels, the
    penalty loop, the Tracker's tick): 12 numbers per frame, ``p_t`` then ``R_t`` row-major
    (zeros for a position's rotation). ``ts``: per frame a float64 numpy ``(N, 4, 4)`` pose or
    ``(N, 3)`` position (or ``(4, 4)`` / ``(3,)`` with ``out`` of shape ``(12 F,)``); written
    into ``out`` where given (a position leaves that frame's rotation entries as they are)."""
    if out is None:
        out = np.zeros((len(ts[0]), 12 * len(ts)))
    for i, t in enumerate(ts):
        o = out[..., 12 * i:12 * i + 12]
        if t.shape[-2:] == (4, 4):
            o[..., :3] = t[..., :3, 3]
            o[..., 3:] = t[..., :3, :3].reshape(*t.shape[:-2], 9)
        else:
            o[..., :3] = t
    return out


def problem_targets(problem) -> list:
    """The problem's targets per frame as float64 numpy ``(N, 4, 4)`` or ``(N, 3)`` (the
    input of :func:`pack_targets`)."""
    n = problem.n
    if problem.frames is None:
        if problem.R_target is None:
            return [problem.p_target.detach().cpu().double().numpy().reshape(n, 3)]
        T = np.zeros((n, 4, 4))
        T[:, :3, 3] = problem.p_target.detach().cpu().double().numpy()
        T[:, :3, :3] = problem.R_target.detach().cpu().double().numpy()
        return [T]
    return [problem.target[f].detach().cpu().double().numpy().reshape(
        (n, 4, 4) if k == "pose" else (n, 3)) for f, k in zip(problem.frames, problem.kinds)]


def judge(q, pos, rot, lower, upper, judged, pos_tol, rot_tol):
    """``success``: every frame within ``pos_tol`` (``pos (N, F)`` or ``(N,)``), every judged
    rotation (``judged (F,)``: a full-rotation pose) within ``rot_tol``, and ``q (N, dof)``
    inside ``[lower, upper]`` (NaN fails). Numpy; one row (``q (dof,)``) in plain Python, a
    single call's cost."""
    judged = np.asarray(judged, dtype=bool)
    if q.ndim == 1:
        lo, hi = lower.tolist(), upper.tolist()
        ok = all(lo[j] <= x <= hi[j] and math.isfinite(x) for j, x in enumerate(q.tolist()))
        ps, rs = np.atleast_1d(pos).tolist(), np.atleast_1d(rot).tolist()
        ok = ok and all(p_ <= pos_tol for p_ in ps) and all(
            r_ <= rot_tol for r_, j in zip(rs, judged.tolist()) if j)
        return np.array(ok)
    ok = ((q >= lower) & (q <= upper)).all(-1) & np.isfinite(q).all(-1)
    if pos.ndim == 1:
        ok &= pos <= pos_tol
        if judged[0]:
            ok &= rot <= rot_tol
        return ok
    ok &= (pos <= pos_tol).all(-1)
    return ok & ((rot <= rot_tol) | ~judged).all(-1)


def resolve_options(options, default, overrides: dict, what: str):
    """``options`` (or ``default``, an instance of the options dataclass) with ``overrides``
    applied; an unknown field or an ``options`` of another type is refused, naming the right
    ones. ``what`` names the options in messages ("IK", "Tracker")."""
    cls = type(default)
    opt = options if options is not None else default
    if not isinstance(opt, cls):
        article = "an" if cls.__name__[0] in "AEIOU" else "a"
        raise InputTypeError(f"options must be {article} {cls.__name__}, got "
                             f"{type(opt).__name__}")
    if overrides:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise InvalidArgumentError(f"unknown {what} option(s) {', '.join(unknown)}; the "
                                       f"options are: {', '.join(sorted(names))}")
        opt = dataclasses.replace(opt, **overrides)
    return opt
