"""The ``Robot`` (built by :func:`difik.load`): a serial chain or a whole kinematic tree, with
batched, differentiable FK and Jacobians of any frame and of points on it.

Conventions (the only place they are spelled out; every docstring refers here):

- Batch axes first: ``q`` is ``(*batch, dof)``; a pose ``T_base_ee`` is ``(*batch, 4, 4)``; a
  Jacobian ``J_base_ee`` is ``(*batch, 6, dof)``. A single configuration ``(dof,)`` gives unbatched
  results.
- Frames: every link reachable from the base is a frame (``robot.frames``: base first, then
  depth first in URDF order). ``frame=`` picks one (``(*batch, 4, 4)``) or a list
  (``(*batch, F, 4, 4)``); the default is the end effector ``robot.ee``.
- Jacobian: geometric, rows ``[v; w]`` (linear, then angular velocity), expressed in the base frame
  and taken at the frame's origin (or at ``point``, given in the frame's own coordinates):
  Pinocchio's ``LOCAL_WORLD_ALIGNED`` (not ``WORLD``), so ``dp/dq = J[:3]`` and
  ``dR/dt = [J[3:] qdot]_x R``. It spans all of ``q``: joints that do not move the frame have
  zero columns. ``(*batch, 6, dof)``, or ``(*batch, F, 6, dof)`` for a list of frames.
- Coordinates: every movable joint except mimic joints, depth first in URDF order (a chain:
  base to end effector). A mimic joint follows ``multiplier * q[master] + offset``; its Jacobian
  column is added into its master's, times the multiplier (``robot.mimic`` lists them).
- Units: meters and radians.
- dtype and device belong to the robot; ``q`` is cast to them. float64 is the precision reference,
  float32 the fast path.
- NaN in ``q`` propagates: the pose and Jacobian of that configuration are NaN, never a finite
  wrong value.
"""

from __future__ import annotations

import difflib
import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .errors import (AmbiguousEndEffectorError, InputTypeError, InvalidArgumentError, ShapeError,
                     UnknownLinkError)
from .kinematics import SOA_MIN_BATCH, Kernel, TreeKernel, empty_output
from .urdf import ChainSpec, MimicJoint, TreeSpec, parse_urdf

class RobotData:
    """What difik computes once per robot and keeps, beside the model as Pinocchio keeps ``Data``
    beside ``Model``: ``robot.data``. Built on first use; a robot from :meth:`Robot.to` starts a
    fresh one (its tensors have another dtype or device).

    Attributes:
        collision: the :class:`difik.collision.CollisionModel` (``robot.collision``), or None.
        ik: the solvers' caches by key: compiled SX kernels and seed tables
            (:mod:`difik.ik.sx`, :mod:`difik.ik.seeds`), the sphere kinematics and pair sets of
            the CPU distances (:mod:`difik.collision.cpu`), the clear holds
            (:mod:`difik.ik.clearance`).
        memo: values derived from the model once: limits and masks as numpy
            (:mod:`difik.ik.numerical`), mass tables (:meth:`Robot.com`), a floating robot's
            lifted fixed-base robot (:mod:`difik.ik.floating`), MuJoCo's compiled model and
            bodies (:mod:`difik.mjcf`, :mod:`difik.mjcf_collision`).
    """

    __slots__ = ("collision", "ik", "memo")

    def __init__(self):
        self.collision = None
        self.ik: dict = {}
        self.memo: dict = {}

    def __repr__(self) -> str:
        return (f"RobotData(collision={'fitted' if self.collision is not None else None}, "
                f"{len(self.ik)} ik caches, {len(self.memo)} memos)")


#: Builds ``robot.collision`` (a :class:`difik.collision.CollisionModel`); set by
#: :mod:`difik.collision` when it is imported (``import difik`` does), so that the robot model
#: does not import the collision layer above it.
COLLISION_MODEL = None


def available_devices() -> list[str]:
    """The device types this machine can run on: ``cpu``, then ``cuda:0 ...`` and ``mps`` where
    torch finds them."""
    have = ["cpu"]
    if torch.cuda.is_available():
        have += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        have.append("mps")
    return have


def as_device(device) -> torch.device:
    """``device`` as a ``torch.device`` this machine has; raises InvalidArgumentError (naming
    the devices there are) for an unknown name, CUDA without a GPU, a GPU index past the last
    one, or MPS off macOS, instead of torch's driver error at the first tensor."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InvalidArgumentError(
            f"device {device!r} is not a torch device name (such as 'cpu', 'cuda', 'cuda:0', "
            f"'mps'); this machine has: {', '.join(available_devices())}") from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InvalidArgumentError(
                f"device {str(dev)!r}: CUDA is not available on this machine "
                f"(torch.cuda.is_available() is False: no NVIDIA GPU or driver, or a CPU-only "
                f"torch build); available devices: {', '.join(available_devices())}")
        n = torch.cuda.device_count()
        if dev.index is not None and dev.index >= n:
            raise InvalidArgumentError(
                f"device {str(dev)!r}: this machine has {n} CUDA device(s); available "
                f"devices: {', '.join(available_devices())}")
    elif dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise InvalidArgumentError(
                f"device 'mps': MPS is not available on this machine "
                f"(torch.backends.mps.is_available() is False); available devices: "
                f"{', '.join(available_devices())}")
    return dev


@dataclass(frozen=True)
class FrameChain:
    """The serial chain from the base to one frame, in the robot's coordinates.

    ``spec`` is its :class:`difik.urdf.ChainSpec` (None if no joint moves the frame); its joint
    ``i`` takes ``scale[i] * q[coord[i]] + offset[i]`` (mimic joints follow their masters)."""

    spec: ChainSpec | None
    coord: np.ndarray
    scale: np.ndarray
    offset: np.ndarray

    @property
    def identity(self) -> bool:
        """The chain's joints are the coordinates themselves, in order."""
        n = len(self.coord)
        return (self.spec is not None and bool(np.array_equal(self.coord, np.arange(n)))
                and bool((self.scale == 1).all() and (self.offset == 0).all()))


class _FrameKernel:
    """The chain kernel of one frame, with its map from ``q``."""

    def __init__(self, chain: FrameChain, dof, dtype, device, pose):
        kw = dict(dtype=dtype, device=device)
        self.kernel = None if chain.spec is None else Kernel(chain.spec, dtype, device)
        self.identity = chain.identity and len(chain.coord) == dof
        self.coord = torch.as_tensor(chain.coord, dtype=torch.long, device=device)
        self.scale = torch.as_tensor(chain.scale, **kw)
        self.offset = torch.as_tensor(chain.offset, **kw)
        self.plain = bool((chain.scale == 1).all() and (chain.offset == 0).all())
        S = torch.zeros(len(chain.coord), dof, dtype=torch.float64)
        if len(chain.coord):
            S[torch.arange(len(chain.coord)), self.coord.cpu()] = torch.as_tensor(chain.scale)
        self.S = S.to(**kw)
        self.pose = torch.as_tensor(pose, **kw)  # the frame's pose when no joint moves it

    def theta(self, q):
        """q (B, dof) -> (B, n) the chain's joint values (mimic joints from their masters)."""
        th = q.index_select(-1, self.coord)
        return th if self.plain else torch.addcmul(self.offset, th, self.scale)

    def run(self, q, want_jac):
        Bn, dof = q.shape
        if self.kernel is None:
            T = self.pose.expand(Bn, 4, 4).clone()
            J = q.new_zeros(Bn, 6, dof) if want_jac else None
            return T, J
        if self.identity:
            return self.kernel.fk_and_jacobian(q, want_jac)
        T, J = self.kernel.fk_and_jacobian(self.theta(q), want_jac)
        if J is None:
            return T, None
        if Bn < 64:  # one small matmul is the fewest ops
            return T, torch.matmul(J, self.S)
        # columns added into the coordinates they follow, joint-major (the kernel's own
        # layout at large batches), returned as a (B, 6, dof) view like the chain's Jacobian
        Jt = self._scaled_columns(J)
        out = Jt.new_zeros(dof, 6, Bn).index_add(0, self.coord, Jt)
        return T, out.permute(2, 1, 0)

    def _scaled_columns(self, J):
        """The chain Jacobian ``(B, 6, n)`` joint-major ``(n, 6, B)``, times each joint's
        multiplier (a mimic joint's column counts ``a`` times into its master's)."""
        Jt = J.permute(2, 1, 0)
        return Jt if self.plain else Jt * self.scale[:, None, None]

    def add_jacobian_into(self, q, J_out, root=None):
        """Large batches without autograd: the frame's pose ``(B, 4, 4)``, its Jacobian added
        into ``J_out (dof, 6, B)`` (joint-major, the chain kernel's own layout). ``root``: the
        base's pose per configuration, ``(B, 4, 4)``: both come out in the world."""
        Bn = q.shape[0]
        if self.kernel is None:
            return self.pose.expand(Bn, 4, 4).clone() if root is None else root @ self.pose
        qc = q if self.identity else self.theta(q)
        if root is None:
            T, J = self.kernel.fk_and_jacobian(qc, True)
        else:  # the root's columns' rows, (4, 3, B), under the chain's first joint
            T, J = self.kernel._soa_inplace(qc, True, root[:, :3, :].permute(2, 1, 0))
        J_out.index_add_(0, self.coord, self._scaled_columns(J))
        return T


@dataclass(frozen=True, eq=False)
class Robot:
    """A robot: the chain from ``base`` to ``ee``, or a whole tree. Immutable; ``to()`` returns a
    new one.

    Attributes:
        name: robot name.
        tree: the float64 description (:class:`difik.urdf.TreeSpec`): joints, frames, mimic.
        urdf: the URDF text it came from (for ``difik.reference`` and checkpoints).
        dtype, device: of every tensor it returns.
        lower, upper: ``(dof,)`` joint limits [rad or m]; continuous joints: [-pi, pi].
        continuous: ``(dof,)`` bool, joints without limits (sampled and wrapped in [-pi, pi]).
        chain_spec: the base-to-ee :class:`difik.urdf.ChainSpec` when loaded as a chain, else None.
        urdf_path: the URDF file it was loaded from (None for URDF text): where relative mesh
            paths and the SRDF are looked for.
    """

    tree: TreeSpec
    urdf: str
    name: str = "robot"
    dtype: torch.dtype = torch.float64
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    chain_spec: ChainSpec | None = None
    urdf_path: str | None = None
    source_format: str = "urdf"

    def __post_init__(self):
        if self.dtype not in (torch.float32, torch.float64):
            raise InputTypeError(f"dtype must be torch.float32 or torch.float64, not {self.dtype}")
        object.__setattr__(self, "device", as_device(self.device))
        object.__setattr__(self, "_tree_kernel", TreeKernel(self.tree, self.dtype, self.device))
        object.__setattr__(self, "_frame_kernels", {})
        object.__setattr__(self, "_frame_lists", {})
        object.__setattr__(self, "_frame_index",
                           {name: i for i, name in enumerate(self.tree.frame_names)})
        kw = dict(dtype=self.dtype, device=self.device)
        object.__setattr__(self, "lower", torch.as_tensor(self.tree.lower, **kw))
        object.__setattr__(self, "upper", torch.as_tensor(self.tree.upper, **kw))
        object.__setattr__(self, "continuous",
                           torch.as_tensor(self.tree.is_continuous, device=self.device))

    # ------------------------------------------------------------------ description

    @property
    def collision(self):
        """The links' collision spheres (:class:`difik.collision.CollisionModel`), fitted to the
        URDF's ``<collision>`` elements on first use and kept (a robot from ``to()`` reuses the
        fit)."""
        data = self.data
        if data.collision is None:
            data.collision = COLLISION_MODEL(self)
        return data.collision

    @property
    def data(self) -> RobotData:
        """The robot's :class:`RobotData` (its caches), created on first use."""
        data = self.__dict__.get("_data")
        if data is None:
            data = RobotData()
            object.__setattr__(self, "_data", data)
        return data

    @property
    def velocity_limits(self) -> torch.Tensor:
        """``(dof,)`` joint velocity limits [rad/s or m/s] from the URDF's ``<limit velocity=>``;
        ``inf`` where the URDF gives none (or 0). :class:`difik.ik.Tracker` bounds every step by
        them (``velocity_limits=`` there overrides them)."""
        v = self.tree.velocity
        if v is None:
            v = np.full(self.dof, np.inf)
        return torch.as_tensor(v, dtype=self.dtype, device=self.device)

    @property
    def dof(self) -> int:
        """Number of coordinates: movable joints that are not mimic joints."""
        return self.tree.dof

    @property
    def joint_names(self) -> list[str]:
        """The coordinates of ``q``, in order."""
        return list(self.tree.coord_names)

    @property
    def joint_types(self) -> list[str]:
        """"revolute", "continuous" or "prismatic", per coordinate."""
        return list(self.tree.coord_types)

    @property
    def frames(self) -> list[str]:
        """Every link reachable from the base (the rows of ``frame_poses``): base first, then depth
        first in URDF order (each link's subtree right after it)."""
        return list(self.tree.frame_names)

    @property
    def leaves(self) -> list[str]:
        """The frames without children (a hand's fingertips, a humanoid's hands and feet...)."""
        parents = set(int(i) for i in self.tree.frame_parent)
        return [f for i, f in enumerate(self.tree.frame_names) if i not in parents]

    @property
    def mimic(self) -> list[MimicJoint]:
        """The mimic joints: ``joint`` follows ``multiplier * q[master] + offset``."""
        return list(self.tree.mimic)

    @property
    def is_chain(self) -> bool:
        """Loaded as the chain from ``base`` to ``ee`` (else a whole tree)."""
        return self.chain_spec is not None

    @property
    def spec(self) -> ChainSpec:
        """The base-to-ee :class:`ChainSpec` whose joints are exactly ``q``'s coordinates (what the
        CasADi kinematics read). Raises for a tree or a chain with mimic joints: use
        :meth:`chain`."""
        ch = self.chain(self.ee) if self.ee is not None else None
        if ch is None or not ch.identity or len(ch.coord) != self.dof:
            raise InvalidArgumentError(
                f"robot {self.name!r} is not a serial chain whose joints are its coordinates "
                f"(a tree, or a chain with mimic joints): use robot.chain(frame)")
        return ch.spec

    def chain(self, frame: str) -> FrameChain:
        """The serial chain from the base to ``frame`` in the robot's coordinates."""
        return self._frame_chain(self.frame_index(frame))

    def _frame_chain(self, fi: int) -> FrameChain:
        spec, path = self.tree.chain(fi)
        t = self.tree
        return FrameChain(spec, t.joint_coord[path].copy(), t.joint_scale[path].copy(),
                          t.joint_offset[path].copy())

    @property
    def link_names(self) -> list[str]:
        """Every link on the base-to-ee chain, base first (the rows of ``link_poses``)."""
        if self.ee is None:
            raise InvalidArgumentError(
                f"robot {self.name!r} is a tree without a single end effector: use robot.frames")
        if self.chain_spec is not None:
            return list(self.chain_spec.link_names)
        path = []
        f = self.frame_index(self.ee)
        while f >= 0:
            path.append(self.tree.frame_names[f])
            f = int(self.tree.frame_parent[f])
        return path[::-1]

    @property
    def base(self) -> str:
        return self.tree.base

    @property
    def ee(self) -> str | None:
        """The default frame of ``fk``/``jacobian``: the end effector, or None for a tree with
        several leaves (then ``frame=`` is needed)."""
        return self.tree.ee

    @property
    def fingerprint(self) -> str:
        """A hash of the kinematics (structure, constants, limits): equal for the same robot."""
        h = hashlib.sha256()
        spec = self.chain_spec
        if spec is not None and spec.joint_names == self.tree.coord_names:
            # a chain without mimic joints: the hash of earlier releases, so checkpoints still load
            h.update(repr((spec.base, spec.ee, spec.joint_names, spec.joint_types)).encode())
            arrays = (spec.P, spec.lower, spec.upper)
        else:
            t = self.tree
            h.update(repr(("tree", t.base, t.ee, t.coord_names, t.joint_names, t.joint_types,
                           t.frame_names, tuple(t.joint_parent), tuple(t.joint_coord))).encode())
            arrays = (t.joint_P, t.frame_offset, t.joint_scale, t.joint_offset, t.lower, t.upper)
        for arr in arrays:
            h.update(np.round(np.asarray(arr, dtype=np.float64), 12).tobytes())
        return h.hexdigest()[:16]

    def __repr__(self) -> str:
        kind = "" if self.is_chain else ", " + self._tree_note()
        return (f"Robot({self.name!r}, dof={self.dof}, base={self.base!r}, ee={self.ee!r}{kind}, "
                f"dtype={self.dtype}, device={self.device})")

    def _tree_note(self) -> str:
        """What a whole tree is, in its repr: its leaves, the ``ee=`` that loads a chain instead,
        and the named robot whose default chain comes from the same file."""
        lv = self.leaves
        shown = ", ".join(repr(f) for f in lv[:6]) + (f", ... ({len(lv)} leaves)"
                                                      if len(lv) > 6 else "")
        note = (f"whole tree with {len(self.frames)} frames, leaves {shown}"
                + ("; fk/jacobian/solve need frame=" if self.ee is None else "")
                + "; difik.load(..., ee=<frame>) gives the chain to a frame")
        from .urdf import EXAMPLE_ROBOT_DATA  # noqa: PLC0415

        entry = EXAMPLE_ROBOT_DATA.get(self.name)
        if entry is not None and entry[2] is not None and not entry[3] and self.urdf_path and \
                self.urdf_path.replace("\\", "/").endswith(entry[0]):
            note += f" (difik.load({self.name!r}) is this file's chain to ee={entry[2]!r})"
        return note

    def to(self, dtype: torch.dtype | None = None, device=None) -> "Robot":
        """A new Robot with the same kinematics in another dtype and/or device (a device alone
        may come first, as for tensors: ``robot.to("cuda")``)."""
        if isinstance(dtype, (str, torch.device)):  # robot.to("cuda"), robot.to(dev, dtype)
            dtype, device = device, dtype
        return type(self)(tree=self.tree, urdf=self.urdf, name=self.name,
                          dtype=dtype or self.dtype, device=as_device(device or self.device),
                          chain_spec=self.chain_spec, urdf_path=self.urdf_path,
                          source_format=self.source_format)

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
            names = ", ".join(self.joint_names)
            if len(names) > 300:
                names = names[:300] + ", ..."
            raise ShapeError(name, tuple(t.shape), f"(*batch, {self.dof}): the last dimension is "
                             f"the robot's dof = {self.dof} ({names})")
        return t.to(dtype=self.dtype, device=self.device)

    def frame_index(self, frame: str) -> int:
        """The row of ``frame`` in ``frames``; an unknown name lists the frames, closest first."""
        if not isinstance(frame, str):
            raise InputTypeError(f"a frame is a link name (str), got {type(frame).__name__}")
        i = self._frame_index.get(frame)
        if i is None:
            close = difflib.get_close_matches(frame, self.tree.frame_names, n=5, cutoff=0.5)
            rest = [f for f in self.tree.frame_names if f not in close]
            raise UnknownLinkError(frame, close + rest, what="frame")
        return i

    def _frames_arg(self, frame):
        """-> (single: bool, indices tuple)."""
        if frame is None:
            if self.ee is None:
                raise AmbiguousEndEffectorError(self.leaves, self.tree.frame_names)
            return True, (self.frame_index(self.ee),)
        if isinstance(frame, str):
            return True, (self.frame_index(frame),)
        if isinstance(frame, (list, tuple)) and len(frame) > 0:
            key = tuple(frame)
            try:
                hit = self._frame_lists.get(key)
            except TypeError:  # unhashable entries
                hit = None
            if hit is None:
                hit = tuple(self.frame_index(f) for f in frame)
                if len(self._frame_lists) > 64:
                    self._frame_lists.clear()
                self._frame_lists[key] = hit
            return False, hit
        raise InputTypeError(f"frame must be a link name or a non-empty list of link names, got "
                             f"{frame!r}")

    def _points_arg(self, point, n_frames: int, single: bool):
        if point is None:
            return None
        if isinstance(point, torch.Tensor):  # as it is: keep its graph
            p = point
        else:
            try:
                p = torch.as_tensor(np.asarray(point, dtype=np.float64))
            except Exception as exc:
                raise InputTypeError(f"point must be numeric, got {type(point).__name__}") from exc
        if p.shape == (3,):
            p = p.expand(n_frames, 3)
        elif single or p.shape != (n_frames, 3):
            raise ShapeError("point", tuple(p.shape),
                             "(3,)" + ("" if single else f" or ({n_frames}, 3), one per frame") +
                             ": coordinates in the frame [m]")
        if not bool(torch.isfinite(p).all()):
            raise InvalidArgumentError("point contains NaN or inf")
        return p.to(dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ kinematics

    def fk(self, q, frame=None) -> torch.Tensor:
        """``T_base_frame``: ``q (*batch, dof)`` -> ``(*batch, 4, 4)`` (``frame`` a name, default
        the end effector) or ``(*batch, F, 4, 4)`` (``frame`` a list of F names). For a list and a
        large batch without autograd, the result is a ``(B, F, 4, 4)`` view of a frame-major
        buffer (each frame's ``(B, 4, 4)`` contiguous); ``.contiguous()`` makes it dense."""
        return self._run(q, frame, None, want_jac=False)[0]

    def jacobian(self, q, frame=None, point=None) -> torch.Tensor:
        """``J_base_frame``: ``q (*batch, dof)`` -> ``(*batch, 6, dof)``, rows [v; w],
        base-aligned, at ``point`` (``(3,)`` in the frame's coordinates [m]; default its origin);
        ``frame`` a list of F names -> ``(*batch, F, 6, dof)`` with ``point`` ``(3,)`` or
        ``(F, 3)``. Large batches without autograd may return a strided view (no transposing
        copy); ``.contiguous()`` makes it dense."""
        return self._run(q, frame, point, want_jac=True)[1]

    def fk_and_jacobian(self, q, frame=None, point=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Both from one pass: the frame's pose (its origin's, whatever ``point``) and the
        Jacobian at ``point``; shapes as :meth:`fk` and :meth:`jacobian`."""
        return self._run(q, frame, point, want_jac=True)

    def frame_poses(self, q) -> torch.Tensor:
        """Every frame's pose in the base frame: ``(*batch, len(frames), 4, 4)``."""
        return self.fk(q, frame=self.tree.frame_names)

    def link_poses(self, q) -> torch.Tensor:
        """Every link on the base-to-ee chain: ``(*batch, len(link_names), 4, 4)``."""
        return self.fk(q, frame=self.link_names)

    def _frame_kernel(self, fi: int) -> _FrameKernel:
        k = self._frame_kernels.get(fi)
        if k is None:
            k = _FrameKernel(self._frame_chain(fi), self.dof, self.dtype, self.device,
                             self.tree.frame_offset[fi])
            self._frame_kernels[fi] = k
        return k

    def _run(self, q, frame, point, want_jac):
        single, idx = self._frames_arg(frame)
        pts = self._points_arg(point, len(idx), single) if want_jac else None
        q = self.as_q(q)
        flat = q.dim() == 2 and q.shape[0] > 0  # the common case, without reshapes
        qf = q if flat else q.reshape(-1, self.dof)
        if qf.shape[0] == 0:
            head = () if single else (len(idx),)
            T = torch.empty(0, *head, 4, 4, dtype=self.dtype, device=self.device)
            J = torch.empty(0, *head, 6, self.dof, dtype=self.dtype, device=self.device)
        elif single:
            T, J = self._frame_kernel(idx[0]).run(qf, want_jac)
            if pts is not None:
                J = _shift_jacobian(J, T, pts[0])
        elif want_jac and qf.shape[0] >= SOA_MIN_BATCH and not (
                torch.is_grad_enabled() and (qf.requires_grad or (pts is not None and
                                                                  pts.requires_grad))):
            # Jacobians of a few frames at large batches: each frame's chain in the fast
            # in-place chain kernel, added into one joint-major buffer (the tree pass would
            # compute every (frame, ancestor) pair in a batch-middle layout, measured slower)
            T, J = self._frames_by_chain(qf, idx, pts)
        else:
            plan = self._tree_kernel.plan(idx)
            T, J = self._tree_kernel.frames(qf, plan, want_jac, pts)
        if flat:
            return T, J
        batch = q.shape[:-1]
        T = T.reshape(*batch, *T.shape[1:])
        if J is not None:
            J = J.reshape(*batch, *J.shape[1:])
        return T, (J if want_jac else None)

    def _poses_on_root(self, q, frame, root):
        """``(B, F, 4, 4)``: the poses of the frames ``frame`` (a list) on a per-configuration
        base pose ``root (B, 4, 4)``, applied inside the tree kernel's large-batch pass (a
        floating robot's world poses at the fixed tree's speed); None where that pass does not
        run (small batches, autograd, one frame): the caller applies ``root`` after."""
        if isinstance(frame, str) or frame is None or q.dim() != 2 or \
                not self._tree_kernel.root_in_pass(q) or \
                (torch.is_grad_enabled() and root.requires_grad):
            return None
        single, idx = self._frames_arg(frame)
        if single:
            return None
        plan = self._tree_kernel.plan(idx)
        return self._tree_kernel.frames(q, plan, root=root.to(self.dtype))[0]

    def _jacobians_on_root(self, q, frame, point, root, lead: int):
        """The poses ``(B, F, 4, 4)`` and Jacobians ``(B, F, 6, lead + dof)`` (the first
        ``lead`` columns zero, for the caller) of a list of frames on the base pose ``root (B,
        4, 4)``, in the chain kernels' large-batch pass; None where that pass does not run
        (small batches, autograd, one frame)."""
        if isinstance(frame, str) or frame is None or q.dim() != 2 or \
                q.shape[0] < SOA_MIN_BATCH or (torch.is_grad_enabled() and (
                    q.requires_grad or root.requires_grad or
                    (isinstance(point, torch.Tensor) and point.requires_grad))):
            return None
        single, idx = self._frames_arg(frame)
        if single:
            return None
        pts = self._points_arg(point, len(idx), single)
        return self._frames_by_chain(q, idx, pts, root=root.to(self.dtype), lead=lead)

    def _frames_by_chain(self, q, idx, pts, root=None, lead: int = 0):
        """q (B, dof) -> T (B, F, 4, 4) and J (B, F, 6, dof), both views of frame-major
        buffers, one chain pass per frame. ``root (B, 4, 4)``: the base's pose per
        configuration (poses and Jacobians in the world); ``lead``: columns left in front of
        the joints' in the Jacobian's buffer (a floating base's six, filled by the caller: J is
        then ``(B, F, 6, lead + dof)``)."""
        Bn, F = q.shape[0], len(idx)
        # large buffers from their own huge-page mapping (zeroed by the kernel, few page faults)
        T = empty_output((F, Bn, 4, 4), self.dtype, self.device)
        Jl = empty_output((F, lead + self.dof, 6, Bn), self.dtype, self.device, zero=True)
        J = Jl[:, lead:]
        for k, fi in enumerate(idx):
            T[k] = self._frame_kernel(fi).add_jacobian_into(q, J[k], root)
            if pts is not None:  # v += w x (R point), in the (dof, 6, B) layout
                d = torch.matmul(T[k, :, :3, :3], pts[k]).t()  # (3, B)
                w = J[k, :, 3:]
                v = J[k, :, :3]
                v[:, 0].addcmul_(w[:, 1], d[2]).addcmul_(w[:, 2], d[1], value=-1.0)
                v[:, 1].addcmul_(w[:, 2], d[0]).addcmul_(w[:, 0], d[2], value=-1.0)
                v[:, 2].addcmul_(w[:, 0], d[1]).addcmul_(w[:, 1], d[0], value=-1.0)
        return T.transpose(0, 1), Jl.permute(3, 0, 2, 1)

    # ------------------------------------------------------------------ sampling

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(n, dof)`` configurations uniform inside the limits (continuous joints: [-pi, pi])."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise InputTypeError(f"sample(n) needs an integer n >= 1, got {n!r}")
        if n < 1:
            raise InvalidArgumentError(f"sample(n) needs n >= 1, got {n}")
        u = torch.rand(int(n), self.dof, generator=generator, dtype=torch.float64)
        lo, hi = self.lower.double().cpu(), self.upper.double().cpu()
        bounded = torch.isfinite(lo) & torch.isfinite(hi)  # unbounded coordinates: 0
        q = torch.where(bounded, lo, 0.0) + u * torch.where(bounded, hi - lo, 0.0)
        return q.to(dtype=self.dtype, device=self.device)

    @property
    def floating(self) -> bool:
        """Whether the base floats (:class:`difik.floating.FloatingRobot`); False: it is fixed."""
        return False

    @property
    def nq(self) -> int:
        """Width of ``q`` (``dof``; a floating base adds 7)."""
        return self.dof

    @property
    def nv(self) -> int:
        """Width of velocities and Jacobian columns (``dof``; a floating base adds 6)."""
        return self.dof

    def neutral(self) -> torch.Tensor:
        """``(dof,)``: every joint at 0, clamped into its limits."""
        z = torch.zeros(self.dof, dtype=self.dtype, device=self.device)
        return torch.minimum(torch.maximum(z, self.lower), self.upper)

    def integrate(self, q, v) -> torch.Tensor:
        """``q + v`` (the configuration reached from ``q`` at velocity ``v`` in unit time; a
        floating base integrates on SE(3))."""
        return self.as_q(q) + self.as_q(v, "v")

    def difference(self, q0, q1) -> torch.Tensor:
        """``q1 - q0``, continuous joints the short way round (in [-pi, pi)): the ``v`` with
        ``integrate(q0, v)`` equal to ``q1`` up to whole turns."""
        d = self.as_q(q1, "q1") - self.as_q(q0, "q0")
        wrapped = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
        return torch.where(self.continuous, wrapped, d)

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

    # ------------------------------------------------------------------ mass

    @property
    def mass(self) -> float:
        """Total mass [kg] of every link of the model with an ``<inertial>`` (0.0 without any);
        see :meth:`com` for which links count."""
        return self._mass_table()["total"]

    def com(self, q) -> torch.Tensor:
        """Centre of mass of the whole model in the base frame [m]: ``q (*batch, dof)`` ->
        ``(*batch, 3)``, ``sum_i m_i p_i(q) / sum_i m_i`` over every URDF link with an
        ``<inertial>`` (``p_i`` its ``<inertial><origin xyz=>`` posed by :meth:`fk`).

        Every link of the model counts, not only ``robot.frames``: a link difik does not pose
        (a Panda finger on the 7-dof chain ``difik.load("panda")``, the other arm of a chain
        robot, a link above the base) is held where its joints' zero, clamped into their limits,
        puts it (continuous joints at 0, mimic joints from their masters' values), rigidly
        attached to its nearest ancestor among the frames, as :mod:`difik.collision` holds it.
        Differentiable in ``q``, batched, in the robot's dtype and device. Pinocchio's
        ``centerOfMass`` on a fixed-base model leaves out the universe body (the root link and
        what is fixed to it); difik counts them, like MuJoCo's world-body subtree. ``q`` is the
        fixed-base tree's: a floating base composes this with its pose.

        Raises:
            InvalidArgumentError: the model has no ``<inertial>`` masses (total mass 0), or a
                mass is negative or not finite.
        """
        return self._com(q, want_jac=False)[0]

    def com_jacobian(self, q) -> torch.Tensor:
        """Jacobian of :meth:`com`: ``q (*batch, dof)`` -> ``(*batch, 3, dof)``, ``d com / d q``
        in the base frame, ``sum_i m_i J_lin(frame_i, point=com_i) / M`` (mimic joints folded
        into their masters' columns, like :meth:`jacobian`)."""
        return self._com(q, want_jac=True)[1]

    def com_and_jacobian(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`com` and :meth:`com_jacobian` from one pass: ``(*batch, 3)``,
        ``(*batch, 3, dof)``."""
        return self._com(q, want_jac=True)

    def _mass_table(self) -> dict:
        """The masses grouped by frame (cached): ``frames`` (moving frames with mass, a tuple of
        indices), ``m`` (their masses), ``c`` ((K, 3) their centres of mass in frame
        coordinates), ``c_fixed`` ((3,) the mass-weighted sum ``sum m p`` of what no coordinate
        moves, base frame), ``total`` [kg], ``bad`` (links with a negative or non-finite mass)."""
        tab = self.data.memo.get("mass_np")
        if tab is not None:
            return tab
        t = self.tree
        n = len(t.frame_names)
        m = np.zeros(n)
        mc = np.zeros((n, 3))  # mass times centre of mass, frame coordinates
        bad = []
        known = t.frame_mass is not None
        if known:
            m += t.frame_mass
            mc += t.frame_mass[:, None] * (t.frame_com if t.frame_com is not None else 0.0)
            bad += [f for f, v in zip(t.frame_names, t.frame_mass)
                    if not (v >= 0 and np.isfinite(v))]
        if self.source_format == "urdf":
            from .urdf import link_inertials

            inertials = link_inertials(parse_urdf(self.urdf))
            in_tree = set(t.frame_names)
            rest = {k: v for k, v in inertials.items()
                    if (not known or k not in in_tree) and v[0] != 0}
            place = None
            if any(k not in in_tree for k in rest):
                from .placement import placements

                place = placements(self)
            for link, (mi, ci) in rest.items():
                if not (mi >= 0 and np.isfinite(mi)):
                    bad.append(link)
                if link in in_tree:
                    fi, p = self._frame_index[link], ci
                else:
                    pl = place[link]
                    fi = self._frame_index[pl.anchor]
                    p = pl.T_anchor_link[:3, :3] @ ci + pl.T_anchor_link[:3, 3]
                m[fi] += mi
                mc[fi] += mi * p
        moving = t.frame_joint >= 0
        mass = (m != 0) & moving
        c_fixed = np.zeros(3)
        for fi in np.flatnonzero((m != 0) & ~moving):  # posed by the constant frame offset
            O = t.frame_offset[fi]
            c_fixed += O[:3, :3] @ mc[fi] + m[fi] * O[:3, 3]
        idx = np.flatnonzero(mass)
        tab = dict(frames=tuple(int(i) for i in idx), m=m[idx],
                   c=mc[idx] / m[idx, None] if len(idx) else np.zeros((0, 3)),
                   c_fixed=c_fixed, total=float(m.sum()), bad=bad)
        self.data.memo["mass_np"] = tab
        return tab

    def _com_tensors(self) -> dict:
        """The constants of :meth:`_com` in the robot's dtype and device (cached); raises
        without masses.

        ``names``: the frames posed (the K with mass first, then the owners of joints),
        ``w`` (K,) the weights ``m_k / M``, ``wc`` (K, 3) ``w_k c_k``, ``c0``
        (3,) the part no coordinate moves. Per tree joint j (mimic ones included), posed from a
        frame ``f`` it owns (``X_j = T_f O_f^-1``): ``joint_pos`` (n,) the row of ``f``, ``u``/``o``
        (n, 3) the z axis and origin of ``O_f^-1``, ``D`` (n, K) ``w_k`` where j moves frame k,
        ``Msub`` (n,) the subtree's weight, ``rev`` (n,) revolute, ``S`` (n, dof) the coordinate
        map (mimic multipliers); ``joints`` False where a joint owns no frame (then the
        Jacobian sums the frames' point Jacobians)."""
        hit = self.data.memo.get("com_t")
        if hit is not None:
            return hit
        tab = self._mass_table()
        if tab["bad"]:
            raise InvalidArgumentError(
                f"robot {self.name!r}: the <inertial> mass of link(s) "
                f"{', '.join(map(repr, tab['bad'][:5]))} is negative or not finite, so the centre "
                "of mass is undefined")
        M = tab["total"]
        if not M > 0:
            raise InvalidArgumentError(
                f"robot {self.name!r} has no mass: its URDF has no <inertial> masses (total mass "
                "0), so it has no centre of mass; add <inertial><mass value=.../></inertial> to "
                "its links")
        t = self.tree
        kw = dict(dtype=self.dtype, device=self.device)
        w = tab["m"] / M
        frames = list(tab["frames"])
        n = len(t.joint_names)
        owner = [-1] * n
        for f in range(len(t.frame_names)):  # the first frame each joint owns
            j = int(t.frame_joint[f])
            if j >= 0 and owner[j] < 0:
                owner[j] = f
        joints = all(f >= 0 for f in owner)
        rows = {f: k for k, f in enumerate(frames)}
        if joints:
            for f in owner:
                rows.setdefault(f, len(rows))
        names = tuple(t.frame_names[f] for f in rows)
        out = dict(names=names, w=torch.as_tensor(w, **kw),
                   wc=torch.as_tensor(w[:, None] * tab["c"], **kw),
                   c=torch.as_tensor(tab["c"], **kw),
                   c0=torch.as_tensor(tab["c_fixed"] / M, **kw), joints=joints)
        if joints and frames:
            Oinv = np.linalg.inv(t.frame_offset[owner])  # (n, 4, 4)
            D = np.zeros((n, len(frames)))
            for k, f in enumerate(frames):
                D[t.joint_path(f), k] = w[k]
            S = np.zeros((n, self.dof))
            S[np.arange(n), t.joint_coord] = t.joint_scale
            out.update(joint_pos=torch.as_tensor([rows[f] for f in owner], device=self.device),
                       u=torch.as_tensor(Oinv[:, :3, 2], **kw),
                       o=torch.as_tensor(Oinv[:, :3, 3], **kw),
                       D=torch.as_tensor(D, **kw), Msub=torch.as_tensor(D.sum(1), **kw),
                       rev=torch.as_tensor([ty != "prismatic" for ty in t.joint_types],
                                           device=self.device),
                       S=torch.as_tensor(S, **kw))
        self.data.memo["com_t"] = out
        return out

    def _com(self, q, want_jac: bool):
        """q -> (com (*batch, 3), its Jacobian (*batch, 3, dof) or None).

        One pose pass over the frames with mass and the joints' frames. The Jacobian is summed
        per joint over its subtree: a revolute joint j (axis ``a_j`` through ``p_j``) moves the
        centre of mass by ``a_j x (s_j - M_j p_j)``, a prismatic one by ``M_j a_j``, with
        ``M_j``, ``s_j`` the subtree's weight and weighted sum of positions (weights ``m / M``);
        mimic joints' columns go into their masters' times the multiplier."""
        k = self._com_tensors()
        q = self.as_q(q)
        batch = q.shape[:-1]
        K = k["w"].numel()
        if K == 0:  # no coordinate moves any mass
            com = k["c0"].expand(*batch, 3) + q.sum(-1, keepdim=True) * 0  # keeps NaN, graph
            return com, (q.new_zeros(*batch, 3, self.dof) if want_jac else None)
        if want_jac and not k["joints"]:
            T, J = self.fk_and_jacobian(q, frame=k["names"][:K], point=k["c"])
            Jc = torch.einsum("...kid,k->...id", J[..., :3, :], k["w"])
        else:
            T, Jc = self.fk(q, frame=k["names"] if want_jac else k["names"][:K]), None
        # frame-major (F, *batch, 4, 4): large batches come as a view of a frame-major buffer
        T = T.movedim(-3, 0)
        ones = (1,) * len(batch)

        def apply(Tx, v):  # (n, *batch, 4, 4) poses applied to (n, 3) points
            vv = v.view(-1, *ones, 3)
            R = Tx[..., :3, :3]
            out = torch.addcmul(Tx[..., :3, 3], R[..., 0], vv[..., 0, None])
            out = torch.addcmul(out, R[..., 1], vv[..., 1, None])
            return torch.addcmul(out, R[..., 2], vv[..., 2, None])

        pos = apply(T[:K], k["c"])  # (K, *batch, 3) the frames' centres of mass
        com = torch.tensordot(k["w"], pos, dims=1) + k["c0"]
        if want_jac and Jc is None:
            Tj = T.index_select(0, k["joint_pos"])  # (n, *batch, 4, 4)
            R = Tj[..., :3, :3]
            u = k["u"].view(-1, *ones, 3)
            a = torch.addcmul(torch.addcmul(R[..., 0] * u[..., 0, None], R[..., 1],
                                            u[..., 1, None]), R[..., 2], u[..., 2, None])
            p = apply(Tj, k["o"])  # joint origins
            s = torch.tensordot(k["D"], pos, dims=1)  # subtree sums of w p
            Msub = k["Msub"].view(-1, *ones, 1)
            rev = k["rev"].view(-1, *ones, 1)
            col = torch.where(rev, torch.linalg.cross(a, s - Msub * p, dim=-1), Msub * a)
            Jc = torch.tensordot(col, k["S"], dims=([0], [0]))  # (*batch, 3, dof)
        return com, Jc


def _shift_jacobian(J, T, point):
    """The Jacobian at ``point`` (frame coordinates) from the one at the frame origin:
    ``v_point = v + w x (R point)`` (``J (B, 6, dof)``, ``T (B, 4, 4)``)."""
    d = torch.matmul(T[:, :3, :3], point)  # (B, 3)
    w = J[:, 3:]
    dx, dy, dz = d[:, 0, None], d[:, 1, None], d[:, 2, None]
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    v = J[:, :3] + torch.stack([wy * dz - wz * dy, wz * dx - wx * dz, wx * dy - wy * dx], 1)
    return torch.cat([v, w], 1)
