"""URDF sources and the chain description difik computes with.

A robot comes from a bundled name (``robots/``), an example-robot-data name, a URDF path or URDF
text. pytorch-kinematics' URDF parser gives the tree: links, joints, joint types, axes and limits.
The constant transforms of the chain are then built here in float64 from the numbers written in
the URDF (pytorch-kinematics itself rounds them to float32, which costs ~1e-8 against Pinocchio).

The chain from ``base`` to ``ee`` is folded into the form the kernels use::

    T_base_ee(q) = P[0] · Z_1(q_1) · P[1] · Z_2(q_2) · ... · Z_n(q_n) · P[n]

where every ``Z_i`` moves along or about its *local z axis* (``Rz(q)`` for revolute and continuous
joints, a z translation by ``q`` for prismatic ones) and every ``P[k]`` is a constant 4x4
transform: the joint origins, the fixed joints in between, and a constant rotation per joint that
maps z onto the joint's (normalised) axis.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import sys
import warnings
from dataclasses import dataclass
from importlib import metadata, resources
from pathlib import Path

import numpy as np

from .errors import (
    AmbiguousEndEffectorError,
    RobotFileNotFoundError,
    UnknownLinkError,
    UnknownRobotError,
    UnsupportedJointError,
    URDFParseError,
)

# name -> (file under example-robot-data's robots/ folder, base link or None for the root, ee link)
EXAMPLE_ROBOT_DATA = {
    "panda": ("panda_description/urdf/panda.urdf", None, "panda_hand"),
    "ur3": ("ur_description/urdf/ur3_robot.urdf", None, "tool0"),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", None, "tool0"),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", None, "tool0"),
    "kinova": ("kinova_description/robots/kinova.urdf", None, "j2s6s200_end_effector"),
    "xarm7": ("xarm_description/urdf/xarm7.urdf", None, "link_eef"),
    "z1": ("z1_description/urdf/z1.urdf", None, "gripperStator"),
    "so100": ("so_arm_description/urdf/so100.urdf", None, "gripper"),
    "so101": ("so_arm_description/urdf/so101.urdf", None, "gripper_frame_link"),
    "talos_left_arm": ("talos_data/robots/talos_left_arm.urdf", None, "gripper_left_base_link"),
    "tiago": ("tiago_description/robots/tiago.urdf", None, "arm_tool_link"),
    "baxter_left": ("baxter_description/urdf/baxter.urdf", None, "left_gripper"),
}

SUPPORTED_JOINTS = ("revolute", "continuous", "prismatic", "fixed")


# --------------------------------------------------------------------------------------------
# Finding the URDF
# --------------------------------------------------------------------------------------------


def bundled_dir() -> Path:
    """The folder of difik's bundled URDFs (the repository's ``robots/``)."""
    return Path(str(resources.files("difik.robots")))


def bundled_names() -> list[str]:
    return sorted(p.stem for p in bundled_dir().glob("*.urdf"))


def example_robot_data_dir() -> Path:
    """``<site-packages>/cmeel.prefix/share/example-robot-data/robots`` of the installed package."""
    rel = Path("cmeel.prefix", "share", "example-robot-data", "robots")
    try:
        root = Path(str(metadata.distribution("example-robot-data").locate_file(rel)))
        if root.is_dir():
            return root
    except metadata.PackageNotFoundError:
        pass
    for entry in sys.path:
        cand = Path(entry) / rel
        if cand.is_dir():
            return cand
    raise FileNotFoundError(
        "example-robot-data is not installed (or ships no robots/ folder); "
        "install it with `pip install example-robot-data`"
    )


def known_names() -> list[str]:
    return bundled_names() + sorted(EXAMPLE_ROBOT_DATA)


@dataclass(frozen=True)
class URDFSource:
    text: str
    name: str
    path: str | None = None
    default_base: str | None = None
    default_ee: str | None = None


def resolve_source(source) -> URDFSource:
    """Turn what the user gave ``difik.load`` into URDF text plus default base/ee links."""
    if isinstance(source, os.PathLike):
        return _read_file(Path(source))
    if not isinstance(source, str):
        raise TypeError(
            f"robot source must be a name, a path or URDF text (str), not {type(source).__name__}"
        )
    if source.lstrip().startswith("<"):
        return URDFSource(text=source, name=_robot_name_from_text(source))
    if source in bundled_names():
        return _read_file(bundled_dir() / f"{source}.urdf", name=source)
    if source in EXAMPLE_ROBOT_DATA:
        rel, base, ee = EXAMPLE_ROBOT_DATA[source]
        src = _read_file(example_robot_data_dir() / rel, name=source)
        return URDFSource(src.text, source, src.path, base, ee)
    looks_like_path = source.endswith((".urdf", ".xml")) or os.sep in source or "/" in source
    if os.path.isfile(source) or looks_like_path:
        return _read_file(Path(source))
    raise UnknownRobotError(source, known_names())


def _read_file(path: Path, name: str | None = None) -> URDFSource:
    if not path.is_file():
        raise RobotFileNotFoundError(str(path))
    text = path.read_text(encoding="utf-8", errors="replace")
    return URDFSource(text=text, name=name or path.stem, path=str(path))


def _robot_name_from_text(text: str) -> str:
    m = re.search(r"<robot[^>]*\bname\s*=\s*[\"']([^\"']*)[\"']", text)
    return m.group(1) if m else "urdf"


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def quiet():
    """Silence the URDF parser's per-attribute complaints ("Unknown attribute ...")."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            yield


def parse_urdf(text: str):
    """Parse URDF text with pytorch-kinematics' parser; raise URDFParseError if it cannot."""
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    # lxml refuses str input that carries an encoding declaration: drop the declaration.
    data = re.sub(r"^\s*<\?xml[^>]*\?>", "", text, count=1)
    try:
        with quiet():
            model = URDF.from_xml_string(data)
    except Exception as exc:  # lxml / xml_reflection raise many different types
        # The parser is strict about elements kinematics never reads (a <texture> without a
        # filename, a <transmission> without a type): retry without them before giving up.
        try:
            with quiet():
                model = URDF.from_xml_string(_strip_non_kinematic(data))
        except Exception:
            raise URDFParseError(f"could not parse the URDF: {exc}") from exc
    if not model.links:
        raise URDFParseError("could not parse the URDF: it has no <link> elements")
    if not model.joints and len(model.links) <= 1:
        raise URDFParseError("the URDF has no joints, so it has no kinematic chain")
    return model


NON_KINEMATIC = ("visual", "collision", "inertial", "material", "transmission", "gazebo")


def _strip_non_kinematic(text: str) -> str:
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    for parent in root.iter():
        for child in list(parent):
            if isinstance(child.tag, str) and child.tag in NON_KINEMATIC:
                parent.remove(child)
    return ET.tostring(root, encoding="unicode")


# --------------------------------------------------------------------------------------------
# The chain
# --------------------------------------------------------------------------------------------


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll), in float64."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


def origin_matrix(origin) -> np.ndarray:
    T = np.eye(4)
    if origin is not None:
        if origin.rpy is not None:
            T[:3, :3] = rpy_to_matrix(origin.rpy)
        if origin.xyz is not None:
            T[:3, 3] = [float(v) for v in origin.xyz]
    return T


def z_to_axis(axis: np.ndarray) -> np.ndarray:
    """A rotation Q (4x4 homogeneous) with Q e_z = axis (unit); exact for the coordinate axes."""
    Q = np.eye(4)
    z = np.array([0.0, 0.0, 1.0])
    c = float(axis @ z)
    v = np.cross(z, axis)
    s2 = float(v @ v)
    if s2 < 1e-30:
        if c < 0:  # axis = -z: half turn about x
            Q[:3, :3] = np.diag([1.0, -1.0, -1.0])
        return Q
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    Q[:3, :3] = np.eye(3) + K + K @ K * ((1.0 - c) / s2)
    return Q


@dataclass(frozen=True, eq=False)
class ChainSpec:
    """The serial chain from ``base`` to ``ee``, in float64 (numpy), independent of torch.

    Attributes:
        base, ee: link names.
        joint_names: (dof,) names of the movable joints, base to ee.
        joint_types: (dof,) "revolute", "continuous" or "prismatic".
        lower, upper: (dof,) joint limits [rad or m]; continuous joints get [-pi, pi].
        P: (dof + 1, 4, 4) constant transforms of the folded chain (module docstring).
        link_names: every link on the chain, base to ee.
        link_index: (n_links,) int; link l has pose T_{0,k} · link_offset[l] with k = link_index[l]
            (the number of movable joints before it; T_{0,0} = identity).
        link_offset: (n_links, 4, 4).
    """

    base: str
    ee: str
    joint_names: tuple
    joint_types: tuple
    lower: np.ndarray
    upper: np.ndarray
    P: np.ndarray
    link_names: tuple
    link_index: np.ndarray
    link_offset: np.ndarray

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def is_revolute(self) -> np.ndarray:
        return np.array([t != "prismatic" for t in self.joint_types], dtype=bool)

    @property
    def is_continuous(self) -> np.ndarray:
        return np.array([t == "continuous" for t in self.joint_types], dtype=bool)


def leaves(model) -> list[str]:
    parents = {j.parent for j in model.joints}
    return [link.name for link in model.links if link.name not in parents]


def root_link(model) -> str:
    children = {j.child for j in model.joints}
    roots = [link.name for link in model.links if link.name not in children]
    if len(roots) != 1:
        raise URDFParseError(
            f"the URDF must have exactly one root link, found {len(roots)}: {', '.join(roots)}"
        )
    return roots[0]


def build_chain_spec(model, base: str | None, ee: str | None) -> ChainSpec:
    """The chain from ``base`` (default: the root) to ``ee`` (default: the single leaf)."""
    link_names = [link.name for link in model.links]
    parent_joint = {j.child: j for j in model.joints}
    if base is None:
        base = root_link(model)
    elif base not in link_names:
        raise UnknownLinkError(base, link_names, what="base link")
    if ee is None:
        lv = leaves(model)
        if len(lv) != 1:
            raise AmbiguousEndEffectorError(lv)
        ee = lv[0]
    elif ee not in link_names:
        raise UnknownLinkError(ee, link_names, what="end-effector link")

    # Walk from ee up to base.
    path = []  # joints, ee side first
    link = ee
    while link != base:
        if link not in parent_joint:
            ancestors = _ancestors(ee, parent_joint)
            raise UnknownLinkError(
                base, ancestors, what=f"base link (it must be an ancestor of {ee!r})"
            )
        j = parent_joint[link]
        path.append(j)
        link = j.parent
    path.reverse()

    P = []
    names, types, lower, upper = [], [], [], []
    chain_links = [base]
    link_index = [0]
    link_offset = [np.eye(4)]
    acc = np.eye(4)  # constant transform accumulated since the last movable joint
    Q_prev_T = np.eye(4)
    for j in path:
        if j.type not in SUPPORTED_JOINTS:
            raise UnsupportedJointError(j.name, j.type)
        O = origin_matrix(j.origin)
        if j.type == "fixed":
            acc = acc @ O
        else:
            axis = np.array([1.0, 0.0, 0.0] if j.axis is None else [float(v) for v in j.axis])
            norm = float(np.linalg.norm(axis))
            if not norm > 0:
                raise URDFParseError(f"joint {j.name!r} has a zero axis")
            Q = z_to_axis(axis / norm)
            P.append(Q_prev_T @ acc @ O @ Q)
            Q_prev_T = Q.T.copy()
            acc = np.eye(4)
            names.append(j.name)
            types.append(j.type)
            lo, hi = _limits(j)
            lower.append(lo)
            upper.append(hi)
        chain_links.append(j.child)
        link_index.append(len(names))
        link_offset.append(Q_prev_T @ acc)
    if not names:
        raise URDFParseError(f"the chain from {base!r} to {ee!r} has no movable joint")
    P.append(Q_prev_T @ acc)
    return ChainSpec(
        base=base,
        ee=ee,
        joint_names=tuple(names),
        joint_types=tuple(types),
        lower=np.array(lower, dtype=np.float64),
        upper=np.array(upper, dtype=np.float64),
        P=np.stack(P),
        link_names=tuple(chain_links),
        link_index=np.array(link_index, dtype=np.int64),
        link_offset=np.stack(link_offset),
    )


def _ancestors(link, parent_joint) -> list[str]:
    out = []
    while link in parent_joint:
        link = parent_joint[link].parent
        out.append(link)
    return out


def _limits(j) -> tuple[float, float]:
    if j.type == "continuous":
        return -math.pi, math.pi
    lim = j.limit
    lo = getattr(lim, "lower", None) if lim is not None else None
    hi = getattr(lim, "upper", None) if lim is not None else None
    if lo is None or hi is None or (lo == 0 and hi == 0):
        # URDF: a revolute/prismatic joint without limits. Revolute joints get one turn;
        # a prismatic joint without limits cannot be sampled, so it is refused.
        if j.type == "revolute":
            return -math.pi, math.pi
        raise URDFParseError(f"prismatic joint {j.name!r} has no <limit lower= upper=>")
    if not lo <= hi:
        raise URDFParseError(f"joint {j.name!r} has lower limit {lo} > upper limit {hi}")
    return float(lo), float(hi)
