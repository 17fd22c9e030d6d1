"""Backward cost of the differentiable IK: implicit gradient against autograd through unrolled LM.

    python benchmarks/ik_grad.py [--n 1000] [--unrolled 30 60] [--warm 10] [--repeat 3] [--quick]
                                 [--threads N] [--json out.json]

On ``--n`` random reachable Panda pose targets (FK of uniform configurations inside the limits,
fixed seed, float64, CPU, one torch thread by default), for the loss ``sum(q * w)`` (a fixed
random ``w``):

1. ``difik.ik.solve`` forward with nothing requiring grad, and with the target requiring grad
   (the forward's extra cost of the implicit layer: none but the graph node);
2. its backward: the implicit gradient (``difik.ik.implicit``), minimum-norm rule, one
   ``fk_and_jacobian`` pass and one batched pseudo-inverse for all targets;
3. the backward of the KKT rule (the ``q_ref`` mode: ``dof`` double-backward passes for the
   Hessian and a 13 x 13 solve per target), timed on the same answers with ``q_ref`` 0.3 rad
   away (timing only: those answers are not the q_ref solutions);
4. a plain LM loop (damping ``1e-6 + 1e-2 |e|^2``, clamped to the limits), from one random seed
   per target for ``--unrolled`` iterations, and from the solver's answers perturbed by 0.1 rad
   for ``--warm`` iterations (the accuracy of the solve at a fraction of the iterations, the
   cheapest an unrolled gradient can be), run with autograd on and differentiated through all its
   iterations: forward and backward time, its success at 1e-5 m / 1e-4 rad, and how far its
   gradient is from the implicit rule's at its own answers (targets it solved, no joint on a
   bound).

Times are medians of ``--repeat`` runs, per target (wall time / n); the ratios are against the
solve's forward time in the same run. The machine may be loaded: compare ratios, not times.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

import difik
from difik.geometry import log_so3
from difik.ik import implicit
from difik.threads import torch_threads


def timed(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def unrolled_lm(robot, T, q, iterations):
    """A plain differentiable LM loop: ``q <- clamp(q + J^T (J J^T + lam I)^-1 e)``."""
    p_t, R_t = T[:, :3, 3], T[:, :3, :3]
    eye = torch.eye(6, dtype=q.dtype)
    for _ in range(iterations):
        Tq, J = robot.fk_and_jacobian(q)
        e = torch.cat([p_t - Tq[:, :3, 3], log_so3(R_t @ Tq[:, :3, :3].transpose(-1, -2))], -1)
        lam = 1e-6 + 1e-2 * (e * e).sum(-1)
        A = J @ J.transpose(-1, -2) + lam[:, None, None] * eye
        dq = (J.transpose(-1, -2) @ torch.linalg.solve(A, e.unsqueeze(-1))).squeeze(-1)
        q = torch.minimum(torch.maximum(q + dq, robot.lower), robot.upper)
    return q


def run(n, unrolled, warm, repeat, seed):
    robot = difik.load("panda")
    g = torch.Generator().manual_seed(seed)
    T = robot.fk(robot.sample(n, g))
    w = torch.randn(robot.dof, generator=g, dtype=torch.float64)
    rows = []
    # Warm-up: the first call of a few LAPACK paths costs ~1 s of one-time initialisation.
    Tw = T[:8].clone().requires_grad_(True)
    qw = difik.ik.solve(robot, Tw).q
    (qw.sum() + implicit.attach(robot, qw.detach(), [(None, "pose", Tw, 1.0)], torch.ones(8),
                                q_ref=qw.detach()).sum()).backward()

    def solve_plain():
        return difik.ik.solve(robot, T, generator=torch.Generator().manual_seed(seed))

    t_fwd, sol = timed(solve_plain, repeat)
    Tg = T.clone().requires_grad_(True)

    def solve_grad():
        return difik.ik.solve(robot, Tg, generator=torch.Generator().manual_seed(seed))

    t_fwd_g, sol_g = timed(solve_grad, repeat)

    def backward():
        Tg.grad = None
        q = implicit.attach(robot, sol_g.q.detach(), [(None, "pose", Tg, 1.0)], sol_g.success)
        (q * w).sum().backward()
        return Tg.grad

    t_bwd, _ = timed(backward, repeat)
    q_ref = sol.q + 0.3 * torch.randn(n, robot.dof, generator=g, dtype=torch.float64)

    def backward_kkt():
        Tg.grad = None
        q = implicit.attach(robot, sol_g.q.detach(), [(None, "pose", Tg, 1.0)], sol_g.success,
                            q_ref=q_ref)
        (q * w).sum().backward()
        return Tg.grad

    t_kkt, _ = timed(backward_kkt, repeat)
    rows.append(("difik.ik.solve forward (no grad)", t_fwd, f"{sol.success_rate:.1%}", ""))
    rows.append(("difik.ik.solve forward (target requires grad)", t_fwd_g,
                 f"{sol_g.success_rate:.1%}", ""))
    rows.append(("implicit backward, minimum-norm rule", t_bwd, "", ""))
    rows.append(("implicit backward, KKT rule (q_ref)", t_kkt, "", ""))

    random_seeds = robot.sample(n, torch.Generator().manual_seed(seed + 1))
    noise = 0.1 * torch.randn(n, robot.dof, generator=g, dtype=torch.float64)
    near = robot.clamp(sol.q + noise)
    cases = [(k, random_seeds, "random seed") for k in unrolled] + \
        [(k, near, "answer + 0.1 rad noise") for k in warm]
    for k, seeds, start in cases:
        def fwd():
            Tu = T.clone().requires_grad_(True)
            return Tu, unrolled_lm(robot, Tu, seeds, k)

        t_f, (Tu, qu) = timed(fwd, repeat)
        t0 = time.perf_counter()
        (qu * w).sum().backward()
        t_b = time.perf_counter() - t0
        with torch.no_grad():
            pe, re, ok = difik.ik.evaluate(robot, T, "pose", qu, 1e-5, 1e-4)
            inside = ((qu - robot.lower).abs() > 1e-8).all(-1) & \
                ((robot.upper - qu).abs() > 1e-8).all(-1)
        use = ok & inside
        # The implicit rule's gradient at the unrolled loop's own answers.
        Ti = T.clone().requires_grad_(True)
        qi = implicit.attach(robot, qu.detach(), [(None, "pose", Ti, 1.0)], ok)
        (qi * w).sum().backward()
        diff = ((Tu.grad - Ti.grad).flatten(1).norm(dim=1) /
                Ti.grad.flatten(1).norm(dim=1).clamp_min(1e-300))[use]
        note = (f"median rel. diff to implicit {float(diff.median()):.1e}, max "
                f"{float(diff.max()):.1e} ({int(use.sum())} targets)") if use.any() else ""
        rows.append((f"unrolled LM from {start}, {k} iterations: forward with graph", t_f,
                     f"{float(ok.double().mean()):.1%}", ""))
        rows.append((f"unrolled LM from {start}, {k} iterations: backward", t_b, "", note))
    return rows, t_fwd


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--unrolled", type=int, nargs="+", default=[30, 60],
                    help="iterations of the unrolled LM loop from random seeds")
    ap.add_argument("--warm", type=int, nargs="+", default=[10],
                    help="iterations of the unrolled LM loop started near the solver's answers")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="100 targets, one repeat")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    n, repeat = (100, 1) if args.quick else (args.n, args.repeat)
    with torch_threads(args.threads):
        rows, t_fwd = run(n, args.unrolled, args.warm, repeat, args.seed)
    print(f"Panda, {n} reachable pose targets, float64, {args.threads} thread(s), "
          f"{platform.processor() or platform.machine()}; median of {repeat}")
    print("| step | ms/target | vs solve forward | success @1e-5 m/1e-4 rad | note |")
    print("|---|---|---|---|---|")
    for name, t, succ, note in rows:
        print(f"| {name} | {1e3 * t / n:.4f} | {t / t_fwd:.2f}x | {succ} | {note} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"n": n, "rows": [dict(step=r[0], ms_per_target=1e3 * r[1] / n,
                                             vs_forward=r[1] / t_fwd, success=r[2], note=r[3])
                                        for r in rows]}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
