"""The Tracker on a floating robot: each tick runs the fixed-base Tracker on the lifted robot
(:func:`difik.floating.lifted`) in a chart centred on the current base pose.

Every tick:

1. the chart is the current base pose ``(p, R)`` (turned about z alone when the centre of
   mass's ``"com_xy"`` is a target: a horizontal projection stays horizontal there);
2. the state in the chart is ``[0, 0, 0, 0, 0, 0, joints]`` (the base's roll and pitch where
   the chart turns about z alone), the targets and ``q_ref`` are expressed in the chart's frame
   (the chart's arithmetic in numpy here: the formulas of :mod:`difik.floating`);
3. one tick of the lifted robot's Tracker: its velocity box holds the base's six coordinates
   (translations along the chart's axes, x-y-z angles about them; the box is one tick of
   ``velocity_limits[:6]``, unbounded by default) and the joints;
4. the answer returns to the free flyer through the chart (:func:`difik.floating.from_chart`):
   the base moves on the manifold, its quaternion stays unit and in the previous one's
   hemisphere.

The chart is centred on the current pose every tick, so its x-y-z angles stay near zero, far
from their singularity at 90 degrees of pitch. With ``world=`` the obstacles must be expressed
in the chart, so the chart stays put instead: level with the ground at the start's base pose,
made again (the world moved into it, the lifted Tracker's distances rebuilt, its programs kept)
only when the base tilts past :data:`RECHART` in it. The program compiled for a target layout is the
lifted Tracker's, built once; a new tick sets values only.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import InputTypeError, InvalidArgumentError, ShapeError
from ..floating import lifted
from ..world import World
from .support import COM_SUPPORT, as_support, checked

# The chart's arithmetic on one configuration, in numpy (torch's per-op overhead on 3-vectors
# was most of a tick): difik.floating's quat_to_matrix, matrix_to_quat, euler_xyz,
# euler_matrix, to_chart and from_chart, the same formulas.


def _quat_matrix(x, y, z, w):
    s = 2.0 / (x * x + y * y + z * z + w * w)
    xx, yy, zz, xy, xz, yz = s * x * x, s * y * y, s * z * z, s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return np.array([[1 - yy - zz, xy - wz, xz + wy], [xy + wz, 1 - xx - zz, yz - wx],
                     [xz - wy, yz + wx, 1 - xx - yy]])


def _matrix_quat(R):
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    cand = (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22)
    k = max(range(4), key=cand.__getitem__)
    r = math.sqrt(max(cand[k], 1e-300))
    row = ((m21 - m12, m02 - m20, m10 - m01, cand[0]), (cand[1], m01 + m10, m02 + m20, m21 - m12),
           (m01 + m10, cand[2], m12 + m21, m02 - m20), (m02 + m20, m12 + m21, cand[3], m10 - m01))[k]
    q = np.array(row) / (2.0 * r)
    return -q if q[3] < 0 else q


def _euler(R):
    return np.array([math.atan2(-R[1, 2], R[2, 2]),
                     math.atan2(R[0, 2], math.sqrt(R[0, 0] ** 2 + R[0, 1] ** 2)),
                     math.atan2(-R[0, 1], R[0, 0])])


def _euler_matrix(e):
    ca, cb, cc = np.cos(e)
    sa, sb, sc = np.sin(e)
    return np.array([[cb * cc, -cb * sc, sb],
                     [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
                     [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb]])


def _yaw(R):
    y = math.atan2(R[1, 0], R[0, 0])
    c, s = math.cos(y), math.sin(y)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _to_chart(p0, R0, q):
    R0t = R0.T
    return np.concatenate([R0t @ (q[:3] - p0), _euler(R0t @ _quat_matrix(*q[3:7])), q[7:]])


def _from_chart(p0, R0, quat0, qL):
    quat = _matrix_quat(R0 @ _euler_matrix(qL[3:6]))
    if quat @ quat0 < 0:
        quat = -quat
    return np.concatenate([p0 + R0 @ qL[:3], quat, qL[6:]])


def _in_chart(value, frame, p0, R0):
    """One target in the chart's frame: a pose ``(4, 4)``, a position ``(3,)``, ``"com_xy"``
    ``(2,)`` (padded with a zero height, mapped, its first two kept)."""
    t = value.detach().cpu().double().numpy() if isinstance(value, torch.Tensor) else \
        np.asarray(value, dtype=np.float64)
    R0t = R0.T
    if frame == "com_xy":
        if t.shape != (2,):
            raise ShapeError("target['com_xy']", tuple(t.shape), "(2,): the centre of mass's "
                             "horizontal projection (x, y)")
        return (R0t @ (np.append(t, 0.0) - p0))[:2]
    if t.shape == (4, 4):
        out = np.eye(4)
        out[:3, :3] = R0t @ t[:3, :3]
        out[:3, 3] = R0t @ (t[:3, 3] - p0)
        out[3] = t[3]
        return out
    if t.shape == (3,):
        return R0t @ (t - p0)
    raise ShapeError("target" if frame is None else f"target[{frame!r}]", tuple(t.shape),
                     "one target per step: a pose (4, 4) or a position (3,)")


#: With ``world=`` the chart stays where it was made (level: turned about z alone; the
#: obstacles are expressed in it once); it is made again at the current base pose, with its
#: whole rotation, once the base's roll or pitch in it passes this [rad] (well short of the
#: x-y-z angles' singularity at 90 degrees of pitch) on a tick without a centre-of-mass target,
#: and level again for a tick with one.
RECHART = 1.0


class FloatingState:
    """The floating side of a :class:`difik.ik.Tracker` (module docs)."""

    def __init__(self, make, robot, q0, dt, q_ref, velocity_limits, world, kwargs):
        if world is not None and not isinstance(world, World):
            raise InputTypeError(f"world must be a difik.World, got {type(world).__name__}")
        self.robot, self.world, self._make, self._dt = robot, world, make, dt
        self._kwargs = kwargs
        self.L = lifted(robot)
        self.q = self._q(q0, "q0")
        self.q_ref = self.q.clone() if q_ref is None else self._q(q_ref, "q_ref")
        v = None
        if velocity_limits is not None:
            v = torch.as_tensor(velocity_limits, dtype=torch.float64).detach().cpu()
            if v.shape != (robot.nv,):
                raise ShapeError("velocity_limits", tuple(v.shape),
                                 f"({robot.nv},): the base's twist (6), then the joints")
        self._v = v
        q, q_ref = self.q.numpy(), self.q_ref.numpy()
        self._qn, self._q_ref_n = q, q_ref
        self._chart = None  # with a world: the fixed chart (p, R) the obstacles are in
        self.inner = None
        p, R = q[:3], _quat_matrix(*q[3:7])
        if world is not None:
            self._rechart(q)
        else:
            self.inner = make(self.L, _to_chart(p, R, q), dt, _to_chart(p, R, q_ref), v,
                              kwargs)

    def _rechart(self, q, level=True):
        """The chart at ``q``'s base (``level``: turned about z alone, so the ground stays
        horizontal in it, as a centre-of-mass target needs; else the base's whole rotation),
        the world expressed in it, and the lifted Tracker's distances on it (made once, its
        compiled programs kept)."""
        p, R = q[:3].copy(), _quat_matrix(*q[3:7])
        if level:
            R = _yaw(R)
        self._chart, self._level = (p, R), level
        world = self.world.in_frame(p, R)
        if getattr(self, "inner", None) is None:
            self.inner = self._make(self.L, _to_chart(p, R, q), self._dt,
                                    _to_chart(p, R, self._q_ref_n), self._v,
                                    {**self._kwargs, "world": world})
        else:
            self.inner._set_world(world, self._kwargs.get("self_collision", False))
            self.inner._box_wait = 0

    def _q(self, x, name):
        q = self.robot.as_q(torch.as_tensor(x), name).detach().to(torch.float64).cpu()
        if q.shape != (self.robot.nq,):
            raise ShapeError(name, tuple(q.shape), f"({self.robot.nq},) for the floating robot "
                             f"{self.robot.name!r}: [x y z qx qy qz qw, joints]")
        if not bool(torch.isfinite(q).all()):
            raise InvalidArgumentError(f"{name} contains NaN or inf")
        return torch.cat([q[:3], q[3:7] / q[3:7].norm(), q[7:]])

    def step(self, target):
        q = self._qn
        p, quat = q[:3], q[3:7]
        level = isinstance(target, dict) and ("com_xy" in target or COM_SUPPORT in target)
        if self._chart is not None:  # the world's chart: kept while it serves
            if level and not self._level:
                self._rechart(q, level=True)  # the ground horizontal for the CoM's target
            p, R = self._chart
        else:
            R = _quat_matrix(*quat)
        if isinstance(target, dict):
            if COM_SUPPORT in target:
                target = checked(target)
            if self._chart is None and level:
                R = _yaw(R)  # the ground stays horizontal
            tgt = {f: as_support(v).in_frame(p, R) if f == COM_SUPPORT else
                   _in_chart(v, f, p, R) for f, v in target.items()}
        else:
            tgt = _in_chart(target, None, p, R)
        inner = self.inner
        inner._q = _to_chart(p, R, q)
        inner.q_ref = _to_chart(p, R, self._q_ref_n)
        res = inner.step(tgt)
        qL = res.q.detach().cpu().double().numpy()
        qn = _from_chart(p, R, quat, qL)
        self._qn = qn
        self.q = torch.from_numpy(qn)
        res.q = self.q.to(dtype=self.robot.dtype, device=self.robot.device)
        res.extra["chart"] = ("the lifted base about a fixed chart (the world's)"
                              if self._chart is not None else
                              "lifted base about the last tick's base pose")
        if self._chart is not None and max(abs(qL[3]), abs(qL[4])) > RECHART and not level:
            self._rechart(qn, level=False)  # (a level chart cannot take the tilt out)
        return res

    def reset(self, q0, q_ref=None):
        self.q = self._q(q0, "q0")
        self._qn = self.q.numpy()
        if q_ref is not None:
            self.set_q_ref(q_ref)
        if self._chart is not None:
            self._rechart(self._qn)
        self.inner._box_wait = 0

    def set_q_ref(self, q_ref):
        self.q_ref = self._q(q_ref, "q_ref")
        self._q_ref_n = self.q_ref.numpy()
