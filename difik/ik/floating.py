"""IK for floating-base robots: the solvers run on a fixed-base *lifted* robot.

A free flyer has no box limits and its rotation lives on SO(3), so the solvers (the SX loop, the
PyTorch loop, IPOPT, the Tracker) do not see it directly. Each call works in a chart centred on
the starting base pose ``T0`` (from ``q0``; the neutral pose without one):

- the targets are expressed in ``T0``'s frame (``T0^-1 T``), so the chart's origin is the start;
- the lifted robot is the same tree on six unbounded virtual joints: translations along x, y, z,
  then rotations about x, y', z'' (``T0^-1 T_base = Trans(t) Rx(a) Ry(b) Rz(c)``), seeded at 0
  (coordinates without finite limits are never drawn at random);
- the answer's base pose is ``T0 Trans(t) Rx(a) Ry(b) Rz(c)`` turned into a unit quaternion in
  the hemisphere of ``q0``'s, so the base moves on the manifold and the quaternion never drifts
  off the unit sphere.

The chart is singular where ``b = +-pi/2`` (the base pitched by 90 degrees about its own y axis
from the start); turns of the base beyond that in one call are solved again from the answer
(a fresh chart), once.
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import InvalidArgumentError, ShapeError
from ..floating import from_chart, lifted, quat_to_matrix, to_chart
from .support import COM_SUPPORT, as_support

def _target_in_chart(value, p0, R0, kind_hint):
    """A pose ``(*b, 4, 4)`` or a position ``(*b, 3)`` in the chart's frame (the base pose's
    batch axes broadcast with the target's)."""
    t = value if isinstance(value, torch.Tensor) else torch.as_tensor(
        np.asarray(value, dtype=np.float64))
    t = t.to(dtype=p0.dtype, device=p0.device)
    pose = t.shape[-2:] == (4, 4) and kind_hint != "position"
    R0t = R0.transpose(-1, -2)
    if pose:
        top = torch.cat([R0t @ t[..., :3, :3], (R0t @ (t[..., :3, 3] - p0)[..., None])], -1)
        return torch.cat([top, t[..., 3:, :].expand(*top.shape[:-2], 1, 4)], -2)
    return (R0t @ (t - p0)[..., None])[..., 0]


# ------------------------------------------------------------------------------------------
# The solve
# ------------------------------------------------------------------------------------------


def _chart(robot, q0, q_ref, batch):
    """The chart's base pose ``(p0, R0, quat0)``: ``q0``'s base (its first seed's, for
    ``(*batch, seeds, nq)``), else ``q_ref``'s, else the neutral pose."""
    start = q0 if q0 is not None else q_ref
    if start is None:
        start = robot.neutral()
    start = robot.as_q(start, "q0" if q0 is not None else "q_ref")
    if not bool(torch.isfinite(start).all()):
        raise InvalidArgumentError(("q0" if q0 is not None else "q_ref") + " contains NaN or inf")
    first = start
    if q0 is not None and start.dim() == len(batch) + 2:
        first = start[..., 0, :]
    quat0 = first[..., 3:7]
    norm = quat0.norm(dim=-1, keepdim=True)
    if not bool((norm > 0).all()):
        raise InvalidArgumentError("the base quaternion q[3:7] is zero: a base orientation needs "
                                   "a non-zero quaternion [qx, qy, qz, qw]")
    return first[..., :3], quat_to_matrix(quat0), quat0 / norm


def _map_targets(target, p0, R0, kind):
    if isinstance(target, dict):
        kinds = kind if isinstance(kind, dict) else {}
        out = {}
        for f, v in target.items():
            if f == COM_SUPPORT:  # a region on the ground: the chart turns about z only
                out[f] = as_support(v).in_frame(p0, R0)
            elif f == "com_xy":  # a horizontal point: the chart turns about z only (see solve)
                t = v if isinstance(v, torch.Tensor) else torch.as_tensor(
                    np.asarray(v, dtype=np.float64))
                t = t.to(dtype=p0.dtype, device=p0.device)
                if t.dim() == 0 or t.shape[-1] != 2:
                    raise ShapeError("target['com_xy']", tuple(t.shape), "(*batch, 2): the "
                                     "centre of mass's horizontal projection (x, y)")
                t3 = torch.cat([t, torch.zeros_like(t[..., :1])], -1)
                out[f] = _target_in_chart(t3, p0, R0, "position")[..., :2]
            else:
                out[f] = _target_in_chart(v, p0, R0, kinds.get(f))
        return out
    return _target_in_chart(target, p0, R0, kind)


def _collide(world, self_collision, p0, R0) -> dict:
    """The collision arguments of the lifted robot's solve: the obstacles in the chart's frame
    (``p0 (3,)``, ``R0 (3, 3)``)."""
    return dict(world=None if world is None else world.in_frame(
        p0.detach().cpu().double().numpy(), R0.detach().cpu().double().numpy()),
        self_collision=self_collision)


def _yaw_only(R0):
    """The rotation about z closest to ``R0``'s heading: ``Rz(atan2(R[1, 0], R[0, 0]))``."""
    yaw = torch.atan2(R0[..., 1, 0], R0[..., 0, 0])
    c, s = torch.cos(yaw), torch.sin(yaw)
    o, i = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, o, s, c, o, o, o, i], -1).reshape(*yaw.shape, 3, 3)


def _batch_of(target):
    v = next(v for f, v in target.items() if f != COM_SUPPORT) if isinstance(target, dict) \
        else target
    t = v if isinstance(v, torch.Tensor) else np.asarray(v)
    return tuple(t.shape[:-2]) if tuple(t.shape[-2:]) == (4, 4) else tuple(t.shape[:-1])


def _plain(v) -> np.ndarray | None:
    """``v`` as float64 numpy where it is a plain value (no gradient asked), else None."""
    if isinstance(v, torch.Tensor):
        return None if v.requires_grad or v.device.type != "cpu" else v.detach().double().numpy()
    if isinstance(v, np.ndarray) and v.dtype in (np.float64, np.float32):
        return v.astype(np.float64, copy=False)
    return None


def _single(robot, target, q0, q_ref, kind):
    """One target, one start, no gradient asked, a float64 CPU robot: the chart's arithmetic in
    numpy (:mod:`difik.ik.tracker_floating`'s copies of the formulas below, which the Tracker
    runs every tick), not torch's per-op cost on 3-vectors (most of a single call's front end).
    ``(targets in the chart, qL0, qLr, (p0, R0, quat0))``, or None where it does not apply."""
    from .tracker_floating import _in_chart, _quat_matrix, _to_chart, _yaw

    if robot.dtype != torch.float64 or robot.device.type != "cpu" or not isinstance(target, dict):
        return None
    if isinstance(kind, str) or (isinstance(kind, dict) and kind):
        return None
    starts = [None if x is None else _plain(x) for x in (q0, q_ref)]
    if any(x is not None and (s is None or s.shape != (robot.nq,))
           for x, s in zip((q0, q_ref), starts)):
        return None
    values = {}
    for f, v in target.items():
        if f == COM_SUPPORT:
            values[f] = v
            continue
        a = _plain(v)
        if a is None or a.shape not in ((4, 4), (3,), (2,)) or (a.shape == (2,) and
                                                                f != "com_xy"):
            return None
        values[f] = a
    for name, x in zip(("q0", "q_ref"), (q0, q_ref)):
        if x is not None:
            robot.as_q(x, name)  # the clear errors (NaN, a zero quaternion)
    start = next((s for s in starts if s is not None), None)
    if start is None:
        start = robot.neutral().numpy()
    p0, quat0 = start[:3], start[3:7] / np.linalg.norm(start[3:7])
    R0 = _quat_matrix(*quat0)
    if "com_xy" in values or COM_SUPPORT in values:
        R0 = _yaw(R0)
    tgt = {}
    for f, a in values.items():
        if f == COM_SUPPORT:
            tgt[f] = as_support(a).in_frame(p0, R0)
        elif a.shape == (4, 4) and not np.array_equal(a[3], [0.0, 0.0, 0.0, 1.0]):
            return None  # (the torch path names the bad bottom row)
        else:
            tgt[f] = _in_chart(a, f, p0, R0)
    if starts[0] is not None:
        qL0 = torch.from_numpy(_to_chart(p0, R0, starts[0]))
    elif starts[1] is None:
        qL0 = torch.from_numpy(np.concatenate([np.zeros(6), robot.neutral().numpy()[7:]]))
    else:
        qL0 = None
    qLr = None if starts[1] is None else torch.from_numpy(_to_chart(p0, R0, starts[1]))
    return tgt, qL0, qLr, (p0, R0, quat0)


def solve(solver, robot, target, q0=None, q_ref=None, *args, kind=None, world=None,
          self_collision=False, **kwargs):
    """``solver(lifted, ...)`` for the floating ``robot`` (``solver`` is
    :func:`difik.ik.solve` or :func:`difik.ik.solve_casadi`), its answers on the free flyer."""
    L = lifted(robot)
    fast = None if (world is not None or self_collision) else _single(robot, target, q0, q_ref,
                                                                      kind)
    if fast is not None:
        from .tracker_floating import _from_chart

        tgt, qL0, qLr, (p0, R0, quat0) = fast
        res = solver(L, tgt, qL0, qLr, *args, kind=kind, **kwargs)
        q = torch.from_numpy(_from_chart(p0, R0, quat0, res.q.detach().numpy()))
        if not bool(res.success) and abs(float(res.q[4])) > 1.2 and not torch.is_grad_enabled():
            return solve(solver, robot, target, q, None, *args, kind=kind, **kwargs)
        res.q = q
        if res.extra is not None:
            res.extra["chart"] = "lifted base: translations and x-y-z angles about q0's base pose"
        return res
    batch = _batch_of(target)
    p0, R0, quat0 = _chart(robot, q0, q_ref, batch)
    if isinstance(target, dict) and ("com_xy" in target or COM_SUPPORT in target):
        # The horizontal projection stays horizontal in a chart that turns about z alone.
        R0 = _yaw_only(R0)
    collide = {}
    if world is not None or self_collision:
        # the obstacles in the chart's frame: one chart for the batch (its first start's)
        if p0.dim() > 1:
            p0, R0, quat0 = (p0.reshape(-1, 3)[0], R0.reshape(-1, 3, 3)[0],
                             quat0.reshape(-1, 4)[0])
        collide = _collide(world, self_collision, p0, R0)
    tgt = _map_targets(target, p0, R0, kind)
    if q0 is not None:
        q0_ = robot.as_q(q0, "q0")
        seeds_axis = q0_.dim() == len(batch) + 2
        qL0 = to_chart(p0[..., None, :] if seeds_axis else p0,
                       R0[..., None, :, :] if seeds_axis else R0, q0_)
    elif q_ref is None:  # no start: the neutral pose (the chart's origin), random seeds after it
        qL0 = torch.cat([torch.zeros(6, dtype=robot.dtype, device=robot.device),
                         robot.neutral()[7:]])
    else:  # q_ref alone: random seeds, the base at q_ref's (the chart's origin)
        qL0 = None
    qLr = None if q_ref is None else to_chart(p0, R0, robot.as_q(q_ref, "q_ref"))
    res = solver(L, tgt, qL0, qLr, *args, kind=kind, **collide, **kwargs)
    q = from_chart(p0, R0, quat0, res.q)
    # One more round from the answer (a fresh chart) where the chart's pitch neared +-90 deg.
    pitch = res.q[..., 4].detach().abs()
    redo = ~res.success & (pitch > 1.2)
    if bool(redo.any()) and not torch.is_grad_enabled() and not collide:
        res2 = solve(solver, robot, target, q.detach(), None, *args, kind=kind, **kwargs)
        better = res2.success | ~res.success
        q = torch.where(redo[..., None] & better[..., None], res2.q, q)
        for name in ("success", "pos_err", "rot_err", "iterations"):
            a, b = getattr(res, name), getattr(res2, name)
            m = redo.reshape(redo.shape + (1,) * (a.dim() - redo.dim()))
            setattr(res, name, torch.where(m & better.reshape(m.shape), b, a))
    res.q = q
    if res.extra is not None:
        res.extra["chart"] = "lifted base: translations and x-y-z angles about q0's base pose"
    return res


def solve_path(path_solver, robot, targets, q0=None, dt=0.05, *, q_ref=None, kind=None,
               world=None, self_collision=False, **kwargs):
    """``path_solver(lifted, ...)`` (:func:`difik.ik.solve_path`) for the floating ``robot``:
    the whole path in one chart at the start's base pose (turned about z alone where a
    centre-of-mass target asks for a level one), the answer's configurations back on the free
    flyer (unit quaternions in the start's hemisphere)."""
    L = lifted(robot)
    qs = {}
    for name, x in (("q0", q0), ("q_ref", q_ref)):
        qs[name] = None if x is None else robot.as_q(x, name)
        if qs[name] is not None and qs[name].dim() != 1:
            raise ShapeError(name, tuple(qs[name].shape),
                             f"({robot.nq},): one configuration [x y z qx qy qz qw, joints]")
    p0, R0, quat0 = _chart(robot, q0, q_ref, ())
    if isinstance(targets, dict) and ("com_xy" in targets or COM_SUPPORT in targets):
        R0 = _yaw_only(R0)
    collide = _collide(world, self_collision, p0, R0) if (
        world is not None or self_collision) else {}
    tgt = _map_targets(targets, p0, R0, kind)
    qL0 = None if q0 is None else to_chart(p0, R0, qs["q0"])
    qLr = None if q_ref is None else to_chart(p0, R0, qs["q_ref"])
    res = path_solver(L, tgt, qL0, dt, q_ref=qLr, kind=kind, **collide, **kwargs)
    res.q = from_chart(p0, R0, quat0, res.q)
    res.extra["chart"] = "lifted base: translations and x-y-z angles about the start's base pose"
    return res
