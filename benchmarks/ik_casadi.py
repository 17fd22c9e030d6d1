"""IK baseline: CasADi/IPOPT under hard joint limits, beside the numerical IK, on the same targets.

    python benchmarks/ik_casadi.py [--n 100] [--robots panda ur5] [--seed 0]

For each robot: N random reachable targets (FK of uniform configurations inside the limits, fixed
seed) and one random reference configuration ``q_ref`` per target (also inside the limits, fixed
seed). Prints

1. success at 1e-6 m / 1e-5 rad (recomputed by FK of the returned q), the worst limit violation,
   and the time per target, for CasADi (pose error), CasADi (closest to q_ref) and the numerical
   IK (``difik.ik.solve``, when available: plain, from ``q0 = q_ref``, and its own ``q_ref``
   mode), with the time ratio against the numerical IK;
2. an optimality table: the joint-space distance ``|q - q_ref|`` (continuous joints wrapped) of
   each solver's answer against CasADi's q_ref-optimal answer, on the targets both solved:
   mean distance, mean and median ratio (1.00 = as close as the baseline), the share within 1e-6
   of the baseline, and the share where the solver is closer (where the multi-start baseline
   missed the global optimum). Its last row is the baseline seeded with the numerical IK's
   answers (``q0``), never farther than those by construction: how much the unseeded baseline
   leaves on the table.

Everything runs in float64 on the CPU.
"""

from __future__ import annotations

import argparse
import time

import torch

import difik
from difik.ik import CasadiOptions, solve_casadi
from difik.ik.casadi import joint_distance

POS_TOL, ROT_TOL = 1e-6, 1e-5


def _summary(robot, res, q_ref=None) -> dict:
    q = res.q
    violation = torch.clamp(torch.maximum(robot.lower - q, q - robot.upper), min=0.0)
    out = {
        "result": res,
        "q": q,
        "success": res.success,
        "success_rate": res.success_rate,
        "n": int(res.success.numel()),
        "time_s": res.time_s,
        "time_per_target_s": res.time_s / max(int(res.success.numel()), 1),
        "max_pos_err": float(res.pos_err.max()) if res.pos_err.numel() else 0.0,
        "max_rot_err": float(res.rot_err.max()) if res.rot_err.numel() else 0.0,
        "max_limit_violation": float(violation.max()) if violation.numel() else 0.0,
    }
    if q_ref is not None:
        out["distance"] = joint_distance(robot, q, q_ref)
    return out


def _as_result(robot, targets, q, time_per_target_s: float):
    """Another solver's answers as an IKResult judged at this benchmark's tolerances."""
    from difik.geometry import as_target
    from difik.ik import IKResult, evaluate

    t, kind = as_target(targets, robot.dtype, robot.device)
    q = robot.as_q(q).detach()
    pos, rot, ok = evaluate(robot, t, kind, q, POS_TOL, ROT_TOL)
    return IKResult(q=q, success=ok, pos_err=pos, rot_err=rot,
                    iterations=torch.zeros(len(q), dtype=torch.long), pos_tol=POS_TOL,
                    rot_tol=ROT_TOL, time_s=time_per_target_s * len(q))


def run_casadi(robot, targets, q_ref=None, q0=None, options: CasadiOptions | None = None) -> dict:
    """CasADi/IPOPT on ``targets (N, 4, 4) | (N, 3)``: closest to ``q_ref (N, dof)`` when given.

    Returns a dict: ``success_rate``, ``n``, ``time_s``, ``time_per_target_s`` [s],
    ``max_pos_err`` [m], ``max_rot_err`` [rad], ``max_limit_violation``, ``success (N,)``,
    ``q (N, dof)``, ``result`` (the IKResult) and, with ``q_ref``, ``distance (N,)``.
    """
    options = options if options is not None else CasadiOptions(pos_tol=POS_TOL, rot_tol=ROT_TOL)
    # The NLPs are built once per robot; build them outside the timing (as a long-lived user would).
    solve_casadi(robot, targets[:1], q_ref=None if q_ref is None else q_ref[:1], options=options)
    res = solve_casadi(robot, targets, q0=q0, q_ref=q_ref, options=options)
    return _summary(robot, res, q_ref)


def run_numerical(robot, targets, q_ref=None, q0=None, seed: int = 0,
                  closest: bool = False) -> dict:
    """The numerical IK (``difik.ik.solve``) on the same targets, same tolerances, same dict
    (``q_ref`` grades the answers; ``closest``: it is passed to the solve too, its q_ref mode)."""
    from difik.ik import solve

    kw = {"q_ref": q_ref} if closest else {}
    solve(robot, targets[:1], pos_tol=POS_TOL, rot_tol=ROT_TOL,
          **({"q_ref": q_ref[:1]} if closest else {}))  # warm-up
    res = solve(robot, targets, q0=q0, pos_tol=POS_TOL, rot_tol=ROT_TOL,
                generator=torch.Generator().manual_seed(seed), **kw)
    return _summary(robot, res, q_ref)


def _print_runs(runs: dict, reference_time: float | None):
    head = (f"  {'solver':<34} {'success':>9} {'max pos [m]':>12} {'max rot [rad]':>14} "
            f"{'limit viol.':>12} {'ms/target':>10}")
    if reference_time:
        head += f" {'vs numerical':>13}"
    print(head)
    for name, r in runs.items():
        line = (f"  {name:<34} {100 * r['success_rate']:8.1f}% {r['max_pos_err']:12.1e} "
                f"{r['max_rot_err']:14.1e} {r['max_limit_violation']:12.1e} "
                f"{1e3 * r['time_per_target_s']:10.2f}")
        if reference_time:
            line += f" {r['time_per_target_s'] / reference_time:12.1f}x"
        print(line)


def _print_optimality(runs: dict, baseline: dict):
    d_base = baseline["distance"]
    print(f"  {'solver':<34} {'both ok':>8} {'mean |q-q_ref|':>15} {'mean ratio':>11} "
          f"{'median ratio':>13} {'= baseline':>11} {'closer':>8}")
    for name, r in runs.items():
        both = r["success"] & baseline["success"]
        k = int(both.sum())
        if k == 0:
            print(f"  {name:<34} {0:8d}")
            continue
        d, b = r["distance"][both], d_base[both]
        ratio = d / b.clamp_min(1e-12)
        same = (d - b).abs() <= 1e-6
        closer = d < b - 1e-6
        print(f"  {name:<34} {k:8d} {float(d.mean()):15.3f} {float(ratio.mean()):11.3f} "
              f"{float(ratio.median()):13.3f} {100 * float(same.float().mean()):10.1f}% "
              f"{100 * float(closer.float().mean()):7.1f}%")


def bench_robot(name: str, n: int, seed: int):
    robot = difik.load(name)
    # Seeds apart from the solvers' own (0, ...), so no start coincides with a target's answer.
    q_true = robot.sample(n, generator=torch.Generator().manual_seed(1000 + seed))
    targets = robot.fk(q_true)
    q_ref = robot.sample(n, generator=torch.Generator().manual_seed(2000 + seed))
    print(f"\n== {name}: {robot.dof} joints, {n} random reachable targets, one random q_ref each, "
          f"tolerance {POS_TOL:g} m / {ROT_TOL:g} rad ==")
    return compare_on_targets(robot, targets, q_ref, seed)


def compare_on_targets(robot, targets, q_ref, seed: int, extra_answers: dict | None = None):
    """CasADi (pose error, closest to ``q_ref``) and the numerical IK on the same targets: the
    success/time table and the optimality table. ``extra_answers`` maps a name to another solver's
    ``(q, time_per_target_s)`` (e.g. a learned IK) to grade in the optimality table too."""
    runs = {}
    plain = run_casadi(robot, targets)
    plain["distance"] = joint_distance(robot, plain["q"], q_ref)
    runs["casadi (pose error)"] = plain
    from_ref = run_casadi(robot, targets, q0=q_ref)
    from_ref["distance"] = joint_distance(robot, from_ref["q"], q_ref)
    runs["casadi (pose error, q0 = q_ref)"] = from_ref
    baseline = run_casadi(robot, targets, q_ref=q_ref)
    reference_time = None
    try:
        num = run_numerical(robot, targets, q_ref=q_ref, seed=seed)
        num_seeded = run_numerical(robot, targets, q_ref=q_ref, q0=q_ref, seed=seed)
        num_closest = run_numerical(robot, targets, q_ref=q_ref, seed=seed, closest=True)
    except ImportError as exc:
        print(f"  (numerical IK unavailable: {exc})")
    else:
        runs["numerical (difik.ik.solve)"] = num
        runs["numerical (q0 = q_ref)"] = num_seeded
        runs["numerical (closest to q_ref)"] = num_closest
        reference_time = num["time_per_target_s"]

    table = dict(runs)
    table["casadi (closest to q_ref)"] = baseline
    if "numerical (difik.ik.solve)" in runs:
        # The baseline seeded with the numerical answers: never farther than them by construction,
        # it shows how much the unseeded multi-start baseline leaves on the table.
        seeded = run_casadi(robot, targets, q_ref=q_ref, q0=runs["numerical (difik.ik.solve)"]["q"])
        table["casadi (closest, q0 = numerical)"] = seeded
        runs["casadi (closest, q0 = numerical)"] = seeded
    for label, (q, t) in (extra_answers or {}).items():
        r = _summary(robot, _as_result(robot, targets, q, t), q_ref)
        r["distance"] = joint_distance(robot, r["q"], q_ref)
        runs[label] = r
        table[label] = r
    print("success, accuracy, limits, time:")
    _print_runs(table, reference_time)
    solves = float(baseline["result"].extra["solves"].float().mean())
    starts = float(plain["result"].extra["starts"].float().mean())
    print(f"  (closest to q_ref: {solves:.1f} IPOPT solves per target on average; "
          f"pose error: {starts:.2f} starts per target)")
    print("optimality: distance to q_ref against CasADi's q_ref-optimal answer (the baseline):")
    _print_optimality(runs, baseline)
    return table


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="targets per robot")
    ap.add_argument("--robots", nargs="+", default=["panda", "ur5"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    for name in args.robots:
        bench_robot(name, args.n, args.seed)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
