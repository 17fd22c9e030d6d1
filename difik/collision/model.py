"""The collision model: every link's collision shapes (URDF ``<collision>`` elements, or an
MJCF robot's geoms), the spheres fitted to them, where each link sits, and the check that a
collision query has something to check. The method is described in :mod:`difik.collision`."""

from __future__ import annotations

import functools
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import torch

from .. import mjcf_collision
from ..errors import (CollisionFileNotFoundError, InputTypeError, InvalidArgumentError,
                     MissingCollisionGeometryError, UnknownLinkError, URDFParseError)
from ..shapes import Shape, ellipsoid_triangles
from ..spheres import (MAX_SPHERES, TOLERANCE, box_triangles, cylinder_triangles, fit_spheres,
                      transform_triangles)
from .. import robot as _robot_module
from .. import placement as _urdf_placement
from ..shapes import Placement
from ..urdf import resolve_mesh_path, resolve_source, rpy_to_matrix
from ..world import World, dot3, norm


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


def _is_mjcf(robot) -> bool:
    return getattr(robot, "source_format", "urdf") == "mjcf"


def placements(robot) -> dict[str, Placement]:
    """Every link's :class:`difik.shapes.Placement`: :func:`difik.placement.placements` for a
    URDF robot, :func:`difik.mjcf_collision.placements` (its bodies) for an MJCF one."""
    if _is_mjcf(robot):
        return mjcf_collision.placements(robot)
    return _urdf_placement.placements(robot)


def rigid_groups(robot) -> dict[str, int]:
    """Links that no coordinate moves relative to each other share a group id
    (:func:`difik.placement.rigid_groups`; MJCF: :func:`difik.mjcf_collision.rigid_groups`)."""
    if _is_mjcf(robot):
        return mjcf_collision.rigid_groups(robot)
    return _urdf_placement.rigid_groups(robot)


def _adjacent_groups(robot, groups) -> set[tuple[int, int]]:
    if _is_mjcf(robot):
        return mjcf_collision.adjacent_groups(robot, groups)
    return _urdf_placement._adjacent_groups(robot, groups)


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

    def self_sphere_pairs(self, pairs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sphere pairs behind link ``pairs`` (e.g. :func:`difik.collision.pairs` of the
        robot): ``I, J (N,)`` sphere indices and ``pair (N,)`` the index of their link pair."""
        pairs = tuple(_check_pairs(self, pairs))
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
    if getattr(robot, "floating", False) and model is None:  # its links, all moved by the base
        robot, include_fixed_links = robot.fixed, True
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


_robot_module.COLLISION_MODEL = CollisionModel  # robot.collision builds one (difik.robot)
