"""The centre of mass as an IK target: the key ``"com"`` of a dict target.

``difik.ik.solve(robot, {"left_foot": T_l, "right_foot": T_r, "com": c})`` puts the centre of
mass (:meth:`difik.Robot.com`, every link with an ``<inertial>``) at ``c`` ``(*batch, 3)`` [m],
in the base frame (the world for a floating robot), as a position task beside the frames'. The
solvers see it as a frame whose pose is ``[I, com(q)]`` and whose Jacobian is
``[com_jacobian(q); 0]``: its rows join the stacked task like any position target (weights,
priorities, ``success`` needs ``|com - c| <= pos_tol``). ``"com_xy"`` with a ``(*batch, 2)``
target constrains the horizontal projection only (balance over a support point), leaving the
height free. A robot with a link named ``"com"`` keeps that link: use ``"com_xy"`` or rename.
"""

from __future__ import annotations

import numpy as np
import torch

COM = "com"
COM_XY = "com_xy"


def is_com(robot, frame) -> bool:
    """``frame`` names the centre of mass (not a link of that name)."""
    return frame in (COM, COM_XY) and frame not in robot._frame_index


def any_com(robot, frames) -> bool:
    return frames is not None and any(is_com(robot, f) for f in frames)


def _com_pose(robot, q, frame, want_jac):
    if want_jac:
        c, Jc = robot.com_and_jacobian(q)
    else:
        c, Jc = robot.com(q), None
    if frame == COM_XY:
        c = torch.cat([c[..., :2], torch.zeros_like(c[..., 2:])], -1)
        if Jc is not None:
            Jc = torch.cat([Jc[..., :2, :], torch.zeros_like(Jc[..., 2:, :])], -2)
    eye = torch.eye(3, dtype=c.dtype, device=c.device).expand(*c.shape[:-1], 3, 3)
    top = torch.cat([eye, c[..., None]], -1)
    bottom = torch.zeros(*c.shape[:-1], 1, 4, dtype=c.dtype, device=c.device)
    bottom[..., 0, 3] = 1.0
    T = torch.cat([top, bottom], -2)
    if Jc is None:
        return T, None
    return T, torch.cat([Jc, torch.zeros_like(Jc)], -2)


def fk(robot, q, frame):
    """``robot.fk(q, frame)`` where ``frame`` (a name or a list) may name the centre of mass."""
    if isinstance(frame, (list, tuple)):
        if not any_com(robot, frame):
            return robot.fk(q, frame=list(frame))
        return torch.stack([fk(robot, q, f) for f in frame], -3)
    if is_com(robot, frame):
        return _com_pose(robot, q, frame, False)[0]
    return robot.fk(q, frame=frame)


def fk_and_jacobian(robot, q, frame):
    """``robot.fk_and_jacobian(q, frame)`` for one frame that may name the centre of mass."""
    if is_com(robot, frame):
        return _com_pose(robot, q, frame, True)
    return robot.fk_and_jacobian(q, frame=frame)


def as_target(value, frame, dtype, device):
    """A CoM target as a ``(*batch, 3)`` position (``"com_xy"``: ``(*batch, 2)`` padded with a
    zero height, which the task's zero row matches)."""
    from ..errors import InputTypeError, InvalidTargetError, ShapeError

    t = value if isinstance(value, torch.Tensor) else None
    if t is None:
        try:
            t = torch.as_tensor(np.asarray(value, dtype=np.float64))
        except Exception as exc:
            raise InputTypeError(f"target[{frame!r}] must be numeric, got "
                                 f"{type(value).__name__}") from exc
    want = 2 if frame == COM_XY else 3
    if t.dim() == 0 or t.shape[-1] != want or (t.dim() >= 2 and t.shape[-2:] == (4, 4)):
        raise ShapeError(f"target[{frame!r}]", tuple(t.shape),
                         f"(*batch, {want}): the centre of mass is a point"
                         + (" (x, y: its horizontal projection)" if want == 2 else " [m]"))
    t = t.to(dtype=dtype, device=device)
    if not bool(torch.isfinite(t).all()):
        raise InvalidTargetError(f"target[{frame!r}] contains NaN or inf")
    if want == 2:
        t = torch.cat([t, torch.zeros_like(t[..., :1])], -1)
    return t


def symbolic(robot, frame):
    """``casadi.Function q -> (p, R, J)`` of the centre of mass (``R = I``), for the SX loop:
    ``(c_fixed + sum_k m_k (p_k + R_k c_k)) / M`` over the frames with mass, each frame's
    symbolic chain from :func:`difik.casadi_kinematics.symbolic_kinematics`."""
    from ..casadi_kinematics import import_casadi, symbolic_kinematics

    ca = import_casadi()
    robot.com(robot.neutral())  # raises the clear error of a robot without masses
    tab = robot._mass_table()
    q = ca.SX.sym("q", robot.dof)
    acc = ca.DM(tab["c_fixed"])
    names = robot.tree.frame_names
    for fi, m, c in zip(tab["frames"], tab["m"], tab["c"]):
        sk = symbolic_kinematics(robot, frame=names[fi])
        p = ca.substitute(sk.p, sk.q, q)
        R = ca.substitute(sk.R, sk.q, q)
        acc = acc + float(m) * (p + ca.mtimes(R, ca.DM(c)))
    p = acc / float(tab["total"])
    if frame == COM_XY:
        p = ca.vertcat(p[0], p[1], 0)
    J = ca.vertcat(ca.jacobian(p, q), ca.SX.zeros(3, robot.dof))
    return ca.Function("fkj_com", [q], [p, ca.SX.eye(3), J])
