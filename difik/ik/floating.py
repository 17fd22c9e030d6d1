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

import dataclasses
import math

import numpy as np
import torch

from ..errors import InvalidArgumentError, ShapeError
from ..floating import matrix_to_quat, quat_to_matrix

#: virtual coordinates of the lifted robot, before the tree's
LIFT_COORDS = ("base_tx", "base_ty", "base_tz", "base_rx", "base_ry", "base_rz")
WORLD_FRAME = "difik_floating_world"


def _rot_y(deg):
    a = math.radians(deg)
    c, s = round(math.cos(a)), round(math.sin(a))
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]], dtype=np.float64)


def _rot_x(deg):
    a = math.radians(deg)
    c, s = round(math.cos(a)), round(math.sin(a))
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], dtype=np.float64)


def lifted_tree(tree):
    """The :class:`difik.urdf.TreeSpec` of ``tree`` on the six virtual joints."""
    A = {"x": _rot_y(90), "y": _rot_x(-90), "z": np.eye(4)}  # each takes z onto its axis
    axes = "xyzxyz"
    P, prev = [], np.eye(4)
    for a in axes:
        P.append(prev.T @ A[a])
        prev = A[a]
    # prev is A["z"] = I: the tree's joints and base frames hang off the last one unchanged.
    n6 = 6
    parent = np.concatenate([np.arange(-1, 5), np.where(tree.joint_parent < 0, 5,
                                                        tree.joint_parent + n6)])
    frame_joint = np.where(tree.frame_joint < 0, 5, tree.frame_joint + n6)
    mass = None if tree.frame_mass is None else np.concatenate([[0.0], tree.frame_mass])
    com = None if tree.frame_com is None else np.concatenate([np.zeros((1, 3)), tree.frame_com])
    inf = np.full(6, np.inf)
    return dataclasses.replace(
        tree,
        base=WORLD_FRAME,
        coord_names=LIFT_COORDS + tuple(tree.coord_names),
        coord_types=("prismatic",) * 3 + ("revolute",) * 3 + tuple(tree.coord_types),
        lower=np.concatenate([-inf, tree.lower]),
        upper=np.concatenate([inf, tree.upper]),
        joint_names=LIFT_COORDS + tuple(tree.joint_names),
        joint_types=("prismatic",) * 3 + ("revolute",) * 3 + tuple(tree.joint_types),
        joint_parent=parent.astype(tree.joint_parent.dtype),
        joint_level=np.concatenate([np.arange(1, 7), tree.joint_level + n6]).astype(
            tree.joint_level.dtype),
        joint_P=np.concatenate([np.stack(P), tree.joint_P]),
        joint_coord=np.concatenate([np.arange(6), tree.joint_coord + n6]).astype(
            tree.joint_coord.dtype),
        joint_scale=np.concatenate([np.ones(6), tree.joint_scale]),
        joint_offset=np.concatenate([np.zeros(6), tree.joint_offset]),
        frame_names=(WORLD_FRAME,) + tuple(tree.frame_names),
        frame_parent=np.concatenate([[-1], np.where(tree.frame_parent < 0, 0,
                                                    tree.frame_parent + 1)]).astype(
            tree.frame_parent.dtype),
        frame_joint=np.concatenate([[-1], frame_joint]).astype(tree.frame_joint.dtype),
        frame_offset=np.concatenate([np.eye(4)[None], tree.frame_offset]),
        velocity=None if tree.velocity is None else np.concatenate([inf, tree.velocity]),
        frame_mass=mass, frame_com=com)


def lifted(robot):
    """The fixed-base robot the solvers see for the floating ``robot`` (cached on it)."""
    L = robot.data.memo.get("lifted")
    if L is None:
        from ..robot import Robot

        assert len(robot.tree.frame_names) + 1 == len(lifted_tree(robot.tree).frame_names)
        L = Robot(tree=lifted_tree(robot.tree), urdf=robot.urdf, name=robot.name + " (lifted)",
                  dtype=robot.dtype, device=robot.device, urdf_path=robot.urdf_path,
                  source_format=robot.source_format)
        robot.data.memo["lifted"] = L
    return L


# ------------------------------------------------------------------------------------------
# Charts
# ------------------------------------------------------------------------------------------


def euler_xyz(R: torch.Tensor) -> torch.Tensor:
    """``(a, b, c)`` with ``R = Rx(a) Ry(b) Rz(c)``, ``(*batch, 3, 3)`` -> ``(*batch, 3)``."""
    b = torch.atan2(R[..., 0, 2], torch.sqrt(R[..., 0, 0] ** 2 + R[..., 0, 1] ** 2))
    a = torch.atan2(-R[..., 1, 2], R[..., 2, 2])
    c = torch.atan2(-R[..., 0, 1], R[..., 0, 0])
    return torch.stack([a, b, c], -1)


def euler_matrix(e: torch.Tensor) -> torch.Tensor:
    """``Rx(a) Ry(b) Rz(c)`` of ``(*batch, 3)``."""
    ca, cb, cc = torch.cos(e).unbind(-1)
    sa, sb, sc = torch.sin(e).unbind(-1)
    R = torch.stack([cb * cc, -cb * sc, sb,
                     ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
                     sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb], -1)
    return R.reshape(*e.shape[:-1], 3, 3)


def to_chart(p0, R0, q):
    """Floating ``q (..., nq)`` -> lifted ``(..., 6 + n)`` in the chart at ``(p0, R0)``
    (broadcast against ``q``'s leading axes)."""
    R = quat_to_matrix(q[..., 3:7])
    R0t = R0.transpose(-1, -2)
    t = (R0t @ (q[..., :3] - p0)[..., None])[..., 0]
    return torch.cat([t, euler_xyz(R0t @ R), q[..., 7:]], -1)


def from_chart(p0, R0, quat0, qL):
    """Lifted ``(..., 6 + n)`` -> floating ``(..., nq)``, the quaternion in ``quat0``'s
    hemisphere."""
    p = p0 + (R0 @ qL[..., :3, None])[..., 0]
    quat = matrix_to_quat(R0 @ euler_matrix(qL[..., 3:6]))
    quat = torch.where((quat * quat0).sum(-1, keepdim=True) < 0, -quat, quat)
    return torch.cat([p, quat, qL[..., 6:]], -1)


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
            if f == "com_xy":  # a horizontal point: the chart turns about z only (see solve)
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


def _yaw_only(R0):
    """The rotation about z closest to ``R0``'s heading: ``Rz(atan2(R[1, 0], R[0, 0]))``."""
    yaw = torch.atan2(R0[..., 1, 0], R0[..., 0, 0])
    c, s = torch.cos(yaw), torch.sin(yaw)
    o, i = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, o, s, c, o, o, o, i], -1).reshape(*yaw.shape, 3, 3)


def _batch_of(target):
    v = next(iter(target.values())) if isinstance(target, dict) else target
    t = v if isinstance(v, torch.Tensor) else np.asarray(v)
    return tuple(t.shape[:-2]) if tuple(t.shape[-2:]) == (4, 4) else tuple(t.shape[:-1])


def solve(solver, robot, target, q0=None, q_ref=None, *args, kind=None, world=None,
          self_collision=False, **kwargs):
    """``solver(lifted, ...)`` for the floating ``robot`` (``solver`` is
    :func:`difik.ik.solve` or :func:`difik.ik.solve_casadi`), its answers on the free flyer."""
    if world is not None or self_collision:
        raise InvalidArgumentError(
            "collision-aware IK (world=, self_collision=) does not support floating-base robots "
            "yet: fix the base (difik.load(..., floating=False)) for collision checks")
    L = lifted(robot)
    batch = _batch_of(target)
    p0, R0, quat0 = _chart(robot, q0, q_ref, batch)
    if isinstance(target, dict) and "com_xy" in target:
        # The horizontal projection stays horizontal in a chart that turns about z alone.
        R0 = _yaw_only(R0)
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
    res = solver(L, tgt, qL0, qLr, *args, kind=kind, **kwargs)
    q = from_chart(p0, R0, quat0, res.q)
    # One more round from the answer (a fresh chart) where the chart's pitch neared +-90 deg.
    pitch = res.q[..., 4].detach().abs()
    redo = ~res.success & (pitch > 1.2)
    if bool(redo.any()) and not torch.is_grad_enabled():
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
