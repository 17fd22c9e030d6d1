"""The independent collision reference of the benchmarks: Pinocchio's geometry model on coal.

    ref = Coal(robot, world)              # any URDF robot difik loads by name, any difik.World
    ref.world_distance(q), ref.self_distance(q)        # (N,) exact mesh distances [m]
    ref.self_distance(q, between=(links_a, links_b))   # only the pairs across two link sets

The robot is its URDF's collision meshes (``pin.buildGeomFromUrdfString``, the meshes resolved
against example-robot-data), the self pairs ``addAllCollisionPairs`` (pairs of geometries on
different joints) minus the SRDF's (:func:`difik.collision.find_srdf`; none if the robot has
none) minus the pairs of two links no coordinate moves (they never change). The obstacles of a
``difik.World`` become coal shapes on the universe joint: a box ``coal.Box`` (full side lengths)
at its centre and rotation, a sphere ``coal.Sphere``, a capsule ``coal.Capsule(radius, length)``
(coal's axis is z, centred: placed at the segment's midpoint with z along it), a half-space
``coal.Halfspace(n, offset)`` (both ``{x : n.x <= offset}``), a point cloud a ``coal.Sphere`` of
its radius on every point. Obstacles are paired with every robot geometry whose link a
coordinate moves (the links no coordinate moves stand on the table, as in difik). Point clouds
are not put in Pinocchio's pair list (hundreds of points times every link): their distance is
the exact coal distance too, but only to the points a bound cannot rule out (``|p - c| -
aabb_radius - r`` of each geometry's bounding sphere) of being the nearest.

Coal's mesh distances are those of the triangle soup: a mesh wholly inside an obstacle, or an
obstacle wholly inside a mesh, reads as clear. Configurations of a benchmark come from random
samples and IK answers, where that does not occur in practice.
"""

from __future__ import annotations

import numpy as np


class Coal:
    """Pinocchio + coal on ``robot``'s URDF: exact distances to the obstacles of a
    ``difik.World`` (any kind) and between the robot's SRDF-filtered self pairs."""

    def __init__(self, robot, world=None, srdf="auto"):
        import coal
        import pinocchio as pin

        import difik
        from difik.reference import Reference
        from difik.urdf import example_robot_data_dir, quiet
        from difik.world import Box, Capsule, HalfSpace, Points, Sphere

        self.coal, self.pin, self.ref = coal, pin, Reference(robot)
        model = self.ref.model
        share = str(example_robot_data_dir().parent.parent)
        with quiet():
            self.geom = pin.buildGeomFromUrdfString(model, robot.urdf, pin.COLLISION,
                                                    package_dirs=[share])
        objs = self.geom.geometryObjects
        #: per geometry object, the name of the URDF link it belongs to (its parent frame)
        self.geom_link = [model.frames[o.parentFrame].name for o in objs]
        cm = robot.collision
        moving = {link: bool(cm.moving[link]) for link in cm.links}
        self.fixed = [o.parentJoint == 0 or not moving.get(self.geom_link[g], True)
                      for g, o in enumerate(objs)]
        self.moving_geoms = [g for g in range(len(objs)) if not self.fixed[g]]
        # self pairs: all on different joints, minus the SRDF's, minus fixed-fixed
        self.srdf = difik.collision.find_srdf(robot) if srdf == "auto" else srdf
        self.self_geom = self.geom.copy()
        self.self_geom.addAllCollisionPairs()
        if self.srdf is not None:
            with quiet():
                pin.removeCollisionPairs(model, self.self_geom, str(self.srdf))
        for cp in list(self.self_geom.collisionPairs):
            if self.fixed[cp.first] and self.fixed[cp.second]:
                self.self_geom.removeCollisionPair(cp)
        self.self_pairs = [(cp.first, cp.second) for cp in self.self_geom.collisionPairs]
        self.self_data = pin.GeometryData(self.self_geom)
        # the world: its obstacles (but point clouds) on the universe joint
        self.world_geom = self.geom.copy()
        ids, self.clouds = [], []
        for o in (world if world is not None else []):
            if isinstance(o, Points):
                self.clouds.append((o.name, np.asarray(o.points, float), float(o.radius)))
                continue
            for shape, M in self.shape(o, Box, Sphere, Capsule, HalfSpace):
                ids.append(self.world_geom.addGeometryObject(
                    pin.GeometryObject(o.name, 0, M, shape)))
        for g in self.moving_geoms:
            for o in ids:
                self.world_geom.addCollisionPair(pin.CollisionPair(g, o))
        self.world_data = pin.GeometryData(self.world_geom)
        self.data = model.createData()
        # the bounding sphere of every moving geometry (in its own frame), for the clouds
        self._bound = {}
        for g in self.moving_geoms:
            cg = objs[g].geometry
            cg.computeLocalAABB()
            self._bound[g] = (np.asarray(cg.aabb_center, float), float(cg.aabb_radius))
        self._req = coal.DistanceRequest()

    def shape(self, o, Box, Sphere, Capsule, HalfSpace):
        """``[(coal shape, pin.SE3 placement)]`` of one difik obstacle."""
        coal, pin = self.coal, self.pin
        if isinstance(o, Box):
            return [(coal.Box(*map(float, o.size)),
                     pin.SE3(np.asarray(o.rotation, float), np.asarray(o.center, float)))]
        if isinstance(o, Sphere):
            return [(coal.Sphere(float(o.radius)), pin.SE3(np.eye(3), np.asarray(o.center,
                                                                                  float)))]
        if isinstance(o, Capsule):
            p0, p1 = np.asarray(o.p0, float), np.asarray(o.p1, float)
            d = p1 - p0
            L = float(np.linalg.norm(d))
            return [(coal.Capsule(float(o.radius), L),  # (radius, full length of the segment)
                     pin.SE3(_frame_z(d / L if L > 0 else np.array([0.0, 0, 1])),
                             0.5 * (p0 + p1)))]
        if isinstance(o, HalfSpace):  # both {x : n.x <= offset}
            return [(coal.Halfspace(np.asarray(o.normal, float), float(o.offset)),
                     pin.SE3.Identity())]
        raise NotImplementedError(f"no coal shape for {type(o).__name__}")

    # ------------------------------------------------------------------ distances

    def _world_one(self, qp) -> float:
        pin = self.pin
        if len(self.world_geom.collisionPairs):
            pin.computeDistances(self.ref.model, self.data, self.world_geom, self.world_data,
                                 qp)
            best = min(r.min_distance for r in self.world_data.distanceResults)
        else:
            best = np.inf
            if self.clouds:
                pin.updateGeometryPlacements(self.ref.model, self.data, self.world_geom,
                                             self.world_data, qp)
        for _, pts, r in self.clouds:
            best = min(best, self._cloud(pts, r, best))
        return float(best)

    def _cloud(self, pts, r, best) -> float:
        """The least exact distance of the moving geometries to the balls ``(pts, r)`` (the
        placements already updated), or ``best`` if none is nearer."""
        coal = self.coal
        objs = self.world_geom.geometryObjects
        sphere = coal.Sphere(r)
        cand = []
        for g in self.moving_geoms:
            M = self.world_data.oMg[g]
            c_loc, rad = self._bound[g]
            c = M.rotation @ c_loc + M.translation
            lb = np.linalg.norm(pts - c, axis=1) - rad - r
            for k in np.nonzero(lb < best)[0]:
                cand.append((lb[k], g, k))
        cand.sort(key=lambda t: t[0])
        Tp = coal.Transform3s()
        for lb, g, k in cand:
            if lb >= best:
                break
            M = self.world_data.oMg[g]
            Tg = coal.Transform3s(M.rotation, M.translation)
            Tp.setTranslation(pts[k])
            res = coal.DistanceResult()
            d = coal.distance(objs[g].geometry, Tg, sphere, Tp, self._req, res)
            best = min(best, d)
        return best

    def world_distance(self, q) -> np.ndarray:
        """``(N,)``: the least distance [m] of the moving links to the obstacles (inf if none);
        <= 0 in contact."""
        return np.array([self._world_one(self.ref.q_pin(qi)) for qi in np.asarray(q)])

    def self_pair_distances(self, q) -> np.ndarray:
        """``(N, pairs)``: the distance [m] of every self pair (``self_pairs`` order)."""
        pin = self.pin
        out = np.full((len(np.asarray(q)), len(self.self_pairs)), np.inf)
        if not self.self_pairs:
            return out
        for i, qi in enumerate(np.asarray(q)):
            pin.computeDistances(self.ref.model, self.data, self.self_geom, self.self_data,
                                 self.ref.q_pin(qi))
            out[i] = [r.min_distance for r in self.self_data.distanceResults]
        return out

    def self_distance(self, q, between=None) -> np.ndarray:
        """``(N,)``: the least self-pair distance [m] (inf if none); with ``between=(links_a,
        links_b)`` only over the pairs of a geometry on one set and one on the other."""
        d = self.self_pair_distances(q)
        if between is not None:
            a, b = set(between[0]), set(between[1])
            L = self.geom_link
            keep = [k for k, (i, j) in enumerate(self.self_pairs)
                    if (L[i] in a and L[j] in b) or (L[i] in b and L[j] in a)]
            d = d[:, keep]
        return d.min(1) if d.shape[1] else np.full(d.shape[0], np.inf)

    def clear(self, q) -> np.ndarray:
        """``(N,)`` bool: clear of the world and of itself (both distances > 0)."""
        return (self.world_distance(q) > 0) & (self.self_distance(q) > 0)


def _frame_z(z) -> np.ndarray:
    """A rotation whose third column is the unit vector ``z``."""
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0.0, 1, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)
