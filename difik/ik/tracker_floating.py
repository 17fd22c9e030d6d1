"""The Tracker on a floating robot: each tick runs the fixed-base Tracker on the lifted robot
(:func:`difik.floating.lifted`) in a chart centred on the current base pose.

Every tick:

1. the chart is the current base pose ``(p, R)`` (turned about z alone when the centre of
   mass's ``"com_xy"`` is a target: a horizontal projection stays horizontal there);
2. the state in the chart is ``[0, 0, 0, 0, 0, 0, joints]`` (the base's roll and pitch where
   the chart turns about z alone), the targets and ``q_ref`` are expressed in the chart's frame
   (:func:`difik.ik.floating._map_targets`);
3. one tick of the lifted robot's Tracker: its velocity box holds the base's six coordinates
   (translations along the chart's axes, x-y-z angles about them; the box is one tick of
   ``velocity_limits[:6]``, unbounded by default) and the joints;
4. the answer returns to the free flyer through the chart (:func:`difik.floating.from_chart`):
   the base moves on the manifold, its quaternion stays unit and in the previous one's
   hemisphere.

The chart is centred on the current pose every tick, so its x-y-z angles stay near zero, far
from their singularity at 90 degrees of pitch. The program compiled for a target layout is the
lifted Tracker's, built once; a new tick sets values only.
"""

from __future__ import annotations

import torch

from ..errors import InvalidArgumentError
from ..floating import from_chart, lifted, quat_to_matrix, to_chart
from .floating import _map_targets, _yaw_only


class FloatingState:
    """The floating side of a :class:`difik.ik.Tracker` (module docs)."""

    def __init__(self, make, robot, q0, dt, q_ref, velocity_limits, world, kwargs):
        if world is not None:
            raise InvalidArgumentError(
                "the Tracker on a floating robot takes self_collision= but not yet world= (the "
                "obstacles would move with each tick's chart): use difik.ik.solve(robot, T, "
                "q0=q_prev, world=world) per tick")
        self.robot = robot
        self.L = lifted(robot)
        self.q = self._q(q0, "q0")
        self.q_ref = self.q.clone() if q_ref is None else self._q(q_ref, "q_ref")
        v = None
        if velocity_limits is not None:
            v = torch.as_tensor(velocity_limits, dtype=torch.float64).detach().cpu()
            if v.shape != (robot.nv,):
                from ..errors import ShapeError

                raise ShapeError("velocity_limits", tuple(v.shape),
                                 f"({robot.nv},): the base's twist (6), then the joints")
        p, R = self.q[:3], quat_to_matrix(self.q[3:7])
        self.inner = make(self.L, to_chart(p, R, self.q), dt, to_chart(p, R, self.q_ref), v,
                          kwargs)

    def _q(self, x, name):
        q = self.robot.as_q(torch.as_tensor(x), name).detach().to(torch.float64).cpu()
        if q.shape != (self.robot.nq,):
            from ..errors import ShapeError

            raise ShapeError(name, tuple(q.shape), f"({self.robot.nq},) for the floating robot "
                             f"{self.robot.name!r}: [x y z qx qy qz qw, joints]")
        if not bool(torch.isfinite(q).all()):
            raise InvalidArgumentError(f"{name} contains NaN or inf")
        return torch.cat([q[:3], q[3:7] / q[3:7].norm(), q[7:]])

    def step(self, target):
        p, quat = self.q[:3], self.q[3:7]
        R = quat_to_matrix(quat)
        if isinstance(target, dict) and "com_xy" in target:
            R = _yaw_only(R)
        inner = self.inner
        inner._q = to_chart(p, R, self.q).numpy().copy()
        inner.q_ref = to_chart(p, R, self.q_ref).numpy().copy()
        res = inner.step(_map_targets(target, p, R, None))
        q = from_chart(p, R, quat, res.q.detach().to(torch.float64).cpu())
        self.q = q
        res.q = q.to(dtype=self.robot.dtype, device=self.robot.device)
        res.extra["chart"] = "lifted base about the last tick's base pose"
        return res

    def reset(self, q0, q_ref=None):
        self.q = self._q(q0, "q0")
        if q_ref is not None:
            self.q_ref = self._q(q_ref, "q_ref")
        self.inner._box_wait = 0

    def set_q_ref(self, q_ref):
        self.q_ref = self._q(q_ref, "q_ref")
