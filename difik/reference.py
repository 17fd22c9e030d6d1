"""Pinocchio as the independent reference, in difik's conventions.

Pinocchio is built from the robot's own URDF text. Joints are mapped by name: a URDF
``continuous`` joint is stored by Pinocchio as (cos, sin) with nq = 2 and nv = 1; joints that are
not difik's (a gripper's fingers on a chain robot, the other arm) stay at Pinocchio's neutral
configuration; mimic joints are set from their masters. Results are expressed in the robot's base
frame (``LOCAL_WORLD_ALIGNED`` rotated into the base frame), like ``Robot.fk``/``Robot.jacobian``.

Typical use, checking any robot in one call::

    err = difik.reference.compare(robot, robot.sample(100))
    # {'fk_pos': ..., 'fk_rot': ..., 'jacobian': ...}   (max abs differences, every frame)
"""

from __future__ import annotations

import numpy as np
import torch


def _pin():
    try:
        import pinocchio
    except ImportError as exc:  # pragma: no cover - pin is a core dependency
        raise ImportError("difik.reference needs Pinocchio: pip install pin") from exc
    return pinocchio


class Reference:
    """A Pinocchio model of ``robot``'s URDF with difik's coordinates and frames.

    Pinocchio gets a plain model (no mimic support: ``buildModelFromUrdf(..., mimic=True)``
    refuses some URDFs, e.g. Talos); every joint difik moves, mimic joints included, is set by
    name from difik's ``q`` (a mimic joint from its master), and a mimic joint's Jacobian column is
    added into its master's, times the multiplier. Points on frames are Pinocchio ``OP_FRAME``
    frames added at the point, so their Jacobians are Pinocchio's own.
    """

    def __init__(self, robot):
        pin = _pin()
        from .urdf import quiet

        self.robot = robot
        self.floating = bool(getattr(robot, "floating", False))
        with quiet():
            if self.floating and not _urdf_floats(robot.urdf):
                self.model = pin.buildModelFromXML(robot.urdf, pin.JointModelFreeFlyer())
            else:
                self.model = pin.buildModelFromXML(robot.urdf)
        self.data = self.model.createData()
        if self.floating:  # the free flyer is the first joint; difik's base is its child body
            ff = self.model.joints[1]
            if ff.nq != 7 or ff.nv != 6:
                raise KeyError(f"Pinocchio's model of {robot.name!r} does not start with a free "
                               "flyer")
            self.ff_q, self.ff_v = ff.idx_q, ff.idx_v
        self.q_neutral = pin.neutral(self.model)
        t = robot.tree
        self.idx_q, self.nq, self.idx_v = [], [], []
        for name in t.joint_names:
            if not self.model.existJointName(name):
                raise KeyError(f"Pinocchio's model of {robot.name!r} has no joint {name!r}")
            j = self.model.joints[self.model.getJointId(name)]
            self.idx_q.append(j.idx_q)
            self.nq.append(j.nq)
            self.idx_v.append(j.idx_v)
        self.coord = np.asarray(t.joint_coord)
        self.scale = np.asarray(t.joint_scale)
        self.offset = np.asarray(t.joint_offset)
        self.base_id = self._body_frame(robot.base)
        self.ee_id = self._body_frame(robot.ee) if robot.ee is not None else None
        self._points = {}

    def _body_frame(self, link: str) -> int:
        pin = _pin()
        # A joint may share its child link's name (SO-100's "gripper"): ask for the BODY frame.
        fid = self.model.getFrameId(link, pin.FrameType.BODY)
        if fid >= len(self.model.frames):
            raise KeyError(f"Pinocchio's model has no link frame {link!r}")
        return fid

    def _point_frame(self, link: str, point) -> int:
        """An OP_FRAME at ``point`` (link coordinates) on ``link``."""
        pin = _pin()
        key = (link, tuple(float(v) for v in point))
        if key not in self._points:
            f = self.model.frames[self._body_frame(link)]
            placement = f.placement * pin.SE3(np.eye(3), np.asarray(key[1]))
            fid = self.model.addFrame(pin.Frame(f"difik_point_{len(self._points)}", f.parentJoint,
                                                self._body_frame(link), placement,
                                                pin.FrameType.OP_FRAME))
            self.data = self.model.createData()
            self._points[key] = fid
        return self._points[key]

    def q_pin(self, q: np.ndarray) -> np.ndarray:
        """difik's ``(dof,)`` -> Pinocchio's ``(nq,)`` (mimic joints set from their masters)."""
        qp = self.q_neutral.copy()
        q = np.asarray(q)
        if self.floating:
            quat = q[3:7] / np.linalg.norm(q[3:7])
            qp[self.ff_q:self.ff_q + 3], qp[self.ff_q + 3:self.ff_q + 7] = q[:3], quat
            q = q[7:]
        theta = self.scale * q[self.coord] + self.offset
        for k, (i, nq) in enumerate(zip(self.idx_q, self.nq)):
            if nq == 2:
                qp[i], qp[i + 1] = np.cos(theta[k]), np.sin(theta[k])
            else:
                qp[i] = theta[k]
        return qp

    def _coords(self, Jw: np.ndarray) -> np.ndarray:
        """Pinocchio's ``(6, nv)`` -> difik's ``(6, dof)``: mimic columns into their masters."""
        out = np.zeros((6, self.robot.nv))
        k0 = 0
        if self.floating:
            out[:, :6] = Jw[:, self.ff_v:self.ff_v + 6]
            k0 = 6
        for k, iv in enumerate(self.idx_v):
            out[:, k0 + self.coord[k]] += self.scale[k] * Jw[:, iv]
        return out

    def _as_np(self, q):
        q = np.asarray(q.detach().cpu() if isinstance(q, torch.Tensor) else q, dtype=np.float64)
        return q, q.shape[:-1], q.reshape(-1, q.shape[-1])

    def frame_poses(self, q, frames=None) -> np.ndarray:
        """``q (*batch, dof)`` -> ``(*batch, F, 4, 4)`` poses in the base frame of ``frames``
        (default: every frame of the robot)."""
        pin = _pin()
        frames = self.robot.frames if frames is None else list(frames)
        ids = [self._body_frame(f) for f in frames]
        q, batch, qf = self._as_np(q)
        out = np.empty((len(qf), len(ids), 4, 4))
        m, d = self.model, self.data
        for b, qb in enumerate(qf):
            pin.framesForwardKinematics(m, d, self.q_pin(qb))
            # A fixed base: poses in the base frame; a floating one: in the world.
            bMo = pin.SE3.Identity() if self.floating else d.oMf[self.base_id].inverse()
            for k, fid in enumerate(ids):
                out[b, k] = (bMo * d.oMf[fid]).homogeneous
        return out.reshape(*batch, len(ids), 4, 4)

    def frame_jacobian(self, q, frame: str, point=None) -> np.ndarray:
        """``q (*batch, dof)`` -> ``(*batch, 6, dof)``: the Jacobian of ``frame`` at ``point``
        (its coordinates; default the origin), LOCAL_WORLD_ALIGNED, rotated into the base."""
        pin = _pin()
        fid = self._body_frame(frame) if point is None else self._point_frame(frame, point)
        q, batch, qf = self._as_np(q)
        out = np.empty((len(qf), 6, self.robot.nv))
        m, d = self.model, self.data
        for b, qb in enumerate(qf):
            pin.computeJointJacobians(m, d, self.q_pin(qb))  # also runs forward kinematics
            pin.updateFramePlacements(m, d)
            Jw = pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)
            # The base is fixed in the world (no coordinate moves it): rotate into the base frame.
            Rb = np.eye(3) if self.floating else d.oMf[self.base_id].rotation.T
            out[b] = self._coords(np.vstack([Rb @ Jw[:3], Rb @ Jw[3:]]))
        return out.reshape(*batch, 6, self.robot.nv)

    def fk_and_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """``q (*batch, dof)`` -> ``T_base_ee (*batch, 4, 4)``, ``J (*batch, 6, dof)`` (float64)."""
        if self.robot.ee is None:
            raise KeyError(f"robot {self.robot.name!r} has no end effector: use frame_poses and "
                           "frame_jacobian")
        T = self.frame_poses(q, [self.robot.ee])[..., 0, :, :]
        return T, self.frame_jacobian(q, self.robot.ee)

    def fk(self, q) -> np.ndarray:
        return self.fk_and_jacobian(q)[0]

    def jacobian(self, q) -> np.ndarray:
        return self.fk_and_jacobian(q)[1]


def _urdf_floats(text: str) -> bool:
    """The URDF has a ``floating`` joint of its own (Pinocchio then builds the free flyer)."""
    import xml.etree.ElementTree as ET

    return any(j.get("type") == "floating" for j in ET.fromstring(text).iter("joint"))


def fk(robot, q) -> np.ndarray:
    """Pinocchio's ``T_base_ee`` for difik's ``q``."""
    return Reference(robot).fk(q)


def jacobian(robot, q) -> np.ndarray:
    """Pinocchio's ``J_base_ee`` (LOCAL_WORLD_ALIGNED, base frame) for difik's ``q``."""
    return Reference(robot).jacobian(q)


def compare(robot, q, jacobian_frames=None, points=None) -> dict[str, float]:
    """Max abs differences between ``robot`` and Pinocchio at ``q (*batch, dof)``.

    ``fk_pos`` [m] and ``fk_rot`` (rotation-matrix entries) over every frame, ``jacobian`` over
    the Jacobians of ``jacobian_frames`` (default: the end effector, or for a tree without one
    every leaf) at ``points`` (None: the origins; else one ``(3,)`` point per frame)."""
    ref = Reference(robot)
    q = robot.as_q(q)
    P_ref = ref.frame_poses(q)
    P = robot.frame_poses(q).detach().double().cpu().numpy()
    if jacobian_frames is None:
        jacobian_frames = [robot.ee] if robot.ee is not None else robot.leaves
    jac = 0.0
    for k, f in enumerate(jacobian_frames):
        pt = None if points is None else points[k]
        J = robot.jacobian(q, frame=f, point=pt).detach().double().cpu().numpy()
        jac = max(jac, float(np.abs(J - ref.frame_jacobian(q, f, pt)).max()))
    return {
        "fk_pos": float(np.abs(P[..., :3, 3] - P_ref[..., :3, 3]).max()),
        "fk_rot": float(np.abs(P[..., :3, :3] - P_ref[..., :3, :3]).max()),
        "jacobian": jac,
    }
