"""The narrow phase: coal's distances between the convex hulls of the URDF's collision elements.

The sphere model of :mod:`difik.collision` is conservative by construction, and so loose by
about a centimetre on a Panda: a hand a few millimetres over a table is clear for the meshes
and not for the spheres. Where a link pair (or a link and an obstacle) is closer than the
clearance asked for on the spheres, the collision-aware IK asks this module instead.

    hulls = difik.narrow.hulls(robot.collision)          # built once per model (kept on it)
    d = hulls.link_link("panda_hand", "panda_link3", T_a, T_b)   # anchors' poses, 4x4
    d = hulls.link_obstacle("panda_hand", difik.narrow.obstacle_shape(world["table"]), T_a)
    difik.collision.min_distance(robot, q, world=world, hulls_below=0.0)  # what the IK reports

Each ``<collision>`` element of a link becomes one coal geometry in its anchor's frame
(:attr:`difik.collision.CollisionModel.anchor`): a mesh (a URDF's file, an MJCF's "trimesh") its
**convex hull** (coal's qhull), a box, cylinder, sphere, capsule or ellipsoid itself; a link with
several boxes and meshes (a Panda finger's four boxes) gets one hull of all their vertices. A
link pair's distance is the least over the pairs of their elements (coal's GJK/EPA: signed,
negative in penetration). The hull contains the mesh, so the distance is never above the
meshes' own: still conservative, and within a millimetre of the meshes where they are nearly
convex (the Panda's links), at 5-10 us a pair of elements in coal (Python around it costs more).

Obstacles of a :class:`difik.World` map to coal shapes the same way (a box, a ball, a capsule
about its segment, a half-space); a point cloud has no shape here (``None``): its sphere
distances stand.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from .world import Box, Capsule, HalfSpace, Sphere

try:  # coal ships with the pin wheel, a dependency; a build without it keeps the spheres
    import coal
except ImportError:  # pragma: no cover
    coal = None

_MESHES: dict = {}
_LOCK = threading.Lock()


def available() -> bool:
    """Whether coal can be imported (the narrow phase needs it)."""
    return coal is not None


def _hull(path: str, scale) -> object:
    """The convex hull of a mesh file as a coal ``ConvexBase`` (cached by file and scale)."""
    key = (path, tuple(float(s) for s in scale))
    with _LOCK:
        hit = _MESHES.get(key)
        if hit is None:
            bvh = coal.MeshLoader().load(path, np.asarray(key[1], dtype=np.float64))
            bvh.buildConvexHull(True, "Qt")
            hit = _MESHES[key] = (bvh, bvh.convex)  # the BVH owns the hull's points
    return hit[1]


def _points_hull(points: np.ndarray):
    """The convex hull of ``points (n, 3)`` as a coal ``ConvexBase`` (coal's qhull)."""
    vec = coal.StdVec_Vec3s()
    for p in np.asarray(points, dtype=np.float64):
        vec.append(p)
    return coal.Convex.convexHull(vec, False, "Qt")


def _trimesh_hull(shape):
    """The convex hull of a "trimesh" shape's vertices (cached by its digest)."""
    key = ("trimesh", shape.params)
    with _LOCK:
        hit = _MESHES.get(key)
        if hit is None:
            hit = _MESHES[key] = _points_hull(np.unique(shape.data.reshape(-1, 3), axis=0))
    return hit


def _element(shape):
    """A :class:`difik.collision.Shape` as a coal geometry in its own frame."""
    p = shape.params
    if shape.kind == "mesh":
        return _hull(p[0], p[1:4])
    if shape.kind == "trimesh":
        return _trimesh_hull(shape)
    if shape.kind == "ellipsoid":
        return coal.Ellipsoid(*map(float, p))
    if shape.kind == "box":
        return coal.Box(*map(float, p))
    if shape.kind == "cylinder":
        return coal.Cylinder(float(p[0]), float(p[1]))
    if shape.kind == "sphere":
        return coal.Sphere(float(p[0]))
    if shape.kind == "capsule":
        return coal.Capsule(float(p[0]), float(p[1]))
    raise ValueError(f"unknown collision element kind {shape.kind!r}")  # pragma: no cover


_CORNERS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T / 2


def _merged(shapes, T_al) -> list:
    """``[(geometry, T_anchor_element)]`` of a link's elements: several boxes and meshes
    become one convex hull of all their vertices (one GJK call instead of one per element
    pair; it contains each of them, so it stays conservative), the rest stay as they are."""
    poly = [s for s in shapes if s.kind in ("box", "mesh", "trimesh")]
    out = [(_element(s), T_al @ s.origin) for s in shapes
           if s.kind not in ("box", "mesh", "trimesh")]
    if len(poly) == 1:
        out.append((_element(poly[0]), T_al @ poly[0].origin))
    elif poly:
        pts = []
        for s in poly:
            T = T_al @ s.origin
            if s.kind == "box":
                local = _CORNERS * np.asarray(s.params, dtype=np.float64)
            else:
                h = _element(s)
                local = np.array([h.point(i) for i in range(h.num_points)])
            pts.append(local @ T[:3, :3].T + T[:3, 3])
        out.append((_points_hull(np.concatenate(pts)), np.eye(4)))
    return out


def obstacle_shape(o):
    """``(coal geometry, pose)`` of an obstacle in the base frame (the pose a coal transform,
    see :func:`transform`), or None (a point cloud)."""
    out = _obstacle(o)
    return None if out is None else (out[0], transform(out[1]))


def _obstacle(o):
    T = np.eye(4)
    if isinstance(o, Box):
        T[:3, :3], T[:3, 3] = np.asarray(o.rotation, float), np.asarray(o.center, float)
        return coal.Box(*map(float, o.size)), T
    if isinstance(o, Sphere):
        T[:3, 3] = np.asarray(o.center, float)
        return coal.Sphere(float(o.radius)), T
    if isinstance(o, Capsule):
        p0, p1 = np.asarray(o.p0, float), np.asarray(o.p1, float)
        axis = p1 - p0
        L = float(np.linalg.norm(axis))
        if L > 0:  # a frame whose z is the segment
            z = axis / L
            a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
            x = np.cross(a, z)
            x /= np.linalg.norm(x)
            T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        T[:3, 3] = (p0 + p1) / 2
        return coal.Capsule(float(o.radius), L), T
    if isinstance(o, HalfSpace):
        return coal.Halfspace(np.asarray(o.normal, float), float(o.offset)), T
    return None


def transform(T) -> "coal.Transform3s":
    """A 4x4 (or 3x4) pose as a coal ``Transform3s`` (a coal transform passes through)."""
    if coal is not None and isinstance(T, coal.Transform3s):
        return T
    T = np.asarray(T, dtype=np.float64)
    return coal.Transform3s(np.array(T[:3, :3]), np.array(T[:3, 3]))


class Hulls:
    """coal geometries of a :class:`difik.collision.CollisionModel`'s links (module docs).

    ``elements[link]`` is a list of ``(geometry, T_anchor_element)`` (a coal transform). The
    anchors' poses given to :meth:`link_link` and :meth:`link_obstacle` are 4x4 arrays or coal
    transforms (:func:`transform`: ~3 us each, worth making once per anchor and row)."""

    def __init__(self, model):
        if coal is None:  # pragma: no cover
            raise ImportError("the narrow phase needs coal (it ships with the pin wheel)")
        self.model = model
        self.elements = {}
        for link in model.links:
            T_al = model.placement[link].T_anchor_link
            self.elements[link] = [(g, transform(T)) for g, T in
                                   _merged(model.shapes[link], T_al)]
        self._req = coal.DistanceRequest()
        self._local = threading.local()

    def _res(self):
        res = getattr(self._local, "res", None)
        if res is None:
            res = self._local.res = coal.DistanceResult()
        return res

    def link_link(self, a: str, b: str, T_a, T_b, points: bool = False):
        """The signed distance [m] between links ``a`` and ``b`` whose anchors sit at ``T_a``
        and ``T_b`` (base frame); with ``points``, ``(d, p_a, p_b)``: the nearest points
        (base frame) of the closest pair of elements."""
        res, req, best, pa, pb = self._res(), self._req, math.inf, None, None
        T_a, T_b = transform(T_a), transform(T_b)
        tb = [(g, T_b * T) for g, T in self.elements[b]]
        for ga, Ta in self.elements[a]:
            ta = T_a * Ta
            for gb, t in tb:
                res.clear()
                d = coal.distance(ga, ta, gb, t, req, res)
                if d < best:
                    best = d
                    if points:
                        pa, pb = res.getNearestPoint1().copy(), res.getNearestPoint2().copy()
        return (best, pa, pb) if points else best

    def link_obstacle(self, a: str, shape, T_a, points: bool = False):
        """The signed distance [m] between link ``a`` (anchor at ``T_a``) and an obstacle
        ``(geometry, pose)`` of :func:`obstacle_shape`; with ``points``, ``(d, p_link,
        p_obstacle)``."""
        res, req, best, pa, pb = self._res(), self._req, math.inf, None, None
        g_o, t_o = shape[0], transform(shape[1])
        T_a = transform(T_a)
        for ga, Ta in self.elements[a]:
            res.clear()
            d = coal.distance(ga, T_a * Ta, g_o, t_o, req, res)
            if d < best:
                best = d
                if points:
                    pa, pb = res.getNearestPoint1().copy(), res.getNearestPoint2().copy()
        return (best, pa, pb) if points else best


def hulls(model) -> Hulls:
    """The model's :class:`Hulls` (built on first use, kept on the model)."""
    h = model.__dict__.get("_hulls")
    if h is None:
        h = model.__dict__["_hulls"] = Hulls(model)
    return h
