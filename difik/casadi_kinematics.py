"""Symbolic forward kinematics and Jacobians in CasADi, built from the robot's own chain data.

The PyPI ``pin`` wheel has no ``pinocchio.casadi``, so difik builds the symbolic kinematics itself,
from the same float64 constants the torch kernel uses (:class:`difik.urdf.ChainSpec`)::

    T_base_ee(q) = P[0] Z_1(q_1) P[1] Z_2(q_2) ... Z_n(q_n) P[n]

with ``Z_i`` a rotation about the local z axis (revolute and continuous joints) or a translation
along it (prismatic joints). The pose is kept as ``(R, p)``; a joint rotation only mixes the first
two columns of ``R``, a prismatic joint adds ``q_i R[:, 2]`` to ``p``, and the constant ``P[k]`` are
applied entry by entry with the exact zeros and ones of the URDF skipped, so the SX graph stays
small (Panda: a few hundred nodes).

Two Jacobians are available, both in difik's convention (geometric, rows ``[v; w]``, base frame,
at the end-effector origin: Pinocchio's ``LOCAL_WORLD_ALIGNED``; see :mod:`difik.robot`):

- ``geometric``: ``J_i = [z_i x (p_ee - p_i); z_i]`` (revolute) or ``[z_i; 0]`` (prismatic), from
  the joint axes ``z_i`` and origins ``p_i`` of the same pass;
- ``autodiff``: ``casadi.jacobian`` of the position for ``v``, and for ``w`` the vee of
  ``(dR/dq_i) R^T`` (skew-symmetric for a rotation ``R``), from ``casadi.jacobian`` of ``R``.

They agree with each other, with ``Robot.fk``/``Robot.jacobian`` and with Pinocchio to ~1e-15 in
float64 (``tests/test_ik_casadi.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .urdf import ChainSpec


def import_casadi():
    """``import casadi`` with an install hint."""
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - casadi is a declared dependency
        raise ImportError("difik's CasADi solver needs CasADi: pip install casadi") from exc
    return casadi


def _spec_of(robot_or_spec) -> ChainSpec:
    if isinstance(robot_or_spec, ChainSpec):
        return robot_or_spec
    spec = getattr(robot_or_spec, "spec", None)
    if not isinstance(spec, ChainSpec):
        raise TypeError("expected a difik Robot or a difik.urdf.ChainSpec, got "
                        f"{type(robot_or_spec).__name__}")
    return spec


def _mul_const(a, c: float):
    """``a * c`` for a constant ``c``, skipping the exact 0 and 1 of the URDF data."""
    if c == 0.0:
        return None
    if c == 1.0:
        return a
    if c == -1.0:
        return -a
    return a * c


def _lincomb(terms):
    """Sum of ``x_k * c_k`` over ``(x_k, c_k)``, with exact zeros and ones skipped; 0 if empty."""
    out = None
    for x, c in terms:
        t = _mul_const(x, c)
        if t is None:
            continue
        out = t if out is None else out + t
    return 0.0 if out is None else out


def _apply_const(R, p, P: np.ndarray):
    """``(R, p) @ P`` for a constant 4x4 ``P``: R, p are lists (3x3 rows, 3) of SX/float entries."""
    Rn = [[_lincomb((R[r][k], float(P[k, c])) for k in range(3)) for c in range(3)]
          for r in range(3)]
    pn = [_lincomb([(R[r][k], float(P[k, 3])) for k in range(3)] + [(p[r], 1.0)])
          for r in range(3)]
    return Rn, pn


@dataclass(frozen=True)
class SymbolicKinematics:
    """The chain's kinematics as CasADi SX expressions and Functions (float64 constants).

    Attributes:
        q: ``SX (dof, 1)`` the joint symbols [rad or m].
        R: ``SX (3, 3)`` end-effector rotation in the base frame.
        p: ``SX (3, 1)`` end-effector position in the base frame [m].
        T: ``SX (4, 4)`` ``T_base_ee``.
        J: ``SX (6, dof)`` geometric Jacobian, rows ``[v; w]`` (LOCAL_WORLD_ALIGNED).
        J_autodiff: ``SX (6, dof)`` the same Jacobian from ``casadi.jacobian`` of ``p`` and ``R``.
        fk: ``Function q (dof,) -> T (4, 4)``.
        jacobian: ``Function q (dof,) -> J (6, dof)``, geometric.
        jacobian_autodiff: ``Function q (dof,) -> J (6, dof)``, from ``casadi.jacobian``.
    """

    q: object
    R: object
    p: object
    T: object
    J: object
    J_autodiff: object
    fk: object
    jacobian: object
    jacobian_autodiff: object

    @property
    def dof(self) -> int:
        return int(self.q.numel())


def symbolic_kinematics(robot_or_spec, name: str = "chain", frame: str | None = None
                        ) -> SymbolicKinematics:
    """Build the symbolic FK and Jacobians of a ``Robot`` (or its ``ChainSpec``).

    Every joint type difik supports is handled: revolute and continuous joints rotate about their
    local z axis (a continuous joint is a plain angle here, unbounded), prismatic joints translate
    along it; fixed joints are already folded into the constants ``P``.

    ``frame``: any frame of a ``Robot`` (a tree's link): the chain from the base to it, from the
    same :class:`difik.urdf.TreeSpec` constants as the torch kernel, as a function of all of the
    robot's coordinates (mimic joints follow their masters; other joints get zero columns).
    """
    ca = import_casadi()
    if frame is None:
        spec = _spec_of(robot_or_spec)
        n = spec.dof
        q = ca.SX.sym("q", n)
        theta, S = [q[i] for i in range(n)], None
    else:
        if not hasattr(robot_or_spec, "chain"):
            raise TypeError("frame= needs a difik Robot, got " + type(robot_or_spec).__name__)
        ch = robot_or_spec.chain(frame)
        q = ca.SX.sym("q", robot_or_spec.dof)
        if ch.spec is None:  # no joint moves the frame: a constant pose
            T = ca.DM(robot_or_spec.tree.frame_offset[robot_or_spec.frame_index(frame)])
            J = ca.SX.zeros(6, robot_or_spec.dof)
            Tsx = ca.SX(T)
            return SymbolicKinematics(
                q=q, R=Tsx[:3, :3], p=Tsx[:3, 3], T=Tsx, J=J, J_autodiff=J,
                fk=ca.Function(f"{name}_fk", [q], [Tsx], ["q"], ["T"]),
                jacobian=ca.Function(f"{name}_jacobian", [q], [J], ["q"], ["J"]),
                jacobian_autodiff=ca.Function(f"{name}_jacobian_autodiff", [q], [J], ["q"],
                                              ["J"]))
        spec = ch.spec
        n = spec.dof
        theta = [q[int(c)] * float(a) + float(b) if (a, b) != (1.0, 0.0) else q[int(c)]
                 for c, a, b in zip(ch.coord, ch.scale, ch.offset)]
        S = np.zeros((n, robot_or_spec.dof))
        S[np.arange(n), ch.coord] = ch.scale
    P = np.asarray(spec.P, dtype=np.float64)
    # Start from P[0].
    R = [[float(P[0, r, c]) for c in range(3)] for r in range(3)]
    p = [float(P[0, r, 3]) for r in range(3)]
    axes, origins = [], []
    for i in range(n):
        # Joint i moves along/about column 2 of the current frame, located at p.
        axes.append([R[r][2] for r in range(3)])
        origins.append(list(p))
        if spec.joint_types[i] == "prismatic":
            p = [p[r] + theta[i] * R[r][2] for r in range(3)]
        else:  # revolute or continuous: R <- R Rz(q_i)
            c, s = ca.cos(theta[i]), ca.sin(theta[i])
            R = [[R[r][0] * c + R[r][1] * s, R[r][1] * c - R[r][0] * s, R[r][2]]
                 for r in range(3)]
        R, p = _apply_const(R, p, P[i + 1])

    R_sx = ca.SX(3, 3)
    for r in range(3):
        for c in range(3):
            R_sx[r, c] = R[r][c]
    p_sx = ca.vertcat(*p)
    T = ca.vertcat(ca.horzcat(R_sx, p_sx), ca.DM([[0.0, 0.0, 0.0, 1.0]]))

    # Geometric Jacobian.
    cols = []
    for i in range(n):
        z = ca.vertcat(*axes[i])
        if spec.joint_types[i] == "prismatic":
            cols.append(ca.vertcat(z, ca.SX.zeros(3)))
        else:
            cols.append(ca.vertcat(ca.cross(z, p_sx - ca.vertcat(*origins[i])), z))
    J = ca.horzcat(*cols)
    if S is not None:  # chain joints -> the robot's coordinates
        J = ca.mtimes(J, ca.DM(S))

    # The same Jacobian by symbolic differentiation: v = dp/dq, [w_i]_x = (dR/dq_i) R^T.
    Jv = ca.jacobian(p_sx, q)
    JR = ca.jacobian(ca.vec(R_sx), q)  # (9, n), column-major vec
    wcols = []
    for i in range(q.numel()):
        dR = ca.reshape(JR[:, i], 3, 3)
        W = ca.mtimes(dR, R_sx.T)
        # vee of the skew part (W is skew for an exact rotation; average for symmetry)
        wcols.append(0.5 * ca.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]))
    J_ad = ca.vertcat(Jv, ca.horzcat(*wcols))

    return SymbolicKinematics(
        q=q, R=R_sx, p=p_sx, T=T, J=J, J_autodiff=J_ad,
        fk=ca.Function(f"{name}_fk", [q], [T], ["q"], ["T"]),
        jacobian=ca.Function(f"{name}_jacobian", [q], [J], ["q"], ["J"]),
        jacobian_autodiff=ca.Function(f"{name}_jacobian_autodiff", [q], [J_ad], ["q"], ["J"]),
    )


def frame_function(robot, frame: str):
    """``casadi.Function q -> (p, R, J)`` of ``frame`` (a link of ``robot``) over the robot's
    coordinates: a chain's own spec for its end effector, else the frame's chain of the tree,
    mimic joints folded."""
    from .errors import InvalidArgumentError

    ca = import_casadi()
    sk = None
    if frame == robot.ee:
        try:
            robot.spec  # a chain whose joints are the coordinates
            sk = symbolic_kinematics(robot)
        except InvalidArgumentError:
            sk = None
    if sk is None:
        sk = symbolic_kinematics(robot, frame=frame)
    return ca.Function("fkj", [sk.q], [sk.p, sk.R, sk.J])


def evaluate_numeric(fun, q) -> np.ndarray:
    """Evaluate a ``q (dof,) -> (r, c)`` CasADi Function on ``q (*batch, dof)``: ``(*batch, r, c)``,
    float64 numpy (one ``map`` call over the batch)."""
    q = np.asarray(q, dtype=np.float64)
    batch = q.shape[:-1]
    qf = q.reshape(-1, q.shape[-1])
    r, c = fun.size_out(0)
    if len(qf) == 0:
        return np.empty((*batch, r, c))
    out = np.asarray(fun.map(len(qf))(qf.T))  # (r, c * B), blocks side by side
    out = out.reshape(r, len(qf), c).transpose(1, 0, 2)
    return out.reshape(*batch, r, c)
