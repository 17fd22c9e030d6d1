"""Collision geometry of robots loaded from MJCF: MuJoCo's compiled geoms as difik shapes.

:mod:`difik.collision` (the sphere model, ``robot.collision``, ``min_distance``, the pairs) and
:mod:`difik.narrow` (coal on the convex hulls) read a URDF's ``<collision>`` elements; for a robot
with ``robot.source_format == "mjcf"`` (:func:`difik.mjcf.load`) they come here instead, through
the functions below. Everything is read from the model MuJoCo compiled (defaults, ``fromto``,
mesh scaling and re-centring are MuJoCo's own), in float64, meters.

What maps to what (one :class:`difik.shapes.Shape` per geom, ``origin = T_body_geom`` from
``geom_pos`` and ``geom_quat``, quaternions w first):

- ``box`` (``size`` = half sizes) -> ``Shape("box", (2 sx, 2 sy, 2 sz))``, full side lengths;
- ``sphere`` -> ``("sphere", (r,))``;
- ``capsule`` (``size = (r, half length)``, along z) -> ``("capsule", (r, 2 h))``;
- ``cylinder`` (the same) -> ``("cylinder", (r, 2 h))``;
- ``ellipsoid`` (``size`` = semi-axes) -> ``("ellipsoid", (a, b, c))``: the sphere fit covers a
  polyhedron that contains it (:func:`difik.shapes.ellipsoid_triangles`), coal measures it exactly;
- ``mesh`` (and an ``sdf`` geom that has a mesh) -> ``("trimesh", (digest,), data=triangles)``:
  the triangles of the convex hull MuJoCo collides (``mesh_graph``; the mesh's own faces where
  MuJoCo made no hull), in the geom frame (MuJoCo re-centres meshes; ``geom_pos``/``geom_quat``
  carry the offset). MuJoCo collides meshes as their convex hulls, and so does difik here.

Which geoms: those that take part in collisions, ``contype | conaffinity != 0`` (visual geoms,
``contype = conaffinity = 0``, are left out), and any geom named in an explicit
``<contact><pair>``. **Skipped**: planes and height fields (unbounded or terrain: a floor belongs
in a :class:`difik.World` as a half-space, not on the robot), and an ``sdf`` geom without a mesh.

Which bodies, and where (:func:`placements`): every body that is a frame of the robot is its own
anchor (identity); a body below the base that is not a frame (left out by ``ee=``) is held where
MuJoCo's ``qpos0`` puts it, rigidly on its nearest ancestor among the frames; bodies above the base
and in other branches of the world (the world body included) are held at ``qpos0`` rigidly on the
base, when the base is fixed to the world (bodies on their own free joints or mocap bodies, props
of a scene, are not part of the robot and are left out; so is everything outside the base's
subtree of a floating robot). ``moving``: a coordinate of ``q`` moves the anchor.

Pairs (:func:`rigid_groups`, :func:`adjacent_groups`, :func:`disabled_pairs`): bodies joined
without a joint of the robot (welded, or by joints that are not coordinates) form one rigid group;
groups joined by a joint are adjacent (both are skipped, as MuJoCo's own same-body and
parent-child filters do; difik skips a world child's pair with the world too). The MJCF's
counterpart of an SRDF's ``<disable_collisions>``: a body pair is disabled when it is
``<contact><exclude>``-d, or when no pair of their geoms is compatible (MuJoCo collides two geoms
only if ``(contype1 & conaffinity2) | (contype2 & conaffinity1)``), unless an explicit
``<contact><pair>`` joins two of their geoms. A pair that is checked is checked on all the
collision geoms of both bodies (a link pair is the unit of difik's pairs), which can only make its
distance smaller. MuJoCo's ``margin``/``gap`` and ``<option><flag>`` settings are simulation
settings and are not read.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidArgumentError, MJCFError
from .mjcf import _model_and_tree, _pose, model_names, mujoco_module
from .placement import group_ids
from .shapes import Placement, Shape

__all__ = ["adjacent_groups", "collision_geoms", "collision_shapes", "disabled_pairs",
           "is_mjcf_robot", "placements", "rigid_groups"]

# mjtGeom values (stable across MuJoCo versions)
_PLANE, _HFIELD, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH, _SDF = range(9)
_GEOM_NAMES = {_PLANE: "plane", _HFIELD: "hfield", _SPHERE: "sphere", _CAPSULE: "capsule",
               _ELLIPSOID: "ellipsoid", _CYLINDER: "cylinder", _BOX: "box", _MESH: "mesh",
               _SDF: "sdf"}
_FREE = 0
#: Compiled models of robots whose copies (``robot.to()``) no longer carry them.
_COMPILED: dict = {}


def is_mjcf_robot(robot) -> bool:
    """Whether ``robot`` was loaded from an MJCF (``robot.source_format == "mjcf"``)."""
    return getattr(robot, "source_format", "urdf") == "mjcf"


def _compiled(robot):
    """``(mujoco.MjModel, difik.mjcf.MJCFTree)`` of an MJCF robot: the ones :func:`difik.mjcf.load`
    kept, else those kept for an earlier copy of the same robot, else compiled again from
    ``robot.urdf_path`` / ``robot.urdf``."""
    if not is_mjcf_robot(robot):
        raise InvalidArgumentError(f"robot {robot.name!r} was not loaded from an MJCF "
                                   f"(source_format={getattr(robot, 'source_format', None)!r})")
    key = (robot.fingerprint, robot.urdf_path, hashlib.sha256(robot.urdf.encode()).hexdigest())
    cached = robot.data.memo.get("mjcf")
    if cached is not None:
        if len(_COMPILED) > 64:
            _COMPILED.clear()
        _COMPILED[key] = cached
        return cached
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit
    if not robot.urdf_path and not robot.urdf:
        raise InvalidArgumentError(
            f"robot {robot.name!r} came from a compiled mujoco.MjModel and this copy no longer "
            "holds it, so its geoms cannot be read: ask for robot.collision on the robot "
            "difik.load() returned (copies from robot.to() then reuse it), or load the MJCF from "
            "its file or text")
    out = _model_and_tree(robot)
    _COMPILED[key] = out
    return out


@dataclass
class _Bodies:
    """The bodies of an MJCF robot with their anchors (see the module docstring)."""

    model: object
    mt: object
    names: object
    included: list  # MuJoCo body ids, in id order
    anchor: dict  # body id -> frame name
    T: dict  # body id -> T_anchor_body (4x4)
    moving: dict  # body id -> bool
    geoms: dict = field(default_factory=dict)  # body id -> collision geom ids


def _bodies(robot) -> _Bodies:
    hit = robot.data.memo.get("mjcf_bodies")
    if hit is not None:
        return hit
    mujoco = mujoco_module()
    model, mt = _compiled(robot)
    names = model_names(model)
    t = robot.tree
    nb = int(model.nbody)
    parent = np.asarray(model.body_parentid, dtype=np.int64)
    loose = np.asarray(model.body_mocapid, dtype=np.int64) >= 0  # moves on its own
    for j in range(int(model.njnt)):
        if int(model.jnt_type[j]) == _FREE:
            loose[int(model.jnt_bodyid[j])] = True
    frame_of = {int(i): t.frame_names[f] for f, (k, i) in
                enumerate(zip(mt.frame_kind, mt.frame_id)) if k == "body"}
    base = int(mt.base_body)

    def loose_between(b, top):  # a free joint or mocap on the way from b up to top (excluded)
        while b != top and b >= 0:
            if loose[b]:
                return True
            b = int(parent[b]) if b != 0 else -1
        return b != top

    base_fixed = base == 0 or not (loose_between(base, 0) or loose[base])
    if mt.floating:
        base_fixed = False
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # at qpos0
    X = np.zeros((nb, 4, 4))
    X[:, 3, 3] = 1.0
    X[:, :3, :3] = np.asarray(data.xmat, dtype=np.float64).reshape(nb, 3, 3)
    X[:, :3, 3] = np.asarray(data.xpos, dtype=np.float64)
    frame_index = {f: i for i, f in enumerate(t.frame_names)}
    included, anchor, T, moving = [], {}, {}, {}
    for b in range(nb):
        if b in frame_of:
            a = b
        elif not loose_between(b, base):  # below the base: on its nearest frame ancestor
            a = int(parent[b])
            while a not in frame_of:
                a = int(parent[a])
        elif base_fixed and not loose_between(b, 0):
            a = base  # above the base, or in another branch of the world
        else:
            continue
        included.append(b)
        anchor[b] = frame_of[a]
        T[b] = np.eye(4) if a == b else np.linalg.inv(X[a]) @ X[b]
        moving[b] = int(t.frame_joint[frame_index[frame_of[a]]]) >= 0
    out = _Bodies(model, mt, names, included, anchor, T, moving)
    inc = set(included)
    explicit = set(np.asarray(model.pair_geom1, dtype=np.int64).tolist()) | set(
        np.asarray(model.pair_geom2, dtype=np.int64).tolist()) if int(model.npair) else set()
    for g in range(int(model.ngeom)):
        b = int(model.geom_bodyid[g])
        if b not in inc:
            continue
        if not (int(model.geom_contype[g]) | int(model.geom_conaffinity[g])) and g not in explicit:
            continue  # visual only
        out.geoms.setdefault(b, []).append(g)
    robot.data.memo["mjcf_bodies"] = out
    return out


def _hull_triangles(model, mesh: int) -> np.ndarray:
    """``(n, 3, 3)`` float64 triangles of mesh ``mesh``'s convex hull (MuJoCo's ``mesh_graph``:
    ``[numvert, numface, vert_edgeadr, vert_globalid, edge_localid, face_globalid]``), or of the
    mesh's faces where MuJoCo made no hull."""
    adr, num = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
    V = np.asarray(model.mesh_vert[adr:adr + num], dtype=np.float64)
    g = int(model.mesh_graphadr[mesh])
    if g >= 0:
        graph = np.asarray(model.mesh_graph)
        nv, nf = int(graph[g]), int(graph[g + 1])
        start = g + 2 + 3 * nv + 3 * nf
        F = graph[start:start + 3 * nf].reshape(nf, 3).astype(np.int64)
        if nf and F.min() >= 0 and F.max() < num:
            return V[F]
    fa, fn = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
    F = np.asarray(model.mesh_face[fa:fa + fn], dtype=np.int64)
    return V[F] if len(F) else np.zeros((0, 3, 3))


def _geom_shape(model, names, g: int) -> Shape | None:
    """The :class:`Shape` of geom ``g`` in its body's frame, or None (skipped: plane, hfield, an
    sdf without a mesh)."""
    typ = int(model.geom_type[g])
    T = _pose(model.geom_pos[g], model.geom_quat[g])
    s = [float(v) for v in model.geom_size[g]]
    if typ == _BOX:
        return Shape("box", (2 * s[0], 2 * s[1], 2 * s[2]), T)
    if typ == _SPHERE:
        return Shape("sphere", (s[0],), T)
    if typ in (_CAPSULE, _CYLINDER):
        return Shape("capsule" if typ == _CAPSULE else "cylinder", (s[0], 2 * s[1]), T)
    if typ == _ELLIPSOID:
        return Shape("ellipsoid", (s[0], s[1], s[2]), T)
    if typ in (_MESH, _SDF):
        mesh = int(model.geom_dataid[g])
        if mesh < 0:
            if typ == _SDF:
                return None
            raise MJCFError(f"mesh geom {_geom_desc(model, names, g)} has no mesh asset")
        tris = _hull_triangles(model, mesh)
        tris.setflags(write=False)
        digest = hashlib.sha256(np.ascontiguousarray(tris).tobytes()).hexdigest()[:32]
        return Shape("trimesh", (digest,), T, data=tris)
    if typ in (_PLANE, _HFIELD):
        return None
    raise MJCFError(f"geom {_geom_desc(model, names, g)} has type {typ} "
                    f"({_GEOM_NAMES.get(typ, 'unknown')}), which difik does not read; it reads "
                    "box, sphere, capsule, cylinder, ellipsoid and mesh geoms (planes and height "
                    "fields are skipped)")


def _geom_desc(model, names, g: int) -> str:
    mujoco = mujoco_module()
    nm = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    return f"{nm!r}" if nm else f"#{g} of body {names.body[int(model.geom_bodyid[g])]!r}"


def collision_geoms(robot) -> dict[str, list[int]]:
    """MuJoCo geom ids behind :func:`collision_shapes`, per body name (the same order; skipped
    geoms left out), for checks against MuJoCo (``mujoco.mj_geomDistance``)."""
    bd = _bodies(robot)
    out = {}
    for b in bd.included:
        ids = [g for g in bd.geoms.get(b, []) if _shape_cached(robot, bd, g) is not None]
        if ids:
            out[bd.names.body[b]] = ids
    return out


def _shape_cached(robot, bd, g):
    cache = robot.data.memo.setdefault("mjcf_shapes", {})
    if g not in cache:
        cache[g] = _geom_shape(bd.model, bd.names, g)
    return cache[g]


def collision_shapes(robot) -> dict[str, list[Shape]]:
    """Every collision body's shapes, ``{body name: [Shape]}`` in the body's frame [m] (bodies
    without collision geoms are left out; see the module docstring for the mapping).

    Raises:
        InvalidArgumentError: ``robot`` is not an MJCF robot, or its compiled model is gone.
        MJCFError: a geom type difik does not read.
    """
    bd = _bodies(robot)
    return {name: [_shape_cached(robot, bd, g) for g in ids]
            for name, ids in collision_geoms(robot).items()}


def placements(robot) -> dict:
    """Every included body's :class:`difik.shapes.Placement` (anchor frame, ``T_anchor_body``
    4x4, whether a coordinate moves it); see the module docstring."""

    bd = _bodies(robot)
    return {bd.names.body[b]: Placement(bd.anchor[b], bd.T[b], bd.moving[b])
            for b in bd.included}


def rigid_groups(robot) -> dict[str, int]:
    """``{body name: group id}``: bodies that no coordinate moves relative to each other share a
    group (joined to their parent by no joint of the robot's tree)."""
    bd = _bodies(robot)
    model = bd.model
    inc = set(bd.included)
    tree_joints = {int(j) for j in bd.mt.joint_ids}
    parent = {b: int(model.body_parentid[b]) for b in bd.included}
    joins = [(b, parent[b]) for b in bd.included
             if b != 0 and parent[b] in inc and not _robot_joints(model, b, tree_joints)]
    ids = group_ids(list(bd.included), joins)
    return {bd.names.body[b]: ids[b] for b in bd.included}


def _robot_joints(model, b: int, tree_joints: set) -> list[int]:
    adr, num = int(model.body_jntadr[b]), int(model.body_jntnum[b])
    return [j for j in range(adr, adr + num) if j in tree_joints] if adr >= 0 else []


def adjacent_groups(robot, groups: dict[str, int]) -> set[tuple[int, int]]:
    """``{(g1, g2)}`` (``g1 < g2``) of :func:`rigid_groups` ids joined by a joint of the robot."""
    bd = _bodies(robot)
    model = bd.model
    inc = set(bd.included)
    tree_joints = {int(j) for j in bd.mt.joint_ids}
    out = set()
    for b in bd.included:
        p = int(model.body_parentid[b])
        if b != 0 and p in inc and _robot_joints(model, b, tree_joints):
            a, c = groups[bd.names.body[p]], groups[bd.names.body[b]]
            if a != c:
                out.add((min(a, c), max(a, c)))
    return out


def disabled_pairs(robot) -> list[tuple[str, str]]:
    """The collision-body pairs MuJoCo never collides (the MJCF's counterpart of an SRDF's
    disabled pairs): ``<contact><exclude body1= body2=/>``, or no geom pair with compatible
    ``contype``/``conaffinity``, unless an explicit ``<contact><pair>`` joins them."""
    bd = _bodies(robot)
    model = bd.model
    geoms = collision_geoms(robot)
    body_id = {bd.names.body[b]: b for b in bd.included}
    sig = np.asarray(model.exclude_signature, dtype=np.int64) if int(model.nexclude) else []
    excluded = {frozenset((int(s) >> 16, int(s) & 0xFFFF)) for s in sig}
    explicit = {frozenset((int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])))
                for g1, g2 in zip(np.asarray(model.pair_geom1), np.asarray(model.pair_geom2))
                } if int(model.npair) else set()
    ct = np.asarray(model.geom_contype, dtype=np.int64)
    ca = np.asarray(model.geom_conaffinity, dtype=np.int64)
    names = list(geoms)
    out = []
    for i, a in enumerate(names):
        ga = np.array(geoms[a])
        for b in names[i + 1:]:
            pair = frozenset((body_id[a], body_id[b]))
            if pair in explicit:
                continue
            gb = np.array(geoms[b])
            compatible = ((ct[ga][:, None] & ca[gb][None]) | (ct[gb][None] & ca[ga][:, None]))
            if pair in excluded or not compatible.any():
                out.append((a, b))
    return out
