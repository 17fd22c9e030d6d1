"""Obstacles around the robot, in its base frame, and their signed distance fields.

    world = difik.World()
    world.add_box("table", center=(0.6, 0, -0.03), size=(0.7, 1.2, 0.06))
    world.add_sphere("ball", center=(0.4, 0.3, 0.5), radius=0.08)
    world.add_capsule("post", p0=(0.5, -0.4, 0), p1=(0.5, -0.4, 0.8), radius=0.04)
    world.add_halfspace("floor", normal=(0, 0, 1), offset=-0.1)   # everything below z = -0.1
    world.add_points("camera", cloud, radius=0.01)                # (P, 3) points of a depth camera
    d = world.signed_distance(x)          # x (*batch, 3) -> (*batch, len(world)) [m]

Every obstacle is a solid given in the robot's base frame [m]:

- box: ``center (3,)``, ``size (3,)`` full side lengths, ``rotation (3, 3)`` (its axes as columns,
  in the base frame; default the identity).
- sphere: ``center (3,)``, ``radius``.
- capsule: the points within ``radius`` of the segment ``p0``-``p1``.
- half-space: ``{x : n.x <= offset}`` with ``n = normal / |normal|`` and the offset scaled to
  match (``{x : normal.x <= offset}`` either way): the side *opposite* the normal is solid.
- points: the union of balls of ``radius`` around each point ``(P, 3)`` (a point cloud).

``signed_distance`` is exact for each of them (for a box, the distance to its surface outside
and minus the depth inside), negative inside, and differentiable with finite gradients
everywhere (norms use the ``where`` trick at zero). Point clouds are searched in chunks without
autograd for the nearest point, whose distance is then recomputed with autograd.

Bad input raises difik's errors: :class:`~difik.errors.ShapeError` (wrong shape),
:class:`~difik.errors.InvalidArgumentError` (NaN, a negative size or radius, a matrix that is not
a rotation, a name already used), :class:`~difik.errors.InputTypeError` (not numeric).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .errors import InputTypeError, InvalidArgumentError, ShapeError

#: Largest ``max |R^T R - I|`` (and ``|det R - 1|``) accepted for a box rotation.
ROTATION_TOL = 1e-6
#: Elements of the ``(rows, points)`` distance block one chunk of a point cloud search holds.
POINTS_CHUNK = 1 << 22


@dataclass(frozen=True)
class Box:
    name: str
    center: np.ndarray  # (3,) [m]
    size: np.ndarray  # (3,) full side lengths [m]
    rotation: np.ndarray  # (3, 3) box axes as columns, in the base frame


@dataclass(frozen=True)
class Sphere:
    name: str
    center: np.ndarray  # (3,) [m]
    radius: float  # [m]


@dataclass(frozen=True)
class Capsule:
    name: str
    p0: np.ndarray  # (3,) [m]
    p1: np.ndarray  # (3,) [m]
    radius: float  # [m]


@dataclass(frozen=True)
class HalfSpace:
    """``{x : normal.x <= offset}``, ``normal`` of unit length."""

    name: str
    normal: np.ndarray  # (3,) unit
    offset: float  # [m]


@dataclass(frozen=True)
class Points:
    name: str
    points: np.ndarray  # (P, 3) [m]
    radius: float  # [m]


KINDS = (Box, Sphere, Capsule, HalfSpace, Points)


class World:
    """Obstacles in the robot's base frame (see the module docstring for each kind). Mutable:
    ``add_*`` adds one (and returns the world, so calls chain), ``remove`` drops one by name.
    ``len(world)``, ``world.names``, ``world[name]`` and iteration (insertion order) inspect it."""

    def __init__(self):
        self._obstacles: dict[str, object] = {}
        self._version = 0
        self._packed: dict = {}

    # ------------------------------------------------------------------ building

    def add_box(self, name: str, center, size, rotation=None) -> "World":
        """A box: ``center (3,)`` [m], ``size (3,)`` full side lengths [m] (>= 0), ``rotation``
        a ``(3, 3)`` rotation matrix (the box's axes as columns; default the identity)."""
        self._check_name(name)
        what = f"box {name!r}"
        R = np.eye(3) if rotation is None else _rotation(f"rotation of {what}", rotation)
        return self._add(Box(name, _array(f"center of {what}", center, (3,)),
                             _nonnegative(f"size of {what}", _array(f"size of {what}", size,
                                                                     (3,))), R))

    def add_sphere(self, name: str, center, radius) -> "World":
        """A ball: ``center (3,)`` [m], ``radius`` [m] (>= 0)."""
        self._check_name(name)
        what = f"sphere {name!r}"
        return self._add(Sphere(name, _array(f"center of {what}", center, (3,)),
                                _radius(f"radius of {what}", radius)))

    def add_capsule(self, name: str, p0, p1, radius) -> "World":
        """The points within ``radius`` [m] (>= 0) of the segment from ``p0 (3,)`` to
        ``p1 (3,)`` [m] (equal ends: a ball)."""
        self._check_name(name)
        what = f"capsule {name!r}"
        return self._add(Capsule(name, _array(f"p0 of {what}", p0, (3,)),
                                 _array(f"p1 of {what}", p1, (3,)),
                                 _radius(f"radius of {what}", radius)))

    def add_halfspace(self, name: str, normal, offset) -> "World":
        """The solid ``{x : normal.x <= offset}``: everything on the side opposite ``normal``
        (``(3,)``, any nonzero length) of the plane ``normal.x = offset``. A floor at height h:
        ``normal=(0, 0, 1), offset=h``."""
        self._check_name(name)
        what = f"half-space {name!r}"
        n = _array(f"normal of {what}", normal, (3,))
        length = float(np.linalg.norm(n))
        if not length > 1e-12:
            raise InvalidArgumentError(f"normal of {what} must be a nonzero vector, got {n}")
        off = _scalar(f"offset of {what}", offset)
        return self._add(HalfSpace(name, n / length, off / length))

    def add_points(self, name: str, points, radius) -> "World":
        """A point cloud ``(P, 3)`` [m] (a depth camera's), each point a ball of ``radius`` [m]
        (>= 0)."""
        self._check_name(name)
        what = f"points {name!r}"
        p = _array(f"points of {what}", points, None)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise ShapeError(f"points of {what}", p.shape, "(P, 3) with P >= 1: one point per "
                             "row, in the base frame [m]")
        return self._add(Points(name, p, _radius(f"radius of {what}", radius)))

    def in_frame(self, position, rotation) -> "World":
        """A new World of the same obstacles expressed in the frame at ``position (3,)``,
        ``rotation (3, 3)`` (that frame's pose in this world's frame): the world as a robot
        standing at that pose sees it in its base frame."""
        p = _array("position", position, (3,))
        R = _rotation("rotation", rotation)
        Rt = R.T

        def pt(x):
            return Rt @ (np.asarray(x, dtype=np.float64) - p)

        out = World()
        for o in self:
            if isinstance(o, Box):
                out.add_box(o.name, pt(o.center), o.size, Rt @ o.rotation)
            elif isinstance(o, Sphere):
                out.add_sphere(o.name, pt(o.center), o.radius)
            elif isinstance(o, Capsule):
                out.add_capsule(o.name, pt(o.p0), pt(o.p1), o.radius)
            elif isinstance(o, HalfSpace):
                out.add_halfspace(o.name, Rt @ o.normal, o.offset - float(o.normal @ p))
            else:
                out.add_points(o.name, (o.points - p) @ R, o.radius)
        return out

    def remove(self, name: str) -> "World":
        """Drop the obstacle ``name``."""
        if name not in self._obstacles:
            raise InvalidArgumentError(f"no obstacle named {name!r}; the obstacles are: "
                                       f"{', '.join(self._obstacles) or '(none)'}")
        del self._obstacles[name]
        self._changed()
        return self

    def _check_name(self, name):
        if not isinstance(name, str) or not name:
            raise InputTypeError(f"an obstacle's name must be a non-empty str, got {name!r}")
        if name in self._obstacles:
            raise InvalidArgumentError(
                f"an obstacle named {name!r} exists already (names must be unique; the "
                f"obstacles are: {', '.join(self._obstacles)}); remove it first or pick another "
                "name")

    def _add(self, obstacle) -> "World":
        self._obstacles[obstacle.name] = obstacle
        self._changed()
        return self

    def _changed(self):
        self._version += 1
        self._packed.clear()

    # ------------------------------------------------------------------ inspecting

    @property
    def names(self) -> list[str]:
        """The obstacles' names, in the order they were added (the columns of
        ``signed_distance``)."""
        return list(self._obstacles)

    def __len__(self) -> int:
        return len(self._obstacles)

    def __iter__(self):
        return iter(list(self._obstacles.values()))

    def __contains__(self, name) -> bool:
        return name in self._obstacles

    def __getitem__(self, name: str):
        if name not in self._obstacles:
            raise InvalidArgumentError(f"no obstacle named {name!r}; the obstacles are: "
                                       f"{', '.join(self._obstacles) or '(none)'}")
        return self._obstacles[name]

    def __repr__(self) -> str:
        items = ", ".join(f"{type(o).__name__.lower()} {o.name!r}" for o in self)
        return f"World({items})"

    # ------------------------------------------------------------------ distances

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance [m] of points ``x (*batch, 3)`` (base frame) to every obstacle:
        ``(*batch, len(world))``, columns in ``names`` order; negative inside an obstacle.
        Differentiable in ``x``; computed in ``x``'s dtype and device."""
        if not isinstance(x, torch.Tensor) or x.shape[-1:] != (3,):
            raise ShapeError("x", tuple(getattr(x, "shape", ())), "(*batch, 3) tensor of points "
                             "[m]")
        pk = self._tensors(x.dtype, x.device)
        cols = []
        if pk["box"] is not None:
            cols.append(box_sdf(x, *pk["box"]))
        if pk["sphere"] is not None:
            c, r = pk["sphere"]
            cols.append(norm(x[..., None, :] - c) - r)
        if pk["capsule"] is not None:
            cols.append(capsule_sdf(x, *pk["capsule"]))
        if pk["halfspace"] is not None:
            n, off = pk["halfspace"]
            cols.append(x @ n.T - off)
        for pts, r in pk["points"]:
            cols.append(points_sdf(x, pts, r)[..., None])
        if not cols:
            return x.new_zeros(*x.shape[:-1], 0)
        out = torch.cat(cols, -1)
        return out if pk["order"] is None else out[..., pk["order"]]

    def signed_distance_numpy(self, x: np.ndarray, gradient: bool = False):
        """float64 numpy twin of :meth:`signed_distance` (the CPU IK's collision checks):
        ``x (M, 3)`` -> ``d (M, len(world))`` [m], and with ``gradient=True`` also
        ``grad (M, len(world), 3)``, each obstacle's unit gradient in ``x`` (the direction that
        increases the distance fastest; at a point where it is not unique, e.g. the centre of a
        ball, one of them or zero). Same formulas as the torch fields (pinned by the tests),
        each kind of obstacle at once."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3:
            raise ShapeError("x", x.shape, "(M, 3) array of points [m]")
        kinds = self._numpy_fields()
        M = x.shape[0]
        if len(kinds) == 1 and kinds[0][0] is None:  # one kind, in order
            return kinds[0][1](x, gradient)
        d = np.empty((M, len(self)))
        g = np.empty((M, len(self), 3)) if gradient else None
        for cols, f in kinds:
            if gradient:
                d[:, cols], g[:, cols] = f(x, True)
            else:
                d[:, cols] = f(x, False)
        return (d, g) if gradient else d

    def signed_distance_numpy_one(self, x: np.ndarray, obstacle: np.ndarray) -> np.ndarray:
        """``(M,)`` the signed distance of each point ``x (M, 3)`` to its own obstacle
        ``obstacle (M,)`` (indices into ``names``), each obstacle's field on its points only."""
        d = np.empty(x.shape[0])
        fields = self._single_fields()
        for k in np.unique(obstacle).tolist():
            m = obstacle == k
            d[m] = fields[k](x[m], False)[:, 0]
        return d

    def _single_fields(self) -> list:
        fields = self._packed.get("numpy_one")
        if fields is None:
            fields = self._packed["numpy_one"] = [_numpy_field(type(o), [o]) for o in self]
        return fields

    def _numpy_fields(self) -> list:
        """Per kind of obstacle: its columns (None: all, in order) and ``f(x (M, 3),
        gradient) -> d (M, n)`` (and ``grad (M, n, 3)``), float64."""
        fields = self._packed.get("numpy")
        if fields is None:
            fields = []
            names = self.names
            for kind in KINDS:
                obs = [o for o in self if isinstance(o, kind)]
                if obs:
                    cols = np.array([names.index(o.name) for o in obs], dtype=np.int64)
                    fields.append((cols, _numpy_field(kind, obs)))
            if len(fields) == 1:
                fields = [(None, fields[0][1])]
            self._packed["numpy"] = fields
        return fields

    def signed_distance_casadi(self, x) -> list:
        """CasADi twin of :meth:`signed_distance` (the IPOPT constraints of
        :func:`difik.ik.solve_casadi`): ``x`` a CasADi ``(3, M)`` expression (points as
        columns) -> one expression per obstacle, in ``names`` order, whose columns are the
        points' signed distances [m]: ``(1, M)`` for a box, sphere, capsule or half-space,
        ``(P, M)`` for a point cloud (a column's least entry is its distance; the caller takes a
        smooth minimum). Square roots are guarded so that their derivatives stay finite where
        the argument vanishes (inside a box, at a centre)."""
        import casadi as ca

        M = x.shape[1]

        def safe_norm(v):  # column norms (1, M)
            n2 = ca.sum1(v * v)
            return ca.sqrt(ca.fmax(n2, 1e-300)) * (n2 > 0)

        def col(a):
            return ca.repmat(ca.DM(np.asarray(a, dtype=np.float64).reshape(3, 1)), 1, M)

        out = []
        for o in self:
            if isinstance(o, Box):
                local = ca.mtimes(ca.DM(o.rotation).T, x - col(o.center))
                qv = ca.fabs(local) - col(0.5 * o.size)
                inside = ca.fmin(ca.fmax(qv[0, :], ca.fmax(qv[1, :], qv[2, :])), 0)
                out.append(safe_norm(ca.fmax(qv, 0)) + inside)
            elif isinstance(o, Sphere):
                out.append(safe_norm(x - col(o.center)) - o.radius)
            elif isinstance(o, Capsule):
                d = o.p1 - o.p0
                L2 = float(d @ d)
                rel = x - col(o.p0)
                if L2 > 0:
                    t = ca.fmin(ca.fmax(ca.mtimes(ca.DM(d).T, rel) / L2, 0), 1)  # (1, M)
                    rel = rel - ca.mtimes(ca.DM(d), t)
                out.append(safe_norm(rel) - o.radius)
            elif isinstance(o, HalfSpace):
                out.append(ca.mtimes(ca.DM(o.normal).T, x) - o.offset)
            else:  # Points
                out.append(ca.vertcat(*[safe_norm(x - col(p)) for p in o.points]) - o.radius)
        return out

    def _tensors(self, dtype, device) -> dict:
        """The obstacles as tensors by kind, and the permutation back to insertion order."""
        key = (dtype, torch.device(device))
        pk = self._packed.get(key)
        if pk is not None:
            return pk
        kw = dict(dtype=dtype, device=device)

        def t(a):
            return torch.as_tensor(np.asarray(a, dtype=np.float64), **kw)

        by = {k: [o for o in self if isinstance(o, k)] for k in KINDS}
        boxes, spheres, caps, halves = by[Box], by[Sphere], by[Capsule], by[HalfSpace]
        pk = {
            "box": None if not boxes else (t([o.center for o in boxes]),
                                           t([o.rotation for o in boxes]),
                                           t([0.5 * o.size for o in boxes])),
            "sphere": None if not spheres else (t([o.center for o in spheres]),
                                                t([o.radius for o in spheres])),
            "capsule": None if not caps else (t([o.p0 for o in caps]), t([o.p1 for o in caps]),
                                              t([o.radius for o in caps])),
            "halfspace": None if not halves else (t([o.normal for o in halves]),
                                                  t([o.offset for o in halves])),
            "points": [(t(o.points), float(o.radius)) for o in by[Points]],
        }
        cat_order = [o.name for k in KINDS for o in by[k]]
        where = {n: i for i, n in enumerate(cat_order)}
        perm = [where[n] for n in self._obstacles]
        pk["order"] = (None if perm == list(range(len(perm)))
                       else torch.as_tensor(perm, dtype=torch.long, device=device))
        self._packed[key] = pk
        return pk


# --------------------------------------------------------------------------------------------
# Signed distance fields (numpy, float64: the CPU IK's checks)
# --------------------------------------------------------------------------------------------


def _unit(v, n):
    return v / np.where(n > 0, n, 1.0)[..., None]


def _dot3(a, b):
    """``a . b`` over a last axis of size 3, written out (numpy's reductions over a size-3 axis
    cost ~100 ns per output, several times the three products)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _numpy_field(kind, obs):
    """``f(x (M, 3), gradient) -> d (M, n)`` (and ``grad (M, n, 3)``) of the obstacles
    ``obs`` of one kind."""
    if kind is Box:
        c = np.array([o.center for o in obs])
        R_cat = np.concatenate([o.rotation for o in obs], 1)  # (3, 3 B): [R_1 | R_2 ...]
        off = np.einsum("bk,bkj->bj", c, np.array([o.rotation for o in obs])).reshape(-1)
        h = np.array([0.5 * o.size for o in obs])
        Rs = np.array([o.rotation for o in obs])
        nb = len(obs)

        def box(x, gradient):
            local = (x @ R_cat - off).reshape(-1, nb, 3)  # R_b^T (x - c_b)
            qv = np.abs(local) - h
            qp = np.maximum(qv, 0.0)
            out = np.sqrt(_dot3(qp, qp))
            d = out + np.minimum(np.maximum(np.maximum(qv[..., 0], qv[..., 1]), qv[..., 2]), 0.0)
            if not gradient:
                return d
            sgn = np.where(local >= 0, 1.0, -1.0)
            g_in = np.zeros_like(local)
            np.put_along_axis(g_in, qv.argmax(-1)[..., None], 1.0, -1)
            gl = np.where((out > 0)[..., None], sgn * qp / np.where(out > 0, out, 1.0)[..., None],
                          sgn * g_in)
            return d, np.einsum("bjk,mbk->mbj", Rs, gl)
        return box
    if kind is Sphere:
        c = np.array([o.center for o in obs])
        r = np.array([o.radius for o in obs])

        def sphere(x, gradient):
            v = x[:, None, :] - c
            n = np.sqrt(_dot3(v, v))
            return (n - r, _unit(v, n)) if gradient else n - r
        return sphere
    if kind is Capsule:
        p0 = np.array([o.p0 for o in obs])
        dd = np.array([o.p1 - o.p0 for o in obs])
        r = np.array([o.radius for o in obs])
        L2 = (dd * dd).sum(-1)

        def capsule(x, gradient):
            rel = x[:, None, :] - p0
            t = np.clip(_dot3(rel, dd) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
            rel = rel - np.where(L2 > 0, t, 0.0)[..., None] * dd
            n = np.sqrt(_dot3(rel, rel))
            return (n - r, _unit(rel, n)) if gradient else n - r
        return capsule
    if kind is HalfSpace:
        nrm = np.array([o.normal for o in obs])
        off = np.array([o.offset for o in obs])

        def halfspace(x, gradient):
            d = x @ nrm.T - off
            return (d, np.broadcast_to(nrm, (x.shape[0], *nrm.shape))) if gradient else d
        return halfspace
    clouds = [(o.points, (o.points * o.points).sum(-1), o.radius) for o in obs]

    def points(x, gradient):
        M = x.shape[0]
        d = np.empty((M, len(clouds)))
        g = np.empty((M, len(clouds), 3)) if gradient else None
        for k, (pts, p2, r) in enumerate(clouds):
            idx = np.empty(M, dtype=np.int64)
            rows = max(1, POINTS_CHUNK // max(len(pts), 1))
            for s in range(0, M, rows):
                xs = x[s:s + rows]
                idx[s:s + rows] = (_dot3(xs, xs)[:, None] + p2 - 2.0 * xs @ pts.T).argmin(-1)
            v = x - pts[idx]
            n = np.sqrt(_dot3(v, v))
            d[:, k] = n - r
            if gradient:
                g[:, k] = _unit(v, n)
        return (d, g) if gradient else d
    return points


# --------------------------------------------------------------------------------------------
# Signed distance fields (torch, differentiable)
# --------------------------------------------------------------------------------------------


def dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a . b`` over a last axis of size 3, written out: a reduction over a size-3 axis is
    several times slower on the CPU than three elementwise products."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def norm(v: torch.Tensor) -> torch.Tensor:
    """``|v|`` over a last axis of size 3, with a zero (not NaN) gradient at ``v = 0``: the
    square root only ever sees positive numbers (``where`` picks 0 afterwards), so its backward
    stays finite."""
    n2 = dot3(v, v)
    pos = n2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, n2, torch.ones_like(n2))),
                       torch.zeros_like(n2))


def box_sdf(x, center, rotation, half):
    """Signed distance of ``x (*batch, 3)`` to boxes ``center (B, 3)``, ``rotation (B, 3, 3)``,
    ``half (B, 3)`` half side lengths: ``(*batch, B)``. Outside: the Euclidean distance to the
    box; inside: minus the distance to the nearest face."""
    nb = center.shape[0]
    # box coordinates R^T (x - c) of every point in every box: one matrix product
    R_cat = rotation.transpose(0, 1).reshape(3, 3 * nb)  # [:, 3b:3b+3] = R_b
    offset = torch.einsum("bk,bkj->bj", center, rotation).reshape(3 * nb)  # R_b^T c_b
    local = (x @ R_cat - offset).reshape(*x.shape[:-1], nb, 3)
    q = local.abs() - half
    outside = norm(q.clamp(min=0))
    inside = torch.maximum(torch.maximum(q[..., 0], q[..., 1]), q[..., 2]).clamp(max=0)
    return outside + inside


def capsule_sdf(x, p0, p1, radius):
    """Signed distance of ``x (*batch, 3)`` to capsules ``p0, p1 (C, 3)``, ``radius (C,)``:
    ``(*batch, C)``."""
    d = p1 - p0
    L2 = dot3(d, d)
    rel = x[..., None, :] - p0
    t = (dot3(rel, d) / torch.where(L2 > 0, L2, torch.ones_like(L2))).clamp(0, 1)
    t = torch.where(L2 > 0, t, torch.zeros_like(t))  # a degenerate capsule is a ball at p0
    return norm(rel - t[..., None] * d) - radius


def points_sdf(x, points, radius: float):
    """Signed distance of ``x (*batch, 3)`` to the union of balls of ``radius`` around
    ``points (P, 3)``: ``(*batch,)``. The nearest point is found in chunks without autograd
    (``|x|^2 + |p|^2 - 2 x.p``), then its distance recomputed exactly, with autograd."""
    flat = x.reshape(-1, 3)
    M, P = flat.shape[0], points.shape[0]
    idx = torch.empty(M, dtype=torch.long, device=x.device)
    with torch.no_grad():
        fd = flat.detach()
        p2 = dot3(points, points)
        rows = max(1, POINTS_CHUNK // max(P, 1))
        for s in range(0, M, rows):
            xs = fd[s:s + rows]
            d2 = torch.addmm(dot3(xs, xs)[:, None] + p2, xs, points.T, alpha=-2.0)
            idx[s:s + rows] = d2.argmin(-1)
    nearest = points[idx].reshape(x.shape)
    return norm(x - nearest) - radius


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _array(name: str, value, shape) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        a = np.asarray(value)
    except Exception as exc:
        raise InputTypeError(f"{name} must be numeric, got {type(value).__name__}") from exc
    if a.dtype.kind not in "biuf":
        raise InputTypeError(f"{name} must be numeric, got {value!r}")
    a = a.astype(np.float64)
    if shape is not None and a.shape != shape:
        raise ShapeError(name, a.shape, f"{shape}: coordinates in the base frame [m]"
                         if shape == (3,) else str(shape))
    if not np.isfinite(a).all():
        raise InvalidArgumentError(f"{name} must be finite, got {a.tolist()}")
    return a


def _scalar(name: str, value) -> float:
    a = _array(name, value, None)
    if a.shape not in ((), (1,)):
        raise ShapeError(name, a.shape, "a number (shape ())")
    return float(a.reshape(()))


def _radius(name: str, value) -> float:
    r = _scalar(name, value)
    if r < 0:
        raise InvalidArgumentError(f"{name} must be >= 0 [m], got {r}")
    return r


def _nonnegative(name: str, a: np.ndarray) -> np.ndarray:
    if (a < 0).any():
        raise InvalidArgumentError(f"{name} must be >= 0 in every axis (full side lengths [m]), "
                                   f"got {a.tolist()}")
    return a


def _rotation(name: str, value) -> np.ndarray:
    R = _array(name, value, None)
    if R.shape != (3, 3):
        raise ShapeError(name, R.shape, "(3, 3) rotation matrix")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > ROTATION_TOL or abs(det - 1) > ROTATION_TOL:
        raise InvalidArgumentError(
            f"{name} is not a rotation matrix (max |R^T R - I| = {err:.2e}, det = {det:.6f}); "
            f"pass a (3, 3) orthonormal matrix with det +1 (tolerance {ROTATION_TOL}), or None")
    return R
