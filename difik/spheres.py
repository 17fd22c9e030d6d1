"""Conservative sphere covers of triangle meshes: the geometry behind :mod:`difik.collision`.

``fit_spheres(triangles)`` returns a few spheres whose union contains every triangle: each
triangle (after splitting long ones) is assigned to one sphere that contains its three vertices,
and a sphere is convex, so it contains the whole triangle. The cover is *conservative* by
construction, whatever the heuristics below choose; they only decide how tight it is.

The method (numpy, float64, deterministic for a given ``seed``):

1. **Surface samples.** ``n_samples`` points uniform on the surface (area-weighted triangles,
   barycentric coordinates), each with its triangle's normal.
2. **Medial candidates.** From each sample the largest ball tangent to the surface there that
   holds no other sample (the shrinking-ball construction of the medial axis, in closed form:
   ``rho = min_j |x_j - p|^2 / (2 n.(x_j - p))``), shot along both ``+n`` and ``-n``; centres
   that are not inside the solid (generalised winding number < 1/2: exact for small meshes,
   estimated from surface samples for large ones) are dropped. A candidate centre ``c`` with
   inner radius ``rho`` and sphere radius ``rho + delta`` lies, every point of it, within
   ``delta`` of the solid: ``delta`` bounds how far the sphere sticks out. Surface samples
   (``rho = 0``) are candidates too, so open or inconsistently oriented meshes, which have no
   inside, still get a cover.
3. **Greedy set cover.** For a given ``delta``, pick the candidate whose sphere covers the most
   samples (and vertices, up to 2000 of them) not yet covered, until all are covered.
   ``delta`` starts at ``tolerance`` and grows (doubling, then bisection to 5%) until at most
   ``max_spheres`` spheres suffice.
4. **Exact radii.** Triangles are split (longest edge first) until every edge is at most
   ``delta``; each goes to the chosen sphere it fits with the most slack, and every radius
   becomes the largest distance from its centre to a vertex of its triangles. A shrinking pass
   then moves triangles that another sphere already contains away from the largest spheres and
   shrinks those. (The exact stage, not the samples, makes the cover conservative; a sphere can
   end up sticking out by a little more than ``delta``, about the split triangles' size.)

Primitives are triangulated first: a box exactly (12 triangles), a cylinder as the prism
circumscribed about it (``sides`` faces whose inner radius is the cylinder's, so the prism
contains the cylinder). URDF spheres are kept as they are by :mod:`difik.collision`.

Units are those of the input (difik: meters).
"""

from __future__ import annotations

import math

import numpy as np

#: Default ``delta`` to start from [m]: how far a sphere may stick out of the mesh.
TOLERANCE = 0.01
#: Default largest number of spheres per link.
MAX_SPHERES = 16
#: Added to every radius [m], against round-off when points are tested against the spheres.
RADIUS_PAD = 1e-9
#: Up to this many (candidate, triangle) pairs the inside test is the exact winding number.
EXACT_WINDING = 2_000_000


def box_triangles(size) -> np.ndarray:
    """``(12, 3, 3)`` triangles of the box ``size = (sx, sy, sz)`` (full side lengths) centred at
    the origin, outward-facing."""
    h = 0.5 * np.asarray(size, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return corners[np.array(faces)]


def cylinder_triangles(radius: float, length: float, sides: int = 32) -> np.ndarray:
    """``(4 * sides, 3, 3)`` triangles of the prism circumscribed about the cylinder of ``radius``
    and ``length`` along z, centred at the origin: its faces touch the cylinder, so it contains
    it (its corners stick out by ``radius * (1 / cos(pi / sides) - 1)``, 0.5% at 32 sides)."""
    R = radius / math.cos(math.pi / sides)
    a = 2 * math.pi * (np.arange(sides) + 0.5) / sides
    ring = np.stack([R * np.cos(a), R * np.sin(a), np.zeros(sides)], 1)
    lo, hi = ring - [0, 0, 0.5 * length], ring + [0, 0, 0.5 * length]
    nxt = np.roll(np.arange(sides), -1)
    c_lo, c_hi = np.array([0, 0, -0.5 * length]), np.array([0, 0, 0.5 * length])
    tris = []
    for i, j in zip(range(sides), nxt):
        tris += [(lo[i], lo[j], hi[j]), (lo[i], hi[j], hi[i]), (c_hi, hi[i], hi[j]),
                 (c_lo, lo[j], lo[i])]
    return np.array(tris, dtype=np.float64)


def transform_triangles(triangles: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` triangles moved by the 4x4 transform ``T``."""
    return triangles @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------------------------
# Geometry helpers (numpy)
# --------------------------------------------------------------------------------------------


def subdivide(triangles: np.ndarray, max_edge: float) -> np.ndarray:
    """Split triangles at the midpoint of their longest edge until every edge is at most
    ``max_edge``. The pieces tile the originals exactly."""
    out, P = [], np.asarray(triangles, dtype=np.float64)
    while len(P):
        e = np.linalg.norm(P[:, [1, 2, 0]] - P, axis=-1)  # edge k runs from vertex k to k + 1
        k = e.argmax(1)
        r = np.arange(len(P))
        long = e[r, k] > max_edge
        out.append(P[~long])
        P, k = P[long], k[long]
        r = np.arange(len(P))
        a, b, c = P[r, k], P[r, (k + 1) % 3], P[r, (k + 2) % 3]
        m = 0.5 * (a + b)
        P = np.concatenate([np.stack([a, m, c], 1), np.stack([m, b, c], 1)])
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def winding_number(points: np.ndarray, triangles: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number ``(m,)`` of ``points (m, 3)`` with respect to a triangle soup
    (van Oosterom-Strackee solid angles): ~1 inside a closed surface, ~0 outside, whichever way
    its triangles face (the absolute value is taken)."""
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        X = points[s:s + chunk, None]
        A, B, C = triangles[None, :, 0] - X, triangles[None, :, 1] - X, triangles[None, :, 2] - X
        a, b, c = (np.linalg.norm(V, axis=-1) for V in (A, B, C))
        num = (A * np.cross(B, C)).sum(-1)
        den = a * b * c + (A * B).sum(-1) * c + (B * C).sum(-1) * a + (C * A).sum(-1) * b
        out[s:s + chunk] = np.arctan2(num, den).sum(1) / (2 * np.pi)
    return np.abs(out)


def winding_number_from_samples(points: np.ndarray, X: np.ndarray, N: np.ndarray, area: float,
                                chunk: int = 256) -> np.ndarray:
    """The winding number estimated from ``X (n, 3)`` surface samples with (oriented) normals
    ``N`` standing for ``area / n`` each (the dipole sum of Barill et al. 2018,
    ``sum a n.(x - p) / (4 pi |x - p|^3)``): cheap for large meshes, accurate a few sample
    spacings away from the surface; absolute value, like :func:`winding_number`."""
    a = area / len(X)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        D = X[None] - points[s:s + chunk, None]  # (m, n, 3)
        r3 = np.maximum(np.linalg.norm(D, axis=-1), 1e-9) ** 3
        out[s:s + chunk] = (a * (D * N[None]).sum(-1) / r3).sum(1) / (4 * np.pi)
    return np.abs(out)


def surface_samples(triangles: np.ndarray, n: int, rng: np.random.Generator):
    """``n`` points uniform on the surface and their triangles' unit normals, both ``(n, 3)``."""
    cr = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    area = 0.5 * np.linalg.norm(cr, axis=-1)
    p = area / area.sum() if area.sum() > 0 else np.full(len(area), 1.0 / len(area))
    i = rng.choice(len(triangles), n, p=p)
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    P = triangles[i]
    X = P[:, 0] + u[:, None] * (P[:, 1] - P[:, 0]) + v[:, None] * (P[:, 2] - P[:, 0])
    N = cr[i] / np.maximum(np.linalg.norm(cr[i], axis=-1, keepdims=True), 1e-300)
    return X, N


def farthest_vertex_distance(centres: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``(n, k)``: distance from each of ``k`` centres to the farthest vertex of each of ``n``
    triangles (the radius a sphere there needs to contain the triangle)."""
    d2 = ((triangles[:, :, None, :] - centres[None, None]) ** 2).sum(-1)  # (n, 3, k)
    return np.sqrt(d2.max(1))


def covers(triangles: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: each triangle lies inside one of the spheres (all three vertices within
    its radius)."""
    if len(centres) == 0:
        return np.zeros(len(triangles), dtype=bool)
    return (farthest_vertex_distance(centres, triangles) <= radii[None]).any(1)


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------


def _medial_candidates(X, N, triangles, n_keep, rng):
    """Shrinking-ball centres ``(m, 3)`` and their inner radii ``(m,)``, inside the solid (by the
    exact winding number for meshes of up to :data:`EXACT_WINDING` triangle-candidate pairs, by
    its estimate from surface samples above)."""
    G = X @ X.T
    sq = np.diag(G)
    q = sq[None] + sq[:, None] - 2 * G  # |x_j - p_i|^2
    h = N @ X.T - (N * X).sum(1)[:, None]  # n_i . (x_j - p_i)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = q / (2 * h)
    r_plus = np.where(h > 1e-12, r, np.inf).min(1)  # the ball along +n (no sample inside it)
    r_minus = np.where(h < -1e-12, -r, np.inf).min(1)  # and along -n
    rho = np.concatenate([r_plus, r_minus])
    ok = np.isfinite(rho)
    C = np.concatenate([X, X])[ok] + (rho[ok, None] * np.concatenate([N, -N])[ok])
    rho = rho[ok]
    if len(C) > n_keep:
        k = rng.choice(len(C), n_keep, replace=False)
        C, rho = C[k], rho[k]
    if len(C) * len(triangles) <= EXACT_WINDING:
        w = winding_number(C, triangles)
    else:
        Xw, Nw = surface_samples(triangles, 4000, rng)
        w = winding_number_from_samples(C, Xw, Nw, _area(triangles))
    inside = w > 0.5
    return C[inside], rho[inside]


def _area(triangles) -> float:
    return float(0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0],
                                               triangles[:, 2] - triangles[:, 0]), axis=-1).sum())


def _greedy_cover(covered: np.ndarray, cap: int):
    """Greedy set cover of the columns of ``covered (candidates, samples)`` (0/1 float32): the
    picked rows, or None when more than ``cap`` are needed."""
    todo = np.ones(covered.shape[1], dtype=np.float32)
    picks: list[int] = []
    while todo.any():
        if len(picks) >= cap:
            return None
        j = int((covered @ todo).argmax())
        picks.append(j)
        todo *= 1.0 - covered[j]
    return picks


def fit_spheres(triangles, tolerance: float = TOLERANCE, max_spheres: int = MAX_SPHERES,
                n_samples: int = 1000, n_candidates: int = 500, seed: int = 0,
                max_triangles: int = 20000) -> tuple[np.ndarray, np.ndarray, float]:
    """Spheres whose union contains every triangle (see the module docstring for the method).

    Args:
        triangles: ``(n, 3, 3)`` vertices [m].
        tolerance: the smallest ``delta`` tried [m]: how far a sphere may stick out of the
            solid before more spheres are worth it.
        max_spheres: at most this many spheres (``delta`` grows until they suffice).
        n_samples, n_candidates: surface samples and medial candidates of the greedy cover.
        seed: of the random sampling (the result is deterministic for a seed).
        max_triangles: the exact-radius stage splits triangles until their edges are at most
            ``delta``, but into no more than about this many.

    Returns:
        ``centres (k, 3)``, ``radii (k,)`` with ``k <= max_spheres``, and the ``delta`` used [m].
    """
    P = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    if len(P) == 0:
        return np.zeros((0, 3)), np.zeros(0), float(tolerance)
    rng = np.random.default_rng(seed)
    X, N = surface_samples(P, n_samples, rng)
    M, rho = _medial_candidates(X, N, P, n_candidates, rng)
    S = X[rng.choice(len(X), min(n_candidates // 5 + 1, len(X)), replace=False)]
    C = np.concatenate([M, S])
    inner = np.concatenate([rho, np.zeros(len(S))])
    V = P.reshape(-1, 3)  # the vertices must be covered as well (up to 2000 of them here)
    pts = np.concatenate([X, V if len(V) <= 2000 else V[rng.choice(len(V), 2000, replace=False)]])
    D = np.sqrt(np.maximum((C ** 2).sum(1)[:, None] + (pts ** 2).sum(1)[None] - 2 * C @ pts.T,
                           0.0))

    def cover(delta):
        return _greedy_cover((D <= (inner + delta)[:, None]).astype(np.float32), max_spheres)

    lo = hi = float(tolerance)
    picks = cover(hi)
    while picks is None:  # double until max_spheres suffice, then bisect (in log) to 5%
        lo, hi = hi, 2 * hi
        picks = cover(hi)
    while hi / lo > 1.05:
        mid = math.sqrt(lo * hi)
        p = cover(mid)
        if p is None:
            lo = mid
        else:
            hi, picks = mid, p
    delta = hi
    centres, target = C[picks], inner[picks] + delta

    # Exact radii over the split triangles.
    Q = subdivide(P, max(delta, math.sqrt(4 * _area(P) / max_triangles)))
    D = farthest_vertex_distance(centres, Q)  # (n, k)
    label = (D - target[None]).argmin(1)
    radii = _radii(D, label, len(centres))
    for _ in range(2):  # shrink the largest spheres: their triangles another sphere holds move
        for j in np.argsort(-radii):
            inside = D <= radii[None]
            inside[:, j] = False
            move = (label == j) & inside.any(1)
            label[move] = np.where(inside[move], radii[None], np.inf).argmin(1)
            mine = label == j
            radii[j] = D[mine, j].max() if mine.any() else 0.0
    keep = np.bincount(label, minlength=len(centres)) > 0
    return centres[keep], radii[keep] + RADIUS_PAD, delta


def _radii(D, label, k):
    radii = np.zeros(k)
    np.maximum.at(radii, label, D[np.arange(len(D)), label])
    return radii
