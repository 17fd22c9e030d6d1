"""Seeds and the float64 numpy FK behind them: the seed table of cold starts, the sampler.

:class:`SeedTable` holds configurations with their poses; the IK loops start a cold target from
the entries nearest it (:mod:`difik.ik.sx`). :func:`sampler` draws configurations inside the
limits from the caller's generator (``robot.sample``'s distribution without its tensors).
:class:`ChainFK` is the chain kernel's arithmetic in numpy (the table's FK for a serial chain),
:class:`TorchFK` the robot's torch kernel for everything else.
"""

from __future__ import annotations

import math

import numpy as np
import torch

#: Levi-Civita as a (9, 3) matrix: the cross products of (z_k, d_k) pairs are one matmul of
#: their outer products.
_EPS = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_j, _k, _i], _EPS[_k, _j, _i] = 1.0, -1.0
_EPS = _EPS.reshape(9, 3)

class ChainFK:
    """FK and Jacobian of a serial chain in float64 numpy (the kernel's arithmetic, few ops)."""

    def __init__(self, spec):
        from ..kinematics import Kernel

        k = Kernel(spec, torch.float64, torch.device("cpu"))
        self.A = k.A.numpy()
        self.B = k.B.numpy()
        self.C = k.C.numpy()
        self.P_last = k.P_last.numpy()
        self.rev = np.asarray(spec.is_revolute, dtype=bool)
        self.all_rev = bool(self.rev.all())
        self.n = spec.dof

    def joint_transforms(self, q):
        """q (R, n) -> G (n, R, 4, 4): each joint's ``P[i-1] Z_i(q_i)``, joints first, so that
        every product reads contiguous (R, 4, 4) blocks."""
        if self.all_rev:
            f, g = np.cos(q), np.sin(q)
        else:
            f = np.where(self.rev, np.cos(q), q)
            g = np.where(self.rev, np.sin(q), 0.0)
        G = self.A[:, None] + f.T[:, :, None, None] * self.B[:, None]
        G += g.T[:, :, None, None] * self.C[:, None]
        return G

    def __call__(self, q):
        """q (R, n) -> T (R, 4, 4), J (R, 6, n)."""
        R, n = q.shape
        G = self.joint_transforms(q)
        Tp = np.empty((n, R, 4, 4))
        Tp[0] = G[0]
        for i in range(1, n):
            np.matmul(Tp[i - 1], G[i], out=Tp[i])
        T = Tp[-1] @ self.P_last
        z = Tp[:, :, :3, 2].transpose(1, 0, 2)  # (R, n, 3)
        d = T[:, None, :3, 3] - Tp[:, :, :3, 3].transpose(1, 0, 2)
        v = (z[..., :, None] * d[..., None, :]).reshape(R, n, 9) @ _EPS  # z x d
        J = np.empty((R, 6, n))
        if self.all_rev:
            J[:, :3] = v.transpose(0, 2, 1)
            J[:, 3:] = z.transpose(0, 2, 1)
        else:
            rev = self.rev[:, None]
            J[:, :3] = np.where(rev, v, z).transpose(0, 2, 1)
            J[:, 3:] = np.where(rev, z, 0.0).transpose(0, 2, 1)
        return T, J

    def fk(self, q):
        """q (R, n) -> T (R, 4, 4) only."""
        n = q.shape[1]
        G = self.joint_transforms(q)
        T = G[0]
        for i in range(1, n):
            T = T @ G[i]
        return T @ self.P_last


class TorchFK:
    """FK and Jacobian through the robot's own torch kernel (any robot, any frames)."""

    def fk(self, q):
        """q (R, dof) -> T (R, [F,] 4, 4) only."""
        with torch.no_grad():
            qt = torch.from_numpy(q)
            T = self.robot.fk(qt) if self.frames is None else self.robot.fk(qt, frame=self.frames)
        return T.numpy()

    def __init__(self, robot, frames=None):
        self.robot = robot.to(torch.float64, "cpu") if (
            robot.dtype != torch.float64 or robot.device.type != "cpu") else robot
        self.frames = frames

    def __call__(self, q):
        with torch.no_grad():
            qt = torch.from_numpy(q)
            if self.frames is None:
                T, J = self.robot.fk_and_jacobian(qt)
            else:
                T, J = self.robot.fk_and_jacobian(qt, frame=self.frames)
        return T.numpy(), np.ascontiguousarray(J.numpy())


def fk_function(robot, frames=None):
    """The fastest float64 numpy FK + Jacobian function for ``robot`` (cached on it): the chain
    kernel in numpy for a serial chain whose joints are the coordinates, else the robot's torch
    kernel (trees, several frames, mimic joints)."""
    key = ("_difik_ik_fk", None if frames is None else tuple(frames))
    cache = robot.data.ik
    fn = cache.get(key)
    if fn is not None:
        return fn
    fn = None
    if frames is None:
        try:
            fn = ChainFK(robot.spec)
        except Exception:  # a tree, or a chain with mimic joints: the torch kernel
            fn = None
    if fn is None:
        fn = TorchFK(robot, frames)
    cache[key] = fn
    return fn


def draw_bounds(lower, upper):
    """``(low, span)`` of :func:`sampler`'s draws: coordinates without finite limits (a floating
    base's virtual joints) are never drawn (0)."""
    bounded = np.isfinite(lower) & np.isfinite(upper)
    return np.where(bounded, lower, 0.0), np.where(bounded, upper - lower, 0.0)


def sampler(robot, generator, lower=None, upper=None, bounds=None):
    """k -> (k, dof) float64 numpy configurations uniform inside the limits (``robot.sample``'s
    distribution and generator stream, without its per-call tensor conversions); ``lower``,
    ``upper``: the limits as float64 numpy arrays when the caller has them already, or
    ``bounds``: their :func:`draw_bounds`."""
    if bounds is None:
        lo = robot.lower.detach().cpu().double().numpy() if lower is None else lower
        hi = robot.upper.detach().cpu().double().numpy() if upper is None else upper
        bounds = draw_bounds(lo, hi)
    lo, span = bounds
    dof = len(lo)

    def sample(k):
        u = torch.rand(int(k), dof, generator=generator, dtype=torch.float64).numpy()
        return lo + u * span

    return sample


def best_per_target(pid, rank):
    """For rows of targets ``pid`` ranked by ``rank`` (lower is better; NaN last): each target's
    best row, as ``(targets, rows, ranks)``."""
    rank = np.where(np.isnan(rank), np.inf, rank)
    order = np.lexsort((rank, pid))
    p = pid[order]
    first = np.ones(len(p), bool)
    first[1:] = p[1:] != p[:-1]
    return p[first], order[first], rank[order][first]


#: Rows the SX loop grows to (over all open targets) once a target takes longer than
#: ``_GROW_AFTER`` iterations: more seeds in parallel cost little at these sizes.
_TAIL_ROWS = 64
_GROW_AFTER = 8
#: ... and after ``_LONG_AFTER`` iterations (the SX loop's own row counts: difik.ik.sx).
_LONG_AFTER = 20


class SeedTable:
    """Configurations with their end-effector poses, for the first seed of cold starts: the
    table's nearest pose to a target (position distance plus ``w^2 / 2`` times the squared
    Frobenius distance of the rotations) starts closer than a random configuration, so a target
    converges in fewer iterations (Panda: 67% of targets within 5 steps from it, 2% from a random
    seed). Built once per robot from a fixed-seed draw (results do not depend on the caller's
    generator through it); restarts stay random.

    The search is local: the table is bucketed by position on a grid of ``CELLS`` cells along
    the longest side of its workspace's bounding box, and a target is compared with the entries
    of its own cell (a few hundred), or with the whole table where its cell is empty."""

    SIZE = 65536
    CELLS = 7

    def __init__(self, robot, fkc: ChainFK):
        g = torch.Generator().manual_seed(0x5EED)
        lo = robot.lower.detach().cpu().double().numpy()
        hi = robot.upper.detach().cpu().double().numpy()
        u = torch.rand(self.SIZE, robot.dof, generator=g, dtype=torch.float64).numpy()
        self.q = lo + u * (hi - lo)
        T = fkc.fk(self.q)
        p = T[:, :3, 3]
        # |p - p_t|^2 + w^2/2 |R - R_t|^2 = |p_t|^2 + 3 w^2 + [|p|^2, p, R] . [1, -2 p_t, -w^2 R_t]
        self.features = np.concatenate([(p * p).sum(-1, keepdims=True), p,
                                        T[:, :3, :3].reshape(-1, 9)], 1)
        self.origin = p.min(0)
        self.h = max(float((p.max(0) - self.origin).max()) / self.CELLS, 1e-9)
        keys = self._keys(p)
        order = np.lexsort(keys.T[::-1])
        ks = keys[order]
        cut = np.nonzero((ks[1:] != ks[:-1]).any(-1))[0] + 1
        self.cells = {tuple(int(v) for v in ks[i]): (self.features[grp], self.q[grp])
                      for i, grp in zip(np.concatenate([[0], cut]), np.split(order, cut))}

    def _keys(self, p):
        return np.floor((p - self.origin) / self.h).astype(np.int64)

    def nearest(self, p_t, R_t, k, w=1.0):
        """``(N, k, dof)``: the k nearest configurations of each target (in its cell),
        :meth:`_nearest_one` each."""
        N = len(p_t)
        rs = [None] * N if R_t is None else R_t.reshape(N, 9).tolist()
        if N == 1:  # one target (a single call): its few array operations alone
            return self._nearest_one(p_t[0].tolist(), rs[0], k, w)[None]
        out = np.empty((N, k, self.q.shape[1]))
        for i, (p, r) in enumerate(zip(p_t.tolist(), rs)):
            out[i] = self._nearest_one(p, r, k, w)
        return out

    def _nearest_one(self, p, r, k, w):
        """The ``(k, dof)`` nearest entries, nearest first, of one target ``p`` (3 floats),
        ``r`` (9 floats or None)."""
        o, h = self.origin.tolist(), self.h
        key = (math.floor((p[0] - o[0]) / h), math.floor((p[1] - o[1]) / h),
               math.floor((p[2] - o[2]) / h))
        F, Q = self.cells.get(key, (None, None))
        if F is None or len(F) < k:
            F, Q = self.features, self.q
        ww = -(w * w)
        v = np.array([1.0, -2.0 * p[0], -2.0 * p[1], -2.0 * p[2]]
                     + ([0.0] * 9 if r is None else [ww * x for x in r]))
        d = F @ v
        if k > 8:
            idx = np.argpartition(d, k - 1)[:k]
            return Q[idx[np.argsort(d[idx])]]
        idx = []  # the k least in order, one argmin each (a few us; argpartition's ~25)
        for _ in range(k):
            i = int(d.argmin())
            idx.append(i)
            d[i] = np.inf
        return Q.take(idx, 0)


def seed_table(robot, fkc):
    """The robot's :class:`SeedTable` (cached on it)."""
    cache = robot.data.ik
    t = cache.get("seed_table")
    if t is None:
        t = cache["seed_table"] = SeedTable(robot, fkc)
    return t


# ------------------------------------------------------------------------------------------------
# Several frames: each frame's table, combined
# ------------------------------------------------------------------------------------------------


class _FrameFK:
    """``fk(q (N, dof)) -> (N, 4, 4)`` of one frame through the robot's torch kernel."""

    def __init__(self, robot, frame):
        import torch

        self.robot, self.frame, self.torch = robot.to(torch.float64, "cpu"), frame, torch

    def fk(self, q):
        with self.torch.no_grad():
            return self.robot.fk(self.torch.from_numpy(q), frame=self.frame).numpy()


class FramesTable:
    """Cold-start seeds for several frames: each frame's own :class:`SeedTable` (the
    configurations whose pose of that frame is nearest its target), combined coordinate by
    coordinate: a frame's chain takes its coordinates from its nearest entries (the first frame
    in the dict wins a coordinate that several chains share, a torso), the coordinates that no
    frame's chain moves start mid-range."""

    def __init__(self, robot, frames, kinds):
        cache = robot.data.ik
        self.tables, self.coords, self.kinds = [], [], list(kinds)
        from . import com

        for f in frames:
            if com.is_com(robot, f):  # no table: the frames' chains seed the coordinates
                self.tables.append(None)
                self.coords.append(np.zeros(0, dtype=np.int64))
                continue
            t = cache.get(("seed_table", f))
            if t is None:
                t = cache[("seed_table", f)] = SeedTable(robot, _FrameFK(robot, f))
            self.tables.append(t)
            self.coords.append(np.unique(np.asarray(robot.chain(f).coord, dtype=np.int64)))
        lo = robot.lower.detach().cpu().double().numpy()
        hi = robot.upper.detach().cpu().double().numpy()
        self.mid = 0.5 * (lo + hi)

    def nearest_rows(self, tgt, k, w=1.0):
        """``(N, k, dof)`` seeds for targets ``tgt (N, 12 F)`` (the kernel's layout)."""
        N = len(tgt)
        out = np.empty((N, k, len(self.mid)))
        out[:] = self.mid
        for i in reversed(range(len(self.tables))):
            if self.tables[i] is None:
                continue
            t = tgt[:, 12 * i:12 * i + 12]
            R_t = t[:, 3:].reshape(N, 3, 3) if self.kinds[i] == "pose" else None
            near = self.tables[i].nearest(np.ascontiguousarray(t[:, :3]), R_t, k, w)
            c = self.coords[i]
            out[:, :, c] = near[:, :, c]
        return out


def frames_table(robot, frames, kinds) -> FramesTable:
    """The :class:`FramesTable` of these frames (cached on the robot; each frame's table once)."""
    cache = robot.data.ik
    key = ("frames_table", tuple(frames), tuple(kinds))
    t = cache.get(key)
    if t is None:
        t = cache[key] = FramesTable(robot, frames, kinds)
    return t


class GroupsTable:
    """Cold-start seeds of a :class:`difik.ik.sx.GroupsKernel`: each group's from its frames'
    :class:`FramesTable` (each frame's :class:`SeedTable`), on the kernel's
    coordinates."""

    def __init__(self, robot, kern, frames, kinds):
        self.parts, f = [], 0
        for k, (_, t, c), cg in zip(kern.groups, kern.slices, kern.group_coords):
            ft = frames_table(robot, frames[f:f + k.F], kinds[f:f + k.F])
            self.parts.append((ft, t, t + 12 * k.F, c, c + k.n, cg))
            f += k.F
        self.n = kern.n
        # one target of groups of one frame each (two grippers): each group's rows straight
        # from its frame's table (a group's coordinates are its frame's chain, which
        # FramesTable takes from that table), without the layers' arrays
        self.one = None
        if all(len(ft.tables) == 1 and ft.tables[0] is not None and
               np.array_equal(ft.coords[0], cg) for ft, *_, cg in self.parts):
            self.one = [(ft.tables[0], ta, ft.kinds[0] == "pose", qa, qb, cg)
                        for ft, ta, _, qa, qb, cg in self.parts]

    def nearest_rows(self, tgt, k, w=1.0):
        """``(N, k, n)`` seeds for targets ``tgt (N, 12 F)`` (the kernel's layout)."""
        out = np.empty((len(tgt), k, self.n))
        if len(tgt) == 1 and self.one is not None:
            t = tgt[0].tolist()
            for table, ta, pose, qa, qb, cg in self.one:
                out[0, :, qa:qb] = table._nearest_one(
                    t[ta:ta + 3], t[ta + 3:ta + 12] if pose else None, k, w)[:, cg]
            return out
        for ft, ta, tb, qa, qb, cg in self.parts:
            out[:, :, qa:qb] = ft.nearest_rows(tgt[:, ta:tb], k, w)[:, :, cg]
        return out
