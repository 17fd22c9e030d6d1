"""Numerical IK benchmark: difik.ik.solve against pytorch-kinematics on the same Panda targets.

    python benchmarks/ik.py [--n 1000] [--trac-n 10000] [--quick] [--threads N]
                            [--solvers difik pytorch-kinematics pytorch-kinematics-readme]
                            [--sequential 100] [--json out.json]

1. *Side by side*: ``--n`` random reachable pose targets (FK of uniform configurations inside the
   limits, fixed seed, float64, CPU), the same for every solver. Each solver's answers are verified
   here by recomputing FK with difik (float64) at 1e-5 m / 1e-4 rad and at 1 mm / 0.01 rad; the
   table gives the verified success rates, the time per target (wall time of the whole batch / n),
   the position and rotation error percentiles, whether every answer is inside the joint limits,
   and each solver's time relative to difik's.
   pytorch-kinematics' ``PseudoInverseIK`` runs with 10 retries and its tolerance 1 mm / 0.01 rad,
   on a float64 chain (its URDF parser rounds the constants to float32, ~1e-7 m, which is far
   below both tolerances), once with its constructor defaults and once with its README settings.
   Every solver runs on ``--threads`` intra-op threads (default 1, see ``--help``).
2. *TRAC-IK protocol*: ``--trac-n`` random reachable targets, tolerance 1e-5 (m and rad), solve
   rate and mean time per target. TRAC-IK's published Panda figure is 99.7% at 0.38 ms, solving
   one target per call; difik's figure is amortised over a batch, and ``--sequential`` targets are
   also solved one per call for the latency.

Adding a solver (e.g. CasADi): write ``solve_NAME(robot, targets, seed) -> SolverRun`` and register
it in ``SOLVERS``; it then appears in the table, the ratios and the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import dataclass, field

import torch

import difik
import difik.ik as ik
from difik.geometry import pose_errors

TIGHT = (1e-5, 1e-4)  # [m, rad]: difik's default tolerance, the goal's
LOOSE = (1e-3, 1e-2)  # [m, rad]: pytorch-kinematics' tolerance in this benchmark
PERCENTILES = (50, 90, 99, 100)
#: Limit slack [rad or m] of the verified success: pytorch-kinematics clamps to its float32-rounded
#: limits, up to ~6e-8 outside the URDF's. The strict check is reported on its own.
LIMIT_TOL = 1e-6


@dataclass
class SolverRun:
    """What a solver returns: one answer per target and the wall time of the whole batch."""

    q: torch.Tensor  # (N, dof), in the robot's dtype
    time_s: float
    note: str = ""
    extra: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------
# Solvers
# ------------------------------------------------------------------------------------------------


def solve_difik(robot, targets, seed: int, pos_tol=TIGHT[0], rot_tol=TIGHT[1]) -> SolverRun:
    """difik.ik.solve with its defaults (4 seeds per target, restarts) at ``pos_tol/rot_tol``,
    on the benchmark's thread count."""
    kw = dict(pos_tol=pos_tol, rot_tol=rot_tol, threads=torch.get_num_threads())
    ik.solve(robot, targets[:8], **kw)  # warm-up (first-call costs)
    t0 = time.perf_counter()
    res = ik.solve(robot, targets, generator=torch.Generator().manual_seed(seed), **kw)
    dt = time.perf_counter() - t0
    return SolverRun(q=res.q, time_s=dt, note=f"tolerance {pos_tol:g} m / {rot_tol:g} rad",
                     extra={"loop_iterations": res.extra["loop_iterations"],
                            "evaluations_per_target": res.extra["evaluations"] / len(targets),
                            "mean_seeds_per_target": float(res.extra["seeds_used"].float().mean())})


def _pk_chain(robot):
    import pytorch_kinematics as pk
    from difik.urdf import quiet

    # The URDF text carries an encoding declaration, which lxml only accepts as bytes.
    with quiet():
        chain = pk.build_serial_chain_from_urdf(robot.urdf.encode(), robot.ee, robot.base)
    return chain.to(dtype=torch.float64, device="cpu")


def _solve_pk(robot, targets, seed: int, settings: dict, note: str) -> SolverRun:
    import pytorch_kinematics as pk

    chain = _pk_chain(robot)
    lim = torch.tensor(chain.get_joint_limits(), dtype=torch.float64)  # (2, dof)

    def make():
        return pk.PseudoInverseIK(chain, pos_tolerance=LOOSE[0], rot_tolerance=LOOSE[1],
                                  num_retries=10, joint_limits=lim.T, **settings)

    goal = pk.Transform3d(matrix=targets.double().cpu(), dtype=torch.float64)
    make().solve(pk.Transform3d(matrix=targets[:8].double().cpu(), dtype=torch.float64))  # warm
    torch.manual_seed(seed)  # its retry configurations come from the global generator
    t0 = time.perf_counter()
    solver = make()
    sol = solver.solve(goal)
    dt = time.perf_counter() - t0
    # Its answer per target: the first converged retry, else the retry with the smallest error.
    err = sol.err_pos + sol.err_rot
    err = torch.where(sol.converged, -1.0, err)
    best = err.argmin(dim=1)
    q = sol.solutions[torch.arange(len(best)), best]
    return SolverRun(q=q.to(robot.dtype), time_s=dt,
                     note=f"{note}, 10 retries, tolerance {LOOSE[0]:g} m / {LOOSE[1]:g} rad",
                     extra={"iterations": int(sol.iterations),
                            "its_own_success": float(sol.converged_any.float().mean())})


def solve_pytorch_kinematics(robot, targets, seed: int) -> SolverRun:
    """PseudoInverseIK with its constructor defaults (50 iterations, lr 1), stop when solved."""
    return _solve_pk(robot, targets, seed, dict(early_stopping_any_converged=True),
                     "constructor defaults")


def solve_pytorch_kinematics_readme(robot, targets, seed: int) -> SolverRun:
    """PseudoInverseIK with the settings of its README (30 iterations, lr 0.2)."""
    return _solve_pk(robot, targets, seed,
                     dict(max_iterations=30, lr=0.2, early_stopping_any_converged=True,
                          early_stopping_no_improvement="all"), "README settings")


#: name -> function(robot, targets (N, 4, 4), seed) -> SolverRun. The first one is the reference
#: of the time ratios.
SOLVERS = {
    "difik": solve_difik,
    "pytorch-kinematics": solve_pytorch_kinematics,
    "pytorch-kinematics-readme": solve_pytorch_kinematics_readme,
}


# ------------------------------------------------------------------------------------------------
# Verification
# ------------------------------------------------------------------------------------------------


def verify(robot, targets, q) -> dict:
    """Success and errors of ``q`` for ``targets``, recomputed by difik's float64 FK."""
    r64 = robot.to(torch.float64)
    q = q.to(torch.float64)
    targets = targets.to(torch.float64)
    T = r64.fk(q)
    pos, rot = pose_errors(targets, T)
    inside = r64.within_limits(q, tol=LIMIT_TOL)
    strict = r64.within_limits(q)
    finite = torch.isfinite(q).all(-1)
    violation = torch.clamp(torch.maximum(r64.lower - q, q - r64.upper), min=0).amax(-1)
    out = {"n": len(q), "all_inside_limits": bool((strict & finite).all()),
           "max_limit_violation": float(torch.nan_to_num(violation, nan=float("inf")).max())}
    for label, (pt, rt) in (("tight", TIGHT), ("loose", LOOSE)):
        ok = (pos <= pt) & (rot <= rt) & inside & finite
        out[f"success_{label}"] = float(ok.float().mean())
    qs = torch.tensor([p / 100 for p in PERCENTILES], dtype=torch.float64)
    pos = torch.nan_to_num(pos, nan=float("inf"))
    rot = torch.nan_to_num(rot, nan=float("inf"))
    out["pos_err_percentiles"] = dict(zip(PERCENTILES, torch.quantile(pos, qs).tolist()))
    out["rot_err_percentiles"] = dict(zip(PERCENTILES, torch.quantile(rot, qs).tolist()))
    return out


def random_targets(robot, n: int, seed: int):
    q = robot.sample(n, generator=torch.Generator().manual_seed(seed))
    return q, robot.fk(q)


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------


def markdown_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def side_by_side_table(results: dict) -> str:
    ref = next(iter(results.values()))["ms_per_target"]
    header = ["solver", "success @1e-5 m/1e-4 rad", "success @1 mm/0.01 rad", "ms/target",
              "time vs difik", "pos err p50/p90/p99/max [m]", "rot err p50/p90/p99/max [rad]",
              "all inside limits (strict)"]
    rows = []
    for name, r in results.items():
        pe = "/".join(f"{v:.1e}" for v in r["pos_err_percentiles"].values())
        re_ = "/".join(f"{v:.1e}" for v in r["rot_err_percentiles"].values())
        rows.append([name, f"{100 * r['success_tight']:.1f}%", f"{100 * r['success_loose']:.1f}%",
                     f"{r['ms_per_target']:.3f}", f"{r['ms_per_target'] / ref:.1f}x", pe, re_,
                     "yes" if r["all_inside_limits"] else
                     f"NO (max violation {r['max_limit_violation']:.1e})"])
    return markdown_table(header, rows)


def trac_ik_protocol(robot, n: int, seed: int, sequential: int) -> dict:
    """TRAC-IK's protocol: n random reachable targets, tolerance 1e-5 (m and rad)."""
    tol = 1e-5
    _, targets = random_targets(robot, n, seed)
    run = solve_difik(robot, targets, seed + 1, pos_tol=tol, rot_tol=tol)
    T = robot.fk(run.q)
    pos, rot = pose_errors(targets, T)
    ok = (pos <= tol) & (rot <= tol) & robot.within_limits(run.q)
    out = {"n": n, "tolerance": tol, "solve_rate": float(ok.float().mean()),
           "ms_per_target_batched": 1e3 * run.time_s / n, **run.extra}
    if sequential:
        k = min(sequential, n)
        g = torch.Generator().manual_seed(seed + 2)
        t0 = time.perf_counter()
        hits = 0
        for i in range(k):
            res = ik.solve(robot, targets[i], pos_tol=tol, rot_tol=tol, generator=g,
                           threads=torch.get_num_threads())
            hits += int(res.success)
        out["sequential_n"] = k
        out["sequential_solve_rate"] = hits / k
        out["ms_per_target_sequential"] = 1e3 * (time.perf_counter() - t0) / k
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--n", type=int, default=1000, help="targets of the side-by-side comparison")
    ap.add_argument("--trac-n", type=int, default=10000, help="targets of the TRAC-IK protocol")
    ap.add_argument("--sequential", type=int, default=100,
                    help="targets solved one per call in the TRAC-IK protocol (0: skip)")
    ap.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=list(SOLVERS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads for every solver (default 1: on a shared 2-core "
                         "machine two threads made both libraries 10-20x slower)")
    ap.add_argument("--quick", action="store_true",
                    help="smaller runs: --n 200, --trac-n 1000, --sequential 20")
    ap.add_argument("--casadi-n", type=int, default=100,
                    help="CasADi/IPOPT on the first N of the same targets, with the optimality "
                         "table (0: skip)")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.trac_n, args.sequential = min(args.n, 200), min(args.trac_n, 1000), \
            min(args.sequential, 20)
        args.casadi_n = min(args.casadi_n, 20)
    torch.set_num_threads(args.threads)

    robot = difik.load(args.robot, dtype=torch.float64)
    load = os.getloadavg()
    print(f"# IK benchmark: {args.robot} ({robot.dof} joints), float64, CPU "
          f"({platform.processor() or platform.machine()}), torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, {os.cpu_count()} cores, load average "
          f"{load[0]:.2f} at the start")
    report = {"robot": args.robot, "threads": torch.get_num_threads(), "load_average": load,
              "side_by_side": {}, "trac_ik": None}

    _, targets = random_targets(robot, args.n, args.seed)
    print(f"\n## {args.n} random reachable pose targets (seed {args.seed}), verified by difik FK\n")
    for name in args.solvers:
        run = SOLVERS[name](robot, targets, args.seed + 1)
        res = verify(robot, targets, run.q)
        res.update(ms_per_target=1e3 * run.time_s / args.n, time_s=run.time_s, note=run.note,
                   extra=run.extra)
        report["side_by_side"][name] = res
        print(f"- {name}: {run.note}; {run.time_s:.3f} s for the batch; "
              + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                          for k, v in run.extra.items()), flush=True)
    print()
    print(side_by_side_table(report["side_by_side"]))

    if args.casadi_n:
        import ik_casadi

        k = min(args.casadi_n, args.n)
        print(f"\n## CasADi/IPOPT on the first {k} of the same targets, tolerance "
              f"{ik_casadi.POS_TOL:g} m / {ik_casadi.ROT_TOL:g} rad\n")
        q_ref = robot.sample(k, generator=torch.Generator().manual_seed(args.seed + 2000))
        ik_casadi.compare_on_targets(robot, targets[:k], q_ref, args.seed)

    if args.trac_n:
        print(f"\n## TRAC-IK protocol: {args.trac_n} random reachable targets, tolerance 1e-5 m "
              "and 1e-5 rad\n")
        t = trac_ik_protocol(robot, args.trac_n, args.seed + 100, args.sequential)
        report["trac_ik"] = t
        rows = [["difik, one batch", f"{100 * t['solve_rate']:.2f}%",
                 f"{t['ms_per_target_batched']:.3f}"]]
        if "sequential_n" in t:
            rows.append([f"difik, one target per call ({t['sequential_n']} targets)",
                         f"{100 * t['sequential_solve_rate']:.2f}%",
                         f"{t['ms_per_target_sequential']:.3f}"])
        rows.append(["TRAC-IK (published, one target per call)", "99.7%", "0.38"])
        print(markdown_table(["solver", "solve rate", "ms/target"], rows))
    print(f"\n(load average at the end: {os.getloadavg()[0]:.2f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=str)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
