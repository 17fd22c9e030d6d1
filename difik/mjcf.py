"""MJCF (MuJoCo's XML) through MuJoCo's own compiler, into difik's constant description.

``difik.load("robot.xml")`` (a file whose root element is ``<mujoco>``; a URDF saved as ``.xml``
stays a URDF), ``difik.load(mjcf_text)`` (text starting with ``<mujoco``),
``difik.load(mujoco.MjModel)`` and ``difik.load("menagerie:NAME")`` all come here. MuJoCo
compiles the model (``pip install "difik[mjcf]"``: the ``mujoco`` wheel), so defaults,
``<include>``, ``<frame>``, ``childclass``, degrees, euler/axis-angle orientations and
``autolimits`` are MuJoCo's own; the compiled float64 numbers (``body_pos``, ``body_quat``,
``jnt_pos``, ``jnt_axis``, ``jnt_range``, ``qpos0``, ``site_pos``, ``site_quat``, ``body_mass``,
``body_ipos``) become a :class:`difik.urdf.TreeSpec`, so MJCF robots run on the same tree kernel
as URDF ones and match ``mj_kinematics`` / ``mj_jacBody`` / ``mj_jacSite`` to ~1e-15 in float64.
MuJoCo's compiler warnings become Python :class:`MuJoCoWarning` warnings (MuJoCo alone appends
them to a ``MUJOCO_LOG.TXT`` in the current folder).

What becomes what:

- **Frames**: every body and every site, named as in the XML. Unnamed bodies are ``body<ID>``,
  unnamed sites ``site<ID>`` (MuJoCo's ids; deterministic). Bodies and sites have separate
  namespaces in MuJoCo: a site whose name is already a frame's gets ``_site`` appended (then a
  number, until unique). The world body is the frame ``"world"``, the base of a fixed-base
  robot. Order: depth first in XML order, each body followed by its own sites, then its children.
- **Joints**: ``hinge`` -> revolute (``"continuous"``, in ``[-pi, pi]``, when not limited),
  ``slide`` -> prismatic. A body with several joints applies them in order, each about its own
  ``jnt_pos`` anchor, exactly as MuJoCo does (each joint is its own tree joint; only the body has
  a frame). ``q`` holds MuJoCo's ``qpos`` values of the hinge/slide joints, in joint-id order,
  ``ref`` (``qpos0``) included: ``q = qpos`` for a fixed-base model. Unnamed joints are
  ``joint<ID>``. Limits: ``jnt_range`` where ``jnt_limited``. An unlimited slide joint has no
  range to sample from: it gets ``qpos0 +- unlimited_slide`` [m] (default 1 m; ``None`` makes it
  an error instead). Velocity limits: ``inf`` (MJCF has none).
- **Ball joints** are refused (:class:`difik.errors.UnsupportedJointError`, naming the joint and
  ``"ball"``): difik's coordinates are one scalar per joint.
- **Free joint**: one ``<freejoint/>`` (or ``<joint type="free"/>``) on a body directly under the
  world makes the robot floating (:class:`difik.floating.FloatingRobot`): its base is that body
  and the tree is the bodies below it. More than one free joint, or a free joint deeper in the
  tree, is an :class:`difik.errors.MJCFError` naming them. Other top-level bodies of a floating
  model (a floor, a target, props fixed to the world or moving on their own joints) are **not**
  part of the robot; sites on the world body neither.
- **Equality constraints**: a ``<joint joint1= joint2= polycoef="a0 a1 0 0 0">`` coupling (active,
  degree 1, both hinge/slide joints of the robot) becomes a mimic joint: ``joint1`` follows
  ``joint2`` (``q1 = qpos0_1 + a0 + a1 (q2 - qpos0_2)``), its column added into ``joint2``'s.
  Every other equality (connect, weld, tendon, flex, higher-degree or one-joint polynomials,
  inactive ones) is ignored: they close loops or constrain dynamics, which a kinematic tree does
  not represent.
- **Inertials**: ``TreeSpec.frame_mass`` is ``body_mass``, ``frame_com`` is ``body_ipos`` (in the
  body frame); sites have mass 0.
- ``ee=`` a body or site: the chain from the base to it (only its joints are coordinates, as for
  URDFs; ``robot.ee`` the default frame). ``base=`` a body: the tree below it, fixed (the free
  body's name: the floating robot). ``base="world"`` on a model with free bodies leaves them out
  (props of a scene). ``floating=False`` fixes a free body at the origin.
- ``robot.collision`` reads MuJoCo's compiled collision geoms (:mod:`difik.mjcf_collision`).
  Not for MJCF robots (yet): the viewer reads URDF geometry, and :mod:`difik.reference` builds
  Pinocchio from URDF text; :func:`check_against_mujoco` (and ``difik check robot.xml``) is
  their reference.

Typical use::

    robot = difik.load("humanoid.xml")                 # floating: q = [x y z qx qy qz qw, joints]
    err = difik.mjcf.check_against_mujoco(robot, 100)  # {'fk_pos': ..., 'jacobian': ...}
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import (InvalidArgumentError, MissingExtraError, MJCFError, RobotFileNotFoundError,
                     UnknownLinkError, UnsupportedJointError)
from .urdf import ChainSpec, MimicJoint, TreeSpec, z_to_axis

#: Half-width [m] of the range given to slide joints that MJCF leaves unlimited (about qpos0).
UNLIMITED_SLIDE = 1.0
MENAGERIE_ENV = "MUJOCO_MENAGERIE_PATH"
INSTALL = 'pip install "difik[mjcf]"'

# mjtJoint / mjtEq values (stable across MuJoCo versions; mujoco itself is imported lazily).
_FREE, _BALL, _SLIDE, _HINGE = 0, 1, 2, 3
_EQ_JOINT = 2
_JOINT_TYPE_NAMES = {_FREE: "free", _BALL: "ball", _SLIDE: "slide", _HINGE: "hinge"}


def mujoco_module():
    """``import mujoco``, or :class:`difik.errors.MissingExtraError` (an ImportError) naming
    ``pip install "difik[mjcf]"``."""
    try:
        import mujoco
    except ImportError as exc:
        raise MissingExtraError("mjcf", "mujoco", INSTALL) from exc
    return mujoco


# --------------------------------------------------------------------------------------------
# Sources
# --------------------------------------------------------------------------------------------

_ROOT_TAG = re.compile(r"<([A-Za-z_][\w:.-]*)")


def _root_tag(text: str) -> str | None:
    """The name of the first element of XML text (after declarations and comments)."""
    t = re.sub(r"<!--.*?-->", "", text, flags=re.DOTALL)
    t = re.sub(r"<[?!][^>]*>", "", t)
    m = _ROOT_TAG.search(t)
    return m.group(1) if m else None


def is_mjcf_text(text: str) -> bool:
    return (isinstance(text, str) and text.lstrip().startswith("<")
            and _root_tag(text[:1 << 16]) == "mujoco")


def is_mjcf_model(obj) -> bool:
    """A compiled ``mujoco.MjModel`` (checked without importing mujoco)."""
    t = type(obj)
    return t.__name__ == "MjModel" and t.__module__.split(".")[0] == "mujoco"


def is_mjcf_source(source) -> bool:
    """What :func:`difik.load` hands to this module: a ``mujoco.MjModel``, MJCF text, a
    ``"menagerie:NAME"`` name, or a path to an existing ``.xml``/``.mjcf`` file whose root element
    is ``<mujoco>`` (a URDF saved as ``.xml`` stays a URDF)."""
    if is_mjcf_model(source):
        return True
    if isinstance(source, os.PathLike):
        source = os.fspath(source)
    if not isinstance(source, str):
        return False
    if source.startswith("menagerie:"):
        return True
    if source.lstrip().startswith("<"):
        return is_mjcf_text(source)
    if source.lower().endswith(".mjcf"):
        return True
    if os.path.isfile(source) and source.lower().endswith(".xml"):
        try:
            with open(source, encoding="utf-8", errors="replace") as fh:
                head = fh.read(1 << 16)
        except OSError:
            return False
        return _root_tag(head) == "mujoco"
    return False


@dataclass
class MJCFSource:
    """A compiled model and where it came from."""

    model: object  # mujoco.MjModel
    text: str  # the XML text ("" for a model given compiled)
    name: str
    path: str | None = None


def menagerie_dirs() -> list[Path]:
    """Where a MuJoCo Menagerie checkout is looked for: ``$MUJOCO_MENAGERIE_PATH``, the
    ``robot_descriptions`` package's cache (``$ROBOT_DESCRIPTIONS_CACHE`` or
    ``~/.cache/robot_descriptions``, ``mujoco_menagerie/``; it is not downloaded here), and the
    folder of an installed ``mujoco_menagerie`` package."""
    out = []
    env = os.environ.get(MENAGERIE_ENV)
    if env:
        out.append(Path(env).expanduser())
    cache = os.environ.get("ROBOT_DESCRIPTIONS_CACHE",
                           os.path.join("~", ".cache", "robot_descriptions"))
    out.append(Path(cache).expanduser() / "mujoco_menagerie")
    try:
        import importlib.util

        spec = importlib.util.find_spec("mujoco_menagerie")
    except (ImportError, ValueError):
        spec = None
    if spec is not None:
        for loc in spec.submodule_search_locations or []:
            out += [Path(loc), Path(loc) / "mujoco_menagerie", Path(loc) / "models"]
    return out


def menagerie_file(name: str) -> Path:
    """``NAME/scene.xml`` or ``NAME/<NAME>.xml`` (the robot alone is preferred when both exist:
    the scene adds a floor and lights around it) of a Menagerie checkout."""
    tried = []
    for root in menagerie_dirs():
        d = root / name
        tried.append(str(d))
        if not d.is_dir():
            continue
        stem = name.split("/")[-1]
        cands = [d / f"{stem}.xml", d / f"{stem.split('_')[-1]}.xml", d / "scene.xml"]
        cands += sorted(p for p in d.glob("*.xml") if p.name != "scene.xml")
        for c in cands:
            if c.is_file():
                return c
    raise RobotFileNotFoundError(
        f"menagerie:{name}", what="MuJoCo Menagerie robot", hint=(
            f" (no Menagerie checkout with a folder {name!r} found; looked in: {', '.join(tried)}"
            "). Get one with `git clone https://github.com/google-deepmind/mujoco_menagerie` and "
            f"set {MENAGERIE_ENV}=/path/to/mujoco_menagerie"))


def compile_source(source) -> MJCFSource:
    """Compile what :func:`is_mjcf_source` accepts (MuJoCo's own compiler).

    Raises :class:`difik.errors.MJCFError` (a ``URDFParseError``, ``ValueError``) with MuJoCo's
    message and the file, :class:`difik.errors.RobotFileNotFoundError` for a missing file, and
    :class:`difik.errors.MissingExtraError` (``ImportError``) without ``mujoco``."""
    if is_mjcf_model(source):
        return MJCFSource(model=source, text="", name=_model_name(source, "mjcf"))
    mujoco = mujoco_module()
    if isinstance(source, os.PathLike):
        source = os.fspath(source)
    if not isinstance(source, str):
        raise TypeError(f"an MJCF source is a path, MJCF text or a mujoco.MjModel, not "
                        f"{type(source).__name__}")
    if source.startswith("menagerie:"):
        path = menagerie_file(source[len("menagerie:"):])
        src = compile_source(str(path))
        src.name = source[len("menagerie:"):]
        return src
    if source.lstrip().startswith("<"):
        try:
            with _mujoco_warnings(mujoco, "the MJCF text"):
                model = mujoco.MjModel.from_xml_string(source)
        except Exception as exc:
            raise MJCFError(f"MuJoCo could not compile the MJCF text: {exc}") from exc
        return MJCFSource(model=model, text=source, name=_model_name(model, "mjcf"))
    path = Path(source)
    if not path.is_file():
        raise RobotFileNotFoundError(str(path), what="MJCF file")
    try:
        with _mujoco_warnings(mujoco, str(path)):
            model = mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:
        raise MJCFError(f"MuJoCo could not compile {path}: {exc}") from exc
    text = path.read_text(encoding="utf-8", errors="replace")
    return MJCFSource(model=model, text=text, name=path.stem, path=str(path))


class MuJoCoWarning(UserWarning):
    """A warning of MuJoCo's compiler (a deprecated attribute, a near-singular inertia...)."""


@contextlib.contextmanager
def _mujoco_warnings(mujoco, where: str):
    """MuJoCo's warnings while compiling as Python :class:`MuJoCoWarning` warnings (MuJoCo alone
    would append them to a ``MUJOCO_LOG.TXT`` in the current folder)."""
    got = []
    setter = getattr(mujoco, "set_mju_user_warning", None)
    if setter is None:
        yield
        return
    prev = mujoco.get_mju_user_warning()
    setter(got.append)
    try:
        yield
    finally:
        setter(prev)
        for msg in got:
            warnings.warn(f"MuJoCo, compiling {where}: {msg}", MuJoCoWarning, stacklevel=4)


def _model_name(model, default: str) -> str:
    """The ``<mujoco model=...>`` name (the first entry of MuJoCo's name buffer), or ``default``."""
    try:
        name = bytes(model.names).split(b"\0", 1)[0].decode()
    except (AttributeError, TypeError, ValueError, UnicodeDecodeError):
        name = None
    return name or default


# --------------------------------------------------------------------------------------------
# The tree
# --------------------------------------------------------------------------------------------


def _quat_matrix(quat) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), float64 (MuJoCo's ``mju_quat2Mat``)."""
    w, x, y, z = (float(v) for v in quat)
    n = w * w + x * x + y * y + z * z
    if abs(n - 1.0) > 1e-14:  # MuJoCo normalises the quaternions it compiles; be safe anyway
        s = 1.0 / math.sqrt(n)
        w, x, y, z = w * s, x * s, y * s, z * s
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    return np.array([
        [ww + xx - yy - zz, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), ww - xx + yy - zz, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), ww - xx - yy + zz],
    ], dtype=np.float64)


def _pose(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _quat_matrix(quat)
    T[:3, 3] = np.asarray(pos, dtype=np.float64)
    return T


def _translation(v) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = np.asarray(v, dtype=np.float64)
    return T


def _z_motion(value: float, revolute: bool) -> np.ndarray:
    """``Z(value)``: Rz(value) or a z translation by ``value``."""
    T = np.eye(4)
    if revolute:
        c, s = math.cos(value), math.sin(value)
        T[:2, :2] = [[c, -s], [s, c]]
    else:
        T[2, 3] = value
    return T


def _unique(name: str, used: set, suffix: str) -> str:
    if name not in used:
        return name
    cand = f"{name}{suffix}"
    k = 2
    while cand in used:
        cand = f"{name}{suffix}{k}"
        k += 1
    return cand


@dataclass(frozen=True)
class MJCFNames:
    """Frame and joint names of a compiled model, as difik gives them (see the module docstring)."""

    body: tuple
    site: tuple
    joint: tuple


def model_names(model) -> MJCFNames:
    mujoco = mujoco_module()
    obj = mujoco.mjtObj
    used: set = set()
    raw_body = [mujoco.mj_id2name(model, obj.mjOBJ_BODY, i) for i in range(model.nbody)]
    raw_body[0] = "world"
    body = [None] * model.nbody
    for i in range(model.nbody):  # named bodies first, so that they keep their names
        if raw_body[i]:
            body[i] = raw_body[i]
            used.add(raw_body[i])
    for i in range(model.nbody):
        if body[i] is None:
            body[i] = _unique(f"body{i}", used, "_")
            used.add(body[i])
    site = []
    for i in range(model.nsite):
        nm = mujoco.mj_id2name(model, obj.mjOBJ_SITE, i) or f"site{i}"
        nm = _unique(nm, used, "_site")
        used.add(nm)
        site.append(nm)
    jused: set = set()
    joint = []
    raw_joint = [mujoco.mj_id2name(model, obj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    jused.update(n for n in raw_joint if n)
    for j in range(model.njnt):
        nm = raw_joint[j] or _unique(f"joint{j}", jused, "_")
        jused.add(nm)
        joint.append(nm)
    return MJCFNames(tuple(body), tuple(site), tuple(joint))


@dataclass(frozen=True)
class MJCFTree:
    """A compiled model as difik sees it.

    Attributes:
        tree: the :class:`difik.urdf.TreeSpec` below ``base_body``.
        floating: the base is a free body (the robot is a :class:`difik.floating.FloatingRobot`).
        base_body: MuJoCo id of the base body (0: the world).
        free_joint: MuJoCo id of the free joint, or -1.
        coord_joint: ``(dof,)`` MuJoCo joint id of each coordinate of ``tree``.
        joint_ids: ``(n_joints,)`` MuJoCo joint id of each tree joint (``tree.joint_names``).
        frame_kind, frame_id: ``(F,)`` ``"body"`` or ``"site"`` and its MuJoCo id, per frame.
        ignored_equality: ids of the equality constraints that are not mimic joints.
    """

    tree: TreeSpec
    floating: bool
    base_body: int
    free_joint: int
    coord_joint: np.ndarray
    joint_ids: np.ndarray
    frame_kind: tuple
    frame_id: np.ndarray
    ignored_equality: tuple = field(default=())


def _descendants(model, b: int) -> set:
    out = {b}
    for i in range(b + 1, model.nbody):
        if int(model.body_parentid[i]) in out:
            out.add(i)
    return out


def _base_body(model, names, base, floating):
    """``(base_body, free_joint, floating, free joints)``: the body the robot's tree starts at
    (``base=``, the free body, or the world), its free joint (-1: none) and whether it floats."""
    nb = model.nbody
    jtype = np.asarray(model.jnt_type, dtype=np.int64)
    jbody = np.asarray(model.jnt_bodyid, dtype=np.int64)
    parent = np.asarray(model.body_parentid, dtype=np.int64)
    frees = [j for j in range(model.njnt) if jtype[j] == _FREE]
    if len(frees) > 1 and base is None:
        raise MJCFError(
            f"the MJCF has {len(frees)} free joints "
            f"({', '.join(_jdesc(names, jbody, j) for j in frees)}); difik represents one "
            "floating base: keep one <freejoint/>, or pass base= a body (base='world' leaves "
            "every free body out)")
    for j in frees:
        if parent[jbody[j]] != 0:
            raise MJCFError(
                f"free joint {_jdesc(names, jbody, j)} is not on a body directly under the world "
                f"(its parent is body {names.body[parent[jbody[j]]]!r}); difik supports one free "
                "joint, on a top-level body")

    body_index = {n: i for i, n in enumerate(names.body)}
    free_of_body = {int(jbody[j]): j for j in frees}
    if base is not None:
        if base not in body_index:
            close = difflib.get_close_matches(base, names.body, n=5, cutoff=0.5)
            raise UnknownLinkError(base, close + [n for n in names.body if n not in close],
                                   what="base body")
        base_body = body_index[base]
    elif frees:  # floating (default) or, floating=False, fixed at the free body
        base_body = int(jbody[frees[0]])
    elif floating:
        top = [i for i in range(1, nb) if parent[i] == 0]
        if len(top) != 1:
            raise MJCFError(
                "floating=True needs base= a body when the MJCF has several top-level bodies ("
                + ", ".join(names.body[i] for i in top) + ")")
        base_body = top[0]
    else:
        base_body = 0
    free_joint = free_of_body.get(base_body, -1)
    is_floating = free_joint >= 0 if floating is None else bool(floating)
    if is_floating and base_body == 0:
        raise MJCFError("the world body cannot float: name a body as base=")
    return base_body, free_joint, is_floating, frees


def _body_joints(model, b) -> list:
    """The MuJoCo joint ids of body ``b``."""
    adr, num = int(model.body_jntadr[b]), int(model.body_jntnum[b])
    return list(range(adr, adr + num)) if num > 0 and adr >= 0 else []


def _ee_bodies(model, names, members, sites_of, all_frames, base_body, ee):
    """The bodies on the path from the base to frame ``ee`` (None: no ``ee``, the whole tree)."""
    parent = np.asarray(model.body_parentid, dtype=np.int64)
    if ee is None:
        return None
    if ee not in all_frames:
        order = [names.body[b] for b in members] + [names.site[s] for b in members
                                                     for s in sites_of[b]]
        close = difflib.get_close_matches(ee, order, n=5, cutoff=0.5)
        raise UnknownLinkError(ee, close + [n for n in order if n not in close],
                               what="end-effector frame")
    kind, i = all_frames[ee]
    b = i if kind == "body" else int(model.site_bodyid[i])
    path = set()
    while b != base_body:
        path.add(b)
        b = int(parent[b])
    return path


def _mimic_equalities(model, names, movable, qpos0):
    """Mimic joints from the model's degree-1 joint equalities: ``({joint: (root joint,
    multiplier, offset)}, the equalities left out)``."""
    in_robot = {m[0]: k for k, m in enumerate(movable)}
    raw_mimic, ignored = {}, []
    for e in range(model.neq):
        if int(model.eq_type[e]) != _EQ_JOINT:
            ignored.append(e)
            continue
        j1, j2 = int(model.eq_obj1id[e]), int(model.eq_obj2id[e])
        c = np.asarray(model.eq_data[e, :5], dtype=np.float64)
        ok = (bool(model.eq_active0[e]) and j2 >= 0 and j1 != j2 and j1 in in_robot
              and j2 in in_robot and not np.any(c[2:] != 0) and j1 not in raw_mimic)
        if not ok:
            ignored.append(e)
            continue
        y0 = float(qpos0[int(model.jnt_qposadr[j1])])
        x0 = float(qpos0[int(model.jnt_qposadr[j2])])
        raw_mimic[j1] = (j2, float(c[1]), y0 + float(c[0]) - float(c[1]) * x0)

    def resolve(j, seen):
        if j not in raw_mimic:
            return j, 1.0, 0.0
        if j in seen:
            raise MJCFError(f"joint equalities form a cycle through joint {names.joint[j]!r}")
        m, a, b = raw_mimic[j]
        root, a2, b2 = resolve(m, seen | {j})
        return root, a * a2, a * b2 + b

    resolved = {j: resolve(j, frozenset()) for j in raw_mimic}
    return resolved, ignored


def _coordinate_limits(model, names, coord_joints, qpos0, unlimited_slide):
    """``(lower, upper, types)`` of the coordinates: a joint's range, [-pi, pi] for an
    unlimited hinge, ``qpos0 +- unlimited_slide`` for an unlimited slide (None: refused)."""
    jtype = np.asarray(model.jnt_type, dtype=np.int64)
    lower, upper, ctypes, bad_slides = [], [], [], []
    for j in coord_joints:
        ref = float(qpos0[int(model.jnt_qposadr[j])])
        if bool(model.jnt_limited[j]):
            lo, hi = (float(v) for v in model.jnt_range[j])
            if not lo <= hi:
                raise MJCFError(f"joint {names.joint[j]!r} has range {lo} > {hi}")
            ctypes.append("revolute" if jtype[j] == _HINGE else "prismatic")
        elif jtype[j] == _HINGE:
            lo, hi = -math.pi, math.pi
            ctypes.append("continuous")
        else:
            if unlimited_slide is None:
                bad_slides.append(names.joint[j])
                continue
            lo, hi = ref - float(unlimited_slide), ref + float(unlimited_slide)
            ctypes.append("prismatic")
        lower.append(lo)
        upper.append(hi)
    if bad_slides:
        raise MJCFError(
            f"slide joint(s) {', '.join(map(repr, bad_slides))} have no range (limited=\"false\"); "
            "give them range=, or load with unlimited_slide= a half-width [m]")
    return lower, upper, ctypes


def _walk(model, names, base_body, children, sites_of, only_bodies, qpos0):
    """The frames (bodies and sites, depth first) and the movable joints below ``base_body``:
    ``frames, frame_owner, frame_off, frame_parent, frame_kind, frame_id, frame_mass, frame_com,
    movable`` (``movable``: ``(joint id, type, owner index into movable or None, P)``)."""
    jtype = np.asarray(model.jnt_type, dtype=np.int64)

    def body_joints(b):
        return _body_joints(model, b)

    frames, frame_owner, frame_off, frame_parent = [], [], [], []
    frame_kind, frame_id, frame_mass, frame_com = [], [], [], []
    movable = []  # (mujoco joint id, type, owner index into movable or None, P)

    def visit(b, owner, acc, parent_frame):
        # acc: this body's frame relative to the frame of joint ``owner`` (after its Z)
        if b != base_body:
            acc = acc @ _pose(model.body_pos[b], model.body_quat[b])
            for j in body_joints(b):
                revolute = jtype[j] == _HINGE
                axis = np.asarray(model.jnt_axis[j], dtype=np.float64)
                norm = float(np.linalg.norm(axis))
                if not norm > 0:
                    raise MJCFError(f"joint {names.joint[j]!r} has a zero axis")
                Q = z_to_axis(axis / norm)
                ref = float(qpos0[int(model.jnt_qposadr[j])])
                if revolute:  # T(a) Q Rz(q - ref) Q^T T(-a), a the anchor
                    a = np.asarray(model.jnt_pos[j], dtype=np.float64)
                    P = acc @ _translation(a) @ Q
                    after = Q.T @ _translation(-a)
                else:  # a translation along the axis by q - ref (the anchor does not matter)
                    P = acc @ Q
                    after = Q.T.copy()
                if ref != 0.0:
                    P = P @ _z_motion(-ref, revolute)
                movable.append((j, "revolute" if revolute else "prismatic", owner, P))
                owner = len(movable) - 1
                acc = after
        me = len(frames)
        frames.append(names.body[b])
        frame_owner.append(owner)
        frame_off.append(acc)
        frame_parent.append(parent_frame)
        frame_kind.append("body")
        frame_id.append(b)
        frame_mass.append(float(model.body_mass[b]) if b != 0 else 0.0)
        frame_com.append(np.asarray(model.body_ipos[b], dtype=np.float64) if b != 0
                         else np.zeros(3))
        for s in sites_of[b]:
            frames.append(names.site[s])
            frame_owner.append(owner)
            frame_off.append(acc @ _pose(model.site_pos[s], model.site_quat[s]))
            frame_parent.append(me)
            frame_kind.append("site")
            frame_id.append(s)
            frame_mass.append(0.0)
            frame_com.append(np.zeros(3))
        for c in children[b]:
            if only_bodies is not None and body_joints(c) and c not in only_bodies:
                continue
            visit(c, owner, acc, me)

    visit(base_body, None, np.eye(4), -1)
    return (frames, frame_owner, frame_off, frame_parent, frame_kind, frame_id, frame_mass,
            frame_com, movable)


def build_tree(model, ee: str | None = None, base: str | None = None,
               floating: bool | None = None,
               unlimited_slide: float | None = UNLIMITED_SLIDE) -> MJCFTree:
    """The :class:`MJCFTree` of a compiled ``mujoco.MjModel``.

    Args:
        ee: a frame (body or site): the robot is the chain from the base to it (only the joints
            on the way are coordinates; bodies behind other joints are left out) and it is the
            default frame of ``fk``/``jacobian``. Default: the single leaf frame if there is one.
        base: a body: the tree below it (fixed to it). Default: the free body of a floating model,
            else the world. Naming the free body gives the floating robot.
        floating: None (default): floating when the model has a free joint. False: a model with a
            free joint is fixed at its free body (the base). True: also a model without a free
            joint floats, at ``base`` or its single top-level body.
        unlimited_slide: half-width [m] of the range of unlimited slide joints about their qpos0;
            None refuses them (:class:`difik.errors.MJCFError`).
    """
    names = model_names(model)
    jtype = np.asarray(model.jnt_type, dtype=np.int64)
    jbody = np.asarray(model.jnt_bodyid, dtype=np.int64)
    parent = np.asarray(model.body_parentid, dtype=np.int64)

    base_body, free_joint, is_floating, frees = _base_body(model, names, base, floating)

    # Bodies of the robot: below base_body (base included). The base body's own joints are
    # the floating base's (a free joint) or fixed (base= some other body: the tree below it).
    members = _descendants(model, base_body)
    if not is_floating:  # free bodies below a fixed base (props of a scene) are left out
        for j in frees:
            if jbody[j] != base_body:
                members -= _descendants(model, int(jbody[j]))
    members = sorted(members)
    children: dict[int, list] = {b: [] for b in members}
    for b in members:
        if b != base_body and int(parent[b]) in children:
            children[int(parent[b])].append(b)
    sites_of: dict[int, list] = {b: [] for b in members}
    for s in range(model.nsite):
        b = int(model.site_bodyid[s])
        if b in sites_of:
            sites_of[b].append(s)

    def body_joints(b):
        return _body_joints(model, b)

    for b in members:
        if b == base_body:
            continue
        for j in body_joints(b):
            if jtype[j] == _BALL:
                raise UnsupportedJointError(names.joint[j], "ball", detail=(
                    f"an MJCF ball joint (on body {names.body[b]!r}) turns about three axes at "
                    "once; difik supports hinge and slide joints (one scalar coordinate each) and "
                    "one free joint on a top-level body (replace the ball by three hinges)"))
            if jtype[j] not in (_HINGE, _SLIDE):
                raise UnsupportedJointError(names.joint[j], _JOINT_TYPE_NAMES.get(int(jtype[j]),
                                                                                  str(jtype[j])))

    # ee: restrict to the joints on the path from the base to it.
    all_frames = {names.body[b]: ("body", b) for b in members}
    for b in members:
        for s in sites_of[b]:
            all_frames[names.site[s]] = ("site", s)
    only_bodies = _ee_bodies(model, names, members, sites_of, all_frames, base_body, ee)
    qpos0 = np.asarray(model.qpos0, dtype=np.float64)
    (frames, frame_owner, frame_off, frame_parent, frame_kind, frame_id, frame_mass, frame_com,
     movable) = _walk(model, names, base_body, children, sites_of, only_bodies, qpos0)
    if not movable and not is_floating:
        raise MJCFError(f"the MJCF has no hinge or slide joint below body "
                        f"{names.body[base_body]!r}, so it has no kinematic chain")

    resolved, ignored = _mimic_equalities(model, names, movable, qpos0)
    coord_joints = [m[0] for m in movable if m[0] not in resolved]
    coord_index = {j: i for i, j in enumerate(coord_joints)}
    lower, upper, ctypes = _coordinate_limits(model, names, coord_joints, qpos0, unlimited_slide)

    # Joints level by level (stable), as TreeSpec wants.
    level = []
    for _j, _t, owner, _P in movable:
        level.append(1 if owner is None else level[owner] + 1)
    order = sorted(range(len(movable)), key=lambda k: (level[k], k))
    pos = {k: i for i, k in enumerate(order)}
    jn, jt, jp, jl, jP, jc, js, jo, jids = [], [], [], [], [], [], [], [], []
    for k in order:
        j, t, owner, P = movable[k]
        jn.append(names.joint[j])
        jt.append(t)
        jp.append(-1 if owner is None else pos[owner])
        jl.append(level[k])
        jP.append(P)
        root, a, b = resolved.get(j, (j, 1.0, 0.0))
        jc.append(coord_index[root])
        js.append(a)
        jo.append(b)
        jids.append(j)
    parents = {p for p in frame_parent if p >= 0}
    leaves = [f for i, f in enumerate(frames) if i not in parents]
    if ee is None:
        ee = leaves[0] if len(leaves) == 1 else None
    mimic = tuple(MimicJoint(names.joint[j], names.joint[resolved[j][0]], resolved[j][1],
                             resolved[j][2]) for j in (m[0] for m in movable) if j in resolved)
    tree = TreeSpec(
        base=names.body[base_body], ee=ee, coord_names=tuple(names.joint[j] for j in coord_joints),
        coord_types=tuple(ctypes),
        lower=np.array(lower, dtype=np.float64), upper=np.array(upper, dtype=np.float64),
        joint_names=tuple(jn), joint_types=tuple(jt),
        joint_parent=np.array(jp, dtype=np.int64), joint_level=np.array(jl, dtype=np.int64),
        joint_P=np.stack(jP) if jP else np.zeros((0, 4, 4)),
        joint_coord=np.array(jc, dtype=np.int64),
        joint_scale=np.array(js, dtype=np.float64), joint_offset=np.array(jo, dtype=np.float64),
        frame_names=tuple(frames), frame_parent=np.array(frame_parent, dtype=np.int64),
        frame_joint=np.array([-1 if o is None else pos[o] for o in frame_owner], dtype=np.int64),
        frame_offset=np.stack(frame_off), mimic=mimic,
        velocity=np.full(len(coord_joints), np.inf),
        frame_mass=np.array(frame_mass, dtype=np.float64),
        frame_com=np.stack(frame_com).astype(np.float64))
    return MJCFTree(tree=tree, floating=is_floating, base_body=base_body, free_joint=free_joint,
                    coord_joint=np.array(coord_joints, dtype=np.int64),
                    joint_ids=np.array(jids, dtype=np.int64), frame_kind=tuple(frame_kind),
                    frame_id=np.array(frame_id, dtype=np.int64), ignored_equality=tuple(ignored))


def _jdesc(names: MJCFNames, jbody, j) -> str:
    return f"{names.joint[j]!r} (body {names.body[int(jbody[j])]!r})"


def chain_spec_of(tree: TreeSpec) -> ChainSpec | None:
    """The base-to-ee :class:`difik.urdf.ChainSpec` of a tree loaded as a chain (every frame on
    the way listed), or None when ``tree.ee`` is None or no joint moves it."""
    if tree.ee is None:
        return None
    fi = tree.frame_names.index(tree.ee)
    spec, path = tree.chain(fi)
    if spec is None:
        return None
    on_path = []
    f = fi
    while f >= 0:
        on_path.append(f)
        f = int(tree.frame_parent[f])
    on_path.reverse()
    where = {j: k + 1 for k, j in enumerate(path)}
    return ChainSpec(
        base=spec.base, ee=spec.ee, joint_names=spec.joint_names, joint_types=spec.joint_types,
        lower=spec.lower, upper=spec.upper, P=spec.P,
        link_names=tuple(tree.frame_names[f] for f in on_path),
        link_index=np.array([where.get(int(tree.frame_joint[f]), 0) for f in on_path],
                            dtype=np.int64),
        link_offset=np.stack([tree.frame_offset[f] for f in on_path]))


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def load(source, ee: str | None = None, base: str | None = None, dtype=None, device="cpu",
         floating: bool | None = None, unlimited_slide: float | None = UNLIMITED_SLIDE):
    """A difik robot from an MJCF: a path, MJCF text, a ``mujoco.MjModel`` or
    ``"menagerie:NAME"`` (see the module docstring for what becomes what).

    ``ee`` makes it the chain from the base to that frame (body or site), as ``difik.load`` does
    for URDFs; ``base`` a body to fix the tree below; ``floating`` as :func:`build_tree`. The robot
    is a :class:`difik.robot.Robot`, or a :class:`difik.floating.FloatingRobot` for a model with a
    free joint. ``robot.urdf`` holds the MJCF text (``""`` for a compiled model),
    ``robot.urdf_path`` its file, ``robot.source_format`` is ``"mjcf"``.
    """
    import torch

    from .floating import make_robot

    src = compile_source(source)
    mt = build_tree(src.model, ee=ee, base=base, floating=floating,
                    unlimited_slide=unlimited_slide)
    chain = chain_spec_of(mt.tree) if ee is not None else None
    if chain is not None and mt.floating:
        chain = None  # a floating robot's coordinates are not the chain's joints
    robot = make_robot(tree=mt.tree, urdf=src.text, name=src.name,
                       dtype=torch.float64 if dtype is None else dtype, device=device,
                       chain_spec=chain, urdf_path=src.path, floating=mt.floating,
                       source_format="mjcf")
    # the compiled model and the mapping, for check_against_mujoco (robot.to() drops them; they
    # are rebuilt from urdf_path / urdf then)
    robot.data.memo["mjcf"] = (src.model, mt)
    return robot


# --------------------------------------------------------------------------------------------
# MuJoCo as a reference
# --------------------------------------------------------------------------------------------


def _model_and_tree(robot, model=None):
    cached = robot.data.memo.get("mjcf")
    if model is None and cached is not None:
        return cached
    if model is None:
        if getattr(robot, "source_format", "urdf") != "mjcf":
            raise InvalidArgumentError(f"robot {robot.name!r} was not loaded from an MJCF")
        if robot.urdf_path:
            model = compile_source(robot.urdf_path).model
        elif robot.urdf:
            model = compile_source(robot.urdf).model
        else:
            raise InvalidArgumentError(
                f"robot {robot.name!r} came from a compiled mujoco.MjModel: pass it as model=")
    t = robot.tree
    from .floating import WORLD_FRAME, lifted_tree

    if t.base == WORLD_FRAME:  # a floating robot's lifted robot (difik.floating.lifted): the
        # floating model's tree on the six base coordinates, the base frame a frame of none
        mt = build_tree(model, floating=True)
        lt = lifted_tree(mt.tree)
        if lt.frame_names == t.frame_names and lt.joint_names == t.joint_names:
            return model, dataclasses.replace(
                mt, tree=lt, frame_kind=("world",) + tuple(mt.frame_kind),
                frame_id=np.concatenate([[-1], np.asarray(mt.frame_id)]).astype(
                    np.asarray(mt.frame_id).dtype))
    names = model_names(model)
    body_index = {n: i for i, n in enumerate(names.body)}
    fl = bool(getattr(robot, "floating", False)) or type(robot).__name__ == "FloatingRobot"
    base = t.base if t.base in body_index else None
    for ee in (None, t.ee) if t.ee is not None else (None,):  # the whole tree, or a chain
        mt = build_tree(model, ee=ee, base=base, floating=fl)
        if mt.tree.frame_names == t.frame_names and mt.tree.joint_names == t.joint_names:
            return model, mt
    raise InvalidArgumentError(f"the MuJoCo model does not describe robot {robot.name!r}")


class MuJoCoReference:
    """MuJoCo's ``mj_kinematics``, ``mj_jacBody``/``mj_jacSite`` and centre of mass of a difik
    robot loaded from MJCF, in difik's conventions (poses in the base frame; Jacobians rows
    [v; w], base-aligned, at the frame origin, one column per coordinate of ``q``).

    For a fixed base, ``qpos`` holds ``q`` (mimic joints set from their masters, other joints of
    the model at ``qpos0``) and difik's columns are MuJoCo's dof columns (a mimic joint's added
    into its master's, times the multiplier). For a floating base, ``q = [x y z qx qy qz qw,
    joints]`` becomes MuJoCo's free-joint ``qpos = [x y z qw qx qy qz]``, and difik's velocity
    ``[v_base, w_base]`` (both in the base frame) MuJoCo's ``[R v_base, w_base]`` (linear in the
    world, angular in the body): the base columns are MuJoCo's linear ones times ``R`` and its
    angular ones as they are; poses and Jacobians are then expressed in the *world* frame, as
    :class:`difik.floating.FloatingRobot` gives them.
    """

    def __init__(self, robot, model=None):
        self.mujoco = mujoco_module()
        self.robot = robot
        self.model, self.mt = _model_and_tree(robot, model)
        self.data = self.mujoco.MjData(self.model)
        m, t = self.model, robot.tree
        self.floating = self.mt.floating
        self.coord_qadr = np.array([int(m.jnt_qposadr[j]) for j in self.mt.coord_joint], dtype=int)
        self.coord_dof = np.array([int(m.jnt_dofadr[j]) for j in self.mt.coord_joint], dtype=int)
        self.joint_qadr = np.array([int(m.jnt_qposadr[j]) for j in self.mt.joint_ids], dtype=int)
        self.joint_dof = np.array([int(m.jnt_dofadr[j]) for j in self.mt.joint_ids], dtype=int)
        self.joint_coord = np.asarray(t.joint_coord)
        self.joint_scale = np.asarray(t.joint_scale)
        self.joint_offset = np.asarray(t.joint_offset)
        # MuJoCo's dof columns -> difik's coordinates (a mimic joint's times its multiplier;
        # the products with 0 and 1 and the sums with 0 are exact)
        self.S = np.zeros((m.nv, t.dof))
        np.add.at(self.S, (self.joint_dof, self.joint_coord), self.joint_scale)
        if self.floating:
            fj = self.mt.free_joint
            self.free_qadr = int(m.jnt_qposadr[fj]) if fj >= 0 else -1
            self.free_dof = int(m.jnt_dofadr[fj]) if fj >= 0 else -1

    def qpos(self, q) -> np.ndarray:
        """MuJoCo's ``qpos`` for one difik configuration."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        qp = np.array(self.model.qpos0, dtype=np.float64)
        joints = q[7:] if self.floating else q
        qp[self.joint_qadr] = self.joint_scale * joints[self.joint_coord] + self.joint_offset
        if self.floating:
            if self.free_qadr < 0:
                raise InvalidArgumentError("the MJCF model has no free joint to set the base with "
                                           "(floating=True on a fixed model)")
            a = self.free_qadr
            qp[a:a + 3] = q[:3]
            qp[a + 3] = q[6]
            qp[a + 4:a + 7] = q[3:6]
        return qp

    def kinematics(self, q):
        """One configuration -> (poses (F, 4, 4), Jacobians (F, 6, nv)) in difik's conventions."""
        mj, m, d = self.mujoco, self.model, self.data
        d.qpos[:] = self.qpos(q)
        mj.mj_kinematics(m, d)
        mj.mj_comPos(m, d)
        t = self.robot.tree
        nv_robot = (t.dof + 6) if self.floating else t.dof
        F = len(t.frame_names)
        T = np.zeros((F, 4, 4))
        J = np.zeros((F, 6, nv_robot))
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        if self.floating:
            R0, p0 = np.eye(3), np.zeros(3)
        else:
            b0 = self.mt.base_body
            R0, p0 = d.xmat[b0].reshape(3, 3).copy(), d.xpos[b0].copy()
        for f, (kind, i) in enumerate(zip(self.mt.frame_kind, self.mt.frame_id)):
            if kind == "body":
                R, p = d.xmat[i].reshape(3, 3), d.xpos[i]
                mj.mj_jacBody(m, d, jacp, jacr, int(i))
            else:
                R, p = d.site_xmat[i].reshape(3, 3), d.site_xpos[i]
                mj.mj_jacSite(m, d, jacp, jacr, int(i))
            T[f, :3, :3] = R0.T @ R
            T[f, :3, 3] = R0.T @ (p - p0)
            T[f, 3, 3] = 1.0
            Jw = np.vstack([R0.T @ jacp, R0.T @ jacr])  # (6, nv) in the base frame
            if self.floating:
                a = self.free_dof
                Rb = d.xmat[self.mt.base_body].reshape(3, 3)
                J[f, :, 6:] = Jw @ self.S
                J[f, :, :3] = Jw[:, a:a + 3] @ Rb
                J[f, :, 3:6] = Jw[:, a + 3:a + 6]
            else:
                J[f] = Jw @ self.S
        return T, J

    def com(self, q) -> np.ndarray:
        """The robot's centre of mass (its bodies' ``xipos`` weighted by ``body_mass``), in the
        base frame (the world for a floating robot)."""
        mj, m, d = self.mujoco, self.model, self.data
        d.qpos[:] = self.qpos(q)
        mj.mj_kinematics(m, d)
        ids = [i for k, i in zip(self.mt.frame_kind, self.mt.frame_id) if k == "body"]
        mass = np.asarray(self.model.body_mass)[ids]
        c = (mass[:, None] * d.xipos[ids]).sum(0) / mass.sum()
        if self.floating:
            return c
        b0 = self.mt.base_body
        return d.xmat[b0].reshape(3, 3).T @ (c - d.xpos[b0])


def check_against_mujoco(robot, n: int = 100, seed: int = 0, model=None) -> dict:
    """Max ``|difik - MuJoCo|`` over every frame (bodies and sites) on ``n`` random
    configurations, float64: ``{"fk_pos": m, "fk_rot": (rotation-matrix entries),
    "jacobian": ..., "com": m}`` (``com``: ``robot.com`` against the ``body_mass``-weighted mean
    of MuJoCo's ``xipos`` over the robot's bodies; absent for a massless model). A floating
    robot's base is drawn in a 2 m cube with a uniform random orientation. ``model``: the
    compiled ``mujoco.MjModel`` (needed only for a robot loaded from one and then moved with
    ``to()``)."""
    import torch

    r64 = robot.to(dtype=torch.float64, device="cpu")
    ref = MuJoCoReference(r64, model=model if model is not None else
                          (robot.data.memo.get("mjcf") or (None,))[0])
    g = torch.Generator().manual_seed(seed)
    q = r64.sample(n, generator=g) if not ref.floating else _floating_sample(r64, n, g)
    frames = list(r64.frames)
    T, J = r64.fk_and_jacobian(q, frame=frames)
    T, J = T.contiguous().numpy(), J.contiguous().numpy()
    err = {"fk_pos": 0.0, "fk_rot": 0.0, "jacobian": 0.0}
    for k in range(n):
        Tm, Jm = ref.kinematics(q[k].numpy())
        err["fk_pos"] = max(err["fk_pos"], float(np.abs(T[k, :, :3, 3] - Tm[:, :3, 3]).max()))
        err["fk_rot"] = max(err["fk_rot"], float(np.abs(T[k, :, :3, :3] - Tm[:, :3, :3]).max()))
        err["jacobian"] = max(err["jacobian"], float(np.abs(J[k] - Jm).max()))
    mass = r64.tree.frame_mass
    if hasattr(r64, "com") and mass is not None and float(mass.sum()) > 0:
        c = r64.com(q).numpy()
        err["com"] = max(float(np.abs(c[k] - ref.com(q[k].numpy())).max()) for k in range(n))
    return err


def _floating_sample(robot, n, g):
    """Random floating configurations: the joints uniform in their limits, the base anywhere in
    a 2 m cube with a uniformly random unit quaternion."""
    import torch

    t = robot.tree
    u = torch.rand(n, t.dof, generator=g, dtype=torch.float64)
    joints = torch.as_tensor(t.lower) + u * torch.as_tensor(t.upper - t.lower)
    xyz = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1
    quat = torch.randn(n, 4, generator=g, dtype=torch.float64)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    return torch.cat([xyz, quat, joints], -1)
