"""Collision spheres fitted to the URDF, self-collision pairs, and batched signed distances.

    model = robot.collision                      # fitted on first use, then kept
    model.links, model.centers["panda_link3"], model.radii["panda_link3"]
    X = model.sphere_positions(q)                # (*batch, S, 3) in the base frame [m]
    world = difik.World().add_box("table", center=(0.5, 0, -0.02), size=(1, 1, 0.04))
    d = difik.collision.min_distance(robot, q, world=world)            # (*batch,), autograd
    res = difik.collision.distances(robot, q, world=world)             # per pair, closest pair
    difik.collision.pairs(robot)                 # the self-collision pairs checked

**The model.** Every URDF link with ``<collision>`` elements (meshes: binary STL read directly,
``.dae``/``.obj``/others by coal's loader; boxes, cylinders, spheres, capsules) gets spheres in
its own frame, fitted by
:func:`difik.spheres.fit_spheres`: conservative (every triangle of its meshes, boxes and of the
prism circumscribed about each cylinder lies inside their union; URDF spheres are kept exactly),
and tight (at most ``max_spheres`` per link, each sticking out of the solid by about ``delta``,
the smallest tolerance that number allows; 10-25 mm on the Panda at 16 spheres). Mesh paths
resolve like the viewer's (:func:`difik.urdf.resolve_mesh_path`: ``package://`` against
example-robot-data, ``package_dirs``, the URDF's folder). A robot loaded from an MJCF gets
MuJoCo's compiled collision geoms instead, its bodies as links, and its ``<contact>`` filters
(``<exclude>``, contype/conaffinity) in place of an SRDF (:mod:`difik.mjcf_collision`).

**Posing.** A link that is one of ``robot.frames`` is posed by :meth:`difik.Robot.fk`. A link
difik does not pose (a Panda finger on the 7-dof chain, a link above the base, the other arm of a
chain robot) is held where its joints' zero, clamped into their limits, puts it, rigidly attached
to its nearest ancestor among the frames (or to the base); its spheres are stored in that
*anchor* frame. ``moving[link]`` says whether any coordinate moves it; links that none moves (the
base and what is fixed to it) are left out of world checks unless ``include_fixed_links=True``:
the robot stands on its table.

**Self-collision pairs** (:func:`self_pairs`, as MoveIt's setup assistant does): every pair of
links with geometry, minus *adjacent* links (links no coordinate moves relative to each other
form one rigid group, fixed joints and joints that are not coordinates alike; pairs within a
group and between groups joined by one joint are adjacent), minus the pairs the robot's SRDF
disables (``<disable_collisions link1= link2=/>``: found next to the URDF for example-robot-data
robots, or given as ``srdf=`` a path or the text), minus the pairs the sphere model finds never
in contact, or always in contact, over ``samples`` random configurations (uniform in the limits,
seeded).

**Distances** are signed [m], negative when the spheres overlap (penetration): for a pair of
links the smallest ``|c_i - c_j| - r_i - r_j`` over their spheres, for a link and an obstacle the
smallest signed distance of its sphere centres to the obstacle minus the radius
(:meth:`difik.World.signed_distance`: exact for boxes, spheres, capsules, half-spaces, point
clouds). Since the spheres contain the links, a distance is never larger than the meshes' own
while they do not touch, and a configuration with ``min_distance > 0`` is collision free (as far
as the collision meshes go). In penetration the depths differ in kind: the spheres give their
centre's depth plus the radius, coal each triangle's own penetration depth, which can be larger;
every contact is flagged all the same. All of it is batched over configurations, in the robot's
dtype and device, and differentiable in ``q`` (the gradient of a minimum is that of its smallest
term; norms have finite gradients at zero).

Measured on the Panda (16 spheres per link at most, 143 in all; 400 random configurations
against a table, a post and a ball; coal on the meshes as the reference): distances never above
coal's where coal is >= 0, median 17 mm below (the table: the bulge under ``panda_link1``;
8 mm against the post and the ball); every self-collision coal finds is flagged. Large links
(Talos, G1) get looser fits at 16 spheres (deltas near 30 mm): pass ``max_spheres=`` for more.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import mjcf_collision
from .errors import (CollisionFileNotFoundError, InputTypeError, InvalidArgumentError,
                     MissingCollisionGeometryError, UnknownLinkError, URDFParseError)
from .shapes import Shape, ellipsoid_triangles
from .spheres import (MAX_SPHERES, TOLERANCE, box_triangles, cylinder_triangles, fit_spheres,
                      transform_triangles)
from .urdf import (_mimic_of, origin_matrix, parse_urdf, resolve_mesh_path, resolve_source,
                   root_link, rpy_to_matrix)
from .world import World, dot3, norm

__all__ = ["CollisionModel", "Distances", "SelfPairs", "Shape", "check_request",
           "collision_shapes", "distances", "find_srdf", "fit_link", "min_distance", "pairs",
           "parse_srdf", "reach_bounds", "self_pairs", "World"]

#: Random configurations of the "always in contact" filter, and its seed.
PAIR_SAMPLES = 5000
#: Self pairs proven to stay farther apart than this at every configuration within the limits
#: are not checked [m] (:func:`reach_bounds`); clearance margins must stay below it.
PAIR_REACH = 0.25
PAIR_SEED = 0
#: Elements (configurations x sphere pairs) of one chunk of the self-distance pass.
SELF_CHUNK = 1 << 17
#: Sides of the prism that stands in for a URDF cylinder (it contains the cylinder).
CYLINDER_SIDES = 32


# --------------------------------------------------------------------------------------------
# The URDF's collision elements
# --------------------------------------------------------------------------------------------


def collision_shapes(urdf: str, urdf_dir=None, package_dirs=()) -> dict[str, list[Shape]]:
    """Every link's ``<collision>`` shapes (links without any are left out).

    Raises:
        CollisionFileNotFoundError: a mesh file that cannot be found (the message lists what
            was tried; pass ``package_dirs=`` or ``urdf_dir=``).
        URDFParseError: an unreadable URDF or an unknown geometry.
    """
    text = re.sub(r"^\s*<\?xml[^>]*\?>", "", urdf, count=1)
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise URDFParseError(f"could not parse the URDF: {exc}") from exc
    out: dict[str, list[Shape]] = {}
    for link in root.iter("link"):
        name = link.get("name")
        for col in link.findall("collision"):
            geom = col.find("geometry")
            if geom is None or len(geom) == 0:
                continue
            shape = _shape(name, geom[0], _origin(col.find("origin")), urdf_dir, package_dirs)
            out.setdefault(name, []).append(shape)
    return out


def _floats(text, n, what):
    try:
        v = [float(x) for x in (text or "").split()]
    except ValueError:
        v = []
    if len(v) != n:
        raise URDFParseError(f"{what} must be {n} numbers, got {text!r}")
    return v


def _origin(el) -> np.ndarray:
    T = np.eye(4)
    if el is not None:
        if el.get("rpy"):
            T[:3, :3] = rpy_to_matrix(_floats(el.get("rpy"), 3, "origin rpy"))
        if el.get("xyz"):
            T[:3, 3] = _floats(el.get("xyz"), 3, "origin xyz")
    return T


def _shape(link, g, origin, urdf_dir, package_dirs) -> Shape:
    what = f"link {link!r}: <collision><{g.tag}>"
    if g.tag == "mesh":
        filename = g.get("filename") or ""
        path = resolve_mesh_path(filename, urdf_dir, package_dirs)
        if path is None:
            raise CollisionFileNotFoundError(
                f"collision mesh of link {link!r}", filename,
                hint="; pass package_dirs= (folders holding the package) or urdf_dir= (the "
                     "URDF's folder) to difik.collision.CollisionModel")
        scale = _floats(g.get("scale"), 3, f"{what} scale") if g.get("scale") else [1.0] * 3
        return Shape("mesh", (str(path), *scale), origin)
    if g.tag == "box":
        return Shape("box", tuple(_floats(g.get("size"), 3, f"{what} size")), origin)
    if g.tag in ("cylinder", "capsule"):
        r = _floats(g.get("radius"), 1, f"{what} radius")[0]
        h = _floats(g.get("length"), 1, f"{what} length")[0]
        return Shape(g.tag, (r, h), origin)
    if g.tag == "sphere":
        return Shape("sphere", (_floats(g.get("radius"), 1, f"{what} radius")[0],), origin)
    raise URDFParseError(f"{what} is not a geometry difik reads; it reads mesh, box, cylinder, "
                         "sphere and capsule")


@functools.lru_cache(maxsize=256)
def mesh_triangles(path: str, sx: float = 1.0, sy: float = 1.0, sz: float = 1.0) -> np.ndarray:
    """``(n, 3, 3)`` triangles of a mesh file, scaled: binary STL read directly, everything else
    (``.dae``, ``.obj``, ASCII STL...) by coal's loader, the one Pinocchio uses. Read-only
    (cached)."""
    scale = np.array([sx, sy, sz], dtype=np.float64)
    P = _binary_stl(path)
    if P is None:
        import coal

        bvh = coal.MeshLoader().load(path, scale)
        V = np.asarray(bvh.vertices(), dtype=np.float64)
        idx = np.array([[t[0], t[1], t[2]] for t in (bvh.tri_indices(i) for i in
                                                     range(bvh.num_tris))], dtype=np.int64)
        P = V[idx] if len(idx) else np.zeros((0, 3, 3))
    else:
        P = P * scale
    P.setflags(write=False)
    return P


def _binary_stl(path: str) -> np.ndarray | None:
    """The triangles of a binary STL file (80-byte header, a uint32 count, then 50 bytes per
    triangle: normal and three vertices as float32, a uint16), or None if it is not one."""
    p = Path(path)
    if p.suffix.lower() != ".stl":
        return None
    data = p.read_bytes()
    if len(data) < 84:
        return None
    n = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
    if len(data) != 84 + 50 * n:
        return None  # ASCII STL (or something else)
    rec = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    return np.frombuffer(data, dtype=rec, count=n, offset=84)["v"].astype(np.float64)


def shape_triangles(shape: Shape) -> np.ndarray:
    """The triangles of a mesh, box, cylinder (as its circumscribed prism), ellipsoid (as a
    polyhedron that contains it, :func:`difik.shapes.ellipsoid_triangles`) or trimesh (its own) in
    the link frame (spheres and capsules have none: they are covered exactly by spheres)."""
    if shape.kind == "mesh":
        P = mesh_triangles(*shape.params)
    elif shape.kind == "box":
        P = box_triangles(shape.params)
    elif shape.kind == "cylinder":
        P = cylinder_triangles(*shape.params, sides=CYLINDER_SIDES)
    elif shape.kind == "ellipsoid":
        P = ellipsoid_triangles(shape.params)
    elif shape.kind == "trimesh":
        P = shape.data
    else:
        return np.zeros((0, 3, 3))
    return transform_triangles(P, shape.origin)


def _exact_spheres(shape: Shape, tolerance: float):
    """Spheres for a URDF sphere (itself) or capsule (balls of the capsule's radius plus
    ``tolerance`` on its axis, close enough that their union contains it)."""
    if shape.kind == "sphere":
        return shape.origin[None, :3, 3].copy(), np.array([shape.params[0]])
    if shape.kind == "capsule":
        r, h = shape.params
        # balls of radius R = r + eps on the axis every s contain the capsule when the
        # circle of radius r fits in the lens: (s / 2)^2 + r^2 <= R^2
        R = r + min(tolerance, max(0.25 * r, 0.1 * tolerance))
        s = 2 * math.sqrt(R * R - r * r)
        n = max(1, math.ceil(h / s)) + 1
        z = np.linspace(-h / 2, h / 2, n)
        pts = np.stack([np.zeros(n), np.zeros(n), z], 1)
        return pts @ shape.origin[:3, :3].T + shape.origin[:3, 3], np.full(n, R)
    return np.zeros((0, 3)), np.zeros(0)


_FITS: dict = {}


def fit_link(shapes: list[Shape], tolerance: float = TOLERANCE,
             max_spheres: int = MAX_SPHERES) -> tuple[np.ndarray, np.ndarray]:
    """Spheres ``(k, 3)`` centres and ``(k,)`` radii [m] in the link frame covering every shape
    of a link: one :func:`~difik.spheres.fit_spheres` over all its triangles, plus the exact
    spheres of its URDF spheres and capsules. Cached by the shapes' content."""
    key = (tuple(s.key() for s in shapes), float(tolerance), int(max_spheres))
    hit = _FITS.get(key)
    if hit is None:
        tris = [shape_triangles(s) for s in shapes]
        tris = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
        c, r, _ = fit_spheres(tris, tolerance, max_spheres)
        for s in shapes:
            ce, re_ = _exact_spheres(s, tolerance)
            c, r = np.concatenate([c, ce]), np.concatenate([r, re_])
        hit = (c, r)
        _FITS[key] = hit
    return hit[0].copy(), hit[1].copy()


# --------------------------------------------------------------------------------------------
# Where every link sits
# --------------------------------------------------------------------------------------------


def _joint_motion(j, value: float) -> np.ndarray:
    T = np.eye(4)
    axis = np.asarray(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=np.float64)
    axis = axis / max(np.linalg.norm(axis), 1e-300)
    if j.type in ("revolute", "continuous"):
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(value) * K + (1 - math.cos(value)) * K @ K
    elif j.type == "prismatic":
        T[:3, 3] = value * axis
    return T


def _reference_value(j, values: dict) -> float:
    """0 clamped into the joint's limits; a mimic joint follows its master's value."""
    m = _mimic_of(j)
    if m is not None and m[0] in values:
        return m[1] * values[m[0]] + m[2]
    if j.type not in ("revolute", "prismatic"):  # fixed, continuous (and floating, planar)
        return 0.0
    lim = j.limit
    lo = getattr(lim, "lower", None) if lim is not None else None
    hi = getattr(lim, "upper", None) if lim is not None else None
    v = 0.0
    if lo is not None and hi is not None and lo <= hi and not (lo == 0 and hi == 0):
        v = min(max(v, float(lo)), float(hi))
    return v


@dataclass(frozen=True, eq=False)
class Placement:
    """Where a link sits: rigidly on ``anchor`` (one of ``robot.frames``) at ``T_anchor_link``;
    ``moving`` if a coordinate moves the anchor."""

    anchor: str
    T_anchor_link: np.ndarray = field(repr=False)
    moving: bool


def placements(robot) -> dict[str, Placement]:
    """Every URDF link's :class:`Placement` (links not among ``robot.frames`` held at their
    joints' zero, clamped into the limits; an MJCF robot's bodies:
    :func:`difik.mjcf_collision.placements`)."""
    if getattr(robot, "source_format", "urdf") == "mjcf":
        return mjcf_collision.placements(robot)
    model = parse_urdf(robot.urdf)
    parent_joint = {j.child: j for j in model.joints}
    children: dict[str, list] = {}
    for j in model.joints:
        children.setdefault(j.parent, []).append(j)
    # T_root_link at the reference values, depth first (masters of mimic joints may come later:
    # two passes settle them)
    values: dict[str, float] = {}
    for _ in range(2):
        T_root = {}
        stack = [(root_link(model), np.eye(4))]
        while stack:
            link, T = stack.pop()
            T_root[link] = T
            for j in children.get(link, []):
                v = _reference_value(j, values)
                values[j.name] = v
                stack.append((j.child, T @ origin_matrix(j.origin) @ _joint_motion(j, v)))
    frames = set(robot.frames)
    t = robot.tree
    moving_frame = {f: int(t.frame_joint[i]) >= 0 for i, f in enumerate(t.frame_names)}
    out = {}
    for link in T_root:
        a = link
        while a not in frames and a in parent_joint:
            a = parent_joint[a].parent
        if a not in frames:  # above the base, or in another branch: rigid with the base
            a = robot.base
        T = np.linalg.inv(T_root[a]) @ T_root[link]
        out[link] = Placement(a, T, moving_frame[a])
    return out


def rigid_groups(robot) -> dict[str, int]:
    """Links that no coordinate moves relative to each other share a group id: joined by fixed
    joints, or by joints that are not coordinates of ``robot`` (nor mimic joints of them)."""
    if getattr(robot, "source_format", "urdf") == "mjcf":
        return mjcf_collision.rigid_groups(robot)
    model = parse_urdf(robot.urdf)
    moving = set(robot.tree.joint_names)
    group = {link.name: link.name for link in model.links}

    def find(a):
        while group[a] != a:
            group[a] = group[group[a]]
            a = group[a]
        return a

    for j in model.joints:
        if j.name not in moving:
            group[find(j.child)] = find(j.parent)
    ids: dict[str, int] = {}
    return {link.name: ids.setdefault(find(link.name), len(ids)) for link in model.links}


def _adjacent_groups(robot, groups) -> set[tuple[int, int]]:
    if getattr(robot, "source_format", "urdf") == "mjcf":
        return mjcf_collision.adjacent_groups(robot, groups)
    model = parse_urdf(robot.urdf)
    out = set()
    for j in model.joints:
        a, b = groups[j.parent], groups[j.child]
        if a != b:
            out.add((min(a, b), max(a, b)))
    return out


def _urdf_path(robot) -> Path | None:
    """The URDF file ``robot`` was loaded from (``robot.urdf_path``, or the file its name finds
    when that holds the same text)."""
    path = getattr(robot, "urdf_path", None)
    if path:
        return Path(path)
    try:
        src = resolve_source(robot.name)
    except Exception:  # not a known name or path: the folder is unknown
        return None
    return Path(src.path) if src.path and src.text == robot.urdf else None


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


class CollisionModel:
    """Collision spheres of a robot's links (see the module docstring). Usually
    ``robot.collision``; build one directly for other settings.

    Args:
        robot: a :class:`difik.Robot`; tensors follow its dtype and device.
        tolerance: the smallest ``delta`` the fit tries [m] (how far spheres may stick out).
        max_spheres: at most this many spheres per link (URDF spheres and capsules add theirs).
        package_dirs: extra folders holding ``package://`` packages.
        urdf_dir: the URDF's folder, for relative mesh paths (default: found for robots loaded
            by name or path).

    Attributes:
        links: the links with geometry (``robot.frames`` order first, then URDF order).
        centers, radii: per link, ``(n, 3)`` sphere centres in the link's own frame [m] and
            ``(n,)`` radii [m] (tensors in the robot's dtype/device).
        anchor: per link, the frame of ``robot.frames`` that poses it (itself when it is one).
        moving: per link, whether a coordinate moves it.
        sphere_link: ``(S,)`` index into ``links`` of every sphere; ``sphere_radius (S,)``.
        anchor_frames: the frames ``sphere_positions`` asks ``robot.fk`` for;
            ``sphere_anchor (S,)`` indexes them and ``sphere_local (S, 3)`` is each centre in its
            anchor's frame (for other backends, e.g. a symbolic FK).
    """

    def __init__(self, robot, *, tolerance: float = TOLERANCE, max_spheres: int = MAX_SPHERES,
                 package_dirs=(), urdf_dir=None):
        if not (isinstance(tolerance, (int, float)) and tolerance > 0):
            raise InvalidArgumentError(f"tolerance must be a length > 0 [m], got {tolerance!r}")
        if isinstance(max_spheres, bool) or not isinstance(max_spheres, int) or max_spheres < 1:
            raise InvalidArgumentError(f"max_spheres must be an int >= 1, got {max_spheres!r}")
        self.robot = robot
        self.tolerance = float(tolerance)
        self.max_spheres = int(max_spheres)
        path = _urdf_path(robot)
        if urdf_dir is None and path is not None:
            urdf_dir = path.parent
        self.urdf_path = path
        if getattr(robot, "source_format", "urdf") == "mjcf":  # MuJoCo's compiled geoms
            self.shapes = mjcf_collision.collision_shapes(robot)
        else:
            self.shapes = collision_shapes(robot.urdf, urdf_dir, tuple(package_dirs))
        place = placements(robot)
        order = [f for f in robot.frames if f in self.shapes]
        order += [name for name in self.shapes if name not in order and name in place]
        fits = {name: fit_link(self.shapes[name], tolerance, max_spheres) for name in order}
        order = [name for name in order if len(fits[name][1])]  # (an empty mesh has none)
        self.links: list[str] = order
        self.placement = {name: place[name] for name in order}
        self.anchor = {name: place[name].anchor for name in order}
        self.moving = {name: place[name].moving for name in order}
        self.anchor_frames: list[str] = list(dict.fromkeys(self.anchor[n] for n in order))
        kw = dict(dtype=robot.dtype, device=robot.device)
        self.centers, self.radii = {}, {}
        local, rad, link_of, anchor_of = [], [], [], []
        for i, name in enumerate(order):
            c, r = fits[name]
            self.centers[name] = torch.as_tensor(c, **kw)
            self.radii[name] = torch.as_tensor(r, **kw)
            T = self.placement[name].T_anchor_link
            local.append(c @ T[:3, :3].T + T[:3, 3])
            rad.append(r)
            link_of += [i] * len(r)
            anchor_of += [self.anchor_frames.index(self.anchor[name])] * len(r)
        self._local_np = np.concatenate(local) if local else np.zeros((0, 3))
        self.sphere_local = torch.as_tensor(self._local_np, **kw)
        self.sphere_radius = torch.as_tensor(np.concatenate(rad) if rad else np.zeros(0), **kw)
        self.sphere_link = torch.as_tensor(link_of, dtype=torch.long, device=robot.device)
        self.sphere_anchor = torch.as_tensor(anchor_of, dtype=torch.long, device=robot.device)
        # (4 A, S): sphere s's homogeneous local centre in the rows of its anchor, so that one
        # matrix product poses every sphere (X^T = [T_a[:3, :]]_a @ lift)
        lift = np.zeros((4 * len(self.anchor_frames), len(anchor_of)))
        for s, a in enumerate(anchor_of):
            lift[4 * a:4 * a + 3, s] = self._local_np[s]
            lift[4 * a + 3, s] = 1.0
        self._lift = torch.as_tensor(lift, **kw)
        self._plans: dict = {}
        self._pairs: dict = {}
        #: links a coordinate moves that have a ``<visual>`` but no ``<collision>`` element: the
        #: URDF declares them collision-free, so no pair checks them (sensors, displays, cables)
        self.uncovered: list[str] = _visual_only(robot, place)

    def __repr__(self) -> str:
        return (f"CollisionModel({self.robot.name!r}, {len(self.links)} links, "
                f"{self.num_spheres} spheres)")

    @property
    def num_spheres(self) -> int:
        return int(self.sphere_radius.shape[0])

    def link_index(self, link: str) -> int:
        try:
            return self.links.index(link)
        except ValueError:
            raise UnknownLinkError(link, self.links, what="collision link") from None

    # ------------------------------------------------------------------ posing

    def sphere_positions(self, q) -> torch.Tensor:
        """Sphere centres in the base frame: ``q (*batch, dof)`` -> ``(*batch, S, 3)`` [m]
        (through ``robot.fk`` of ``anchor_frames``; differentiable in ``q``)."""
        q = self.robot.as_q(q)
        if self.num_spheres == 0:
            return q.new_zeros(*q.shape[:-1], 0, 3)
        T = self.robot.fk(q, frame=self.anchor_frames)  # (*batch, A, 4, 4)
        top = T[..., :3, :].transpose(-3, -2).reshape(*T.shape[:-3], 3, 4 * T.shape[-3])
        return (top @ self._lift).transpose(-1, -2)  # (*batch, S, 3)

    # ------------------------------------------------------------------ pair plans

    def _self_plan(self, pairs: tuple) -> list["_PairBlock"]:
        """The sphere pairs of link ``pairs`` in padded blocks (:class:`_PairBlock`): each pair
        goes to the group of whichever of its links is in more pairs, and groups with similar
        numbers of partners share a block (at most twice as many as the fewest)."""
        key = ("self", pairs)
        plan = self._plans.get(key)
        if plan is None:
            link = self.sphere_link.cpu().numpy()
            r = self.sphere_radius.cpu().double().numpy()
            spheres = [np.flatnonzero(link == i) for i in range(len(self.links))]
            ends = [(self.link_index(a), self.link_index(b)) for a, b in pairs]
            degree = np.bincount(np.array(ends, dtype=np.int64).reshape(-1),
                                 minlength=len(self.links)) if ends else []
            by_link: dict[int, list] = {}
            for p, (a, b) in enumerate(ends):
                a, b = (a, b) if degree[a] >= degree[b] else (b, a)
                by_link.setdefault(a, []).append((p, b))
            groups = sorted(by_link.items(), key=lambda g: -len(g[1]))
            plan, start = [], 0
            while start < len(groups):
                stop = start + 1
                while stop < len(groups) and 2 * len(groups[stop][1]) >= len(groups[start][1]):
                    stop += 1
                plan.append(_PairBlock(groups[start:stop], spheres, r, len(pairs),
                                       self.robot.dtype, self.robot.device))
                start = stop
            self._plans[key] = plan
        return plan

    def _world_plan(self, include_fixed_links: bool):
        """The checked links, their spheres ``W (M,)`` and ``pad (L, K)`` indexing ``W`` per link
        (``M`` = the +inf slot)."""
        key = ("world", bool(include_fixed_links))
        plan = self._plans.get(key)
        if plan is None:
            checked = [n for n in self.links if include_fixed_links or self.moving[n]]
            link = self.sphere_link.cpu().numpy()
            W = np.concatenate([np.flatnonzero(link == self.link_index(n)) for n in checked]
                               ) if checked else np.zeros(0, np.int64)
            seg = np.concatenate([np.full(int((link == self.link_index(n)).sum()), k)
                                  for k, n in enumerate(checked)]) if checked else W
            dev = self.robot.device
            Wt = torch.as_tensor(W, dtype=torch.long, device=dev)
            plan = (checked, Wt, self.sphere_radius[Wt], _pad_index(seg, len(checked), dev))
            self._plans[key] = plan
        return plan

    def self_sphere_pairs(self, pairs=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sphere pairs behind link ``pairs`` (default :func:`pairs` of the robot):
        ``I, J (N,)`` sphere indices and ``pair (N,)`` the index of their link pair."""
        pairs = tuple(self.robot_pairs() if pairs is None else _check_pairs(self, pairs))
        link = self.sphere_link.cpu().numpy()
        I, J, seg = [], [], []
        for p, (a, b) in enumerate(pairs):
            ia = np.flatnonzero(link == self.link_index(a))
            ib = np.flatnonzero(link == self.link_index(b))
            I.append(np.repeat(ia, len(ib)))
            J.append(np.tile(ib, len(ia)))
            seg.append(np.full(len(ia) * len(ib), p))
        cat = (lambda x: np.concatenate(x) if x else np.zeros(0, dtype=np.int64))
        return cat(I), cat(J), cat(seg)

    def robot_pairs(self) -> list[tuple[str, str]]:
        """The default self-collision pairs (:func:`pairs` with its defaults)."""
        return self_pairs(self.robot).pairs

    # ------------------------------------------------------------------ distances

    def _self_values(self, X, pairs: tuple):
        """``X (*batch, S, 3)`` -> ``(*batch, P)``: per link pair, the smallest
        ``|c_i - c_j| - r_i - r_j`` over its sphere pairs.

        The closest sphere pair of every link pair is found without autograd, from
        ``|c_i - c_j|^2 = |c_i|^2 + |c_j|^2 - 2 c_i.c_j`` (batched matrix products over blocks
        of pairs sharing a link, :class:`_PairBlock`; in chunks that stay small, since large
        temporaries cost page faults), and its distance is then computed directly, with
        autograd: the exact value, and the gradient of a minimum is its smallest term's."""
        P = len(pairs)
        batch = X.shape[:-2]
        Xf = X.reshape(-1, X.shape[-2], 3)
        B = Xf.shape[0]
        si = torch.zeros(B, P + 1, dtype=torch.long, device=X.device)  # (+ a spare column)
        sj = torch.zeros_like(si)
        with torch.no_grad():
            x = Xf.detach()
            sq = dot3(x, x)
            for block in self._self_plan(pairs):
                rows = max(1, SELF_CHUNK // block.rsum.numel())
                for s in range(0, B, rows):
                    block.closest(x[s:s + rows], sq[s:s + rows], si[s:s + rows], sj[s:s + rows])
        si, sj = si[:, :P], sj[:, :P]
        r = self.sphere_radius
        xi = Xf.gather(1, si[..., None].expand(-1, -1, 3))
        xj = Xf.gather(1, sj[..., None].expand(-1, -1, 3))
        return (norm(xi - xj) - r[si] - r[sj]).reshape(*batch, P)

    def _world_values(self, X, world: World, include_fixed_links: bool):
        checked, W, r, pad = self._world_plan(include_fixed_links)
        sd = world.signed_distance(X.index_select(-2, W)) - r[:, None]  # (*batch, M, O)
        per_link = _segment_min(sd.transpose(-1, -2), pad)  # (*batch, O, L)
        pairs = [(n, o) for o in world.names for n in checked]
        return per_link.reshape(*per_link.shape[:-2], -1), pairs


class _PairBlock:
    """Sphere pairs of ``G`` groups of link pairs that share a link, padded into one batched
    matrix product.

    ``own (G, NA)``: each group's link's spheres; ``other (G, M * N)``: its ``M`` partner links'
    spheres, each partner padded to ``N`` (padding repeats a sphere); ``rsum (G, M * N, NA)``:
    radii sums, ``-inf`` wherever either side is padding (its distance is then +inf);
    ``out (G, M)``: each slot's place among the pairs (the spare column ``P`` for padding)."""

    def __init__(self, groups, spheres, r, P, dtype, device):
        G = len(groups)
        NA = max(len(spheres[a]) for a, _ in groups)
        M = max(len(ps) for _, ps in groups)
        N = max(len(spheres[b]) for _, ps in groups for _, b in ps)
        own = np.zeros((G, NA), dtype=np.int64)
        other = np.zeros((G, M, N), dtype=np.int64)
        rsum = np.full((G, M, N, NA), -np.inf)
        out = np.full((G, M), P, dtype=np.int64)
        for g, (a, partners) in enumerate(groups):
            ia = spheres[a]
            own[g] = np.resize(ia, NA)
            for k, (p, b) in enumerate(partners):
                ib = spheres[b]
                other[g, k] = np.resize(ib, N)
                rsum[g, k, :len(ib), :len(ia)] = r[ib][:, None] + r[ia][None]
                out[g, k] = p
        self.own = torch.as_tensor(own, device=device)
        self.other = torch.as_tensor(other.reshape(G, M * N), device=device)
        self.rsum = torch.as_tensor(rsum.reshape(G, M * N, NA), dtype=dtype, device=device)
        self.out = torch.as_tensor(out, device=device)
        self.N = N
        self.g_idx = torch.arange(G, device=device)[:, None]
        self.m_idx = torch.arange(M, device=device) * N

    def closest(self, x, sq, si, sj):
        """For configurations ``x (c, S, 3)`` (``sq = |x|^2``), write each link pair's closest
        sphere pair into ``si, sj (c, P + 1)``."""
        G, NA = self.own.shape
        MN, N = self.other.shape[1], self.N
        c = x.shape[0]
        own, other = self.own.reshape(-1), self.other.reshape(-1)
        xa = x.index_select(1, own).reshape(c * G, NA, 3)
        xb = x.index_select(1, other).reshape(c * G, MN, 3)
        d2 = torch.baddbmm(sq.index_select(1, other).reshape(c * G, MN, 1)
                           + sq.index_select(1, own).reshape(c * G, 1, NA),
                           xb, xa.transpose(1, 2), alpha=-2.0)  # (c G, M N, NA)
        d = d2.clamp_min_(0).sqrt_().view(c, G, MN, NA).sub_(self.rsum)
        k = d.view(c, G, MN // N, N * NA).argmin(-1)  # (c, G, M) (argmin: min(dim) is slow)
        # the slot's partner sphere is k // NA of its N, its own sphere k % NA
        slots = self.out.reshape(1, -1).expand(c, -1)
        si.scatter_(1, slots, self.own[self.g_idx, k % NA].reshape(c, -1))
        sj.scatter_(1, slots, self.other[self.g_idx, self.m_idx + k // NA].reshape(c, -1))


def _pad_index(seg: np.ndarray, n_groups: int, device) -> torch.Tensor:
    """``(n_groups, K)`` indices of the members of each group (``seg`` gives each member's
    group), padded with ``len(seg)``, the slot of +inf."""
    counts = np.bincount(seg, minlength=n_groups) if len(seg) else np.zeros(n_groups, np.int64)
    K = max(int(counts.max()) if n_groups else 0, 1)
    pad = np.full((n_groups, K), len(seg), dtype=np.int64)
    order = np.argsort(seg, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if n_groups else np.zeros(0)
    for g in range(n_groups):
        members = order[int(starts[g]):int(starts[g]) + int(counts[g])]
        pad[g, :len(members)] = members
    return torch.as_tensor(pad, dtype=torch.long, device=device)


def _segment_min(d: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """``d (*batch, N)`` -> ``(*batch, G)``: the minimum over each group of ``pad (G, K)``
    (+inf for an empty group); the gradient goes to each group's smallest member."""
    inf = d.new_full((*d.shape[:-1], 1), math.inf)
    full = torch.cat([d, inf], -1)
    g = full.index_select(-1, pad.reshape(-1)).reshape(*d.shape[:-1], *pad.shape)
    return g.amin(-1)  # (amin: min(dim) with indices is slow on the CPU)


def _visual_only(robot, place) -> list[str]:
    if getattr(robot, "source_format", "urdf") != "urdf" or not robot.urdf:
        return []
    try:
        root = ET.fromstring(re.sub(r"^\s*<\?xml[^>]*\?>", "", robot.urdf, count=1))
    except ET.ParseError:
        return []
    return [link.get("name") for link in root.iter("link")
            if link.find("visual") is not None and link.find("collision") is None
            and link.get("name") in place and place[link.get("name")].moving]


def check_request(robot, world, self_collision, margin: float = 0.0,
                  include_fixed_links: bool = False, model: "CollisionModel | None" = None
                  ) -> None:
    """Raise when a collision query cannot be answered truthfully: ``world`` obstacles but no
    link with collision geometry that could meet them, ``self_collision`` on a robot with no
    collision geometry at all, or a ``margin`` beyond :data:`PAIR_REACH` (the clearance the
    pairs left out are proven to keep). Every entry point (``distances``, ``min_distance``,
    ``solve``, the Tracker, ``solve_casadi``) calls it before it checks anything.

    Raises:
        MissingCollisionGeometryError: nothing to check; the message names the links.
        InvalidArgumentError: a margin >= :data:`PAIR_REACH` with self-collision pairs.
    """
    if world is None and not self_collision:
        return
    model = robot.collision if model is None else model
    if world is not None and len(world):
        if not any(model.moving[n] or include_fixed_links for n in model.links):
            moving = [f for f in robot.frames
                      if int(robot.tree.frame_joint[robot.tree.frame_names.index(f)]) >= 0]
            raise MissingCollisionGeometryError(
                f"robot {robot.name!r} has no collision geometry on the links its joints move "
                f"({', '.join(moving[:12])}{', ...' if len(moving) > 12 else ''}), so world= "
                f"would check nothing; add <collision> elements (mesh, box, cylinder, sphere, "
                f"capsule) to those links, or leave world= out", moving)
    if self_collision is not False and self_collision is not None:
        if not model.links:
            raise MissingCollisionGeometryError(
                f"robot {robot.name!r} has no collision geometry (none of its links "
                f"{', '.join(robot.frames[:12])}{', ...' if len(robot.frames) > 12 else ''} "
                f"has a <collision> element), so self_collision would check nothing; add "
                f"<collision> elements to its links, or pass self_collision=False",
                list(robot.frames))
        if self_collision is True and margin >= PAIR_REACH:
            raise InvalidArgumentError(
                f"margin={margin!r} m with self_collision=True: self pairs proven to stay more "
                f"than difik.collision.PAIR_REACH = {PAIR_REACH} m apart are not checked, so "
                f"margins must stay below it")


# --------------------------------------------------------------------------------------------
# SRDF and the self-collision pairs
# --------------------------------------------------------------------------------------------


def parse_srdf(srdf) -> list[tuple[str, str]]:
    """The ``<disable_collisions link1= link2=/>`` pairs of an SRDF, given as a path or as text.

    Raises:
        CollisionFileNotFoundError: a path that does not exist.
        InvalidArgumentError: text that is not SRDF XML.
    """
    text = _srdf_text(srdf)
    try:
        root = ET.fromstring(re.sub(r"^\s*<\?xml[^>]*\?>", "", text, count=1))
    except ET.ParseError as exc:
        raise InvalidArgumentError(f"srdf is not readable SRDF XML ({exc}); pass the path of an "
                                   ".srdf file or its text") from exc
    out = []
    for el in root.iter("disable_collisions"):
        a, b = el.get("link1"), el.get("link2")
        if a and b:
            out.append((a, b))
    return out


def _srdf_text(srdf) -> str:
    if isinstance(srdf, os.PathLike):
        srdf = os.fspath(srdf)
    if not isinstance(srdf, str):
        raise InputTypeError(f"srdf must be a path or SRDF text (str), got {type(srdf).__name__}")
    if srdf.lstrip().startswith("<"):
        return srdf
    p = Path(srdf)
    if not p.is_file():
        raise CollisionFileNotFoundError("SRDF file", srdf)
    return p.read_text(encoding="utf-8", errors="replace")


def find_srdf(robot) -> Path | None:
    """The SRDF of an example-robot-data robot: in the ``srdf/`` folder of its description
    (found from its URDF path, or from its meshes' ``package://`` paths), the file named like the
    URDF (``ur5_robot.urdf`` -> ``ur5.srdf`` too), else the folder's only SRDF. None if none
    fits."""
    path = _urdf_path(robot)
    stems = []
    folders = []
    if path is not None:
        stems.append(path.stem)
        folders += [path.parent, *list(path.parents)[:3]]
    m = re.search(r"<robot[^>]*\bname\s*=\s*[\"']([^\"']*)[\"']", robot.urdf)
    if m:
        stems.append(m.group(1))
    for fname in re.findall(r"filename\s*=\s*[\"'](package://[^\"']+)[\"']", robot.urdf)[:3]:
        p = resolve_mesh_path(fname)
        if p is not None:
            folders += list(p.parents)[:4]
    stems += [s[: -len("_robot")] for s in stems if s.endswith("_robot")]
    for folder in dict.fromkeys(folders):
        d = folder / "srdf"
        if not d.is_dir():
            continue
        files = sorted(d.glob("*.srdf"))
        for s in stems:
            for f in files:
                if f.stem == s:
                    return f
        if len(files) == 1:
            return files[0]
        return None
    return None


#: Arcs the joint nearest the frame where two chains part is cut into by :func:`reach_bounds`
#: (the joints below it are swept whole).
REACH_ARCS = 16


def _swept_balls(tree, j: int, c: np.ndarray, r: np.ndarray, arcs: int = 1
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Balls that contain the balls ``(c, r)`` of joint ``j``'s moving frame swept over the
    joint's whole range, in the frame of its parent (``P_j · Z_j(theta)``, theta in range):
    ``arcs`` balls per ball for a revolute joint, one per piece of its range."""
    a = int(tree.joint_coord[j])
    ends = tree.joint_scale[j] * np.array([tree.lower[a], tree.upper[a]]) + tree.joint_offset[j]
    lo, hi = float(ends.min()), float(ends.max())
    if tree.joint_types[j] == "prismatic":  # the centre slides along z
        c = c.copy()
        c[:, 2] += 0.5 * (lo + hi)
        r = r + 0.5 * (hi - lo)
    else:  # the centre runs on an arc of the circle about the z axis
        span = min(hi - lo, 2 * math.pi)
        arcs = max(1, int(arcs))
        piece = span / arcs
        rho = np.hypot(c[:, 0], c[:, 1])
        if piece < math.pi:  # an arc of angle a lies within rho sin(a / 2) of its chord's middle
            mids = lo + piece * (np.arange(arcs) + 0.5)
            ang = np.arctan2(c[:, 1], c[:, 0])[None] + mids[:, None]  # (arcs, n)
            k = rho * math.cos(0.5 * piece)
            c = np.stack([k * np.cos(ang), k * np.sin(ang),
                          np.broadcast_to(c[:, 2], ang.shape)], -1).reshape(-1, 3)
            r = np.tile(r + rho * math.sin(0.5 * piece), arcs)
        else:  # about the circle's centre
            c = c.copy()
            c[:, :2] = 0.0
            r = r + rho
    P = tree.joint_P[j]
    return c @ P[:3, :3].T + P[:3, 3], r


def _side_balls(tree, model, link, k: int, path: list) -> np.ndarray:
    """``(n, 4)`` balls ``[centre (3), radius]`` in the frame of joint ``path[k - 1]`` (the base
    when ``k == 0``) that contain every sphere of ``link`` at every configuration within the
    limits: each sphere swept over the range of every joint of ``path[k:]``, from the last up
    (:func:`_swept_balls`; rotations and translations keep balls balls), the last of them
    (``path[k]``) in :data:`REACH_ARCS` pieces."""
    f = tree.frame_names.index(model.anchor[link])
    T = tree.frame_offset[f] @ model.placement[link].T_anchor_link
    c = model.centers[link].detach().cpu().double().numpy() @ T[:3, :3].T + T[:3, 3]
    r = model.radii[link].detach().cpu().double().numpy()
    for j in reversed(path[k:]):
        c, r = _swept_balls(tree, j, c, r, REACH_ARCS if j == path[k] else 1)
    return np.concatenate([c, r[:, None]], 1)


def reach_bounds(robot, pairs, model: CollisionModel | None = None) -> np.ndarray:
    """``(len(pairs),)`` a lower bound [m] of each link pair's sphere distance over every
    configuration within the joint limits (``-inf`` where the bound proves nothing).

    Both links are placed in the frame where their chains part (the last movable joint they
    share, or the base), each sphere inside a ball that holds it over the ranges of the joints
    below that frame (:func:`_side_balls`). The bound is the smallest
    gap between the two sides' balls. Since the spheres contain the collision geometry, a pair
    whose bound is above ``r`` is never within ``r`` of touching: a proof, not a sample."""
    model = robot.collision if model is None else model
    tree = robot.tree
    out = np.full(len(pairs), -np.inf)
    paths = {}
    for n, (a, b) in enumerate(pairs):
        for link in (a, b):
            if link not in paths:
                paths[link] = tree.joint_path(tree.frame_names.index(model.anchor[link]))
        pa, pb = paths[a], paths[b]
        k = 0
        while k < min(len(pa), len(pb)) and pa[k] == pb[k]:
            k += 1
        A, B = _side_balls(tree, model, a, k, pa), _side_balls(tree, model, b, k, pb)
        gap = np.linalg.norm(A[:, None, :3] - B[None, :, :3], axis=-1) - A[:, None, 3] - \
            B[None, :, 3]
        out[n] = float(gap.min()) if gap.size else np.inf
    return out


@dataclass(frozen=True)
class SelfPairs:
    """The self-collision pairs and what each filter removed (pairs as ``(link_a, link_b)`` in
    ``model.links`` order).

    Attributes:
        pairs: the pairs checked.
        candidates: every pair of links with geometry.
        adjacent, disabled, out_of_reach, always: the pairs each filter removed, in that order:
            rigid or adjacent; the SRDF's; proven to stay more than ``reach`` apart at every
            configuration within the limits (:func:`reach_bounds`); in contact in every one of
            ``samples`` random configurations (the SRDF's "Adjacent"/"Default" kind: a pair that
            always touches would fail every answer).
        srdf: the SRDF used (a path, "<text>", or None).
        samples: the random configurations of the always-in-contact filter.
        reach: the clearance [m] ``out_of_reach`` pairs are proven to keep.
        never: pairs of ``pairs`` that no random configuration brought into contact. They stay
            checked (a sample cannot prove two links never meet); the solvers look at them last.
    """

    pairs: list
    candidates: list
    adjacent: list
    disabled: list
    out_of_reach: list
    always: list
    srdf: str | None
    samples: int
    reach: float = 0.0
    never: list = field(default_factory=list)

    @property
    def counts(self) -> dict[str, int]:
        """How many pairs remain after each filter."""
        n = len(self.candidates)
        out = {"all": n}
        for k in ("adjacent", "disabled", "out_of_reach", "always"):
            n -= len(getattr(self, k))
            out[f"after_{k}"] = n
        return out


_PAIR_CACHE: dict = {}


def self_pairs(robot, srdf=None, samples: int = PAIR_SAMPLES, seed: int = PAIR_SEED,
               model: CollisionModel | None = None) -> SelfPairs:
    """The self-collision pairs of ``robot`` and how they were filtered (module docstring).

    Pairs leave the checked set only for a reason that holds at every configuration: adjacency,
    the SRDF, a proof that they stay more than :data:`PAIR_REACH` apart, or contact in every
    sampled configuration.

    Args:
        srdf: None finds the robot's SRDF (:func:`find_srdf`); False uses none; else a path or
            SRDF text.
        samples: random configurations of the always-in-contact filter (0 skips it).
        seed: their seed.
        model: the collision model (default ``robot.collision``).
    """
    model = robot.collision if model is None else model
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0:
        raise InvalidArgumentError(f"samples must be an int >= 0, got {samples!r}")
    memo = (srdf if srdf is None or srdf is False else str(srdf), samples, seed)
    hit = model._pairs.get(memo)
    if hit is not None:
        return hit
    if srdf is None and getattr(robot, "source_format", "urdf") == "mjcf":
        srdf_used, disabled_raw = "<mjcf>", mjcf_collision.disabled_pairs(robot)
    elif srdf is None:
        found = find_srdf(robot)
        srdf_used, disabled_raw = (str(found), parse_srdf(found)) if found else (None, [])
    elif srdf is False:
        srdf_used, disabled_raw = None, []
    else:
        disabled_raw = parse_srdf(srdf)
        srdf_used = "<text>" if str(srdf).lstrip().startswith("<") else str(srdf)
    h = hashlib.sha256(robot.urdf.encode()).hexdigest()
    key = (robot.fingerprint, h, model.tolerance, model.max_spheres, tuple(disabled_raw),
           samples, seed)
    hit = _PAIR_CACHE.get(key)
    if hit is not None:
        model._pairs[memo] = hit
        return hit

    links = model.links
    groups = rigid_groups(robot)
    adjacent_groups = _adjacent_groups(robot, groups)
    candidates = [(a, b) for i, a in enumerate(links) for b in links[i + 1:]]
    adjacent, rest = [], []
    for a, b in candidates:
        ga, gb = groups[a], groups[b]
        if ga == gb or (min(ga, gb), max(ga, gb)) in adjacent_groups:
            adjacent.append((a, b))
        else:
            rest.append((a, b))
    off = {frozenset(p) for p in disabled_raw}
    disabled = [p for p in rest if frozenset(p) in off]
    rest = [p for p in rest if frozenset(p) not in off]
    far = reach_bounds(robot, rest, model) > PAIR_REACH
    out_of_reach = [p for p, f in zip(rest, far) if f]
    rest = [p for p, f in zip(rest, far) if not f]
    never, always = [], []
    if samples > 0 and rest:
        gen = torch.Generator().manual_seed(seed)
        q = robot.sample(samples, generator=gen)
        touch = torch.zeros(len(rest), dtype=torch.long)
        with torch.no_grad():
            for s in range(0, samples, 500):
                d = model._self_values(model.sphere_positions(q[s:s + 500]), tuple(rest))
                touch += (d <= 0).sum(0).cpu()
        always = [p for p, t in zip(rest, touch.tolist()) if t == samples]
        never = [p for p, t in zip(rest, touch.tolist()) if t == 0]
        rest = [p for p in rest if p not in set(always)]
    out = SelfPairs(rest, candidates, adjacent, disabled, out_of_reach, always, srdf_used,
                    samples, PAIR_REACH, never)
    _PAIR_CACHE[key] = model._pairs[memo] = out
    return out


def pairs(robot, srdf=None, samples: int = PAIR_SAMPLES, seed: int = PAIR_SEED
          ) -> list[tuple[str, str]]:
    """The self-collision link pairs checked for ``robot`` (:func:`self_pairs`'s ``pairs``)."""
    return list(self_pairs(robot, srdf=srdf, samples=samples, seed=seed).pairs)


def _check_pairs(model: CollisionModel, given) -> list[tuple[str, str]]:
    out = []
    for p in given:
        if not (isinstance(p, (tuple, list)) and len(p) == 2):
            raise InputTypeError(f"a self-collision pair is (link_a, link_b), got {p!r}")
        a, b = str(p[0]), str(p[1])
        model.link_index(a)
        model.link_index(b)
        out.append((a, b))
    return out


# --------------------------------------------------------------------------------------------
# Distances
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Distances:
    """Signed distances [m] of the checked pairs (negative: penetration).

    Attributes:
        values: ``(*batch, P)``: self pairs first (``(link_a, link_b)``), then world pairs
            (``(link, obstacle)``, obstacle by obstacle).
        pairs: the ``P`` names.
        is_world: ``(P,)`` bool, True for ``(link, obstacle)`` pairs.
    """

    values: torch.Tensor
    pairs: list
    is_world: torch.Tensor

    @property
    def min(self) -> torch.Tensor:
        """``(*batch,)`` the smallest distance (+inf when no pair is checked)."""
        if self.values.shape[-1] == 0:
            return self.values.new_full(self.values.shape[:-1], math.inf)
        return self.values.amin(-1)

    @property
    def closest(self) -> torch.Tensor:
        """``(*batch,)`` index into ``pairs`` of the closest pair (-1 when none is checked)."""
        if self.values.shape[-1] == 0:
            return torch.full(self.values.shape[:-1], -1, dtype=torch.long,
                              device=self.values.device)
        return self.values.argmin(-1)

    @property
    def closest_pair(self):
        """The closest pair's names: one tuple for a single configuration, else a list over the
        flattened batch."""
        idx = self.closest.reshape(-1).tolist()
        names = [self.pairs[i] if i >= 0 else None for i in idx]
        return names[0] if self.values.dim() == 1 else names

    def __getitem__(self, pair) -> torch.Tensor:
        """``(*batch,)`` the distance of one named pair (either order for a self pair)."""
        for k, p in enumerate(self.pairs):
            if tuple(pair) == p or (not bool(self.is_world[k]) and tuple(pair)[::-1] == p):
                return self.values[..., k]
        raise InvalidArgumentError(f"pair {tuple(pair)!r} is not checked; the pairs are: "
                                   f"{', '.join(map(str, self.pairs[:50]))}")


def distances(robot, q, world: World | None = None, self_collision=True,
              include_fixed_links: bool = False, model: CollisionModel | None = None
              ) -> Distances:
    """Signed distance of every checked pair, batched and differentiable.

    Args:
        robot: a :class:`difik.Robot` (its ``robot.collision`` spheres).
        q: ``(*batch, dof)`` configurations.
        world: obstacles (:class:`difik.World`) or None.
        self_collision: True for the robot's pairs (:func:`pairs`), False for none, or a list of
            ``(link_a, link_b)`` pairs.
        include_fixed_links: check the links no coordinate moves against the world too.
        model: the spheres (default ``robot.collision``; another :class:`CollisionModel` of
            the robot, e.g. with other ``max_spheres``).

    Returns:
        :class:`Distances`: ``values (*batch, P)`` [m], ``pairs``, ``min``, ``closest``.
    """
    if model is None:
        model = robot.collision
    elif not isinstance(model, CollisionModel) or model.robot.fingerprint != robot.fingerprint:
        raise InputTypeError("model must be a difik.collision.CollisionModel of this robot")
    q = robot.as_q(q)
    if world is not None and not isinstance(world, World):
        raise InputTypeError(f"world must be a difik.World or None, got {type(world).__name__}")
    check_request(robot, world, self_collision, include_fixed_links=include_fixed_links,
                  model=model)
    if self_collision is True:
        self_p = tuple(self_pairs(robot, model=model).pairs)
    elif self_collision is False or self_collision is None:
        self_p = ()
    else:
        self_p = tuple(_check_pairs(model, self_collision))
    X = model.sphere_positions(q)
    values, names = [], []
    if self_p:
        values.append(model._self_values(X, self_p))
        names += list(self_p)
    n_self = len(names)
    if world is not None and len(world):
        v, wn = model._world_values(X, world, include_fixed_links)
        values.append(v)
        names += wn
    if values:
        vals = torch.cat(values, -1) if len(values) > 1 else values[0]
    else:
        vals = q.new_zeros(*q.shape[:-1], 0)
    is_world = torch.zeros(len(names), dtype=torch.bool, device=q.device)
    is_world[n_self:] = True
    return Distances(vals, names, is_world)


def min_distance(robot, q, world: World | None = None, self_collision=True,
                 include_fixed_links: bool = False, model: CollisionModel | None = None,
                 hulls_below: float | None = None) -> torch.Tensor:
    """``(*batch,)`` the smallest signed distance [m] over the checked pairs (negative:
    penetration; +inf when nothing is checked), differentiable in ``q``. Arguments as
    :func:`distances`, and:

    Args:
        hulls_below: a distance [m]: the link pairs (and link-obstacle pairs) that the spheres
            put closer than this are measured again by coal on the convex hulls of their
            collision elements (:mod:`difik.narrow`), and take the larger of the two values,
            still a lower bound of the meshes' own distance and far tighter near contact
            (point clouds keep their spheres). ``difik.ik.solve(..., margin=m)`` reports
            ``min_distance`` with ``hulls_below=m``. Not differentiable: ``q`` must not require
            grad; the robot's own pairs and model only (``model=None``,
            ``include_fixed_links=False``).
    """
    if hulls_below is None:
        return distances(robot, q, world=world, self_collision=self_collision,
                         include_fixed_links=include_fixed_links, model=model).min
    from .ik import clearance

    below = float(hulls_below)
    if not math.isfinite(below):
        raise InvalidArgumentError(f"hulls_below must be a finite distance [m], got "
                                   f"{hulls_below!r}")
    if model is not None or include_fixed_links:
        raise InvalidArgumentError("hulls_below= takes the robot's own collision model and "
                                   "pairs (model=None, include_fixed_links=False)")
    q = robot.as_q(q)
    if q.requires_grad and torch.is_grad_enabled():
        raise InvalidArgumentError("hulls_below= is not differentiable: pass a q that does "
                                   "not require grad (or leave hulls_below=None)")
    if world is not None and not isinstance(world, World):
        raise InputTypeError(f"world must be a difik.World, got {type(world).__name__}")
    check_request(robot, world, self_collision)
    kin = clearance._kinematics(robot)
    pairs = clearance._pair_set(robot, world, bool(self_collision))
    nar = clearance._narrow(robot, kin, pairs)
    q_np = q.detach().reshape(-1, robot.dof).cpu().double().numpy()
    d = clearance._measure(pairs, nar, kin, below)(q_np)
    return torch.as_tensor(d, dtype=robot.dtype, device=robot.device).reshape(q.shape[:-1])
