"""Pinocchio as the independent reference, in difik's conventions.

Pinocchio is built from the robot's own URDF text. Joints are mapped by name: a URDF
``continuous`` joint is stored by Pinocchio as (cos, sin) with nq = 2 and nv = 1; joints that are
not on difik's chain (a gripper's fingers, the other arm) stay at Pinocchio's neutral
configuration. Results are expressed in the chain's base frame at the end-effector origin
(``LOCAL_WORLD_ALIGNED`` rotated into the base frame), like ``Robot.fk``/``Robot.jacobian``.

Typical use, checking any robot in one call::

    err = difik.reference.compare(robot, robot.sample(100))
    # {'fk_pos': ..., 'fk_rot': ..., 'jacobian': ...}   (max abs differences)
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
    """A Pinocchio model of ``robot``'s URDF with difik's joint order and frames."""

    def __init__(self, robot):
        pin = _pin()
        from .urdf import quiet

        self.robot = robot
        with quiet():
            self.model = pin.buildModelFromXML(robot.urdf)
        self.data = self.model.createData()
        self.q_neutral = pin.neutral(self.model)
        self.idx_q, self.nq, self.idx_v = [], [], []
        for name in robot.joint_names:
            if not self.model.existJointName(name):
                raise KeyError(f"Pinocchio's model of {robot.name!r} has no joint {name!r}")
            j = self.model.joints[self.model.getJointId(name)]
            self.idx_q.append(j.idx_q)
            self.nq.append(j.nq)
            self.idx_v.append(j.idx_v)
        self.ee_id = self._body_frame(robot.ee)
        self.base_id = self._body_frame(robot.base)

    def _body_frame(self, link: str) -> int:
        pin = _pin()
        # A joint may share its child link's name (SO-100's "gripper"): ask for the BODY frame.
        fid = self.model.getFrameId(link, pin.FrameType.BODY)
        if fid >= len(self.model.frames):
            raise KeyError(f"Pinocchio's model has no link frame {link!r}")
        return fid

    def q_pin(self, q: np.ndarray) -> np.ndarray:
        """difik's ``(dof,)`` -> Pinocchio's ``(nq,)``."""
        qp = self.q_neutral.copy()
        for k, (i, nq) in enumerate(zip(self.idx_q, self.nq)):
            if nq == 2:
                qp[i], qp[i + 1] = np.cos(q[k]), np.sin(q[k])
            else:
                qp[i] = q[k]
        return qp

    def fk_and_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """``q (*batch, dof)`` -> ``T_base_ee (*batch, 4, 4)``, ``J (*batch, 6, dof)`` (float64)."""
        pin = _pin()
        q = np.asarray(q.detach().cpu() if isinstance(q, torch.Tensor) else q, dtype=np.float64)
        batch = q.shape[:-1]
        qf = q.reshape(-1, q.shape[-1])
        Ts = np.empty((len(qf), 4, 4))
        Js = np.empty((len(qf), 6, len(self.idx_v)))
        m, d = self.model, self.data
        for b, qb in enumerate(qf):
            qp = self.q_pin(qb)
            pin.computeJointJacobians(m, d, qp)  # also runs forward kinematics
            pin.updateFramePlacements(m, d)
            oMb = d.oMf[self.base_id]
            oMe = d.oMf[self.ee_id]
            Ts[b] = (oMb.inverse() * oMe).homogeneous
            Jw = pin.getFrameJacobian(m, d, self.ee_id, pin.LOCAL_WORLD_ALIGNED)[:, self.idx_v]
            # The base is fixed in the world (no chain joint moves it): rotate into the base frame.
            Rb = oMb.rotation.T
            Js[b, :3] = Rb @ Jw[:3]
            Js[b, 3:] = Rb @ Jw[3:]
        return Ts.reshape(*batch, 4, 4), Js.reshape(*batch, 6, -1)

    def fk(self, q) -> np.ndarray:
        return self.fk_and_jacobian(q)[0]

    def jacobian(self, q) -> np.ndarray:
        return self.fk_and_jacobian(q)[1]


def fk(robot, q) -> np.ndarray:
    """Pinocchio's ``T_base_ee`` for difik's ``q``."""
    return Reference(robot).fk(q)


def jacobian(robot, q) -> np.ndarray:
    """Pinocchio's ``J_base_ee`` (LOCAL_WORLD_ALIGNED, base frame) for difik's ``q``."""
    return Reference(robot).jacobian(q)


def compare(robot, q) -> dict[str, float]:
    """Max abs differences between ``robot`` and Pinocchio at ``q (*batch, dof)``:
    ``fk_pos`` [m], ``fk_rot`` (rotation-matrix entries), ``jacobian``."""
    ref = Reference(robot)
    q = robot.as_q(q)
    T_ref, J_ref = ref.fk_and_jacobian(q)
    T, J = robot.fk_and_jacobian(q)
    T = T.detach().double().cpu().numpy()
    J = J.detach().double().cpu().numpy()
    return {
        "fk_pos": float(np.abs(T[..., :3, 3] - T_ref[..., :3, 3]).max()),
        "fk_rot": float(np.abs(T[..., :3, :3] - T_ref[..., :3, :3]).max()),
        "jacobian": float(np.abs(J - J_ref).max()),
    }
