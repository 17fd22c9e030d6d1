"""Floating bases: a robot on a free-flyer root, in Pinocchio's convention.

A :class:`FloatingRobot` is a fixed-base tree (its ``tree``, rooted at the base link) on a free
joint to the world, exactly as Pinocchio's ``JointModelFreeFlyer``:

- ``q = [x, y, z, qx, qy, qz, qw, joints...]`` (``nq = n + 7``): the base's position and unit
  quaternion in the world, then the tree's coordinates.
- velocities and Jacobian columns ``[v_base, w_base, joint rates]`` (``nv = n + 6``), with the
  base twist expressed in the base's own frame (Pinocchio's ``LOCAL`` twist of the free-flyer).
  Jacobian rows stay ``[v; w]`` in the world at the frame's origin (``LOCAL_WORLD_ALIGNED``).
- ``integrate(q, v)`` and ``difference(q0, q1)`` are Pinocchio's on SE(3) for the base (its
  exponential and logarithm, so ``integrate(q0, difference(q0, q1)) == q1``), and plain addition /
  subtraction for the joints (continuous joints the short way round in ``difference``).
- The quaternion in ``q`` is normalised wherever it is read (FK, Jacobians, the CoM): ``q`` and
  ``2 q`` mean the same pose, and derivatives through the quaternion are tangent to the sphere. A
  zero, NaN or infinite quaternion has no rotation to normalise to: every public call that takes
  ``q`` raises :class:`difik.InvalidArgumentError` naming ``q[..., 3:7]`` (NaN in the joints
  still propagates, as on a fixed base).

Poses are in the world frame: ``fk(q, frame=robot.base)`` is the base's pose itself.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from .errors import InvalidArgumentError, ShapeError
from .geometry import skew as _skew
from .robot import Robot, as_device
from .urdf import ChainSpec, TreeSpec

BASE_COORDS = ("base_x", "base_y", "base_z", "base_qx", "base_qy", "base_qz", "base_qw")


# ------------------------------------------------------------------------------------------
# Rotations and SE(3) (batched, differentiable, float64-exact)
# ------------------------------------------------------------------------------------------


def quat_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """``(*batch, 4)`` quaternions ``[x, y, z, w]`` (any non-zero norm) -> ``(*batch, 3, 3)``."""
    x, y, z, w = quat.unbind(-1)
    s = 2.0 / (x * x + y * y + z * z + w * w)  # normalises: a zero quaternion gives inf/NaN
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    R = torch.stack([1 - yy - zz, xy - wz, xz + wy,
                     xy + wz, 1 - xx - zz, yz - wx,
                     xz - wy, yz + wx, 1 - xx - yy], -1)
    return R.reshape(*quat.shape[:-1], 3, 3)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """``(*batch, 3, 3)`` rotations -> ``(*batch, 4)`` unit quaternions ``[x, y, z, w]`` with
    ``w >= 0`` (Shepperd's method: the largest of the four candidates, so exact everywhere)."""
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2 (clamped: rounding may make a tiny one negative)
    cand = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                        1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = cand.argmax(-1, keepdim=True)
    r = torch.sqrt(cand.gather(-1, k).clamp_min(1e-300))  # 2 |component|
    # Each row: (x, y, z, w) * (2 r) from the candidate's cross terms.
    rows = torch.stack([
        torch.stack([m21 - m12, m02 - m20, m10 - m01, cand[..., 0]], -1),  # w largest
        torch.stack([cand[..., 1], m01 + m10, m02 + m20, m21 - m12], -1),  # x largest
        torch.stack([m01 + m10, cand[..., 2], m12 + m21, m02 - m20], -1),  # y largest
        torch.stack([m02 + m20, m12 + m21, cand[..., 3], m10 - m01], -1),  # z largest
    ], -2)
    row = rows.gather(-2, k[..., None].expand(*k.shape[:-1], 1, 4)).squeeze(-2)
    quat = row / (2.0 * r)
    return torch.where(quat[..., 3:] < 0, -quat, quat)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of ``[x, y, z, w]`` quaternions: the rotation ``R(a) R(b)``."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw,
                        aw * bw - ax * bx - ay * by - az * bz], -1)


def quat_exp(w: torch.Tensor) -> torch.Tensor:
    """The unit quaternion ``[sin(t/2) w/t, cos(t/2)]`` of the rotation vector ``w (*batch, 3)``."""
    t2 = (w * w).sum(-1)
    small = t2 < 1e-8
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    # sin(t/2)/t and its series 1/2 - t^2/48 near 0
    s = torch.where(small, 0.5 - t2 / 48, torch.sin(0.5 * t) / t)
    c = torch.where(small, 1 - t2 / 8, torch.cos(0.5 * t))
    return torch.cat([w * s[..., None], c[..., None]], -1)


def _exp_coefficients(t2: torch.Tensor):
    """``a = sin t / t``, ``b = (1 - cos t) / t^2``, ``c = (t - sin t) / t^3`` of ``t^2``, with
    their series below 1e-4 rad (where the closed forms lose digits)."""
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(t)) / t2s)
    c = torch.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (t - torch.sin(t)) / (t2s * t))
    return a, b, c


def exp_se3(v: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinocchio's ``exp6``: the motion ``(R, p)`` of the constant body twist ``[v; w]`` over unit
    time, ``(*batch, 3)`` each -> ``(*batch, 3, 3)``, ``(*batch, 3)``."""
    t2 = (w * w).sum(-1)
    a, b, c = _exp_coefficients(t2)
    W = _skew(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    R = eye + a[..., None, None] * W + b[..., None, None] * W2
    V = eye + b[..., None, None] * W + c[..., None, None] * W2
    return R, (V @ v[..., None])[..., 0]


def log_se3(R: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinocchio's ``log6``: the body twist ``[v; w]`` whose exponential is ``(R, p)``."""
    from .geometry import log_so3

    w = log_so3(R)
    t2 = (w * w).sum(-1)
    a, b, _ = _exp_coefficients(t2)
    # V^-1 = I - W / 2 + (1 - a / (2 b)) / t^2 W^2, with its series 1/12 + t^2/720 near 0.
    small = t2 < 1e-8
    d = torch.where(small, 1.0 / 12 + t2 / 720, (1 - a / (2 * b)) / torch.where(small, 1.0, t2))
    W = _skew(w)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    Vinv = eye - 0.5 * W + d[..., None, None] * (W @ W)
    return (Vinv @ p[..., None])[..., 0], w


# ------------------------------------------------------------------------------------------
# The robot
# ------------------------------------------------------------------------------------------


class FloatingRobot(Robot):
    """A :class:`~difik.robot.Robot` whose base link floats (module docstring: the convention).

    Build it with ``difik.load(source, floating=True)`` (or from an MJCF ``freejoint`` or a URDF
    ``floating`` joint). ``tree`` describes the joints below the base; ``fixed`` is the same robot
    bolted at the origin (its ``q`` are the joints alone).

    Attributes:
        nq, nv: widths of ``q`` (``n + 7``) and of velocities / Jacobians (``n + 6``); ``dof`` is
            ``nq``, the width of ``q``.
        lower, upper: ``(nq,)``: -inf/inf for the base's position, -1/1 for its quaternion, the
            joints' limits after them.
    """

    def __post_init__(self):
        super().__post_init__()
        fixed = Robot(tree=self.tree, urdf=self.urdf, name=self.name, dtype=self.dtype,
                      device=self.device, chain_spec=self.chain_spec, urdf_path=self.urdf_path,
                      source_format=self.source_format)
        object.__setattr__(self, "fixed", fixed)
        kw = dict(dtype=self.dtype, device=self.device)
        inf = math.inf
        lo = torch.tensor([-inf, -inf, -inf, -1.0, -1.0, -1.0, -1.0], **kw)
        object.__setattr__(self, "lower", torch.cat([lo, fixed.lower]))
        object.__setattr__(self, "upper", torch.cat([-lo, fixed.upper]))
        object.__setattr__(self, "continuous", torch.cat(
            [torch.zeros(7, dtype=torch.bool, device=self.device), fixed.continuous]))

    # ------------------------------------------------------------------ description

    @property
    def floating(self) -> bool:
        return True

    @property
    def n_joints(self) -> int:
        """Coordinates below the base (``nq - 7``)."""
        return self.tree.dof

    @property
    def nq(self) -> int:
        return self.tree.dof + 7

    @property
    def nv(self) -> int:
        return self.tree.dof + 6

    @property
    def dof(self) -> int:
        """The width of ``q``: ``nq`` (velocities and Jacobians have ``nv``)."""
        return self.nq

    @property
    def joint_names(self) -> list[str]:
        """The coordinates of ``q``: ``base_x .. base_qw``, then the joints."""
        return list(BASE_COORDS) + list(self.tree.coord_names)

    @property
    def velocity_names(self) -> list[str]:
        """The columns of Jacobians and velocities: the base twist, then the joints."""
        return ["base_vx", "base_vy", "base_vz", "base_wx", "base_wy", "base_wz"] + \
            list(self.tree.coord_names)

    @property
    def velocity_limits(self) -> torch.Tensor:
        """``(nv,)``: inf for the base twist, the URDF's joint velocity limits after it."""
        return torch.cat([torch.full((6,), math.inf, dtype=self.dtype, device=self.device),
                          self.fixed.velocity_limits])

    @property
    def is_chain(self) -> bool:
        return False

    @property
    def collision(self):
        raise InvalidArgumentError(
            "a floating robot's collision model is its fixed robot's, in the base frame: "
            "robot.fixed.collision; difik.collision.distances / min_distance, solve(world=, "
            "self_collision=) and solve_casadi take the floating robot and its q directly")

    def fingerprint(self) -> str:
        return "float-" + self.fixed.fingerprint()[:10]

    def __repr__(self) -> str:
        return (f"FloatingRobot({self.name!r}, nq={self.nq}, nv={self.nv}, base={self.base!r} "
                f"on a free flyer, ee={self.ee!r}, {len(self.frames)} frames, "
                f"dtype={self.dtype}, device={self.device})")

    # ------------------------------------------------------------------ configurations

    def split(self, q):
        """``q (*batch, nq)`` -> base position ``(*batch, 3)``, base rotation ``(*batch, 3, 3)``
        (from the normalised quaternion), joints ``(*batch, n)``."""
        q = self.as_q(q)
        return q[..., :3], quat_to_matrix(q[..., 3:7]), q[..., 7:]

    def base_pose(self, q) -> torch.Tensor:
        """``T_world_base``: ``(*batch, 4, 4)``."""
        p, R, _ = self.split(q)
        return _homogeneous(R, p)

    def neutral(self) -> torch.Tensor:
        """``(nq,)``: the base at the origin, upright (identity quaternion), the joints at 0
        clamped into their limits (Pinocchio's ``neutral`` where 0 is inside the limits)."""
        base = torch.tensor([0, 0, 0, 0, 0, 0, 1.0], dtype=self.dtype, device=self.device)
        return torch.cat([base, self.fixed.neutral()])

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(n, nq)``: the joints uniform inside their limits (as a fixed-base robot's), the base
        at its neutral pose (the origin, upright): a free-flyer has no limits to sample within.
        Draw a base pose yourself and write it into ``q[:, :7]`` for other bases."""
        qj = self.fixed.sample(n, generator=generator)
        base = self.neutral()[:7].expand(qj.shape[0], 7)
        return torch.cat([base, qj], -1)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Joints into their limits (as :meth:`Robot.clamp`), the quaternion normalised."""
        quat = q[..., 3:7]
        quat = quat / quat.norm(dim=-1, keepdim=True)
        return torch.cat([q[..., :3], quat, self.fixed.clamp(q[..., 7:])], -1)

    def within_limits(self, q: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """``(*batch,)`` bool: every joint inside its limits (the base has none) and a finite
        base pose with a non-zero quaternion."""
        base_ok = torch.isfinite(q[..., :7]).all(-1) & (q[..., 3:7].norm(dim=-1) > 0)
        return base_ok & self.fixed.within_limits(q[..., 7:], tol)

    def integrate(self, q, v) -> torch.Tensor:
        """``q ⊕ v``: the base moved by the body twist ``v[:6]`` over unit time (SE(3)
        exponential, Pinocchio's ``integrate``), the joints by ``v[6:]``. ``(*batch, nq)``,
        ``(*batch, nv)`` -> ``(*batch, nq)``; the quaternion comes out normalised."""
        p, R, qj = self.split(q)
        v = self._as_v(v)
        _, dp = exp_se3(v[..., :3], v[..., 3:6])
        p1 = p + (R @ dp[..., None])[..., 0]
        # The quaternion by the quaternion product, in q's hemisphere (as Pinocchio's).
        quat = self.as_q(q)[..., 3:7]
        quat = quat / quat.norm(dim=-1, keepdim=True)
        quat1 = quat_multiply(quat, quat_exp(v[..., 3:6]))
        quat1 = torch.where((quat1 * quat).sum(-1, keepdim=True) < 0, -quat1, quat1)
        return torch.cat([p1, quat1, qj + v[..., 6:]], -1)

    def difference(self, q0, q1) -> torch.Tensor:
        """``q1 ⊖ q0``: the velocity ``(*batch, nv)`` that :meth:`integrate` turns ``q0`` into
        ``q1`` with (Pinocchio's ``difference``: the base by SE(3)'s logarithm of
        ``T0^-1 T1``, continuous joints the short way round)."""
        p0, R0, j0 = self.split(q0)
        p1, R1, j1 = self.split(q1)
        R0t = R0.transpose(-1, -2)
        v, w = log_se3(R0t @ R1, (R0t @ (p1 - p0)[..., None])[..., 0])
        return torch.cat([v, w, self.fixed.difference(j0, j1)], -1)

    def as_q(self, q, name: str = "q") -> torch.Tensor:
        """``q`` checked as :meth:`Robot.as_q`, and its base quaternion ``q[..., 3:7]`` finite
        and non-zero (a non-unit one is fine: it is normalised where it is read)."""
        t = super().as_q(q, name)
        n2 = t[..., 3:7].detach().square().sum(-1)
        bad = ~(torch.isfinite(n2) & (n2 > 0))
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0]) if bad.dim() else ()
            row = t.detach()[idx][3:7].tolist()
            at = ", ".join(map(str, idx)) + (", " if idx else "")
            raise InvalidArgumentError(
                f"{name}[..., 3:7] is the base quaternion [qx, qy, qz, qw]; it must be finite and "
                f"non-zero (any norm: it is normalised), got {row} at {name}[{at}3:7] "
                f"({int(bad.sum())} of {bad.numel()} configurations); the identity is "
                f"[0, 0, 0, 1]")
        return t

    def _as_v(self, v) -> torch.Tensor:
        t = v if isinstance(v, torch.Tensor) else torch.as_tensor(np.asarray(v, dtype=np.float64))
        if t.dim() == 0 or t.shape[-1] != self.nv:
            raise ShapeError("v", tuple(t.shape), f"(*batch, {self.nv}): nv = {self.nv} "
                             "(the base twist [v, w] in the base frame, then the joint rates)")
        return t.to(dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ kinematics

    def fk(self, q, frame=None) -> torch.Tensor:
        """``T_world_frame``: ``q (*batch, nq)`` -> ``(*batch, 4, 4)`` or ``(*batch, F, 4, 4)``
        for a list of frames (as :meth:`Robot.fk`, with the base's pose in front; a list may
        come back as a strided view, ``.contiguous()`` makes it dense)."""
        p, R, qj = self.split(q)
        Tb = _homogeneous(R, p)
        T = self.fixed._poses_on_root(qj, frame, Tb)  # in the kernel's pass, where it runs
        return T if T is not None else _in_world(Tb, self.fixed.fk(qj, frame))

    def jacobian(self, q, frame=None, point=None) -> torch.Tensor:
        """``(*batch, 6, nv)`` (or ``(*batch, F, 6, nv)``): rows ``[v; w]`` in the world at the
        frame's origin (or ``point``, in the frame's coordinates), columns the base twist (in the
        base frame) then the joints: Pinocchio's ``LOCAL_WORLD_ALIGNED`` frame Jacobian."""
        return self.fk_and_jacobian(q, frame, point)[1]

    def fk_and_jacobian(self, q, frame=None, point=None) -> tuple[torch.Tensor, torch.Tensor]:
        p, R, qj = self.split(q)
        Tb = _homogeneous(R, p)
        hit = self.fixed._jacobians_on_root(qj, frame, point, Tb, lead=6)
        if hit is not None:  # the base inside the chain kernels: world poses and joint columns
            return hit[0], _base_columns(R, p, hit[0], hit[1], self._points_arg(
                point, hit[0].shape[1], False) if point is not None else None)
        T, J = self.fixed.fk_and_jacobian(qj, frame, point)
        many = T.dim() > p.dim() + 1
        # The point's offset from the base origin, in the base frame: (*batch, [F,] 3).
        d = T[..., :3, 3]
        if point is not None:
            pt = self._points_arg(point, T.shape[-3] if many else 1, not many)
            d = d + (T[..., :3, :3] @ (pt if many else pt[0])[..., None])[..., 0]
        Tb = _homogeneous(R, p)
        Tw = _in_world(Tb, T)
        if many and J.dim() == 4 and J.stride(0) == 1 and J.shape[0] > 1:
            return Tw, _jacobian_batch_inner(R, d, J)
        # Joint columns: both row blocks rotated into the world, one batched product.
        n = J.shape[-1]
        Jr = J.reshape(*J.shape[:-2], 2, 3, n)  # (..., [F,] 2, 3, n)
        Jw = _in_world(Tb, Jr, rows=3).reshape(J.shape)
        # Base columns: v_base -> R (linear), w_base -> -[R d]x R (linear) and R (angular).
        Rf = R[..., None, :, :].expand(*T.shape[:-2], 3, 3) if many else R
        w = (Rf @ d[..., None])[..., 0]
        cols = torch.linalg.cross(Rf.transpose(-1, -2), w[..., None, :].expand_as(Rf))
        base_lin = torch.cat([Rf, cols.transpose(-1, -2)], -1)  # R e_k x ... = -[w]x R e_k
        base_ang = torch.cat([torch.zeros_like(Rf), Rf], -1)
        return Tw, torch.cat([torch.cat([base_lin, base_ang], -2), Jw], -1)

    def com(self, q) -> torch.Tensor:
        """``(*batch, 3)``: the centre of mass in the world."""
        p, R, qj = self.split(q)
        return p + (R @ self.fixed.com(qj)[..., None])[..., 0]

    def com_jacobian(self, q) -> torch.Tensor:
        """``(*batch, 3, nv)``: the centre of mass's velocity in the world per velocity
        coordinate (Pinocchio's ``jacobianCenterOfMass``)."""
        p, R, qj = self.split(q)
        c = self.fixed.com(qj)
        Jc = self.fixed.com_jacobian(qj)
        base = torch.cat([R, -_skew((R @ c[..., None])[..., 0]) @ R], -1)
        return torch.cat([base, R @ Jc], -1)


def _in_world(Tb: torch.Tensor, X: torch.Tensor, rows: int = 4) -> torch.Tensor:
    """``Tb @ X`` with the base pose ``Tb (*batch, 4, 4)`` and ``X (*batch, [F, ...,] r, k)``:
    poses (``rows=4``: ``Tb @ T``) or vectors (``rows=3``: ``R_b @ x``) of any number of frames,
    as one batched product ``(B, r, r) @ (B, r, F k)``: many small matrix products, and a
    broadcast ``matmul`` over them copies its operands per product (10x slower on the G1)."""
    M = Tb if rows == 4 else Tb[..., :3, :3]
    batch = Tb.shape[:-2]
    if X.dim() == Tb.dim():  # one frame
        return M @ X
    inner = X.shape[len(batch):-2]  # the frame (and row-block) axes
    k = X.shape[-1]
    B = math.prod(batch)
    Xs = X.reshape(B, -1, rows, k).permute(0, 2, 1, 3).reshape(B, rows, -1)
    out = torch.bmm(M.reshape(B, rows, rows), Xs)  # (B, rows, F k)
    return out.reshape(B, rows, -1, k).permute(0, 2, 1, 3).reshape(*batch, *inner, rows, k)


def _base_columns(R, p, Tw, J, pts):
    """Fill the base twist's six columns of the floating Jacobian ``J (B, F, 6, 6 + n)`` (a
    view of a ``(F, 6 + n, 6, B)`` buffer whose joint columns are written) from the base's
    ``R (B, 3, 3)``, ``p (B, 3)`` and the frames' world poses ``Tw (B, F, 4, 4)`` (at ``pts
    (F, 3)`` in the frames' coordinates, or their origins): ``v_base -> R``, ``w_base -> R``
    (angular) and ``R e_c x (x - p)`` (linear) (:func:`_fill_base_columns`). Returns J."""
    buf = J.permute(1, 3, 2, 0)  # (F, 6 + n, 6, B)
    Rs = R.permute(1, 2, 0)  # (3, 3, B)
    x = Tw[..., :3, 3]
    if pts is not None:
        x = x + (Tw[..., :3, :3] @ pts[..., None])[..., 0]
    w = (x - p[:, None]).permute(1, 2, 0)  # (F, 3, B): the point's offset in the world
    _fill_base_columns(buf, Rs, w)
    return J


def _fill_base_columns(buf, Rs, w):
    """The base twist's columns of a ``(F, 6 + n, 6, B)`` Jacobian buffer (zero there), from
    ``Rs (3, 3, B)`` (the base's rotation) and ``w (F, 3, B)`` (the point's offset from the base
    origin, in the world): ``v_base -> R``, ``w_base -> R`` (angular) and ``R e_c x w``
    (linear)."""
    for c in range(3):
        col = Rs[:, c]  # (3, B): R e_c
        buf[:, c, :3, :] = col  # v_base -> R
        buf[:, 3 + c, 3:, :] = col  # w_base -> R (angular)
        buf[:, 3 + c, 0, :] = col[1] * w[:, 2] - col[2] * w[:, 1]
        buf[:, 3 + c, 1, :] = col[2] * w[:, 0] - col[0] * w[:, 2]
        buf[:, 3 + c, 2, :] = col[0] * w[:, 1] - col[1] * w[:, 0]


def _jacobian_batch_inner(R, d, J):
    """The floating Jacobian ``(B, F, 6, 6 + n)`` from the fixed one ``J (B, F, 6, n)`` when the
    batch is its innermost axis in memory (the tree kernel's large-batch layout, ``(F, n, 6, B)``
    underneath): every product is a multiply-add over contiguous ``B``-long rows, and the
    answer has the same layout (a strided view, like the fixed robot's)."""
    B, F, _, n = J.shape
    Js = J.permute(1, 3, 2, 0)  # (F, n, 6, B), contiguous when the layout is as expected
    Rs = R.permute(1, 2, 0)  # (3, 3, B): Rs[i, j] = R[:, i, j]
    ds = d.permute(1, 2, 0)  # (F, 3, B)
    out = torch.empty(F, 6 + n, 6, B, dtype=J.dtype, device=J.device)
    for blk in (0, 3):  # v rows, w rows: R @ J rows
        src = Js[:, :, blk:blk + 3, :]
        dst = out[:, 6:, blk:blk + 3, :]
        for i in range(3):
            torch.mul(src[:, :, 0, :], Rs[i, 0], out=dst[:, :, i, :])
            dst[:, :, i, :].addcmul_(src[:, :, 1, :], Rs[i, 1])
            dst[:, :, i, :].addcmul_(src[:, :, 2, :], Rs[i, 2])
    # w = R d (the point's offset in the world), then the base twist's columns.
    w = Rs[None, :, 0] * ds[:, 0:1] + Rs[None, :, 1] * ds[:, 1:2] + Rs[None, :, 2] * ds[:, 2:3]
    out[:, :6].zero_()
    _fill_base_columns(out, Rs, w)
    return out.permute(3, 0, 2, 1)


def _homogeneous(R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    top = torch.cat([R, p[..., None]], -1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def make_robot(tree: TreeSpec, urdf: str, name: str, dtype=torch.float64, device="cpu",
               chain_spec: ChainSpec | None = None, urdf_path: str | None = None,
               floating: bool = False, source_format: str = "urdf") -> "Robot":
    """The :class:`Robot` over ``tree`` (fixed base), or over ``tree`` on a free-flyer root
    (``floating=True``: :class:`difik.floating.FloatingRobot`). ``urdf`` is the source text
    (URDF, or MJCF when ``source_format="mjcf"``), ``urdf_path`` its file."""
    kw = dict(tree=tree, urdf=urdf, name=name, dtype=dtype, device=as_device(device),
              chain_spec=chain_spec, urdf_path=urdf_path, source_format=source_format)
    if floating:
        return FloatingRobot(**kw)
    return Robot(**kw)


# ------------------------------------------------------------------------------------------
# The lifted robot: the same tree on six virtual joints (what the solvers and the collision
# checks see of a floating robot)
# ------------------------------------------------------------------------------------------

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
