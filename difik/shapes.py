"""Collision elements of a link (:class:`Shape`) and the polytope that stands in for an ellipsoid.

A :class:`Shape` is one piece of collision geometry in its link's frame, whichever format it came
from: a URDF ``<collision>`` element (:func:`difik.collision.collision_shapes`) or a MuJoCo geom
(:func:`difik.mjcf_collision.collision_shapes`). :mod:`difik.collision` fits spheres to it and
:mod:`difik.narrow` measures its convex hull; both re-export it (``difik.collision.Shape``).

Units: meters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Shape", "ellipsoid_triangles"]


@dataclass(frozen=True, eq=False)
class Shape:
    """One collision element of a link, in the link's frame.

    ``kind`` and ``params``:

    - "mesh": ``(path, sx, sy, sz)``, the resolved file and its scale (URDF);
    - "box": ``(sx, sy, sz)``, full side lengths;
    - "cylinder": ``(radius, length)``, along z, centred;
    - "sphere": ``(radius,)``;
    - "capsule": ``(radius, length)``, along z, centred (``length`` between the two centres of
      its end caps);
    - "ellipsoid": ``(a, b, c)``, the semi-axes along x, y, z (MJCF);
    - "trimesh": ``(digest,)``, a hash of ``data``, the ``(n, 3, 3)`` float64 triangles in the
      shape's frame (MJCF meshes: the convex hull MuJoCo collides).

    ``origin`` is ``T_link_shape`` (4x4); ``data`` is None but for "trimesh" (not part of
    :meth:`key`: the digest stands for it).
    """

    kind: str
    params: tuple
    origin: np.ndarray = field(repr=False)
    data: np.ndarray | None = field(default=None, repr=False)

    def key(self) -> tuple:
        """A hashable key of the content (kind, parameters, origin)."""
        return (self.kind, self.params, tuple(np.round(self.origin, 12).ravel()))


def _icosphere(subdivisions: int) -> np.ndarray:
    """``(20 * 4**subdivisions, 3, 3)`` triangles with vertices on the unit sphere, outward
    facing (each subdivision splits a triangle in four and pushes the midpoints out)."""
    t = (1 + math.sqrt(5)) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 dtype=np.float64)
    F = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    P = V[np.array(F)]
    P /= np.linalg.norm(P, axis=-1, keepdims=True)
    for _ in range(subdivisions):
        a, b, c = P[:, 0], P[:, 1], P[:, 2]
        ab, bc, ca = a + b, b + c, c + a
        ab, bc, ca = (x / np.linalg.norm(x, axis=-1, keepdims=True) for x in (ab, bc, ca))
        P = np.concatenate([np.stack(s, 1) for s in
                            ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return P


def ellipsoid_triangles(semi_axes, subdivisions: int = 2) -> np.ndarray:
    """``(20 * 4**subdivisions, 3, 3)`` triangles of a closed polyhedron that contains the
    ellipsoid of ``semi_axes = (a, b, c)`` [m] centred at the origin, axes along x, y, z.

    A subdivided icosahedron on the unit sphere is scaled up until every face's plane is at least
    1 from the centre: the surface is star-shaped about the centre, so every ray from it meets a
    face at distance >= 1 and the solid contains the unit ball. Scaling per axis maps the ball onto
    the ellipsoid and the solid onto one that contains it. At 2 subdivisions (320 faces) it sticks
    out by at most 1.8% of the semi-axis (at a vertex), 0.4% at a face's centre."""
    abc = np.asarray(semi_axes, dtype=np.float64).reshape(3)
    P = _icosphere(int(subdivisions))
    n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    d = np.abs((n * P[:, 0]).sum(-1)).min()  # the closest face plane to the centre
    return P * (1.0 / d) * (1.0 + 1e-12) * abc


@dataclass(frozen=True, eq=False)
class Placement:
    """Where a link sits: rigidly on ``anchor`` (one of ``robot.frames``) at ``T_anchor_link``;
    ``moving`` if a coordinate moves the anchor."""

    anchor: str
    T_anchor_link: np.ndarray = field(repr=False)
    moving: bool
