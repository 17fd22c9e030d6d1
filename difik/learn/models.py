"""The learned models: joint encodings, the 6D rotation head, the FK network and the IK network.

Both networks are plain ``torch.nn.Module`` MLPs whose whole architecture (and the normalisation
constants measured on the training data) lives in a JSON-able ``config`` dict, so a checkpoint is
``config`` + ``state_dict`` and ``FKNet(**config)`` rebuilds the model.

Shapes follow difik's conventions (:mod:`difik.robot`): batch axes first, meters and radians.

- :class:`FKNet`: ``q (*batch, dof)`` -> ``T_base_ee (*batch, 4, 4)`` (``output="pose"``, the
  rotation is exactly orthonormal by construction) or ``p_base_ee (*batch, 3)``
  (``output="position"``).
- :class:`IKNet`: a target ``(*batch, 4, 4)`` pose or ``(*batch, 3)`` position -> ``q (*batch,
  dof)``, inside the joint limits (see the class for the output bounds), optionally with several
  hypotheses per target.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ..errors import InvalidArgumentError, ShapeError

#: Hidden-layer activations by name.
ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh, "gelu": nn.GELU,
               "softplus": nn.Softplus, "elu": nn.ELU}

#: Joint types whose angle is encoded as (sin q, cos q); prismatic joints are normalised instead.
ANGULAR_JOINTS = ("revolute", "continuous")


# --------------------------------------------------------------------------------------------
# Rotation representation
# --------------------------------------------------------------------------------------------


def rotation_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """The 6D rotation representation (Zhou et al. 2019) -> rotation matrices.

    ``x (*batch, 6)`` holds two 3-vectors ``a1, a2`` (the would-be first two columns); Gram-Schmidt
    makes them orthonormal ``b1, b2`` and ``b3 = b1 x b2``. Returns ``(*batch, 3, 3)`` with columns
    ``b1, b2, b3``: always a proper rotation (``R^T R = I``, ``det R = 1``) up to rounding.
    """
    if x.shape[-1] != 6:
        raise ShapeError("x", tuple(x.shape), "(*batch, 6)")
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = F.normalize(a1, dim=-1, eps=1e-12)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-12)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(*batch, 3, 3)`` -> their 6D representation ``(*batch, 6)`` (the first
    two columns); ``rotation_6d_to_matrix`` inverts it exactly."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------


def check_activation(name: str) -> str:
    if name not in ACTIVATIONS:
        raise InvalidArgumentError(
            f"unknown activation {name!r}; choose one of: {', '.join(ACTIVATIONS)}")
    return name


def check_hidden(hidden) -> list[int]:
    try:
        sizes = [int(h) for h in hidden]
    except TypeError as exc:
        raise InvalidArgumentError(f"hidden must be a sequence of layer widths, got {hidden!r}") \
            from exc
    if any(h < 1 for h in sizes) or any(int(h) != h for h in hidden):
        raise InvalidArgumentError(f"hidden layer widths must be positive integers, got {hidden!r}")
    return sizes


def mlp(n_in: int, hidden: Sequence[int], n_out: int, activation: str) -> nn.Sequential:
    """``n_in -> hidden[0] -> ... -> hidden[-1] -> n_out``, the activation after each hidden layer,
    none after the last (``hidden=[]`` is a linear map)."""
    act = ACTIVATIONS[check_activation(activation)]
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, h), act()]
        width = h
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class JointEncoding(nn.Module):
    """``q (*batch, dof)`` -> features ``(*batch, n_features)``.

    Revolute and continuous joints become ``(sin q, cos q)`` (continuous and smooth across +-pi);
    prismatic joints are scaled to [-1, 1] over their limits. Features are ordered: all sines, all
    cosines, then the prismatic joints.
    """

    def __init__(self, joint_types: Sequence[str], lower: Sequence[float],
                 upper: Sequence[float]):
        super().__init__()
        angular = torch.tensor([t in ANGULAR_JOINTS for t in joint_types])
        lo = torch.as_tensor(lower, dtype=torch.float32)
        hi = torch.as_tensor(upper, dtype=torch.float32)
        self.register_buffer("angular_idx", torch.nonzero(angular).flatten(), persistent=False)
        self.register_buffer("linear_idx", torch.nonzero(~angular).flatten(), persistent=False)
        self.register_buffer("center", ((lo + hi) / 2)[~angular], persistent=False)
        self.register_buffer("half_range", ((hi - lo) / 2).clamp_min(1e-9)[~angular],
                             persistent=False)
        self.n_features = 2 * int(angular.sum()) + int((~angular).sum())

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        a = q.index_select(-1, self.angular_idx)
        parts = [torch.sin(a), torch.cos(a)]
        if self.linear_idx.numel():
            parts.append((q.index_select(-1, self.linear_idx) - self.center) / self.half_range)
        return torch.cat(parts, -1)


def _axis_selector(axes: Sequence[int]) -> torch.Tensor:
    """``(len(axes), 3)`` 0/1 matrix scattering the active coordinates into xyz."""
    E = torch.zeros(len(axes), 3)
    for row, a in enumerate(axes):
        E[row, a] = 1.0
    return E


def _check_axes(axes) -> list[int]:
    out = [int(a) for a in axes]
    if not out or len(set(out)) != len(out) or any(a not in (0, 1, 2) for a in out):
        raise InvalidArgumentError(f"axes must be distinct coordinates among 0, 1, 2; got {axes!r}")
    return sorted(out)


# --------------------------------------------------------------------------------------------
# FK network
# --------------------------------------------------------------------------------------------


class FKNet(nn.Module):
    """Neural forward kinematics: ``q (*batch, dof)`` -> the end-effector pose or position.

    ``forward(q)`` returns ``T_base_ee (*batch, 4, 4)`` for ``output="pose"`` (position + a 6D
    rotation head made orthonormal by Gram-Schmidt) or ``p_base_ee (*batch, 3)`` for
    ``output="position"``. The position is ``pos_offset + pos_scale * net`` on the active ``axes``
    (a planar arm's constant coordinate is not learned: it stays at ``pos_offset``).

    Every argument is JSON-able and the set of them is :attr:`config`; :func:`difik.learn.save`
    stores it next to the weights. Normally built by :func:`difik.learn.train_fk`.

    Args:
        joint_types, lower, upper: per joint, as on the robot (``Robot.joint_types`` etc.).
        hidden: hidden-layer widths; activation: a name in ``ACTIVATIONS``.
        output: ``"pose"`` or ``"position"``.
        axes: the position coordinates the net predicts (others are constant ``pos_offset``).
        pos_offset, pos_scale: ``(3,)`` [m] the output normalisation (training data mean, std).
        robot_name, fingerprint: the robot it was trained for (checked on loading).
    """

    kind = "fk"

    def __init__(self, *, joint_types: Sequence[str], lower: Sequence[float],
                 upper: Sequence[float], hidden: Sequence[int] = (256, 256, 256),
                 activation: str = "silu", output: str = "pose", axes: Sequence[int] = (0, 1, 2),
                 pos_offset: Sequence[float] = (0.0, 0.0, 0.0),
                 pos_scale: Sequence[float] = (1.0, 1.0, 1.0), robot_name: str = "robot",
                 fingerprint: str = ""):
        super().__init__()
        if output not in ("pose", "position"):
            raise InvalidArgumentError(f"output must be 'pose' or 'position', got {output!r}")
        if not (len(joint_types) == len(lower) == len(upper)):
            raise InvalidArgumentError("joint_types, lower and upper must have one entry per joint")
        axes = _check_axes(axes)
        self.config = dict(joint_types=list(joint_types), lower=[float(v) for v in lower],
                           upper=[float(v) for v in upper], hidden=check_hidden(hidden),
                           activation=check_activation(activation), output=output, axes=axes,
                           pos_offset=[float(v) for v in pos_offset],
                           pos_scale=[float(v) for v in pos_scale], robot_name=str(robot_name),
                           fingerprint=str(fingerprint))
        self.dof = len(joint_types)
        self.output = output
        self.encoding = JointEncoding(joint_types, lower, upper)
        n_out = len(axes) + (6 if output == "pose" else 0)
        self.net = mlp(self.encoding.n_features, self.config["hidden"], n_out, activation)
        self.register_buffer("axis_selector", _axis_selector(axes), persistent=False)
        self.register_buffer("axes_idx", torch.tensor(axes), persistent=False)
        self.register_buffer("pos_offset", torch.tensor(self.config["pos_offset"]),
                             persistent=False)
        self.register_buffer("pos_scale", torch.tensor(self.config["pos_scale"]), persistent=False)
        # The raw 6D output is learned as a correction to the identity's [e1, e2]: a zero output
        # then maps to a well-conditioned rotation instead of Gram-Schmidt of ~0 vectors.
        self.register_buffer("r6_bias", torch.tensor([1.0, 0, 0, 0, 1.0, 0]), persistent=False)
        self.register_buffer("bottom_row", torch.tensor([[0.0, 0.0, 0.0, 1.0]]), persistent=False)

    @property
    def robot_name(self) -> str:
        return self.config["robot_name"]

    @property
    def fingerprint(self) -> str:
        return self.config["fingerprint"]

    def _check_q(self, q) -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            q = torch.as_tensor(q)
        if q.dim() == 0 or q.shape[-1] != self.dof:
            raise ShapeError("q", tuple(q.shape), f"(*batch, {self.dof})")
        ref = self.pos_offset
        return q.to(dtype=ref.dtype, device=ref.device)

    def raw(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(position (*batch, 3) [m], 6D rotation (*batch, 6) or None)`` before Gram-Schmidt."""
        q = self._check_q(q)
        out = self.net(self.encoding(q))
        k = self.axis_selector.shape[0]
        p = self.pos_offset + (out[..., :k] @ self.axis_selector) * self.pos_scale
        r6 = out[..., k:k + 6] + self.r6_bias if self.output == "pose" else None
        return p, r6

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """``q (*batch, dof)`` -> ``(*batch, 4, 4)`` pose or ``(*batch, 3)`` position [m]."""
        p, r6 = self.raw(q)
        if r6 is None:
            return p
        R = rotation_6d_to_matrix(r6)
        top = torch.cat([R, p[..., None]], -1)
        return torch.cat([top, self.bottom_row.expand(*top.shape[:-2], 1, 4)], -2)

    def position(self, q: torch.Tensor) -> torch.Tensor:
        """``(*batch, 3)`` predicted end-effector position [m], for either output kind."""
        return self.raw(q)[0]

    def jacobian(self, q: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
        """The network's own Jacobian by autograd, in difik's convention (rows [v; w], base frame,
        at the end-effector origin): ``(*batch, 6, dof)`` for pose nets (the angular rows from
        ``dR/dq_i R^T``), ``(*batch, 3, dof)`` (linear rows only) for position nets."""
        from .metrics import model_jacobian  # noqa: PLC0415 (metrics imports this module)

        return model_jacobian(self, q, create_graph=create_graph)

    def extra_repr(self) -> str:
        return (f"robot={self.robot_name!r}, dof={self.dof}, output={self.output!r}, "
                f"axes={self.config['axes']}")


# --------------------------------------------------------------------------------------------
# IK network
# --------------------------------------------------------------------------------------------


def joint_bounds(joint_types: Sequence[str], lower: Sequence[float], upper: Sequence[float],
                 max_angle: float | None) -> tuple[list[float], list[float], list[bool]]:
    """The output box of an IK net: ``(lo, hi, bounded)`` per joint.

    Joints with limits (revolute, prismatic) are always bounded by them; ``max_angle=a`` further
    bounds every revolute/continuous joint to ``[-a, a]``. A continuous joint without
    ``max_angle`` (or with ``a >= pi``) is unbounded: its raw output is wrapped to [-pi, pi), which
    leaves FK unchanged.
    """
    if max_angle is not None:
        max_angle = float(max_angle)
        if not (max_angle > 0 and math.isfinite(max_angle)):
            raise InvalidArgumentError(f"max_angle must be a positive angle [rad], got {max_angle}")
    lo, hi, bounded = [], [], []
    for name_i, (t, l, u) in enumerate(zip(joint_types, lower, upper)):
        l, u = float(l), float(u)
        if t == "continuous":
            if max_angle is not None and max_angle < math.pi:
                lo.append(-max_angle), hi.append(max_angle), bounded.append(True)
            else:
                lo.append(-math.pi), hi.append(math.pi), bounded.append(False)
            continue
        if t == "revolute" and max_angle is not None:
            l, u = max(l, -max_angle), min(u, max_angle)
            if l >= u:
                raise InvalidArgumentError(
                    f"max_angle={max_angle} leaves joint {name_i} no range: its limits are "
                    f"[{lower[name_i]:.4f}, {upper[name_i]:.4f}] rad")
        lo.append(l), hi.append(u), bounded.append(True)
    return lo, hi, bounded


class IKNet(nn.Module):
    """Neural IK: a target -> joint configurations inside the limits.

    Input: ``(*batch, 4, 4)`` poses (``target="pose"``: the position on the active ``axes``,
    normalised, and the 9 rotation entries) or ``(*batch, 3)`` positions (``target="position"``).
    ``hypotheses(target)`` gives ``(*batch, K, dof)``; ``forward(target)`` gives ``(*batch, dof)``:
    for ``K = 1`` the only one, otherwise the one whose FK is closest to the target (the same error
    the training minimised), which needs the robot (``attach(robot)``; training and
    :func:`difik.learn.load_model` attach it).

    Output bounds (:func:`joint_bounds`): each bounded joint is ``mid + half * tanh(raw)`` over its
    box (its limits, narrowed to ``[-max_angle, max_angle]`` when given); continuous joints without
    ``max_angle`` have no output activation and are wrapped to [-pi, pi). So every output is inside
    the robot's limits.

    Args:
        joint_types, lower, upper: per joint, as on the robot.
        hidden, activation: the MLP. target: ``"pose"`` or ``"position"``.
        axes: target coordinates fed to the net: those that vary over the training targets (a
            planar arm's constant z is dropped, so is any coordinate the training targets hold
            constant: the net then ignores it).
        pos_offset, pos_scale: ``(3,)`` [m] input normalisation.
        max_angle: [rad] or None. n_hypotheses: K >= 1.
        rot_scale: [m] how much a rotation error weighs against a position error when selecting
            the best hypothesis (the training loss, see :class:`difik.learn.IKConfig`) and in the
            built-in Gauss-Newton steps.
        refine_steps: damped Gauss-Newton steps on the robot's exact FK applied to every
            hypothesis inside ``hypotheses``/``forward`` (0: the network alone); part of the
            model, so they need the robot attached (:meth:`gauss_newton`).
        refine_damping: their initial relative damping.
        robot_name, fingerprint: the robot it was trained for.
    """

    kind = "ik"

    def __init__(self, *, joint_types: Sequence[str], lower: Sequence[float],
                 upper: Sequence[float], hidden: Sequence[int] = (512, 512, 512),
                 activation: str = "silu", target: str = "pose", axes: Sequence[int] = (0, 1, 2),
                 pos_offset: Sequence[float] = (0.0, 0.0, 0.0),
                 pos_scale: Sequence[float] = (1.0, 1.0, 1.0), max_angle: float | None = None,
                 n_hypotheses: int = 1, rot_scale: float = 0.2, robot_name: str = "robot",
                 fingerprint: str = "", refine_steps: int = 0, refine_damping: float = 1e-3):
        super().__init__()
        if target not in ("pose", "position"):
            raise InvalidArgumentError(f"target must be 'pose' or 'position', got {target!r}")
        if int(n_hypotheses) != n_hypotheses or n_hypotheses < 1:
            raise InvalidArgumentError(f"n_hypotheses must be an integer >= 1, got {n_hypotheses}")
        axes = _check_axes(axes)
        if isinstance(refine_steps, bool) or int(refine_steps) != refine_steps or refine_steps < 0:
            raise InvalidArgumentError(f"refine_steps must be an integer >= 0, got {refine_steps!r}")
        if not (refine_damping > 0 and math.isfinite(refine_damping)):
            raise InvalidArgumentError(f"refine_damping must be > 0, got {refine_damping!r}")
        lo, hi, bounded = joint_bounds(joint_types, lower, upper, max_angle)
        self.config = dict(joint_types=list(joint_types), lower=[float(v) for v in lower],
                           upper=[float(v) for v in upper], hidden=check_hidden(hidden),
                           activation=check_activation(activation), target=target, axes=axes,
                           pos_offset=[float(v) for v in pos_offset],
                           pos_scale=[float(v) for v in pos_scale],
                           max_angle=None if max_angle is None else float(max_angle),
                           n_hypotheses=int(n_hypotheses), rot_scale=float(rot_scale),
                           robot_name=str(robot_name), fingerprint=str(fingerprint),
                           refine_steps=int(refine_steps), refine_damping=float(refine_damping))
        self.dof = len(joint_types)
        self.target = target
        self.refine_steps = int(refine_steps)
        self.n_hypotheses = int(n_hypotheses)
        n_in = len(axes) + (9 if target == "pose" else 0)
        self.net = mlp(n_in, self.config["hidden"], self.n_hypotheses * self.dof, activation)
        self.register_buffer("axes_idx", torch.tensor(axes), persistent=False)
        self.register_buffer("pos_offset", torch.tensor(self.config["pos_offset"]),
                             persistent=False)
        self.register_buffer("pos_scale", torch.tensor(self.config["pos_scale"]), persistent=False)
        # The box shrunk by a hair (1e-6 rad or m, relative to the bound) and the output clamped to
        # it: float32 rounding of the limits, of mid + half * tanh and of pi can then never put an
        # output outside the robot's float64 limits.
        lo_t, hi_t = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
        lo_t, hi_t = lo_t + 1e-6 * (1 + lo_t.abs()), hi_t - 1e-6 * (1 + hi_t.abs())
        self.register_buffer("out_mid", ((lo_t + hi_t) / 2).float(), persistent=False)
        self.register_buffer("out_half", ((hi_t - lo_t) / 2).float(), persistent=False)
        self.register_buffer("out_lo", lo_t.float(), persistent=False)
        self.register_buffer("out_hi", hi_t.float(), persistent=False)
        self.register_buffer("bounded", torch.tensor(bounded), persistent=False)
        self.robot = None

    @property
    def robot_name(self) -> str:
        return self.config["robot_name"]

    @property
    def fingerprint(self) -> str:
        return self.config["fingerprint"]

    def attach(self, robot) -> "IKNet":
        """Use ``robot`` to pick the best of several hypotheses (kept as a plain attribute)."""
        self.robot = robot
        return self

    def _check_target(self, target) -> torch.Tensor:
        if not isinstance(target, torch.Tensor):
            target = torch.as_tensor(target)
        if self.target == "pose":
            if target.dim() < 2 or target.shape[-2:] != (4, 4):
                raise ShapeError("target", tuple(target.shape), "(*batch, 4, 4) poses")
        elif target.dim() < 1 or target.shape[-1] != 3:
            raise ShapeError("target", tuple(target.shape), "(*batch, 3) positions")
        ref = self.pos_offset
        return target.to(dtype=ref.dtype, device=ref.device)

    def features(self, target: torch.Tensor) -> torch.Tensor:
        """The network input: normalised active position coordinates (+ 9 rotation entries)."""
        target = self._check_target(target)
        p = target[..., :3, 3] if self.target == "pose" else target
        x = ((p - self.pos_offset) / self.pos_scale).index_select(-1, self.axes_idx)
        if self.target == "pose":
            x = torch.cat([x, target[..., :3, :3].flatten(-2)], -1)
        return x

    def raw_hypotheses(self, target: torch.Tensor) -> torch.Tensor:
        """``(*batch, K, dof)``: the network's own outputs (no built-in steps), inside the bounds."""
        raw = self.net(self.features(target))
        raw = raw.reshape(*raw.shape[:-1], self.n_hypotheses, self.dof)
        bounded_q = self.out_mid + self.out_half * torch.tanh(raw)
        # Continuous joints: no activation; wrapping (gradient 1) leaves FK unchanged.
        wrapped = torch.remainder(raw + math.pi, 2 * math.pi) - math.pi
        q = torch.where(self.bounded, bounded_q, wrapped)
        return torch.clamp(q, self.out_lo, self.out_hi)

    def hypotheses(self, target: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """``(*batch, K, dof)`` joint configurations, every one inside the output bounds.

        ``steps`` built-in Gauss-Newton steps (default: the model's ``refine_steps``; 0: the raw
        network) are applied to every hypothesis (:meth:`gauss_newton`).
        """
        steps = self.refine_steps if steps is None else int(steps)
        q = self.raw_hypotheses(target)
        if steps > 0:
            t = self._check_target(target)
            tail = (4, 4) if self.target == "pose" else (3,)
            t = t.reshape(*t.shape[:-len(tail)], 1, *tail).expand(*q.shape[:-1], *tail)
            q = self.gauss_newton(q, t, steps)
        return q

    def _require_robot(self, why: str):
        if self.robot is None:
            raise InvalidArgumentError(
                f"an IKNet needs its robot {why}: call model.attach(robot) (training and "
                f"difik.learn.load_model attach it), or use model.raw_hypotheses(target)")
        return self.robot

    def gauss_newton(self, q: torch.Tensor, target: torch.Tensor, steps: int) -> torch.Tensor:
        """``steps`` damped Gauss-Newton (Levenberg-Marquardt) steps on the robot's exact FK.

        ``q (*batch, dof)`` and ``target (*batch, 4, 4)`` poses or ``(*batch, 3)`` positions. The
        residual is ``[p_t - p; rot_scale * log(R_t R^T)]`` (active position axes only; no
        rotation rows for position targets) against the Jacobian rows ``[J_v; rot_scale * J_w]``
        (difik's base-aligned convention), the step ``dq = J^T (J J^T + lambda I)^-1 r`` with a
        per-row damping ``lambda`` (starting at ``refine_damping * (1 + |r|^2)``, times 10 after
        a step that does not lower the error, which is then undone; divided by 3 after one that
        does), each step's joint move capped at 0.5 rad and the result clamped to the output
        bounds, so the answer stays inside the limits. Runs in the robot's dtype, returns the
        network's; differentiable (plain torch operations).
        """
        from ..ik import lm  # noqa: PLC0415

        robot = self._require_robot("for its Gauss-Newton steps")
        out_dtype = q.dtype
        batch = q.shape[:-1]
        qf = q.reshape(-1, self.dof).to(dtype=robot.dtype, device=robot.device)
        pose = self.target == "pose"
        tf = target.reshape(-1, 4, 4) if pose else target.reshape(-1, 3)
        tf = tf.to(dtype=robot.dtype, device=robot.device)
        idx = torch.as_tensor(self.config["axes"], device=robot.device)
        s = self.config["rot_scale"]
        lo = self.out_lo.to(dtype=robot.dtype, device=robot.device)
        hi = self.out_hi.to(dtype=robot.dtype, device=robot.device)
        bounded = self.bounded.to(robot.device)

        def residual(qq):
            T, J = robot.fk_and_jacobian(qq)
            if pose:
                e = lm.pose_error(T, tf[:, :3, 3], tf[:, :3, :3])
                r = torch.cat([e[:, :3].index_select(-1, idx), s * e[:, 3:]], -1)
                Jr = torch.cat([J[:, :3].index_select(1, idx), s * J[:, 3:]], 1)
            else:
                r = lm.pose_error(T, tf).index_select(-1, idx)
                Jr = J[:, :3].index_select(1, idx)
            return r, Jr

        r, Jr = residual(qf)
        cost = (r * r).sum(-1)
        lam = self.config["refine_damping"] * (1.0 + cost)
        for _ in range(int(steps)):
            dq = lm.step(Jr, r, lam, qf, -math.inf, math.inf, 0.5)  # clamped below
            q_new = qf + dq
            wrapped = torch.remainder(q_new + math.pi, 2 * math.pi) - math.pi
            q_new = torch.where(bounded, torch.minimum(torch.maximum(q_new, lo), hi), wrapped)
            r_new, J_new = residual(q_new)
            cost_new = (r_new * r_new).sum(-1)
            better = cost_new < cost
            b = better[:, None]
            qf = torch.where(b, q_new, qf)
            r = torch.where(b, r_new, r)
            Jr = torch.where(b[..., None], J_new, Jr)
            cost = torch.where(better, cost_new, cost)
            lam = torch.where(better, lam / 3.0, lam * 10.0)
        q = qf.reshape(*batch, self.dof).to(out_dtype)
        return torch.clamp(q, self.out_lo.to(out_dtype), self.out_hi.to(out_dtype))

    def forward(self, target: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """``(*batch, dof)``: the (best) configuration for each target, after ``steps`` built-in
        Gauss-Newton steps (default: the model's ``refine_steps``)."""
        hyp = self.hypotheses(target, steps)
        if self.n_hypotheses == 1:
            return hyp[..., 0, :]
        robot = self._require_robot("to pick the best of several hypotheses")
        with torch.no_grad():
            err = target_error(robot, hyp, self._check_target(target)[..., None, :, :]
                               if self.target == "pose" else
                               self._check_target(target)[..., None, :],
                               self.config["axes"], self.config["rot_scale"])
            best = err.argmin(-1)
        idx = best[..., None, None].expand(*best.shape, 1, self.dof).to(hyp.device)
        return torch.gather(hyp, -2, idx).squeeze(-2)

    def extra_repr(self) -> str:
        return (f"robot={self.robot_name!r}, dof={self.dof}, target={self.target!r}, "
                f"K={self.n_hypotheses}, max_angle={self.config['max_angle']}, "
                f"refine_steps={self.refine_steps}")


def target_error(robot, q: torch.Tensor, target: torch.Tensor, axes: Sequence[int],
                 rot_scale: float) -> torch.Tensor:
    """The IK training error of ``q (*batch, dof)`` for targets broadcastable to ``(*batch, ...)``.

    The mean squared error [m^2] over the active position coordinates and, for pose targets, the
    9 rotation entries scaled by ``rot_scale`` [m] (``||R - R_t||_F^2 = 8 sin^2(theta/2)``, about
    ``2 theta^2``): ``(sum_axes dp^2 + rot_scale^2 ||dR||_F^2) / (len(axes) + 9)``. For position
    targets this is exactly ``torch.nn.MSELoss`` over the active coordinates.
    """
    T = robot.fk(q.to(dtype=robot.dtype, device=robot.device))
    target = target.to(dtype=T.dtype, device=T.device)
    idx = torch.as_tensor(list(axes), device=T.device)
    if target.shape[-2:] == (4, 4):
        dp = (T[..., :3, 3] - target[..., :3, 3]).index_select(-1, idx)
        dR = (T[..., :3, :3] - target[..., :3, :3]).flatten(-2)
        return ((dp * dp).sum(-1) + rot_scale ** 2 * (dR * dR).sum(-1)) / (len(axes) + 9)
    dp = (T[..., :3, 3] - target).index_select(-1, idx)
    return (dp * dp).mean(-1)
