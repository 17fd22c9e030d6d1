"""``difik.load`` and the ``Robot``: a serial chain with batched, differentiable FK and Jacobians.

Conventions (the only place they are spelled out; every docstring refers here):

- Batch axes first: ``q`` is ``(*batch, dof)``; a pose ``T_base_ee`` is ``(*batch, 4, 4)``; a
  Jacobian ``J_base_ee`` is ``(*batch, 6, dof)``. A single configuration ``(dof,)`` gives unbatched
  results.
- Jacobian: geometric, rows ``[v; w]`` (linear, then angular velocity), expressed in the base frame
  and taken at the end-effector origin: Pinocchio's ``LOCAL_WORLD_ALIGNED`` (not ``WORLD``), so
  ``dp_ee/dq = J[:3]`` and ``dR/dt = [J[3:] qdot]_x R``.
- Units: meters and radians.
- dtype and device belong to the robot; ``q`` is cast to them. float64 is the precision reference,
  float32 the fast path.
- NaN in ``q`` propagates: the pose and Jacobian of that configuration are NaN, never a finite
  wrong value.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import InputTypeError, InvalidArgumentError, ShapeError
from .kinematics import Kernel
from .urdf import ChainSpec, build_chain_spec, parse_urdf, resolve_source


def load(source, ee: str | None = None, base: str | None = None, dtype: torch.dtype = torch.float64,
         device="cpu") -> "Robot":
    """Load a robot.

    Args:
        source: a bundled robot name (``robots/``, e.g. ``"planar_3link"``), an example-robot-data
            name (``"panda"``, ``"ur5"``, ... see ``difik.known_robots()``), a path to a URDF file,
            or URDF text.
        ee: end-effector link. Default: the robot's default for named robots, else the single
            leaf of the URDF tree (an error lists the leaves when there are several).
        base: base link, an ancestor of ``ee``. Default: the root link (or the named robot's).
        dtype: ``torch.float64`` (default, exact) or ``torch.float32``.
        device: where the kinematics run.

    Raises:
        UnknownRobotError (KeyError), RobotFileNotFoundError (FileNotFoundError),
        URDFParseError (ValueError), UnknownLinkError (KeyError), AmbiguousEndEffectorError,
        UnsupportedJointError (ValueError).
    """
    src = resolve_source(source)
    model = parse_urdf(src.text)
    spec = build_chain_spec(model, base if base is not None else src.default_base,
                            ee if ee is not None else src.default_ee)
    return Robot(spec=spec, urdf=src.text, name=src.name, dtype=dtype, device=torch.device(device))


@dataclass(frozen=True, eq=False)
class Robot:
    """A serial chain from ``base`` to ``ee``. Immutable; ``to()`` returns a new one.

    Attributes:
        name: robot name.
        spec: the float64 chain description (:class:`difik.urdf.ChainSpec`).
        urdf: the URDF text it came from (for ``difik.reference`` and checkpoints).
        dtype, device: of every tensor it returns.
        lower, upper: ``(dof,)`` joint limits [rad or m]; continuous joints: [-pi, pi].
        continuous: ``(dof,)`` bool, joints without limits (sampled and wrapped in [-pi, pi]).
    """

    spec: ChainSpec
    urdf: str
    name: str = "robot"
    dtype: torch.dtype = torch.float64
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    def __post_init__(self):
        if self.dtype not in (torch.float32, torch.float64):
            raise InputTypeError(f"dtype must be torch.float32 or torch.float64, not {self.dtype}")
        object.__setattr__(self, "device", torch.device(self.device))
        object.__setattr__(self, "_kernel", Kernel(self.spec, self.dtype, self.device))
        kw = dict(dtype=self.dtype, device=self.device)
        object.__setattr__(self, "lower", torch.as_tensor(self.spec.lower, **kw))
        object.__setattr__(self, "upper", torch.as_tensor(self.spec.upper, **kw))
        object.__setattr__(self, "continuous",
                           torch.as_tensor(self.spec.is_continuous, device=self.device))

    # ------------------------------------------------------------------ description

    @property
    def dof(self) -> int:
        """Number of movable joints on the chain."""
        return self.spec.dof

    @property
    def joint_names(self) -> list[str]:
        return list(self.spec.joint_names)

    @property
    def joint_types(self) -> list[str]:
        """"revolute", "continuous" or "prismatic", per joint."""
        return list(self.spec.joint_types)

    @property
    def link_names(self) -> list[str]:
        """Every link on the chain, base to end effector (the rows of ``link_poses``)."""
        return list(self.spec.link_names)

    @property
    def base(self) -> str:
        return self.spec.base

    @property
    def ee(self) -> str:
        return self.spec.ee

    @property
    def fingerprint(self) -> str:
        """A hash of the chain (structure, constants, limits): equal for the same kinematics."""
        h = hashlib.sha256()
        h.update(repr((self.spec.base, self.spec.ee, self.spec.joint_names,
                       self.spec.joint_types)).encode())
        for arr in (self.spec.P, self.spec.lower, self.spec.upper):
            h.update(np.round(np.asarray(arr, dtype=np.float64), 12).tobytes())
        return h.hexdigest()[:16]

    def __repr__(self) -> str:
        return (f"Robot({self.name!r}, dof={self.dof}, base={self.base!r}, ee={self.ee!r}, "
                f"dtype={self.dtype}, device={self.device})")

    def to(self, dtype: torch.dtype | None = None, device=None) -> "Robot":
        """A new Robot with the same chain in another dtype and/or device."""
        return Robot(spec=self.spec, urdf=self.urdf, name=self.name,
                     dtype=dtype or self.dtype, device=torch.device(device or self.device))

    # ------------------------------------------------------------------ inputs

    def as_q(self, q, name: str = "q") -> torch.Tensor:
        """``q`` as a tensor of the robot's dtype/device, checked to be ``(*batch, dof)``."""
        if isinstance(q, torch.Tensor):
            t = q
        else:
            try:
                arr = np.asarray(q)
            except Exception as exc:
                raise InputTypeError(f"{name} must be numeric, got {type(q).__name__}") from exc
            if arr.dtype.kind not in "biuf":
                raise InputTypeError(
                    f"{name} must be numeric (float array or tensor), got dtype {arr.dtype}")
            t = torch.as_tensor(arr)
        if t.dtype == torch.bool or t.is_complex():
            raise InputTypeError(f"{name} must be real numeric, got dtype {t.dtype}")
        if t.dim() == 0 or t.shape[-1] != self.dof:
            raise ShapeError(name, tuple(t.shape), f"(*batch, {self.dof}): the last dimension is "
                             f"the robot's dof = {self.dof} ({', '.join(self.joint_names)})")
        return t.to(dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ kinematics

    def fk(self, q) -> torch.Tensor:
        """``T_base_ee``: ``q (*batch, dof)`` -> ``(*batch, 4, 4)`` end-effector pose."""
        return self._run(q, want_jac=False)[0]

    def jacobian(self, q) -> torch.Tensor:
        """``J_base_ee``: ``q (*batch, dof)`` -> ``(*batch, 6, dof)``, rows [v; w], base-aligned at
        the end-effector origin (LOCAL_WORLD_ALIGNED). Large batches without autograd return a
        strided view (no transposing copy); ``.contiguous()`` makes it dense."""
        return self._run(q, want_jac=True)[1]

    def fk_and_jacobian(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """Both from one pass: ``(*batch, 4, 4)`` and ``(*batch, 6, dof)``."""
        return self._run(q, want_jac=True)

    def link_poses(self, q) -> torch.Tensor:
        """Every chain link's pose in the base frame: ``(*batch, len(link_names), 4, 4)``."""
        q = self.as_q(q)
        batch = q.shape[:-1]
        out = self._kernel.link_poses(q.reshape(-1, self.dof))
        return out.reshape(*batch, *out.shape[1:])

    def _run(self, q, want_jac):
        q = self.as_q(q)
        if q.dim() == 2 and q.shape[0] > 0:  # the common case, without reshapes
            return self._kernel.fk_and_jacobian(q, want_jac)
        if q.dim() == 1:
            T, J = self._kernel.fk_and_jacobian(q.unsqueeze(0), want_jac)
            return T[0], (None if J is None else J[0])
        batch = q.shape[:-1]
        qf = q.reshape(-1, self.dof)
        if qf.shape[0] == 0:
            T = torch.empty(0, 4, 4, dtype=self.dtype, device=self.device)
            J = torch.empty(0, 6, self.dof, dtype=self.dtype, device=self.device)
        else:
            T, J = self._kernel.fk_and_jacobian(qf, want_jac)
        T = T.reshape(*batch, 4, 4)
        if J is not None:
            J = J.reshape(*batch, 6, self.dof)
        return T, J

    # ------------------------------------------------------------------ sampling

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(n, dof)`` configurations uniform inside the limits (continuous joints: [-pi, pi])."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise InputTypeError(f"sample(n) needs an integer n >= 1, got {n!r}")
        if n < 1:
            raise InvalidArgumentError(f"sample(n) needs n >= 1, got {n}")
        u = torch.rand(int(n), self.dof, generator=generator, dtype=torch.float64)
        q = self.lower.double().cpu() + u * (self.upper - self.lower).double().cpu()
        return q.to(dtype=self.dtype, device=self.device)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Joints into their limits: bounded joints clamped, continuous joints wrapped to
        [-pi, pi)."""
        wrapped = torch.remainder(q + math.pi, 2 * math.pi) - math.pi
        clamped = torch.minimum(torch.maximum(q, self.lower), self.upper)
        return torch.where(self.continuous, wrapped, clamped)

    def within_limits(self, q: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """``(*batch,)`` bool: every joint inside ``[lower - tol, upper + tol]``."""
        ok = (q >= self.lower - tol) & (q <= self.upper + tol)
        return ok.all(-1)
