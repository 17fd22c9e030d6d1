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
    """``casadi.Function q -> (p, R, J)`` of the centre of mass (``R = I``), for the SX loop.

    One pass down the tree poses every joint once (``T_j = T_parent(j) P_j Z_j(theta_j)``,
    shared by every link below it), with each joint's links' masses lumped in its frame
    (``m_j``, ``sum m c`` in joint coordinates); the centre of mass is ``(c_fixed + sum_j m_j p_j
    + R_j mc_j) / M``. One pass up sums each joint's subtree (``S_k``, ``M_k``), and the
    Jacobian's column of joint ``k`` is ``z_k x (S_k - M_k o_k) / M`` (revolute) or
    ``M_k z_k / M`` (prismatic), times its scale (mimic joints add to their master's column):
    the analytic subtree form of ``robot.com_jacobian``, a few thousand SX operations for a
    humanoid where one chain per link and automatic differentiation took ten times more."""
    from ..casadi_kinematics import _apply_const, import_casadi

    ca = import_casadi()
    robot.com(robot.neutral())  # raises the clear error of a robot without masses
    tab = robot._mass_table()
    t = robot.tree
    nj = len(t.joint_names)
    m_j, mc_j = np.zeros(nj), np.zeros((nj, 3))  # each joint's lumped links, joint coordinates
    for fi, m, c in zip(tab["frames"], tab["m"], tab["c"]):
        j, O = int(t.frame_joint[fi]), t.frame_offset[fi]
        m_j[j] += float(m)
        mc_j[j] += float(m) * (O[:3, :3] @ np.asarray(c, dtype=np.float64) + O[:3, 3])
    M_sub = m_j.copy()  # subtree masses (joints come parents first: sum them backwards)
    for j in range(nj - 1, -1, -1):
        if t.joint_parent[j] >= 0:
            M_sub[t.joint_parent[j]] += M_sub[j]
    q = ca.SX.sym("q", robot.dof)
    eye = [[1.0 if r == c else 0.0 for c in range(3)] for r in range(3)]
    pose, axis, origin = {}, {}, {}
    for j in range(nj):
        if M_sub[j] == 0.0:
            continue  # nothing with mass below: no row needs this joint
        par = int(t.joint_parent[j])
        R, p = pose[par] if par >= 0 else (eye, [0.0, 0.0, 0.0])
        R, p = _apply_const(R, p, t.joint_P[j])
        axis[j], origin[j] = [R[r][2] for r in range(3)], list(p)
        a, b = float(t.joint_scale[j]), float(t.joint_offset[j])
        th = q[int(t.joint_coord[j])]
        th = th if (a, b) == (1.0, 0.0) else th * a + b
        if t.joint_types[j] == "prismatic":
            p = [p[r] + th * R[r][2] for r in range(3)]
        else:  # revolute or continuous: R <- R Rz(theta)
            cs, sn = ca.cos(th), ca.sin(th)
            R = [[R[r][0] * cs + R[r][1] * sn, R[r][1] * cs - R[r][0] * sn, R[r][2]]
                 for r in range(3)]
        pose[j] = (R, p)
    S = {}  # each joint's subtree: sum of m (its links' centres of mass), base frame
    for j in range(nj - 1, -1, -1):
        if j not in pose:
            continue
        R, p = pose[j]
        w = ca.vertcat(*[m_j[j] * p[r] + sum(R[r][k] * mc_j[j, k] for k in range(3))
                         for r in range(3)]) if m_j[j] else ca.SX.zeros(3)
        S[j] = w + S[j] if j in S else w
        par = int(t.joint_parent[j])
        if par >= 0:
            S[par] = S[j] + S[par] if par in S else S[j]
    total = float(tab["total"])
    roots = [j for j in pose if t.joint_parent[j] < 0]
    acc = ca.DM(tab["c_fixed"])
    for j in roots:
        acc = acc + S[j]
    p_com = acc / total
    cols = [ca.SX.zeros(3) for _ in range(robot.dof)]
    for j in pose:
        z = ca.vertcat(*axis[j])
        if t.joint_types[j] == "prismatic":
            col = (M_sub[j] / total) * z
        else:
            col = ca.cross(z, S[j] - M_sub[j] * ca.vertcat(*origin[j])) / total
        k = int(t.joint_coord[j])
        a = float(t.joint_scale[j])
        cols[k] = cols[k] + (col if a == 1.0 else a * col)
    Jc = ca.horzcat(*cols)
    if frame == COM_XY:
        p_com = ca.vertcat(p_com[0], p_com[1], 0)
        Jc = ca.vertcat(Jc[0:2, :], ca.SX.zeros(1, robot.dof))
    J = ca.vertcat(Jc, ca.SX.zeros(3, robot.dof))
    return ca.Function("fkj_com", [q], [p_com, ca.SX.eye(3), J])
