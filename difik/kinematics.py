"""The batched forward-kinematics and Jacobian kernel.

It works on the folded chain of :mod:`difik.urdf`::

    T_base_ee(q) = P[0] Z_1(q_1) P[1] Z_2(q_2) ... Z_n(q_n) P[n]

with each joint moving along or about its local z axis. Two implementations of the same
arithmetic serve different batch sizes, because eager PyTorch pays a few microseconds per
operation while a batched 4x4 matmul on the CPU is slow per element:

- *small batches* build every joint's transform in one shot, ``G_i = A_i + f_i B_i + g_i C_i``
  (``f, g = cos q, sin q`` for revolute joints and ``q, 0`` for prismatic ones, with the constant
  offset ``P[i-1]`` already folded into ``A, B, C``), then chain them with ``torch.bmm`` on
  unbound views: the fewest, cheapest ops, since per-op overhead is what small batches pay.
- *large batches* keep the pose as a structure of arrays, columns x rows x batch ``(4, 3, B)``:
  the constant offset is one large GEMM ``P^T @ T`` and the joint rotation is four multiply-adds on
  contiguous columns, so every op streams over long contiguous vectors.

The Jacobian comes out of the same pass: after joint i, column 2 of the pose is the joint axis
``z_i`` in the base frame and column 3 its origin ``p_i``, so (geometric Jacobian, rows [v; w], at
the end-effector origin, base-aligned) ``J_i = [z_i x (p_ee - p_i); z_i]`` for a revolute joint and
``[z_i; 0]`` for a prismatic one. Everything is plain autograd-able torch (double backward too).
"""

from __future__ import annotations

import math
import mmap
import threading
import weakref

import numpy as np
import torch

from .urdf import ChainSpec

#: Batches at least this large use the structure-of-arrays path.
SOA_MIN_BATCH = 256
#: The tree kernel's large-batch pass runs chunks of FRAME_CHUNK configurations, longer ones (up
#: to MAX_FRAME_CHUNK) while its joint slots take at most SLOT_BYTES, and at most CACHE_BYTES of
#: working set with the output (within a last-level cache). Each op of the pass costs a fixed
#: overhead per chunk, which small trees (few slots) spread over longer chunks; larger trees miss
#: the cache sooner. Measured (float32, one thread, batch 10k): Talos best at 2048, Baxter and the
#: Allegro hand near 4096, the SO-101 as a tree and the Panda with its fingers at 8192.
FRAME_CHUNK = 2048
MAX_FRAME_CHUNK = 8192
SLOT_BYTES = 6 << 20
CACHE_BYTES = 1 << 24
#: The frame pass's rows are FRAME_CHUNK + SLOT_PAD long (see _FramePass).
SLOT_PAD = 32
#: Outputs above this size get their own mapping with transparent huge pages (below): glibc's
#: largest threshold for mapping a block anew; smaller blocks are reused from its heap.
HUGE_MIN_BYTES = 1 << 25
#: At most this many bytes of freed output mappings are kept for reuse (0: none).
POOL_MAX_BYTES = 1 << 28
_HUGE = 1 << 21
_MADV_HUGEPAGE = getattr(mmap, "MADV_HUGEPAGE", None)
_pool: dict = {}  # mapping size -> freed mappings of that size
_pool_bytes = 0
_pool_lock = threading.Lock()


def _take_mapping(size: int):
    """A freed mapping of ``size`` bytes from the pool, or None."""
    global _pool_bytes
    with _pool_lock:
        free = _pool.get(size)
        if not free:
            return None
        _pool_bytes -= size
        return free.pop()


def _give_mapping(mm, size: int) -> None:
    """Called when the last tensor on ``mm`` is gone: keep it for reuse, within the budget."""
    global _pool_bytes
    with _pool_lock:
        if _pool_bytes + size <= POOL_MAX_BYTES:
            _pool.setdefault(size, []).append(mm)
            _pool_bytes += size


def release_output_pool() -> None:
    """Unmap every freed output mapping kept for reuse."""
    global _pool_bytes
    with _pool_lock:
        _pool.clear()
        _pool_bytes = 0


def empty_output(shape, dtype: torch.dtype, device: torch.device, zero: bool = False):
    """An uninitialised (``zero``: zeroed) output tensor; large CPU ones from an anonymous
    mapping advised to transparent huge pages (Linux), reused once its tensors are gone.

    glibc maps every block above 32 MB anew, so the first write to each of its 4 KB pages
    faults: for a whole humanoid's frames at batch 10k (38 MB) that was a third of the call.
    With 2 MB pages there are 512 times fewer faults, and the kernel hands out zeroed memory. A
    fresh mapping still costs the kernel's zeroing of every page (~3 ms for 38 MB here), so when
    the last tensor on a mapping dies it goes back to a pool (at most ``POOL_MAX_BYTES``, sizes
    rounded to 2 MB) and the next uninitialised output of that size reuses it, already mapped:
    what a loop over batches does. The tensor keeps its mapping alive (``torch.frombuffer`` on
    a numpy view whose finalizer returns the mapping). Elsewhere: ``torch.empty``/``zeros``."""
    n = math.prod(shape)
    itemsize = torch.empty((), dtype=dtype).element_size()
    nbytes = n * itemsize
    if device.type != "cpu" or _MADV_HUGEPAGE is None or nbytes <= HUGE_MIN_BYTES:
        return (torch.zeros if zero else torch.empty)(shape, dtype=dtype, device=device)
    size = -(-nbytes // _HUGE) * _HUGE + _HUGE
    # a zeroed buffer always maps anew: the kernel zeroes only the pages that get written, and
    # a Jacobian buffer is mostly zeros that are never written
    mm = None if zero else _take_mapping(size)
    if mm is None:
        try:
            mm = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
            mm.madvise(_MADV_HUGEPAGE)
        except (OSError, ValueError):  # no anonymous mappings or no THP: the allocator's memory
            return (torch.zeros if zero else torch.empty)(shape, dtype=dtype, device=device)
    owner = np.frombuffer(mm, dtype=np.uint8)
    weakref.finalize(owner, _give_mapping, mm, size).atexit = False
    return torch.frombuffer(owner, dtype=dtype, count=n).view(shape)


def fold_joint_constants(P: torch.Tensor, rev: torch.Tensor):
    """``P (n, 4, 4)`` float64, ``rev (n,)`` bool -> ``A, B, C (n, 4, 4)`` with
    ``P[i] Z_i(q) = A_i + f B_i + g C_i``: ``f, g = cos q, sin q`` (revolute) or ``q, 0``
    (prismatic). Revolute: ``Z(q) = diag(0,0,1,1) + cos q diag(1,1,0,0) + sin q S`` with
    ``S = e1 e0^T - e0 e1^T``; prismatic: ``Z(q) = I + q E_23``."""
    Dz = torch.diag(torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=torch.float64))
    Dxy = torch.diag(torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64))
    S = torch.zeros(4, 4, dtype=torch.float64)
    S[1, 0], S[0, 1] = 1.0, -1.0
    E23 = torch.zeros(4, 4, dtype=torch.float64)
    E23[2, 3] = 1.0
    r = rev[:, None, None]
    A = torch.where(r, P @ Dz, P)
    B = torch.where(r, P @ Dxy, P @ E23)
    C = torch.where(r, P @ S, torch.zeros_like(P))
    return A, B, C


class Kernel:
    """The chain's constants in one dtype and device, and the FK/Jacobian functions over them."""

    def __init__(self, spec: ChainSpec, dtype: torch.dtype, device: torch.device):
        n = spec.dof
        self.dof = n
        P = torch.as_tensor(spec.P, dtype=torch.float64)  # fold in float64, then cast
        rev = torch.as_tensor(spec.is_revolute)
        self.all_revolute = bool(rev.all())
        self.any_revolute = bool(rev.any())
        A, B, C = fold_joint_constants(P[:n], rev)
        kw = dict(dtype=dtype, device=device)
        self.A, self.B, self.C = A.to(**kw), B.to(**kw), C.to(**kw)
        # The same with the end-effector offset P[n] folded into the last joint (FK only).
        last = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
        last[-1] = P[n]
        self.A_f, self.B_f, self.C_f = ((M @ last).to(**kw) for M in (A, B, C))
        self.P_last = P[n].to(**kw)
        self.Pt = P.transpose(1, 2).contiguous().to(**kw)  # (n+1, 4, 4): P^T for the SoA GEMM
        self.rev = rev.to(device)
        self.rev_list = [bool(v) for v in rev]

    # ---------------------------------------------------------------- small batches

    def _joint_transforms(self, q, fold_last: bool = False):
        """(B, n) -> (B, n, 4, 4): G_i = P[i-1] Z_i(q_i) (times P[n] for the last joint if
        ``fold_last``)."""
        if self.all_revolute:
            f, g = torch.cos(q), torch.sin(q)
        elif not self.any_revolute:
            f, g = q, torch.zeros_like(q)
        else:
            f = torch.where(self.rev, torch.cos(q), q)
            g = torch.where(self.rev, torch.sin(q), torch.zeros_like(q))
        A, B, C = (self.A_f, self.B_f, self.C_f) if fold_last else (self.A, self.B, self.C)
        G = torch.addcmul(A, f[..., None, None], B)
        return torch.addcmul(G, g[..., None, None], C)

    def _prefixes(self, q) -> list:
        """(B, n) -> the n poses T_{0,i} (B, 4, 4) after each joint.

        ``torch.bmm`` on unbound views: at small batches each op's overhead is the cost, and bmm
        skips the broadcasting logic of ``matmul`` (2-3x cheaper per call at batch 1; faster
        here than a log-depth prefix scan, which needs more slicing and concatenation)."""
        Gs = self._joint_transforms(q).unbind(1)
        Ts = [Gs[0]]
        for G in Gs[1:]:
            Ts.append(torch.bmm(Ts[-1], G))
        return Ts

    def _small(self, q, want_jac: bool):
        if not want_jac:  # P[n] is folded into the last joint: n - 1 products
            Gs = self._joint_transforms(q, fold_last=True).unbind(1)
            T = Gs[0]
            for G in Gs[1:]:
                T = torch.bmm(T, G)
            return T, None
        Ts = self._prefixes(q)
        T = torch.bmm(Ts[-1], self.P_last.expand(q.shape[0], 4, 4))
        Tp = torch.stack(Ts, 1)  # (B, n, 4, 4)
        z = Tp[..., :3, 2]
        p = Tp[..., :3, 3]
        return T, self._jac_from(z, p, T[:, None, :3, 3], dim=-1).transpose(-1, -2)

    def _jac_from(self, z, p, p_ee, dim):
        """[v; w] stacked along ``dim`` from joint axes z and origins p (same layout)."""
        d = p_ee - p
        if dim == -1:  # small batches: one op
            v = torch.linalg.cross(z, d, dim=-1)
        else:  # (n, 3, B) layout: torch.linalg.cross over a strided dim is slow, write it out
            zx, zy, zz = z.unbind(dim)
            dx, dy, dz = d.unbind(dim)
            v = torch.stack([zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx], dim)
        if self.all_revolute:
            return torch.cat([v, z], dim)
        shape = [1] * z.dim()
        shape[0 if dim == 1 else 1] = self.dof  # the joint axis of the layout
        rev = self.rev.view(shape)
        v = torch.where(rev, v, z)
        w = torch.where(rev, z, torch.zeros_like(z))
        return torch.cat([v, w], dim)

    # ---------------------------------------------------------------- large batches

    def _soa(self, q, want_jac: bool):
        Bn = q.shape[0]
        qt = q.t().contiguous()
        c, s = torch.cos(qt), torch.sin(qt)  # (n, B); unused rows for prismatic joints
        T = None  # (4 columns, 3 rows, B)
        zs, ps = [], []
        for i in range(self.dof):
            if T is None:
                M = self.Pt[0, :, :3].unsqueeze(-1).expand(4, 3, Bn)
            else:
                M = torch.matmul(self.Pt[i], T.reshape(4, -1)).view(4, 3, Bn)
            if self.rev_list[i]:
                ci, si = c[i], s[i]
                col0 = M[0] * ci + M[1] * si
                col1 = M[1] * ci - M[0] * si
                T = torch.stack([col0, col1, M[2], M[3]], 0)
            else:
                T = torch.stack([M[0], M[1], M[2], torch.addcmul(M[3], M[2], qt[i])], 0)
            if want_jac:
                zs.append(T[2])
                ps.append(T[3])
        Te = torch.matmul(self.Pt[self.dof], T.reshape(4, -1)).view(4, 3, Bn)
        top = Te.permute(2, 1, 0)  # (B, 3, 4)
        bottom = self.P_last[3].expand(Bn, 1, 4)  # (0, 0, 0, 1)
        T_out = torch.cat([top, bottom], 1)
        if not want_jac:
            return T_out, None
        z = torch.stack(zs, 0)  # (n, 3, B)
        p = torch.stack(ps, 0)
        J = self._jac_from(z, p, Te[3].unsqueeze(0), dim=1)  # (n, 6, B)
        return T_out, J.permute(2, 1, 0).contiguous()

    def _soa_inplace(self, q, want_jac: bool, root=None):
        """The structure-of-arrays pass without autograd, in place.

        The pose ping-pongs between two (4, 3, B) buffers that stay in cache; the Jacobian keeps
        only each joint's axis and origin (a full prefix buffer would be n times larger).
        ``root (4, 3, B)``: a pose per configuration under the chain's base (its columns' rows,
        a floating robot's base in the world): the chain's poses and Jacobian come out in that
        frame."""
        Bn, n = q.shape[0], self.dof
        kw = dict(dtype=q.dtype, device=q.device)
        qt = q.t().contiguous()
        c, s = torch.cos(qt), torch.sin(qt)
        X = torch.empty(2, 4, 3, Bn, **kw)
        if want_jac:
            z = torch.empty(n, 3, Bn, **kw)  # joint axes in the base frame
            p = torch.empty(n, 3, Bn, **kw)  # joint origins
        tmp = torch.empty(3, Bn, **kw)
        for i in range(n):
            Xi = X[i % 2]
            if i == 0 and root is None:
                Xi.copy_(self.Pt[0, :, :3].unsqueeze(-1).expand(4, 3, Bn))
            elif i == 0:
                torch.matmul(self.Pt[0], root.reshape(4, -1), out=Xi.view(4, -1))
            else:
                torch.matmul(self.Pt[i], X[(i - 1) % 2].view(4, -1), out=Xi.view(4, -1))
            if self.rev_list[i]:
                torch.mul(Xi[0], c[i], out=tmp)
                tmp.addcmul_(Xi[1], s[i])
                Xi[1].mul_(c[i]).addcmul_(Xi[0], s[i], value=-1.0)
                Xi[0].copy_(tmp)
            else:
                Xi[3].addcmul_(Xi[2], qt[i])
            if want_jac:
                z[i].copy_(Xi[2])
                p[i].copy_(Xi[3])
        Te = torch.matmul(self.Pt[n], X[(n - 1) % 2].view(4, -1)).view(4, 3, Bn)
        T_out = empty_output((Bn, 4, 4), q.dtype, q.device)
        T_out[:, :3].copy_(Te.permute(2, 1, 0))
        T_out[:, 3] = self.P_last[3]
        if not want_jac:
            return T_out, None
        # J_i = [z_i x (p_ee - p_i); z_i], written row by row into a (n, 6, B) buffer: every op
        # streams over contiguous (n, B) rows (torch.linalg.cross on these views is ~10x slower).
        d = p.neg_().add_(Te[3].unsqueeze(0))  # p_ee - p_i, in place
        J = empty_output((n, 6, Bn), q.dtype, q.device)
        for r, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
            torch.mul(z[:, a], d[:, b], out=J[:, r])
            J[:, r].addcmul_(z[:, b], d[:, a], value=-1.0)
        J[:, 3:].copy_(z)
        if not self.all_revolute:
            pri = [i for i, rev in enumerate(self.rev_list) if not rev]
            J[pri, :3] = z[pri]
            J[pri, 3:] = 0.0
        # A (B, 6, n) view of the (n, 6, B) buffer: a transposing copy would cost as much again,
        # and batched consumers (torch.matmul, the IK's row-wise solve) read any strides.
        return T_out, J.permute(2, 1, 0)

    # ---------------------------------------------------------------- public

    def fk_and_jacobian(self, q, want_jac: bool = True):
        """q (B, n) -> T (B, 4, 4), J (B, 6, n) or None."""
        if q.shape[0] >= SOA_MIN_BATCH:
            if torch.is_grad_enabled() and q.requires_grad:
                return self._soa(q, want_jac)
            return self._soa_inplace(q, want_jac)
        return self._small(q, want_jac)


# ------------------------------------------------------------------------------------------------
# Trees
# ------------------------------------------------------------------------------------------------


class _TreePlan:
    """What one set of requested frames needs: the joints on their paths (nothing else), grouped
    level by level, revolute joints first within a level, and the frames' attachments.

    Poses are stored joint-major, ``X (1 + n, B, rows, 4)`` with ``X[0]`` the base (identity) and
    the joints of one level in one contiguous block, so a level reads its parents from the block
    before (one gather) and writes its own block."""

    def __init__(self, kernel: "TreeKernel", frames: tuple):
        tree = kernel.tree
        need = set()
        for f in frames:
            need.update(tree.joint_path(f))
        levels = {}
        for j in sorted(need):
            levels.setdefault(int(tree.joint_level[j]), []).append(j)
        order, self.levels = [], []
        pos = {-1: 0}
        for lvl in sorted(levels):
            js = levels[lvl]
            rev = [j for j in js if kernel.rev_list[j]]
            pri = [j for j in js if not kernel.rev_list[j]]
            lo = len(order)
            prev_lo = self.levels[-1][0] if self.levels else -1
            block = rev + pri
            for j in block:
                pos[j] = 1 + len(order)
                order.append(j)
            # parents' indices inside the previous level's block (level 1: the base)
            par = [pos[int(tree.joint_parent[j])] - 1 - prev_lo for j in block] if lvl > 1 else None
            self.levels.append((lo, lo + len(rev), len(order), par))
        dev = kernel.device
        self.n = len(order)
        idx = torch.as_tensor(order, dtype=torch.long, device=dev)
        self.order = order
        self.par_index = [None if par is None else
                          (None if par == list(range(hi - lo)) and self._prev_len(k) == hi - lo
                           else torch.as_tensor(par, dtype=torch.long, device=dev))
                          for k, (lo, mid, hi, par) in enumerate(self.levels)]
        self.A, self.B, self.C, self.P = (M.index_select(0, idx) if self.n else M[:0]
                                          for M in (kernel.A, kernel.B, kernel.C, kernel.P))
        self.coord = kernel.coord.index_select(0, idx)
        self.scale = kernel.scale.index_select(0, idx)
        self.offset = kernel.offset.index_select(0, idx)
        self.plain = bool((self.scale == 1).all() and (self.offset == 0).all())  # no mimic
        self.rev = kernel.rev.index_select(0, idx)
        self.n_rev = int(self.rev.sum())
        self.all_rev = self.n_rev == self.n
        self.S = kernel.S.index_select(0, idx)  # (n, dof): joint columns -> coordinates
        self.frames = frames
        self.frame_pos = torch.as_tensor([pos[int(tree.frame_joint[f])] for f in frames],
                                         dtype=torch.long, device=dev)
        self.O = kernel.O.index_select(0, torch.as_tensor(frames, dtype=torch.long, device=dev))
        # (frame, ancestor joint) pairs of the Jacobians: the joint's plan index, the frame, the
        # row of the (F * dof) Jacobian buffer it adds into, its multiplier
        pf, pj = [], []
        for i, f in enumerate(frames):
            for j in tree.joint_path(f):
                pf.append(i)
                pj.append(pos[j] - 1)
        self.pair_f = torch.as_tensor(pf, dtype=torch.long, device=dev)
        self.pair_j = torch.as_tensor(pj, dtype=torch.long, device=dev)
        self.pair_dst = self.pair_f * tree.dof + self.coord.index_select(0, self.pair_j)
        self.pair_scale = self.scale.index_select(0, self.pair_j)
        self.pair_rev = self.rev.index_select(0, self.pair_j)
        self.pair_all_rev = bool(self.pair_rev.all()) if pf else True
        self.parent_slot = [pos[int(tree.joint_parent[j])] for j in order]  # 0: the base
        self._gathers = {}
        self._passes = {}
        self._frame_runs = None

    def _prev_len(self, k):
        if k == 0:
            return 1
        lo, _, hi, _ = self.levels[k - 1]
        return hi - lo

    def gathers(self, Bn: int) -> list:
        """Per level, the parents' rows in the previous level's flat ``(L * B, 4, 4)`` block
        (None: the block itself), cached per batch size."""
        g = self._gathers.get(Bn)
        if g is None:
            g = [None if idx is None else
                 (idx[:, None] * Bn + torch.arange(Bn, device=idx.device)).reshape(-1)
                 for idx in self.par_index]
            if len(self._gathers) > 32:
                self._gathers.clear()
            self._gathers[Bn] = g
        return g

    def frame_runs(self) -> list:
        """The frames in runs of evenly stepping slots (:func:`_strided_runs`), cached."""
        if self._frame_runs is None:
            self._frame_runs = _strided_runs([int(v) for v in self.frame_pos])
        return self._frame_runs

    def frame_pass(self, C: int, root: bool = False) -> _FramePass:
        """The large-batch pass over chunks of ``C`` configurations, one per thread (it works in
        its own buffers), cached; ``root``: with a per-configuration base pose (a floating
        robot's), which the first level's joints then take as their parent."""
        key = (threading.get_ident(), C, bool(root))
        p = self._passes.get(key)
        if p is None:
            if len(self._passes) > 8:
                self._passes.clear()
            p = self._passes[key] = _FramePass(self, C, self.P.dtype, self.P.device, root)
        return p

    def theta(self, q):
        """q (B, dof) -> (n, B): every planned joint's value (mimic joints from their masters)."""
        # rows of a contiguous q^T: a gather of whole rows (one of q's transposed columns is slow)
        th = q.t().contiguous().index_select(0, self.coord)
        if self.plain:
            return th
        return torch.addcmul(self.offset[:, None], th, self.scale[:, None])


class TreeKernel:
    """The tree's constants in one dtype and device, and batched FK/Jacobians of any frames.

    One source of constants (:class:`difik.urdf.TreeSpec`), three execution paths:

    - small batches build every joint transform ``G_j = A_j + f B_j + g C_j`` at once and chain
      them level by level with ``torch.bmm`` (op count grows with the tree's depth, not its joint
      count);
    - large batches with autograd or Jacobians keep poses as 3x4 blocks, apply each level's
      constant offsets as one batched GEMM ``X_parent @ P`` and the joint motions as
      multiply-adds on columns;
    - large batches of poses alone run :class:`_FramePass` (structure of arrays, in place,
      chunked), the fast path of ``frame_poses``."""

    def __init__(self, tree, dtype: torch.dtype, device: torch.device):
        self.tree, self.dtype, self.device = tree, dtype, device
        kw = dict(dtype=dtype, device=device)
        P = torch.as_tensor(tree.joint_P, dtype=torch.float64)
        self.rev_list = [t != "prismatic" for t in tree.joint_types]
        rev = torch.as_tensor(self.rev_list, dtype=torch.bool)
        A, B, C = fold_joint_constants(P, rev)
        self.A, self.B, self.C, self.P = (M.to(**kw) for M in (A, B, C, P))
        self.O = torch.as_tensor(tree.frame_offset, **kw)
        self.rev = rev.to(device)
        self.coord = torch.as_tensor(tree.joint_coord, device=device)
        self.scale = torch.as_tensor(tree.joint_scale, **kw)
        self.offset = torch.as_tensor(tree.joint_offset, **kw)
        n = len(tree.joint_names)
        S = torch.zeros(n, tree.dof, dtype=torch.float64)
        S[torch.arange(n), torch.as_tensor(tree.joint_coord)] = torch.as_tensor(tree.joint_scale)
        self.S = S.to(**kw)
        self.eye = torch.eye(4, **kw)
        self._plans: dict = {}

    def plan(self, frames: tuple) -> _TreePlan:
        p = self._plans.get(frames)
        if p is None:
            p = _TreePlan(self, frames)
            if len(self._plans) > 64:
                self._plans.clear()
            self._plans[frames] = p
        return p

    # ---------------------------------------------------------------- joint poses

    def _small(self, plan, th):
        """th (n, B) -> X (1 + n, B, 4, 4).

        Every joint transform at once, then one gather and one ``bmm`` per level on flat
        ``(joints * B, 4, 4)`` views (joint-major): per-op overhead is what small batches pay."""
        Bn = th.shape[1]
        if plan.all_rev:
            f, g = torch.cos(th), torch.sin(th)
        else:
            r = plan.rev[:, None]
            f = torch.where(r, torch.cos(th), th)
            g = torch.where(r, torch.sin(th), torch.zeros_like(th))
        G = torch.addcmul(plan.A[:, None], f[..., None, None], plan.B[:, None])
        G = torch.addcmul(G, g[..., None, None], plan.C[:, None]).view(-1, 4, 4)  # (n B, 4, 4)
        blocks = [self.eye.expand(Bn, 4, 4)]
        prev = None
        gathers = plan.gathers(Bn)
        for (lo, _mid, hi, _par), idx in zip(plan.levels, gathers):
            Gl = G[lo * Bn:hi * Bn]
            if prev is None:
                X = Gl
            else:
                X = torch.bmm(prev if idx is None else prev.index_select(0, idx), Gl)
            blocks.append(X)
            prev = X
        return torch.cat(blocks, 0).view(1 + plan.n, Bn, 4, 4)

    def _large(self, plan, th):
        """th (n, B) -> X (1 + n, B, 3, 4) with autograd: 3x4 blocks, each level's constant
        offsets as one batched GEMM, the joint turns as multiply-adds on columns."""
        Bn = th.shape[1]
        kw = dict(dtype=th.dtype, device=th.device)
        c, s = torch.cos(th)[..., None], torch.sin(th)[..., None]  # (n, B, 1)
        blocks = [torch.eye(4, **kw)[:3].expand(1, Bn, 3, 4)]
        prev = None
        for k, (lo, mid, hi, _par) in enumerate(plan.levels):
            L = hi - lo
            P = plan.P[lo:hi]
            if prev is None:
                M = P[:, None, :3, :].expand(L, Bn, 3, 4)
            else:
                idx = plan.par_index[k]
                Xp = prev if idx is None else prev.index_select(0, idx)
                M = torch.bmm(Xp.reshape(L, Bn * 3, 4), P).view(L, Bn, 3, 4)
            parts = []
            if mid > lo:
                Mr = M[:mid - lo]
                cr, sr = c[lo:mid], s[lo:mid]
                parts.append(torch.stack([Mr[..., 0] * cr + Mr[..., 1] * sr,
                                          Mr[..., 1] * cr - Mr[..., 0] * sr,
                                          Mr[..., 2], Mr[..., 3]], -1))
            if hi > mid:
                Mp = M[mid - lo:]
                parts.append(torch.stack([Mp[..., 0], Mp[..., 1], Mp[..., 2],
                                          Mp[..., 3] + Mp[..., 2] * th[mid:hi, :, None]], -1))
            X_l = parts[0] if len(parts) == 1 else torch.cat(parts, 0)
            blocks.append(X_l)
            prev = X_l
        return torch.cat(blocks, 0)

    # ---------------------------------------------------------------- public

    def frames(self, q, plan: _TreePlan, want_jac: bool = False, points=None, root=None):
        """q (B, dof) -> T (B, F, 4, 4) of the plan's frames, and J (B, F, 6, dof) or None at
        ``points`` ((F, 3) in each frame's coordinates, or None for the origins).

        ``root (B, 4, 4)``: the base's pose per configuration (a floating robot's), applied
        inside the large-batch pass (every frame's pose then comes out in the world); only for
        the large-batch poses alone (:meth:`root_in_pass` says when).

        Large batches of poses alone, without autograd, run through :class:`_FramePass` in
        chunks sized for the CPU's last-level cache, written straight into a frame-major output
        returned as a ``(B, F, 4, 4)`` view (each frame's ``(B, 4, 4)`` block contiguous)."""
        Bn = q.shape[0]
        if root is not None and not self.root_in_pass(q, want_jac):
            raise ValueError("root= is applied in the large-batch pass only (root_in_pass)")
        if Bn < SOA_MIN_BATCH:
            return self._finish(plan, self._small(plan, plan.theta(q)), 4, want_jac, points)
        if want_jac or (torch.is_grad_enabled() and q.requires_grad):
            return self._finish(plan, self._large(plan, plan.theta(q)), 3, want_jac, points)
        F = len(plan.frames)
        T = empty_output((F, Bn, 4, 4), q.dtype, q.device)
        # slots, the chunk's joint values, cosines and sines, its output
        slots = (1 + plan.n) * _FramePass.ROWS * q.element_size()
        per_config = slots + (3 * plan.n + F * 16) * q.element_size()
        chunk = min(MAX_FRAME_CHUNK, max(FRAME_CHUNK, SLOT_BYTES // slots))
        chunk = max(SOA_MIN_BATCH, min(Bn, chunk, CACHE_BYTES // per_config))
        # one check for the whole batch: the passes may then select joints with a GEMM
        finite = q.device.type == "cpu" and plan.plain and math.isfinite(float(q.sum()))
        for b0 in range(0, Bn, chunk):
            b1 = min(Bn, b0 + chunk)
            plan.frame_pass(b1 - b0, root is not None).run(
                q[b0:b1], T[:, b0:b1], finite, None if root is None else root[b0:b1])
        return T.transpose(0, 1), None

    @staticmethod
    def root_in_pass(q, want_jac: bool = False) -> bool:
        """Whether :meth:`frames` runs the large-batch pass for ``q`` (where a base pose can be
        applied inside it): a batch of at least :data:`SOA_MIN_BATCH`, poses alone, no
        autograd."""
        return (q.shape[0] >= SOA_MIN_BATCH and not want_jac
                and not (torch.is_grad_enabled() and q.requires_grad))

    def _finish(self, plan, X, rows, want_jac, points):
        """Joint poses ``X (1 + n, B, rows, 4)`` -> the frames' poses and Jacobians."""
        Bn = X.shape[1]
        F = len(plan.frames)
        Xf = X.index_select(0, plan.frame_pos)
        Tf = torch.bmm(Xf.view(F, Bn * rows, 4), plan.O).view(F, Bn, rows, 4)
        if rows == 4:
            T = Tf.transpose(0, 1)
        else:
            bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=X.dtype, device=X.device)
            T = torch.cat([Tf.transpose(0, 1), bottom.expand(Bn, F, 1, 4)], 2)
        if not want_jac:
            return T, None
        return T, self._finish_jacobian(plan, X, Tf, points)

    def _finish_jacobian(self, plan, X, Tf, points):
        """The frames' Jacobians from the joint poses X and the frames' poses Tf (joint-major):
        a ``(B, F, 6, dof)`` view of a ``(F, dof, B, 6)`` buffer.

        Only the (frame, ancestor joint) pairs are computed: ``[z_j x (p_f - p_j); z_j]``
        (prismatic: ``[z_j; 0]``), times the joint's multiplier, added into the column of the
        coordinate it follows (a mimic joint into its master's)."""
        Bn = X.shape[1]
        F, dof = len(plan.frames), self.tree.dof
        zP = X[1:, :, :3, 2].index_select(0, plan.pair_j)  # (P, B, 3) axes in the base frame
        pP = X[1:, :, :3, 3].index_select(0, plan.pair_j)  # joint origins
        pf = Tf[:, :, :3, 3]  # (F, B, 3)
        if points is not None:
            pf = pf + torch.einsum("fbij,fj->fbi", Tf[:, :, :3, :3], points)
        d = pf.index_select(0, plan.pair_f) - pP
        v = torch.linalg.cross(zP, d, dim=-1)
        if plan.pair_all_rev:
            src = torch.cat([v, zP], -1)  # (P, B, 6)
        else:
            r = plan.pair_rev[:, None, None]
            src = torch.cat([torch.where(r, v, zP), torch.where(r, zP, torch.zeros_like(zP))], -1)
        if not plan.plain:
            src = src * plan.pair_scale[:, None, None]
        J = src.new_zeros(F * dof, Bn, 6).index_add(0, plan.pair_dst, src)
        return J.view(F, dof, Bn, 6).permute(2, 0, 3, 1)


def _runs(src: list) -> list:
    """Split ``src`` into maximal runs of a constant step >= 0: ``(start, stop, first, step)``."""
    out, i = [], 0
    while i < len(src):
        j, step = i + 1, 0
        if j < len(src) and src[j] >= src[i]:
            step = src[j] - src[i]
            while j < len(src) and src[j] - src[j - 1] == step:
                j += 1
        out.append((i, j, src[i], step))
        i = j
    return out


def _strided_runs(src: list) -> list:
    """Cover ``range(len(src))`` with runs ``(start, stride, count, first, step)``: items
    ``start + stride i`` (``i < count``) whose values are ``first + step i`` (``step >= 0``), in
    few runs. The frames of a hand are such runs across its fingers (each finger's k-th link
    sits on the k-th level's joints, consecutive slots), which :func:`_runs`, taking only
    consecutive items, splits at every finger. Greedy (the longest run over the items not yet
    covered, first), or :func:`_runs` where that gives fewer runs."""
    n = len(src)
    free = [True] * n
    out = []
    left = n
    while left:
        best = None  # (count, -start, -stride, step): the longest run, the first, the densest
        for i in range(n):
            if not free[i]:
                continue
            if best is None:
                best = (1, -i, -1, 0)
            for j in range(i + 1, n):
                if not free[j] or src[j] < src[i]:
                    continue
                stride, step = j - i, src[j] - src[i]
                k = 2
                while (i + k * stride < n and free[i + k * stride]
                       and src[i + k * stride] == src[i] + k * step):
                    k += 1
                best = max(best, (k, -i, -stride, step))
        count, i, stride, step = best[0], -best[1], -best[2], best[3]
        for k in range(count):
            free[i + k * stride] = False
        left -= count
        out.append((i, stride, count, src[i], step))
    plain = [(a, 1, b - a, first, step) for a, b, first, step in _runs(src)]
    return sorted(out) if len(out) < len(plain) else plain


class _FramePass:
    """The large-batch pass for the poses of a plan's frames, in place, over chunks of ``C``
    configurations (no autograd).

    Joint poses are kept as a structure of arrays: slot ``j`` (0 the base, ``1 + i`` the plan's
    joint ``i``) is 18 rows of ``Cp = C + SLOT_PAD``: rows ``3 k + r`` hold ``T_j[r, k]`` for the
    top three rows of the pose, rows 12-17 scratch (row 12 ones when the frames read it), so that

    - a joint's constant offset is one GEMM ``P6 (6x4) @ S_parent (4, 3Cp)`` over long rows,
      one batched GEMM for a level's joints wherever their parents' slots step evenly (siblings
      of one parent included: step 0), written into whole slots (a contiguous output: MKL's
      batched path; a strided one costs a loop over the batch). ``P6`` is ``P^T`` with two more
      rows, column 1 and minus column 0 of the new pose, into the scratch rows;
    - the turn of a level's revolute joints is then two ops on contiguous rows,
      ``(col0, col1) = (col0, col1) c + (col1, -col0) s`` (without the scratch rows it took
      five: a temporary and a copy back). At the first level the parent is the base: columns 2 and
      3 (revolute joints) or 0-2 (prismatic ones) are constants, written once, and the turn or
      slide reads the constant offset itself;
    - a prismatic joint slides: column 3 += q column 2;
    - the chunk's joint values are one GEMM too, ``Sel (n, dof) @ q^T`` (it transposes as it
      selects: a third of the cost of a transposing copy and a gather) when there are no mimic
      joints and ``q`` is finite (``0 * nan`` would spread a NaN to every joint of the
      configuration); else the gather;
    - rows are ``Cp`` long, not ``C``: at ``C = 2048`` rows 8 KB apart map to the same cache sets
      (the GEMMs ran ~10-25% slower); the padding columns are computed and never read out.

    The frames then come out of batched GEMMs that transpose as they multiply, read straight
    from the slots (one GEMM per run of evenly stepping slots): each frame's ``(C, 16)`` block
    of the output is ``S_j^T (C, 13) @ W_f``, with ``W_f`` the frame offset spread over the rows
    (``W[(k, s), (r, c')] = delta(s, r) O_f[k, c']``); the ones row (row 12, refilled over the
    scratch first) gives the bottom row ``(0, 0, 0, 1)`` exactly. The shapes are measured choices
    (MKL on this project's CPUs): a ``(4x4)@(4xN)`` GEMM runs 6x faster than ``(Nx4)@(4x4)``;
    float32 GEMMs are fastest with 16 output columns, float64 ones with 12 (then the bottom row
    is one strided copy); reading the slots in runs beats gathering them into one batch (4-12%
    on the named trees); runs across fingers (:func:`_strided_runs`) take fewer GEMM calls (the
    Allegro hand's 21 frames: 6 instead of 9)."""

    #: Rows per slot: 12 pose, 6 scratch (the first of them the ones row of the frames).
    ROWS = 18

    def __init__(self, plan, C: int, dtype, device, root: bool = False):
        kw = dict(dtype=dtype, device=device)
        n, F = plan.n, len(plan.frames)
        self.C, self.plan, self.root = C, plan, bool(root)
        R = self.ROWS
        Cp = self.Cp = C + SLOT_PAD
        S = self.S = torch.zeros(1 + n, R, Cp, **kw)
        S[:, 12] = 1.0
        S[0, 0] = S[0, 4] = S[0, 8] = 1.0  # the base: identity
        # the chunk's joint values, cosines, sines (written in the first C columns)
        self.th, self.c, self.s = (torch.zeros(n, Cp, **kw) for _ in range(3))
        self.c[:, C:] = 1.0
        self.select = None  # the joint values as one GEMM: CPU, no mimic joints
        if plan.plain and torch.device(device).type == "cpu" and n:
            Sel = torch.zeros(n, plan.S.shape[1], **kw)
            Sel[torch.arange(n), plan.coord] = 1.0
            self.select = Sel
        Pt = plan.P.transpose(1, 2)  # (n, 4, 4): row c' = column c' of P
        P6 = torch.cat([Pt, Pt[:, 1:2], -Pt[:, 0:1]], 1)  # (n, 6, 4)
        slot, row = R * Cp, 3 * Cp

        def poses_in(first, count, step):  # (count, 4, 3Cp): the poses of slots first + step i
            return S.as_strided((count, 4, row), (step * slot, row, 1), first * slot)

        self.levels = []
        n0 = 0  # joints of the first level: their scratch rows are never written
        for k, (lo, mid, hi, _par) in enumerate(plan.levels):
            L = mid - lo
            gemms, turn, slide = [], None, None
            cs = (self.c[lo:mid].view(L, 1, 1, Cp), self.s[lo:mid].view(L, 1, 1, Cp))
            xy = S[1 + lo:1 + mid, 0:6].view(L, 2, 3, Cp)
            col3, col2 = S[1 + mid:1 + hi, 9:12], S[1 + mid:1 + hi, 6:9]
            th = self.th[mid:hi].view(hi - mid, 1, Cp)
            if k == 0 and not root:  # parents: the base (the identity), so the pose is the
                # constant offset, turned
                n0 = hi
                # (n, 6, 3, 1): the rows of P6 are the new columns, their first 3 entries the
                # pose's rows when the parent is the identity
                Pc = P6[:, :, :3, None]
                if mid > lo:  # columns 2, 3 constant; (col0, col1) = (P0, P1) c + (P1, -P0) s
                    S[1 + lo:1 + mid, 6:12] = Pc[lo:mid, 2:4].expand(L, 2, 3, Cp).reshape(L, 6, Cp)
                    turn = (True, xy, Pc[lo:mid, 0:2], Pc[lo:mid, 4:6], *cs)
                if hi > mid:  # columns 0-2 constant; column 3 = P3 + q P2
                    S[1 + mid:1 + hi, 0:9] = \
                        Pc[mid:hi, 0:3].expand(hi - mid, 3, 3, Cp).reshape(hi - mid, 9, Cp)
                    slide = (True, col3, Pc[mid:hi, 3], Pc[mid:hi, 2], th)
            else:
                par = [plan.parent_slot[j] for j in range(lo, hi)]
                for a, b, first, step in _runs(par):
                    gemms.append((P6[lo + a:lo + b], poses_in(first, b - a, step),
                                  S[1 + lo + a:1 + lo + b].view(b - a, 6, row)))
                if mid > lo:
                    turn = (False, xy, None, S[1 + lo:1 + mid, 12:18].view(L, 2, 3, Cp), *cs)
                if hi > mid:
                    slide = (False, col3, None, col2, th)
            self.levels.append((gemms, turn, slide))
        self.ones = S[1 + n0:, 12] if n > n0 else None  # refilled over the GEMMs' scratch
        O = plan.O.to(torch.float64)
        W = torch.zeros(F, 4, 3, 4, 4, dtype=torch.float64)  # (f, k, s, r, c')
        for r in range(3):
            W[:, :, r, r, :] = O
        W = torch.cat([W.view(F, 12, 16), torch.zeros(F, 1, 16, dtype=torch.float64)], 1)
        W[:, 12, 15] = 1.0
        self.full = dtype != torch.float64
        W = (W if self.full else W[:, :12, :12].contiguous()).to(**kw)
        K = 13 if self.full else 12
        # the frames in runs of evenly stepping slots: one GEMM each, straight from the slots
        # into evenly spaced frames of the output
        self.frames = [
            (a, a + stride * (count - 1) + 1, stride,
             S.as_strided((count, C, K), (step * slot, 1, Cp), first * slot),
             W[a:a + stride * (count - 1) + 1:stride].contiguous())
            for a, stride, count, first, step in plan.frame_runs()]
        self.bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], **kw).expand(F, C, 4)

    def _theta(self, q, finite: bool):
        """q (C, dof) -> the first C columns of self.th (n, Cp): every planned joint's value."""
        plan, th = self.plan, self.th[:, :self.C]
        if self.select is not None and finite:
            # exact (one 1 per row, zeros elsewhere; a -0.0 comes out +0.0)
            torch.mm(self.select, q.t(), out=th)
        elif plan.plain:
            th.copy_(q.index_select(1, plan.coord).t())
        else:
            torch.addcmul(plan.offset[:, None], q.index_select(1, plan.coord).t(),
                          plan.scale[:, None], out=th)

    def run(self, q, out, finite: bool = False, root=None):
        """q (C, dof): the chunk's configurations -> out (F, C, 4, 4), written. ``finite``: q is
        known to be finite (the joint values may then come from the selecting GEMM). ``root
        (C, 4, 4)``: the base's pose per configuration (a pass built with ``root=True``)."""
        C = self.C
        if self.root:  # the base slot: pose entry (r, c) in row 3 c + r
            self.S[0, :12, :C].view(4, 3, C).copy_(root[:, :3, :].permute(2, 1, 0))
        self._theta(q, finite)
        th = self.th[:, :C]
        torch.cos(th, out=self.c[:, :C])
        torch.sin(th, out=self.s[:, :C])
        for gemms, turn, slide in self.levels:
            for A, src, dst in gemms:
                torch.bmm(A, src, out=dst)
            if turn is not None:  # (col0, col1) <- (col0, col1) c + (col1, -col0) s
                const, xy, base, other, c, s = turn
                if const:
                    torch.mul(base, c, out=xy).addcmul_(other, s)
                else:
                    xy.mul_(c).addcmul_(other, s)
            if slide is not None:  # column 3 += q column 2
                const, t, t0, z, q_j = slide
                if const:
                    torch.addcmul(t0, z, q_j, out=t)
                else:
                    t.addcmul_(z, q_j)
        if self.ones is not None:
            self.ones.fill_(1.0)
        flat = out.view(-1, C, 16)
        if self.full:
            for a, b, stride, A, W in self.frames:
                torch.bmm(A, W, out=flat[a:b:stride])
        else:
            for a, b, stride, A, W in self.frames:
                torch.bmm(A, W, out=flat[a:b:stride, :, :12])
            out[:, :, 3].copy_(self.bottom)
