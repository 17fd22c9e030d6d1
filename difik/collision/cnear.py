"""The broad phase of :class:`difik.ik.clearance.PairSet` in C, where a C compiler exists.

:meth:`PairSet.near <difik.ik.clearance.PairSet.near>` finds, per configuration, the sphere
pairs closer than a threshold and the least distance. In numpy it is a three-level search of a
few dozen array operations, each of which costs ~10-20 us on this 2-core machine whatever its
size: ~1 ms for a call on two configurations, ~6 ms on 144, and ~40% of a collision-aware
``solve``. Here the same search is one C loop per configuration (the world: a ball per link,
then the link's spheres; for link pairs a ball per link, per cluster of its spheres, then the
sphere pairs), compiled once with the system's compiler into the cache of
:mod:`difik.jit` (``near-<hash>.so``: ~0.6 s once per machine, on the first collision-aware
call) and called through ctypes. The penalty loop's hinges (every close sphere pair's gradient
in ``q`` through its anchor's Jacobian, summed into each row's normal equations) are a second C
function of the same library (:meth:`CNear.hinges`).

Same answers: the pairs closer than the threshold, their distances and the least distance
are the numpy search's (the tests pin them to 1e-12 on random configurations with every kind
of obstacle); only the order of the pairs within a configuration may differ. Without a
compiler, with ``DIFIK_SX_JIT=0`` or ``DIFIK_CNEAR=0``, or when the library cannot be built
or loaded, the numpy search runs (silently).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
import threading

import numpy as np

from .. import jit

SOURCE = r"""
#include <math.h>
#include <stdint.h>

/* Signed distance of x to obstacle kind k with parameters p (see OBSTACLE in cnear.py). */
static double sd(int32_t k, const double *p, const double *pts, int64_t np_, const double *x)
{
    if (k == 0) { /* box: centre, rotation R (row-major, axes as columns), half sizes */
        double v0 = x[0] - p[0], v1 = x[1] - p[1], v2 = x[2] - p[2];
        double l0 = v0 * p[3] + v1 * p[6] + v2 * p[9];
        double l1 = v0 * p[4] + v1 * p[7] + v2 * p[10];
        double l2 = v0 * p[5] + v1 * p[8] + v2 * p[11];
        double q0 = fabs(l0) - p[12], q1 = fabs(l1) - p[13], q2 = fabs(l2) - p[14];
        double a0 = q0 > 0 ? q0 : 0, a1 = q1 > 0 ? q1 : 0, a2 = q2 > 0 ? q2 : 0;
        double m = q0 > q1 ? q0 : q1;
        m = m > q2 ? m : q2;
        return sqrt(a0 * a0 + a1 * a1 + a2 * a2) + (m < 0 ? m : 0);
    }
    if (k == 1) { /* sphere: centre, radius */
        double v0 = x[0] - p[0], v1 = x[1] - p[1], v2 = x[2] - p[2];
        return sqrt(v0 * v0 + v1 * v1 + v2 * v2) - p[3];
    }
    if (k == 2) { /* capsule: p0, p1 - p0, |p1 - p0|^2, radius */
        double r0 = x[0] - p[0], r1 = x[1] - p[1], r2 = x[2] - p[2];
        double L2 = p[6];
        double t = (r0 * p[3] + r1 * p[4] + r2 * p[5]) / (L2 > 0 ? L2 : 1.0);
        t = t < 0 ? 0 : (t > 1 ? 1 : t);
        if (L2 > 0) { r0 -= t * p[3]; r1 -= t * p[4]; r2 -= t * p[5]; }
        return sqrt(r0 * r0 + r1 * r1 + r2 * r2) - p[7];
    }
    if (k == 3) /* half-space: normal, offset */
        return x[0] * p[0] + x[1] * p[1] + x[2] * p[2] - p[3];
    { /* points: the nearest point of the cloud, radius */
        double best = INFINITY;
        for (int64_t i = 0; i < np_; i++) {
            double v0 = x[0] - pts[3 * i], v1 = x[1] - pts[3 * i + 1], v2 = x[2] - pts[3 * i + 2];
            double d2 = v0 * v0 + v1 * v1 + v2 * v2;
            if (d2 < best) best = d2;
        }
        return sqrt(best) - p[0];
    }
}

static double dist(const double *a, const double *b)
{
    double v0 = a[0] - b[0], v1 = a[1] - b[1], v2 = a[2] - b[2];
    return sqrt(v0 * v0 + v1 * v1 + v2 * v2);
}

int64_t difik_near(
    int64_t R, int64_t S, const double *X, double thr, int32_t exact,
    int64_t O, const int32_t *okind, const double *oparam, const double *pts,
    const int64_t *pts_off,
    int64_t Wl, const int64_t *wl_rep, const double *wl_B, const double *wl_rrep,
    const int64_t *wl_start, const int64_t *W, const double *rW,
    int64_t G, const int64_t *ga_rep, const int64_t *gb_rep, const double *g_B,
    const double *g_rrep, const int64_t *g_start, const int64_t *ca_rep, const int64_t *cb_rep,
    const double *c_B, const double *c_rrep, const int64_t *c_start, const int64_t *I,
    const int64_t *J, const double *rsum, int64_t Ps,
    double *best_out, int64_t cap, int64_t *rows, int64_t *ks, double *ds)
{
    int64_t n = 0;
    for (int64_t r = 0; r < R; r++) {
        const double *x = X + r * S * 3;
        double best = exact ? INFINITY : thr;
        /* the world: a ball per moving link and obstacle, then the link's spheres */
        if (O > 0 && Wl > 0) {
            if (exact)
                for (int64_t w = 0; w < Wl; w++)
                    for (int64_t o = 0; o < O; o++) {
                        double d = sd(okind[o], oparam + 16 * o, pts + 3 * pts_off[o],
                                      pts_off[o + 1] - pts_off[o], x + 3 * wl_rep[w]) - wl_rrep[w];
                        if (d < best) best = d;
                    }
            double cut = exact ? (best > thr ? best : thr) : thr;
            for (int64_t w = 0; w < Wl; w++)
                for (int64_t o = 0; o < O; o++) {
                    const double *p = oparam + 16 * o, *pp = pts + 3 * pts_off[o];
                    int64_t np_ = pts_off[o + 1] - pts_off[o];
                    if (sd(okind[o], p, pp, np_, x + 3 * wl_rep[w]) - wl_B[w] >= cut) continue;
                    for (int64_t i = wl_start[w]; i < wl_start[w + 1]; i++) {
                        double d = sd(okind[o], p, pp, np_, x + 3 * W[i]) - rW[i];
                        if (d < best) best = d;
                        if (d < thr) {
                            if (n < cap) { rows[n] = r; ks[n] = Ps + i * O + o; ds[n] = d; }
                            n++;
                        }
                    }
                }
        }
        /* the link pairs: their balls, then their sphere pairs */
        if (G > 0) {
            if (exact)
                for (int64_t g = 0; g < G; g++) {
                    double d = dist(x + 3 * ga_rep[g], x + 3 * gb_rep[g]) - g_rrep[g];
                    if (d < best) best = d;
                }
            for (int64_t g = 0; g < G; g++) {
                double cut = exact ? (best > thr ? best : thr) : thr;
                if (dist(x + 3 * ga_rep[g], x + 3 * gb_rep[g]) - g_B[g] >= cut) continue;
                /* its cluster pairs: a ball per cluster, then their sphere pairs */
                for (int64_t c = g_start[g]; c < g_start[g + 1]; c++) {
                    double dc = dist(x + 3 * ca_rep[c], x + 3 * cb_rep[c]);
                    if (exact && dc - c_rrep[c] < best) best = dc - c_rrep[c];
                    cut = exact ? (best > thr ? best : thr) : thr;
                    if (dc - c_B[c] >= cut) continue;
                    for (int64_t k = c_start[c]; k < c_start[c + 1]; k++) {
                        double d = dist(x + 3 * I[k], x + 3 * J[k]) - rsum[k];
                        if (d < best) best = d;
                        if (d < thr) {
                            if (n < cap) { rows[n] = r; ks[n] = k; ds[n] = d; }
                            n++;
                        }
                    }
                }
            }
        }
        best_out[r] = best;
    }
    return n;
}

/* The unit gradient u of obstacle k's signed distance at x (numpy's formulas, world.py). */
static void grad(int32_t k, const double *p, const double *pts, int64_t np_, const double *x,
                 double *u)
{
    double v0, v1, v2, nn;
    if (k == 0) {
        double w0 = x[0] - p[0], w1 = x[1] - p[1], w2 = x[2] - p[2];
        double l[3], q[3], a[3], gl[3];
        l[0] = w0 * p[3] + w1 * p[6] + w2 * p[9];
        l[1] = w0 * p[4] + w1 * p[7] + w2 * p[10];
        l[2] = w0 * p[5] + w1 * p[8] + w2 * p[11];
        int am = 0;
        for (int j = 0; j < 3; j++) {
            q[j] = fabs(l[j]) - p[12 + j];
            a[j] = q[j] > 0 ? q[j] : 0;
            if (q[j] > q[am]) am = j;
        }
        double out = sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
        for (int j = 0; j < 3; j++) {
            double sg = l[j] >= 0 ? 1.0 : -1.0;
            gl[j] = out > 0 ? sg * a[j] / out : (j == am ? sg : 0.0);
        }
        for (int j = 0; j < 3; j++)
            u[j] = p[3 + 3 * j] * gl[0] + p[4 + 3 * j] * gl[1] + p[5 + 3 * j] * gl[2];
        return;
    }
    if (k == 3) { u[0] = p[0]; u[1] = p[1]; u[2] = p[2]; return; }
    if (k == 1) { v0 = x[0] - p[0]; v1 = x[1] - p[1]; v2 = x[2] - p[2]; }
    else if (k == 2) {
        v0 = x[0] - p[0]; v1 = x[1] - p[1]; v2 = x[2] - p[2];
        double L2 = p[6];
        double t = (v0 * p[3] + v1 * p[4] + v2 * p[5]) / (L2 > 0 ? L2 : 1.0);
        t = t < 0 ? 0 : (t > 1 ? 1 : t);
        if (L2 > 0) { v0 -= t * p[3]; v1 -= t * p[4]; v2 -= t * p[5]; }
    } else {
        double best = INFINITY;
        int64_t bi = 0;
        for (int64_t i = 0; i < np_; i++) {
            double a0 = x[0] - pts[3 * i], a1 = x[1] - pts[3 * i + 1], a2 = x[2] - pts[3 * i + 2];
            double d2 = a0 * a0 + a1 * a1 + a2 * a2;
            if (d2 < best) { best = d2; bi = i; }
        }
        v0 = x[0] - pts[3 * bi]; v1 = x[1] - pts[3 * bi + 1]; v2 = x[2] - pts[3 * bi + 2];
    }
    nn = sqrt(v0 * v0 + v1 * v1 + v2 * v2);
    if (!(nn > 0)) nn = 1.0;
    u[0] = v0 / nn; u[1] = v1 / nn; u[2] = v2 / nn;
}

/* g += s * [u; (x - p) x u] . JA (JA: 6 x n, rows [v; w]) */
static void pull(double *g, double s, const double *u, const double *x, const double *o,
                 const double *JA, int64_t n)
{
    /* o: the anchor's pose [R | p] (3 x 4, row-major): its origin p = (o[3], o[7], o[11]) */
    double v0 = x[0] - o[3], v1 = x[1] - o[7], v2 = x[2] - o[11];
    double f[6] = {u[0], u[1], u[2], v1 * u[2] - v2 * u[1], v2 * u[0] - v0 * u[2],
                   v0 * u[1] - v1 * u[0]};
    for (int64_t c = 0; c < n; c++) {
        double a = 0;
        for (int i = 0; i < 6; i++) a += f[i] * JA[i * n + c];
        g[c] += s * a;
    }
}

/* The hinges of the sphere pairs (rows ri, ids k >= 0, distances d): per row
   H += g g^T, b += g (thr - d), c += (thr - d)^2, g the pair distance's gradient in q. */
void difik_hinges(
    int64_t K, const int64_t *ri, const int64_t *ks, const double *d, double thr,
    int64_t S, const double *X, const double *out, int64_t stride, int64_t o_top, int64_t o_JA,
    int64_t n,
    const int64_t *anchor, const int64_t *I, const int64_t *J, int64_t Ps,
    const int64_t *W, int64_t O, const int32_t *okind, const double *oparam, const double *pts,
    const int64_t *pts_off, double *H, double *b, double *c, double *g)
{
    for (int64_t p = 0; p < K; p++) {
        int64_t k = ks[p], r = ri[p];
        if (k < 0) continue;
        /* the anchors' poses [R | p] (3 x 4 each) and Jacobians (6 x n each) of row r */
        const double *x = X + r * S * 3, *Pr = out + r * stride + o_top,
                     *Jr = out + r * stride + o_JA;
        for (int64_t t = 0; t < n; t++) g[t] = 0;
        double u[3];
        if (k < Ps) {
            const double *xi = x + 3 * I[k], *xj = x + 3 * J[k];
            double v0 = xi[0] - xj[0], v1 = xi[1] - xj[1], v2 = xi[2] - xj[2];
            double nn = sqrt(v0 * v0 + v1 * v1 + v2 * v2);
            if (!(nn > 0)) nn = 1.0;
            u[0] = v0 / nn; u[1] = v1 / nn; u[2] = v2 / nn;
            int64_t ai = anchor[I[k]], aj = anchor[J[k]];
            pull(g, 1.0, u, xi, Pr + 12 * ai, Jr + ai * 6 * n, n);
            pull(g, -1.0, u, xj, Pr + 12 * aj, Jr + aj * 6 * n, n);
        } else {
            int64_t w = (k - Ps) / O, o = (k - Ps) % O, s = W[w];
            grad(okind[o], oparam + 16 * o, pts + 3 * pts_off[o], pts_off[o + 1] - pts_off[o],
                 x + 3 * s, u);
            pull(g, 1.0, u, x + 3 * s, Pr + 12 * anchor[s], Jr + anchor[s] * 6 * n, n);
        }
        double v = thr - d[p];
        double *Hr = H + r * n * n, *br = b + r * n;
        for (int64_t i = 0; i < n; i++) {
            for (int64_t j = 0; j < n; j++) Hr[i * n + j] += g[i] * g[j];
            br[i] += g[i] * v;
        }
        c[r] += v * v;
    }
}
"""

_lock = threading.Lock()
_lib = None  # the loaded function, or False


def _library():
    """The compiled ``difik_near`` (ctypes), or None."""
    global _lib
    if _lib is None:
        with _lock:
            if _lib is None:
                _lib = _build() or False
    return _lib or None


def _build():
    if jit.mode() == "off" or os.environ.get("DIFIK_CNEAR", "1") == "0":
        return None
    cc = jit.compiler()
    if cc is None:
        return None
    flags = ("-O2",) + jit.CFLAGS + ("-fPIC", "-shared")
    key = "\n".join([SOURCE, cc[1], " ".join(flags), jit.platform_tag()])
    h = hashlib.sha256(key.encode()).hexdigest()[:16]
    d = jit.cache_dir()
    path = d / f"near-{h}.so"
    try:
        if not path.exists():
            d.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=d) as tmp:
                src = os.path.join(tmp, "near.c")
                out = os.path.join(tmp, "near.so")
                with open(src, "w") as f:
                    f.write(SOURCE)
                subprocess.run([cc[0], *flags, src, "-o", out, "-lm"], check=True,
                               capture_output=True, timeout=120)
                os.replace(out, path)
        lib = ctypes.CDLL(str(path))
        fn, hinges = lib.difik_near, lib.difik_hinges
    except (OSError, subprocess.SubprocessError, AttributeError):
        return None
    i64, f64, i32 = ctypes.c_int64, ctypes.c_double, ctypes.c_int32
    p = ctypes.c_void_p
    fn.restype = i64
    fn.argtypes = [i64, i64, p, f64, i32,
                   i64, p, p, p, p,
                   i64, p, p, p, p, p, p,
                   i64, p, p, p, p, p, p, p, p, p, p, p, p, p, i64,
                   p, i64, p, p, p]
    hinges.restype = None
    hinges.argtypes = [i64, p, p, p, f64,
                       i64, p, p, i64, i64, i64, i64,
                       p, p, p, i64,
                       p, i64, p, p, p,
                       p, p, p, p, p]
    return fn, hinges


def available() -> bool:
    """Whether the compiled broad phase is used."""
    return _library() is not None


#: Obstacle kinds of the C function (its ``sd``), by class name.
OBSTACLE = {"Box": 0, "Sphere": 1, "Capsule": 2, "HalfSpace": 3, "Points": 4}


class CNear:
    """A :class:`PairSet`'s arrays laid out for ``difik_near`` (None where its layout is not
    the C loop's: see :func:`make`)."""

    def __init__(self, ps, fns):
        self.fn, self._hinges = fns
        c = np.ascontiguousarray
        O = ps.O
        self.O = O
        kind = np.zeros(max(O, 1), dtype=np.int32)
        param = np.zeros((max(O, 1), 16))
        clouds, off = [], [0]
        for o, ob in enumerate(ps.world if ps.world is not None else []):
            name = type(ob).__name__
            kind[o] = OBSTACLE[name]
            if name == "Box":
                param[o, :3] = ob.center
                param[o, 3:12] = np.asarray(ob.rotation, dtype=np.float64).reshape(9)
                param[o, 12:15] = 0.5 * np.asarray(ob.size, dtype=np.float64)
            elif name == "Sphere":
                param[o, :3], param[o, 3] = ob.center, ob.radius
            elif name == "Capsule":
                p0, p1 = np.asarray(ob.p0, dtype=np.float64), np.asarray(ob.p1, dtype=np.float64)
                dd = p1 - p0
                param[o, :3], param[o, 3:6], param[o, 6], param[o, 7] = p0, dd, dd @ dd, \
                    ob.radius
            elif name == "HalfSpace":
                param[o, :3], param[o, 3] = ob.normal, ob.offset
            else:
                param[o, 0] = ob.radius
                clouds.append(np.asarray(ob.points, dtype=np.float64).reshape(-1, 3))
            off.append(off[-1] + (len(clouds[-1]) if name == "Points" else 0))
        self.kind, self.param = kind, c(param)
        self.pts = c(np.concatenate(clouds) if clouds else np.zeros((1, 3)))
        self.pts_off = np.asarray(off + [off[-1]] * (max(O, 1) + 1 - len(off)), dtype=np.int64)
        # the world: per moving link its spheres' places in W (contiguous, in wl's order)
        link_W = ps.sphere_link[ps.W]
        self.Wl = len(ps.wl) if O else 0
        starts = np.searchsorted(link_W, ps.wl) if self.Wl else np.zeros(0, dtype=np.int64)
        self.wl_start = np.r_[starts, len(ps.W)].astype(np.int64)
        self.wl_rep = c(ps.rep_L[ps.wl].astype(np.int64))
        self.wl_B, self.wl_rrep = c(ps.B_L[ps.wl]), c(ps.r_rep_L[ps.wl])
        self.W, self.rW = c(ps.W.astype(np.int64)), c(ps.rW)
        # the link pairs: their cluster pairs contiguous, whose sphere pairs are contiguous
        self.G = ps.Gls
        g_start = np.zeros(self.G + 1, dtype=np.int64)
        np.add.at(g_start, ps.cp_link + 1, 1)
        self.g_start = np.cumsum(g_start)
        c_start = np.zeros(ps.Gs + 1, dtype=np.int64)
        np.add.at(c_start, ps.sp_cluster + 1, 1)
        self.c_start = np.cumsum(c_start)
        self.ca_rep = c(ps.rep[ps.ga].astype(np.int64))
        self.cb_rep = c(ps.rep[ps.gb].astype(np.int64))
        self.c_B = c(ps.B[ps.ga] + ps.B[ps.gb])
        self.c_rrep = c(ps.r_rep[ps.ga] + ps.r_rep[ps.gb])
        self.ga_rep = c(ps.rep_L[ps.la].astype(np.int64))
        self.gb_rep = c(ps.rep_L[ps.lb].astype(np.int64))
        self.g_B = c(ps.B_L[ps.la] + ps.B_L[ps.lb])
        self.g_rrep = c(ps.r_rep_L[ps.la] + ps.r_rep_L[ps.lb])
        self.I, self.J = c(ps.I.astype(np.int64)), c(ps.J.astype(np.int64))
        self.rsum, self.Ps = c(ps.rsum), ps.Ps
        self.anchor = c(ps.anchor.astype(np.int64))

        def a(v):
            return v.ctypes.data

        # the arguments that stay (the arrays above live as long as this object)
        self._static = (self.O, a(self.kind), a(self.param), a(self.pts), a(self.pts_off),
                        self.Wl, a(self.wl_rep), a(self.wl_B), a(self.wl_rrep),
                        a(self.wl_start), a(self.W), a(self.rW),
                        self.G, a(self.ga_rep), a(self.gb_rep), a(self.g_B), a(self.g_rrep),
                        a(self.g_start), a(self.ca_rep), a(self.cb_rep), a(self.c_B),
                        a(self.c_rrep), a(self.c_start), a(self.I), a(self.J), a(self.rsum),
                        self.Ps)
        self._static_h = (a(self.anchor), a(self.I), a(self.J), self.Ps, a(self.W), self.O,
                          a(self.kind), a(self.param), a(self.pts), a(self.pts_off))
        self._local = threading.local()  # per thread: the output buffers

    def _buffers(self, need=0, n=0):
        """This thread's buffers: pairs (rows, ids, distances) for at least ``need`` pairs,
        one gradient of at least ``n`` coordinates."""
        b = getattr(self._local, "b", None)
        if b is None or len(b[0]) < need or len(b[3]) < n:
            cap = max(4096, int(need * 1.5) + 16, 0 if b is None else len(b[0]))
            b = self._local.b = (np.empty(cap, dtype=np.int64), np.empty(cap, dtype=np.int64),
                                 np.empty(cap), np.empty(max(n, 64)))
        return b

    def near(self, X: np.ndarray, thr: float, exact: bool):
        """:meth:`PairSet.near`'s answer: ``(best, rows, pairs, distances)``, sorted by row."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        R, S = X.shape[0], X.shape[1]
        best = np.empty(R)
        need = 0
        while True:
            rows, ks, ds, _ = self._buffers(need)
            cap = len(rows)
            n = self.fn(R, S, X.ctypes.data, float(thr), int(bool(exact)), *self._static,
                        best.ctypes.data, cap, rows.ctypes.data, ks.ctypes.data, ds.ctypes.data)
            if n <= cap:
                return best, rows[:n].copy(), ks[:n].copy(), ds[:n].copy()
            need = n

    def hinges(self, ri, k, d, thr, X, out, o_top, o_JA, n, H, b, c):
        """Add every sphere pair's hinge (rows ``ri``, ids ``k``; ``k < 0``: skipped) to ``H
        (R, n, n)``, ``b (R, n)``, ``c (R,)`` in place: ``g g^T``, ``g (thr - d)``, ``(thr -
        d)^2``, ``g`` the gradient of the pair's distance in ``q`` (:meth:`PairSet.gradients`),
        from the spheres ``X (R, S, 3)`` and each row of ``out (R, width)``: the anchors' poses
        ``[R | p]`` (3 x 4 each) from column ``o_top``, their Jacobians (6 x n each) from
        ``o_JA``."""
        for a_ in (H, b, c, X, out):
            if not (a_.flags.c_contiguous and a_.dtype == np.float64):
                raise ValueError("hinges: float64 C-contiguous arrays expected")
        ri = np.ascontiguousarray(ri, dtype=np.int64)
        k = np.ascontiguousarray(k, dtype=np.int64)
        d = np.ascontiguousarray(d, dtype=np.float64)
        g = self._buffers(0, n)[3]
        self._hinges(len(ri), ri.ctypes.data, k.ctypes.data, d.ctypes.data, float(thr),
                     X.shape[1], X.ctypes.data, out.ctypes.data, out.shape[1], o_top, o_JA,
                     n, *self._static_h, H.ctypes.data, b.ctypes.data, c.ctypes.data,
                     g.ctypes.data)


def make(ps) -> CNear | None:
    """The :class:`CNear` of a :class:`PairSet`, or None (no compiled library, or a layout the
    C loop does not take: a moving link whose spheres are not contiguous in ``W``, sphere
    pairs out of their link pairs' order)."""
    fn = _library()
    if fn is None:
        return None
    if ps.O and len(ps.W):
        link_W = ps.sphere_link[ps.W]
        if np.any(np.diff(link_W) < 0) or not np.array_equal(np.unique(link_W), ps.wl):
            return None
    if ps.Ps and (np.any(np.diff(ps.sp_cluster) < 0) or np.any(np.diff(ps.cp_link) < 0)):
        return None
    return CNear(ps, fn)
