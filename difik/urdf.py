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
import difflib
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
    InputTypeError,
    InvalidArgumentError,
    RobotFileNotFoundError,
    UnknownLinkError,
    UnknownRobotError,
    UnsupportedJointError,
    URDFParseError,
)

# name -> (file under example-robot-data's robots/ folder, base link or None for the root, ee link
# or None, whole tree?). A whole-tree robot has every movable joint as a coordinate; the others
# are the chain from base to ee.
EXAMPLE_ROBOT_DATA = {
    "panda": ("panda_description/urdf/panda.urdf", None, "panda_hand", False),
    "ur3": ("ur_description/urdf/ur3_robot.urdf", None, "tool0", False),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", None, "tool0", False),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", None, "tool0", False),
    "kinova": ("kinova_description/robots/kinova.urdf", None, "j2s6s200_end_effector", False),
    "xarm7": ("xarm_description/urdf/xarm7.urdf", None, "link_eef", False),
    "z1": ("z1_description/urdf/z1.urdf", None, "gripperStator", False),
    "so100": ("so_arm_description/urdf/so100.urdf", None, "gripper", False),
    "so101": ("so_arm_description/urdf/so101.urdf", None, "gripper_frame_link", False),
    "talos_left_arm": ("talos_data/robots/talos_left_arm.urdf", None, "gripper_left_base_link", False),
    "tiago": ("tiago_description/robots/tiago.urdf", None, "arm_tool_link", False),
    "baxter_left": ("baxter_description/urdf/baxter.urdf", None, "left_gripper", False),
    "baxter_right": ("baxter_description/urdf/baxter.urdf", None, "right_gripper", False),
    "baxter": ("baxter_description/urdf/baxter.urdf", None, None, True),
    "panda_full": ("panda_description/urdf/panda.urdf", None, "panda_hand", True),
    "tiago_dual": ("tiago_description/robots/tiago_dual.urdf", None, None, True),
    "talos": ("talos_data/robots/talos_full_v2.urdf", None, None, True),
    "g1": ("g1_description/urdf/g1_29dof_rev_1_0.urdf", None, None, True),
    "g1_with_hand": ("g1_description/urdf/g1_29dof_with_hand_rev_1_0.urdf", None, None, True),
    "allegro_right": ("allegro_hand_description/urdf/allegro_right_hand.urdf", None, None, True),
    "allegro_left": ("allegro_hand_description/urdf/allegro_left_hand.urdf", None, None, True),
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


def resolve_mesh_path(filename: str, urdf_dir: str | Path | None = None,
                      package_dirs=()) -> Path | None:
    """The file a URDF mesh ``filename`` names, or None when it cannot be found.

    ``package://PKG/REST`` is looked up as ``<example-robot-data share>/REST`` when PKG is
    ``example-robot-data``, else as ``<example-robot-data robots>/PKG/REST``, then as
    ``DIR/PKG/REST`` for each folder ``DIR`` of ``package_dirs`` (as ROS and Pinocchio search),
    then in a folder named PKG above the URDF; ``file://`` and plain paths are taken relative to
    the URDF's folder. (The viewer and :mod:`difik.collision` both resolve meshes here.)
    """
    cands: list[Path] = []
    base = Path(urdf_dir) if urdf_dir is not None else None
    if filename.startswith("package://"):
        pkg, _, rest = filename[len("package://"):].partition("/")
        try:
            erd = example_robot_data_dir()
        except FileNotFoundError:
            erd = None
        if erd is not None:
            if pkg == "example-robot-data":
                cands.append(erd.parent / rest)
            cands += [erd / pkg / rest, erd.parent.parent / pkg / rest]
        cands += [Path(d) / pkg / rest for d in package_dirs]
        if base is not None:
            cands += [a / rest for a in [base, *base.parents] if a.name == pkg]
    else:
        path = filename[len("file://"):] if filename.startswith("file://") else filename
        p = Path(path)
        cands.append(p if p.is_absolute() or base is None else base / p)
    for c in cands:
        if c.is_file():
            return c
    return None


def known_names() -> list[str]:
    return bundled_names() + sorted(EXAMPLE_ROBOT_DATA)


@dataclass(frozen=True)
class URDFSource:
    text: str
    name: str
    path: str | None = None
    default_base: str | None = None
    default_ee: str | None = None
    whole: bool = False


def resolve_source(source) -> URDFSource:
    """Turn what the user gave ``difik.load`` into URDF text plus default base/ee links."""
    if isinstance(source, os.PathLike):
        return _read_file(Path(source))
    if not isinstance(source, str):
        raise InputTypeError(
            f"difik.load takes a robot name, a path to a URDF or MJCF file, URDF or MJCF text "
            f"(str), a pytorch_kinematics Chain or SerialChain, or a mujoco.MjModel; got "
            f"{type(source).__name__}")
    if source.lstrip().startswith("<"):
        return URDFSource(text=source, name=_robot_name_from_text(source))
    if source in bundled_names():
        return _read_file(bundled_dir() / f"{source}.urdf", name=source)
    if source in EXAMPLE_ROBOT_DATA:
        rel, base, ee, whole = EXAMPLE_ROBOT_DATA[source]
        src = _read_file(example_robot_data_dir() / rel, name=source)
        return URDFSource(src.text, source, src.path, base, ee, whole)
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
            _check_joint_types(data)  # a typo in a joint type: say which types there are
            raise URDFParseError(f"could not parse the URDF: {exc}") from exc
        # the stripped text has no <inertial>: read the masses from the original text
        model._difik_inertials = _inertials_from_xml(data)
    if not model.links:
        raise URDFParseError("could not parse the URDF: it has no <link> elements")
    if not model.joints and len(model.links) <= 1:
        raise URDFParseError("the URDF has no joints, so it has no kinematic chain")
    return model


#: Every joint type the URDF format knows (difik's own: :data:`SUPPORTED_JOINTS`).
URDF_JOINT_TYPES = SUPPORTED_JOINTS + ("floating", "planar")


def _check_joint_types(text: str) -> None:
    """Raise a URDFParseError naming the first ``<joint type=...>`` that is no URDF joint type,
    with the valid types and the closest one (the parser's own message names neither)."""
    for m in re.finditer(r"<joint\b([^>]*)>", text):
        attrs = dict(re.findall(r"(\w+)\s*=\s*[\"']([^\"']*)[\"']", m.group(1)))
        jtype = attrs.get("type")
        if jtype is None or jtype in URDF_JOINT_TYPES:
            continue
        close = difflib.get_close_matches(jtype.strip().lower(), URDF_JOINT_TYPES, n=1,
                                          cutoff=0.7)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        err = URDFParseError(
            f"joint {attrs.get('name', '?')!r} has type {jtype!r}, which is not a URDF joint "
            f"type{hint}; difik supports {', '.join(SUPPORTED_JOINTS[:-1])} and "
            f"{SUPPORTED_JOINTS[-1]} joints (URDF also has floating and planar ones, which "
            f"difik does not support on the chain)")
        err.joint, err.joint_type = attrs.get("name"), jtype
        err.suggestion = close[0] if close else None
        err.supported = SUPPORTED_JOINTS
        raise err


NON_KINEMATIC = ("visual", "collision", "inertial", "material", "transmission", "gazebo")


def _strip_non_kinematic(text: str) -> str:
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    for parent in root.iter():
        for child in list(parent):
            if isinstance(child.tag, str) and child.tag in NON_KINEMATIC:
                parent.remove(child)
    return ET.tostring(root, encoding="unicode")


def _inertials_from_xml(text: str) -> dict[str, tuple[float, np.ndarray]]:
    """``{link: (mass [kg], centre of mass (3,) in the link frame [m])}`` for every ``<link>``
    with an ``<inertial>``, read from the URDF text itself (float64 from the strings)."""
    import xml.etree.ElementTree as ET

    out = {}
    for link in ET.fromstring(text).findall("link"):
        ine = link.find("inertial")
        name = link.get("name")
        if ine is None or name is None:
            continue
        mass = ine.find("mass")
        origin = ine.find("origin")
        try:
            m = float(mass.get("value", 0.0)) if mass is not None else 0.0
            xyz = origin.get("xyz") if origin is not None else None
            c = np.array([float(v) for v in xyz.split()] if xyz else [0.0, 0.0, 0.0])
        except ValueError as exc:
            raise URDFParseError(f"link {name!r} has an unreadable <inertial>: {exc}") from exc
        if c.shape != (3,):
            raise URDFParseError(f"link {name!r}: <inertial><origin xyz=> needs 3 numbers")
        out[name] = (m, c)
    return out


def link_inertials(model) -> dict[str, tuple[float, np.ndarray]]:
    """``{link: (mass [kg], centre of mass (3,) in the link frame [m])}`` for every link of the
    parsed URDF with an ``<inertial>`` (its rotation does not move the centre of mass)."""
    raw = getattr(model, "_difik_inertials", None)
    if raw is not None:
        return raw
    out = {}
    for link in model.links:
        ine = getattr(link, "inertial", None)
        if ine is None:
            continue
        m = 0.0 if getattr(ine, "mass", None) is None else float(ine.mass)
        o = getattr(ine, "origin", None)
        xyz = getattr(o, "xyz", None) if o is not None else None
        c = np.zeros(3) if xyz is None else np.array([float(v) for v in xyz], dtype=np.float64)
        out[link.name] = (m, c)
    return out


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
    matrix = getattr(origin, "matrix", None)
    if matrix is not None:  # a 4x4 given as numbers (a pytorch-kinematics chain: difik.pk_chain)
        return np.array(matrix, dtype=np.float64)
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


def _velocity_limit(j) -> float:
    """The joint's ``<limit velocity=>`` [rad/s or m/s], ``inf`` when absent, 0 or not finite."""
    v = getattr(j.limit, "velocity", None) if j.limit is not None else None
    try:
        v = float(v)
    except (TypeError, ValueError):
        return math.inf
    return v if math.isfinite(v) and v > 0 else math.inf


# --------------------------------------------------------------------------------------------
# The whole tree
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MimicJoint:
    """A URDF ``<mimic>``: ``joint`` follows ``multiplier * q[master] + offset`` (after resolving a
    mimic of a mimic, ``master`` is a coordinate of ``q``)."""

    joint: str
    master: str
    multiplier: float
    offset: float


@dataclass(frozen=True, eq=False)
class TreeSpec:
    """The kinematic tree below ``base``, in float64 (numpy), independent of torch.

    Movable joints (mimic ones included) are stored level by level (level = number of movable
    joints from the base to the joint, itself included), so that every joint's parent comes from
    the level before::

        T_base_j(q) = T_base_parent(j) · P[j] · Z_j(theta_j),      theta_j = scale[j] q[coord[j]] + offset[j]

    (``T_base_parent = I`` for a joint without a movable ancestor), with ``Z_j`` a rotation about or
    translation along the local z axis, like the chain (:class:`ChainSpec`). Frame ``f`` (a link)
    has pose ``T_base_joint(f) · frame_offset[f]`` (``frame_joint[f] = -1``: the base).

    Attributes:
        base, ee: link names (``ee`` None when the tree has several leaves).
        coord_names, coord_types: ``(dof,)`` the coordinates of ``q``: every movable joint that is
            not a mimic joint, depth first in URDF order.
        lower, upper: ``(dof,)`` limits [rad or m]; continuous joints get [-pi, pi].
        joint_names, joint_types: ``(n_joints,)`` every movable joint, level by level.
        joint_parent: ``(n_joints,)`` index of the parent joint, -1 for the base.
        joint_level: ``(n_joints,)`` >= 1, non-decreasing.
        joint_P: ``(n_joints, 4, 4)``.
        joint_coord, joint_scale, joint_offset: ``(n_joints,)`` the coordinate each joint follows.
        frame_names: ``(F,)`` every link reachable from the base, base first, depth first in URDF
            order (a link's subtree follows it, children in the order their joints appear).
        frame_parent: ``(F,)`` index of the parent link's frame, -1 for the base.
        frame_joint: ``(F,)`` int; frame_offset: ``(F, 4, 4)``.
        mimic: the mimic joints.
        velocity: ``(dof,)`` the URDF's ``<limit velocity=>`` per coordinate [rad/s or m/s];
            ``inf`` where the URDF gives none (or 0, which URDFs in the wild use for "unset").
        frame_mass: ``(F,)`` each frame's mass [kg] from its ``<inertial>`` (0 where it has none),
            or None when not read.
        frame_com: ``(F, 3)`` each frame's centre of mass in its own coordinates [m] (zeros where
            it has no mass), or None when not read.
    """

    base: str
    ee: str | None
    coord_names: tuple
    coord_types: tuple
    lower: np.ndarray
    upper: np.ndarray
    joint_names: tuple
    joint_types: tuple
    joint_parent: np.ndarray
    joint_level: np.ndarray
    joint_P: np.ndarray
    joint_coord: np.ndarray
    joint_scale: np.ndarray
    joint_offset: np.ndarray
    frame_names: tuple
    frame_parent: np.ndarray
    frame_joint: np.ndarray
    frame_offset: np.ndarray
    mimic: tuple
    velocity: np.ndarray | None = None
    frame_mass: np.ndarray | None = None
    frame_com: np.ndarray | None = None

    @property
    def dof(self) -> int:
        return len(self.coord_names)

    @property
    def is_continuous(self) -> np.ndarray:
        return np.array([t == "continuous" for t in self.coord_types], dtype=bool)

    def joint_path(self, frame: int) -> list[int]:
        """Indices of the movable joints from the base to frame ``frame``, base side first."""
        path = []
        j = int(self.frame_joint[frame])
        while j >= 0:
            path.append(j)
            j = int(self.joint_parent[j])
        return path[::-1]

    def chain(self, frame: int) -> tuple["ChainSpec | None", list[int]]:
        """The serial chain from the base to frame ``frame``: its :class:`ChainSpec` (None when no
        movable joint moves the frame) and the tree-joint index of each chain joint."""
        path = self.joint_path(frame)
        if not path:
            return None, path
        P = np.concatenate([self.joint_P[path], self.frame_offset[frame][None]])
        coord = self.joint_coord[path]
        spec = ChainSpec(
            base=self.base, ee=self.frame_names[frame],
            joint_names=tuple(self.joint_names[j] for j in path),
            joint_types=tuple(self.joint_types[j] for j in path),
            lower=self.lower[coord], upper=self.upper[coord], P=P,
            link_names=(self.base, self.frame_names[frame]),
            link_index=np.array([0, len(path)], dtype=np.int64),
            link_offset=np.stack([np.eye(4), self.frame_offset[frame]]))
        return spec, path


def tree_structure(model):
    """Children and parent joints per link; refuses joints naming missing links, links with two
    parents, and cycles."""
    link_names = [link.name for link in model.links]
    known = set(link_names)
    children: dict[str, list] = {name: [] for name in link_names}
    parent_joint: dict[str, object] = {}
    for j in model.joints:
        for role, link in (("parent", j.parent), ("child", j.child)):
            if link not in known:
                raise URDFParseError(
                    f"joint {j.name!r} names {role} link {link!r}, which is not a <link> of the "
                    f"URDF; the links are: {', '.join(link_names)}")
        if j.child in parent_joint:
            raise URDFParseError(
                f"link {j.child!r} has two parent joints ({parent_joint[j.child].name!r} and "
                f"{j.name!r}): a URDF must be a tree (closed loops are not supported)")
        parent_joint[j.child] = j
        children[j.parent].append(j)
    for name in link_names:  # walking up from any link must end at a root
        seen = {name}
        link = name
        while link in parent_joint:
            link = parent_joint[link].parent
            if link in seen:
                raise URDFParseError(f"the URDF's joints form a cycle through link {link!r}: a "
                                     "URDF must be a tree")
            seen.add(link)
    return link_names, children, parent_joint


def _mimic_of(j):
    m = getattr(j, "mimic", None)
    if m is None or getattr(m, "joint", None) is None:
        return None
    a = 1.0 if m.multiplier is None else float(m.multiplier)
    b = 0.0 if m.offset is None else float(m.offset)
    return str(m.joint), a, b


def build_tree_spec(model, base: str | None = None, ee: str | None = None,
                    only_joints=None, missing_mimic: str = "error") -> TreeSpec:
    """The tree below ``base`` (default: the root link).

    Args:
        ee: the default end effector (None: the single leaf if there is one, else None).
        only_joints: None for every movable joint of the tree, or the names of the movable joints
            that may move (a chain); links behind any other movable joint are left out.
        missing_mimic: a ``<mimic joint=...>`` naming a joint the URDF does not have is an error
            (``"error"``), or the mimic joint becomes an independent coordinate
            (``"independent"``, with a warning).
    """
    if missing_mimic not in ("error", "independent"):
        raise InvalidArgumentError(f"missing_mimic must be 'error' or 'independent', got "
                                   f"{missing_mimic!r}")
    link_names, children, parent_joint = tree_structure(model)
    if base is None:
        base = root_link(model)
    elif base not in children:
        raise UnknownLinkError(base, link_names, what="base link")
    joints_by_name = {j.name: j for j in model.joints}

    # Depth-first walk (URDF order): frames, and movable joints with their constants.
    # ``acc`` is the link's constant offset from its owner joint's frame (the frame after
    # Z_j, whose z is the joint axis): a movable joint's child starts at Q^T, since the URDF
    # joint is T_child = T_parent O Q Rz(q) Q^T.
    frames, frame_joint_name, frame_off, has_child, frame_parent = [], [], [], set(), []
    movable = []  # (name, type, owner: parent movable joint name or None, P)

    def visit(link, owner, acc, parent=-1):
        me = len(frames)
        frame_parent.append(parent)
        frames.append(link)
        frame_joint_name.append(owner)
        frame_off.append(acc)
        for j in children[link]:
            if j.type not in SUPPORTED_JOINTS:
                raise UnsupportedJointError(j.name, j.type)
            O = origin_matrix(j.origin)
            if j.type == "fixed":
                has_child.add(link)
                visit(j.child, owner, acc @ O, me)
                continue
            if only_joints is not None and j.name not in only_joints:
                continue
            has_child.add(link)
            axis = np.array([1.0, 0.0, 0.0] if j.axis is None else [float(v) for v in j.axis])
            norm = float(np.linalg.norm(axis))
            if not norm > 0:
                raise URDFParseError(f"joint {j.name!r} has a zero axis")
            Q = z_to_axis(axis / norm)
            movable.append((j.name, j.type, owner, acc @ O @ Q))
            visit(j.child, j.name, Q.T.copy(), me)

    visit(base, None, np.eye(4))
    if not movable:
        raise URDFParseError(f"the tree below {base!r} has no movable joint")

    # Mimic joints follow a master; the other movable joints are the coordinates (walk order).
    names = [m[0] for m in movable]
    present = set(names)
    raw_mimic = {}
    for name in names:
        mm = _mimic_of(joints_by_name[name])
        if mm is None:
            continue
        master = mm[0]
        if master not in joints_by_name:
            close = difflib.get_close_matches(master, list(joints_by_name), n=3, cutoff=0.5)
            msg = (f"joint {name!r} mimics joint {master!r}, which is not a joint of the URDF"
                   + (f" (did you mean {', '.join(map(repr, close))}?)" if close else "")
                   + f"; the joints are: {', '.join(joints_by_name)}")
            if missing_mimic == "error":
                raise URDFParseError(msg + "; difik.load(..., missing_mimic='independent') "
                                     "loads it as an independent joint")
            warnings.warn(msg + "; it is loaded as an independent joint", stacklevel=3)
            continue
        if joints_by_name[master].type == "fixed":
            raise URDFParseError(f"joint {name!r} mimics joint {master!r}, which is fixed")
        if master in present:  # a master outside this robot leaves the joint a coordinate
            raw_mimic[name] = mm
    resolved = {}

    def resolve(name, seen):
        if name not in raw_mimic:
            return name, 1.0, 0.0
        if name in seen:
            raise URDFParseError(f"mimic joints form a cycle through joint {name!r}")
        master, a, b = raw_mimic[name]
        root, a2, b2 = resolve(master, seen | {name})
        return root, a * a2, a * b2 + b

    for name in raw_mimic:
        resolved[name] = resolve(name, frozenset())
    coords = [n for n in names if n not in resolved]
    coord_index = {n: i for i, n in enumerate(coords)}
    lower, upper = [], []
    for n in coords:
        lo, hi = _limits(joints_by_name[n])
        lower.append(lo)
        upper.append(hi)
    velocity = np.array([_velocity_limit(joints_by_name[n]) for n in coords], dtype=np.float64)

    # Joints level by level (stable: walk order within a level).
    level = {}
    for name, _t, owner, _P in movable:
        level[name] = 1 if owner is None else level[owner] + 1
    order = sorted(range(len(movable)), key=lambda i: (level[movable[i][0]], i))
    pos = {movable[i][0]: k for k, i in enumerate(order)}
    jn, jt, jp, jl, jP, jc, js, jo = [], [], [], [], [], [], [], []
    for i in order:
        name, jtype, owner, P = movable[i]
        jn.append(name)
        jt.append(jtype)
        jp.append(-1 if owner is None else pos[owner])
        jl.append(level[name])
        jP.append(P)
        root, a, b = resolved.get(name, (name, 1.0, 0.0))
        jc.append(coord_index[root])
        js.append(a)
        jo.append(b)
    if ee is None:
        lv = [f for f in frames if f not in has_child]
        ee = lv[0] if len(lv) == 1 else None
    elif ee not in frames:
        raise UnknownLinkError(ee, frames, what="end-effector link")
    mimic = tuple(MimicJoint(n, *resolved[n]) for n in names if n in resolved)
    # each link's <inertial> belongs to its own frame (links fixed to another are frames too)
    inertials = link_inertials(model)
    frame_mass = np.array([inertials[f][0] if f in inertials else 0.0 for f in frames],
                          dtype=np.float64)
    frame_com = np.array([inertials[f][1] if frame_mass[i] != 0 else np.zeros(3)
                          for i, f in enumerate(frames)], dtype=np.float64).reshape(-1, 3)
    return TreeSpec(
        base=base, ee=ee, coord_names=tuple(coords),
        coord_types=tuple(joints_by_name[n].type for n in coords),
        lower=np.array(lower, dtype=np.float64), upper=np.array(upper, dtype=np.float64),
        joint_names=tuple(jn), joint_types=tuple(jt),
        joint_parent=np.array(jp, dtype=np.int64), joint_level=np.array(jl, dtype=np.int64),
        joint_P=np.stack(jP), joint_coord=np.array(jc, dtype=np.int64),
        joint_scale=np.array(js, dtype=np.float64), joint_offset=np.array(jo, dtype=np.float64),
        frame_names=tuple(frames), frame_parent=np.array(frame_parent, dtype=np.int64),
        frame_joint=np.array([-1 if o is None else pos[o] for o in frame_joint_name],
                             dtype=np.int64),
        frame_offset=np.stack(frame_off), mimic=mimic, velocity=velocity,
        frame_mass=frame_mass, frame_com=frame_com)
