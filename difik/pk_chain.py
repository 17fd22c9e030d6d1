"""``difik.load(chain)`` for a pytorch-kinematics ``Chain`` or ``SerialChain``.

The chain's frame tree (``chain._root``, ``frame.children``, ``frame.joint``) is read as it is:
frame names (for a chain built by ``pk.build_chain_from_urdf``, the URDF's link names), joint
names, types, axes, limits, and each frame's constant transform ``link.offset @ joint.offset``.
That description goes through the same builders as a URDF (:func:`difik.urdf.build_tree_spec`,
:func:`difik.urdf.build_chain_spec`, on a stand-in for the parsed URDF whose joint origins are
the chain's own 4x4 matrices), so the robot computes with pytorch-kinematics' numbers exactly:
its float64 FK equals ``chain.to(dtype=torch.float64).forward_kinematics(q)`` to float64
rounding. (pytorch-kinematics parses URDF origins in float32; a robot loaded from the URDF itself
is exact against Pinocchio, one loaded from a chain carries the chain's float32 rounding.) One
difference remains: difik turns about (or slides along) the unit joint axis, pytorch-kinematics
along its axis as stored, normalised in float32; for an axis that is not exactly unit in float32
(not a coordinate axis, e.g. ``0 0.6 0.8``) the two differ by ~1e-8.

- A ``SerialChain`` becomes the chain robot from its root to its last frame (``robot.ee``); a
  ``Chain`` the whole tree (every movable joint a coordinate, in ``get_joint_parameter_names()``
  order). ``ee=``/``base=`` pick a sub-chain or sub-tree, as for a URDF.
- pytorch-kinematics has one revolute type: a revolute joint with finite limits
  (``chain.get_joint_limits()``) keeps them, one without (none, infinite, or both 0, what the URDF
  parser gives a ``continuous`` joint) is ``continuous`` ([-pi, pi], wrapped). A prismatic joint
  without finite limits is refused (it cannot be sampled). pytorch-kinematics 0.10 keeps no mimic
  information: every movable joint is a coordinate, as in pytorch-kinematics.
- If the root frame itself sits at a non-identity pose (a ``Chain`` built from an MJCF below a
  body other than the world), a base frame ``"world"`` is added above it, so every frame's pose
  equals pytorch-kinematics'.
- ``robot.urdf`` is URDF text written from the same numbers (origins as ``xyz``/``rpy`` in
  float64, the rotations made orthonormal): what :mod:`difik.reference` (Pinocchio), checkpoints
  and the viewer read. It agrees with the robot to the chain's float32 rounding (~1e-7), not to
  1e-12.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import numpy as np
import torch

from .errors import InvalidArgumentError, UnsupportedJointError


def is_pk_chain(source) -> bool:
    """``source`` is a ``pytorch_kinematics.Chain`` (``SerialChain`` included)."""
    if "pytorch_kinematics" not in sys.modules:  # nothing can be a Chain without the import
        return False
    from pytorch_kinematics.chain import Chain

    return isinstance(source, Chain)


# ------------------------------------------------------------------ a stand-in for the parsed URDF
# The attributes difik.urdf's builders read from urdf_parser_py's objects.


@dataclass
class _Origin:
    matrix: np.ndarray  # (4, 4) float64: difik.urdf.origin_matrix takes it as it is


@dataclass
class _Limit:
    lower: float | None = None
    upper: float | None = None
    velocity: float | None = None


@dataclass
class _Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: _Origin
    axis: list | None = None
    limit: _Limit | None = None
    mimic: None = None


@dataclass
class _Link:
    name: str


@dataclass
class _Model:
    links: list = field(default_factory=list)
    joints: list = field(default_factory=list)


def _matrix(transform) -> np.ndarray:
    """A pytorch-kinematics ``Transform3d`` (or None) -> (4, 4) float64."""
    if transform is None:
        return np.eye(4)
    m = transform.get_matrix()
    if m.dim() == 3:
        if m.shape[0] != 1:
            raise InvalidArgumentError(f"a chain offset with batch {m.shape[0]}: expected one")
        m = m[0]
    return m.detach().to(device="cpu", dtype=torch.float64).numpy().copy()


def _finite_limits(limits):
    if limits is None:
        return None
    try:
        lo, hi = (float(v) for v in limits)
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(lo) and math.isfinite(hi)) or (lo == 0 and hi == 0):
        return None
    return lo, hi


def _velocity(joint) -> float | None:
    v = getattr(joint, "velocity_limits", None)
    if v is None:
        return None
    try:
        v = max(abs(float(x)) for x in v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def chain_model(chain):
    """The pytorch-kinematics chain as the stand-in model: ``(model, root, joint_order)``."""
    model = _Model()
    names: set[str] = set()
    joint_names: set[str] = set()
    root = chain._root
    root_name = root.name.strip("\n")
    root_offset = _matrix(root.link.offset) @ _matrix(root.joint.offset)

    def add_link(name):
        if name in names:
            raise InvalidArgumentError(f"the chain has two frames named {name!r}: difik names "
                                       "frames by their names, which must be unique")
        names.add(name)
        model.links.append(_Link(name))

    def fixed_name(child):
        base = f"{child}_fixed_joint"
        name, k = base, 1
        while name in joint_names:
            name, k = f"{base}_{k}", k + 1
        return name

    def add_joint(frame, parent):
        child = frame.name.strip("\n")
        j = frame.joint
        jtype = j.joint_type
        O = _matrix(frame.link.offset) @ _matrix(j.offset)
        if jtype == "fixed":
            name = j.name if j.name and j.name not in joint_names else fixed_name(child)
            joint = _Joint(name, "fixed", parent, child, _Origin(O))
        elif jtype in ("revolute", "prismatic"):
            name = j.name
            if not name or name in joint_names:
                raise InvalidArgumentError(
                    f"the chain's movable joint into frame {child!r} has "
                    + ("no name" if not name else f"the name {name!r} of another joint")
                    + ": difik names coordinates by their joints' names")
            axis = j.axis.detach().to(device="cpu", dtype=torch.float64).tolist()
            lim = _finite_limits(j.limits)
            if lim is None and jtype == "prismatic":
                raise InvalidArgumentError(
                    f"prismatic joint {name!r} of the chain has no finite limits "
                    f"(limits={j.limits!r}): difik needs them to sample it")
            if lim is None:
                jtype = "continuous"
                limit = _Limit(velocity=_velocity(j))
            else:
                limit = _Limit(lim[0], lim[1], _velocity(j))
            joint = _Joint(name, jtype, parent, child, _Origin(O), axis, limit)
        else:
            raise UnsupportedJointError(j.name or child, str(jtype))
        joint_names.add(joint.name)
        add_link(child)
        model.joints.append(joint)
        for c in frame.children:
            add_joint(c, child)

    if not np.array_equal(root_offset, np.eye(4)):
        base = "world"
        k = 1
        all_names = _frame_names(root)
        while base in all_names:
            base, k = f"world_{k}", k + 1
        add_link(base)
        joint_names.add(f"{root_name}_fixed_joint")
        model.joints.append(_Joint(f"{root_name}_fixed_joint", "fixed", base, root_name,
                                   _Origin(root_offset)))
        top = base
    else:
        top = root_name
    add_link(root_name)
    for c in root.children:
        add_joint(c, root_name)
    return model, top


def _frame_names(frame) -> set:
    out = {frame.name.strip("\n")}
    for c in frame.children:
        out |= _frame_names(c)
    return out


# ------------------------------------------------------------------ URDF text from the same numbers


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of the rotation nearest ``R`` (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:  # not a rotation: keep the nearest proper one
        U[:, -1] *= -1
        R = U @ Vt
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:  # gimbal lock: yaw = 0
        return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def _num(v) -> str:
    return repr(float(v))


def urdf_text(model, name: str) -> str:
    """URDF text of the stand-in model (kinematics only)."""
    lines = [f"<robot name={quoteattr(name)}>"]
    for link in model.links:
        lines.append(f"  <link name={quoteattr(link.name)}/>")
    for j in model.joints:
        M = j.origin.matrix
        xyz = " ".join(_num(v) for v in M[:3, 3])
        rpy = " ".join(_num(v) for v in _rpy(M[:3, :3]))
        lines.append(f"  <joint name={quoteattr(j.name)} type={quoteattr(j.type)}>")
        lines.append(f"    <parent link={quoteattr(j.parent)}/>")
        lines.append(f"    <child link={quoteattr(j.child)}/>")
        lines.append(f'    <origin xyz="{xyz}" rpy="{rpy}"/>')
        if j.type != "fixed":
            lines.append(f'    <axis xyz="{" ".join(_num(v) for v in j.axis)}"/>')
            vel = _num(j.limit.velocity) if j.limit.velocity is not None else "0.0"
            if j.type == "continuous":
                lines.append(f'    <limit effort="0.0" velocity="{vel}"/>')
            else:
                lines.append(f'    <limit lower="{_num(j.limit.lower)}" '
                             f'upper="{_num(j.limit.upper)}" effort="0.0" velocity="{vel}"/>')
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ the robot


def load(chain, ee: str | None = None, base: str | None = None,
         dtype: torch.dtype = torch.float64, device="cpu", floating: bool | None = None):
    """The :class:`difik.Robot` of a pytorch-kinematics ``Chain``/``SerialChain`` (module
    docstring): a ``SerialChain`` is the chain robot to its last frame, a ``Chain`` the whole
    tree; ``ee``/``base`` as in :func:`difik.load`."""
    from pytorch_kinematics.chain import SerialChain

    from .floating import make_robot
    from .urdf import build_chain_spec, build_tree_spec

    model, top = chain_model(chain)
    if ee is None and isinstance(chain, SerialChain):
        ee = chain._serial_frames[-1].name.strip("\n")
    name = "pk_chain"
    chain_spec = None
    if ee is not None:
        chain_spec = build_chain_spec(model, base if base is not None else top, ee)
        tree = build_tree_spec(model, chain_spec.base, chain_spec.ee,
                               only_joints=set(chain_spec.joint_names))
    else:
        tree = build_tree_spec(model, base if base is not None else top)
    return make_robot(tree=tree, urdf=urdf_text(model, name), name=name, dtype=dtype,
                      device=device, chain_spec=chain_spec, urdf_path=None,
                      floating=bool(floating))
