"""Path benchmark: difik.ik.solve_path beside the Tracker, pink and a greedy solve, one run.

    python benchmarks/path.py [--sections replays line reach enclosure] [--no-pink]
                              [--jit eager|off|lazy] [--json out.json]

Every section feeds the same pose path to each method:

- ``solve_path``: the whole path at once (:func:`difik.ik.solve_path`);
- the Tracker (:class:`difik.ik.Tracker`, one tick per waypoint at the path's ``dt``);
- pink (``pin-pink`` with ``daqp``, benchmarks/tracking.py's setup: a FrameTask, a posture task,
  configuration and velocity limits; one QP per waypoint);
- greedy: one ``solve(T_k, q0=q_prev, q_ref=q_prev)`` per waypoint (exact, unbounded steps).

Sections:

- ``replays``: five smooth Panda joint trajectories (300 waypoints at dt = 0.04 s, every joint a
  sine of amplitude 0.6 of its half range: benchmarks/tracking.py's), replayed through their hand
  poses. Goals for ``solve_path``: 100% of waypoints exact (1e-5 m / 1e-4 rad, recomputed by
  FK), largest step <= 1.5x the original path's, 0 velocity-limit violations; time per waypoint
  <= 10x a plain batched ``solve`` of the same targets (timed in the same run).
- ``line``: the Panda hand along a straight 0.4 m line (100 waypoints, dt = 0.05 s).
- ``reach``: a line that leaves the reach: solved as far as it can be, the rest flagged with
  the reason; nothing after the first failure flagged success, no step above the limits.
- ``enclosure``: the hand down into an open bin (a scene of benchmarks/scenes.py, drawn from
  a seeded generator), ``world=`` and ``self_collision=True``: every waypoint flagged success
  is checked by coal on the URDF's meshes (benchmarks/coal_reference.py); goal 0 in collision.

Times are wall-clock on this machine (shared: run twice when a figure matters).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import difik  # noqa: E402
from difik import ik  # noqa: E402
from tracking import Pink, panda_start, replay, run_difik  # noqa: E402

TOL = (1e-5, 1e-4)


def judge(robot, T, Q, q0, dt, jump0=None):
    """The figures of one joint path ``Q`` for poses ``T``: exact share, largest step (and its
    ratio to the original's), velocity violations, inside the limits."""
    P = robot.fk(Q)
    pe, re = difik.geometry.pose_errors(T, P)
    exact = (pe <= TOL[0]) & (re <= TOL[1])
    prev = torch.cat([q0[None], Q[:-1]])
    steps = (Q - prev).abs()
    over = steps > robot.velocity_limits * dt
    out = {"exact": float(exact.double().mean()), "max_pos_err": float(pe.max()),
           "max_step": float(steps.max()), "velocity_violations": int(over.any(-1).sum()),
           "inside_limits": bool(robot.within_limits(Q).all())}
    if jump0:
        out["step_ratio"] = out["max_step"] / jump0
    return out


def run_all(robot, T, q0, dt, use_pink, jump0=None):
    rows = {}
    N = len(T)
    ik.solve(robot, T[:2])  # warm-up
    t = time.perf_counter()
    batch = ik.solve(robot, T)
    t_batch = time.perf_counter() - t
    t = time.perf_counter()
    res = ik.solve_path(robot, T, q0=q0, dt=dt)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    res = ik.solve_path(robot, T, q0=q0, dt=dt)  # the layout's NLP is built by the first call
    t_path = time.perf_counter() - t
    r = rows["solve_path"] = judge(robot, T, res.q, q0, dt, jump0)
    r.update(ms_per_waypoint=1e3 * t_path / N, fraction=res.fraction,
             flagged=float(res.success.double().mean()), first_call_s=t_first)
    rows["batched solve (no path)"] = {"ms_per_waypoint": 1e3 * t_batch / N,
                                       "exact": float(batch.success.double().mean())}
    t = time.perf_counter()
    Qt, _ = run_difik(robot, {robot.ee: T}, q0, dt)
    rows["Tracker"] = judge(robot, T, Qt, q0, dt, jump0)
    rows["Tracker"]["ms_per_waypoint"] = 1e3 * (time.perf_counter() - t) / N
    if use_pink:
        t = time.perf_counter()
        Qp, _ = Pink(robot, [robot.ee], q0).run({robot.ee: T}, dt)
        rows["pink (daqp)"] = judge(robot, T, Qp, q0, dt, jump0)
        rows["pink (daqp)"]["ms_per_waypoint"] = 1e3 * (time.perf_counter() - t) / N
    q_prev, Qg = q0, []
    t = time.perf_counter()
    for k in range(N):
        q_prev = ik.solve(robot, T[k], q0=q_prev, q_ref=q_prev).q
        Qg.append(q_prev)
    rows["greedy solve(q_ref=prev)"] = judge(robot, T, torch.stack(Qg), q0, dt, jump0)
    rows["greedy solve(q_ref=prev)"]["ms_per_waypoint"] = 1e3 * (time.perf_counter() - t) / N
    rows["_time_ratio"] = t_path / t_batch
    return rows


def print_rows(rows, original=True):
    head = f"    {'method':28s} {'exact':>7s} {'max step':>9s}" + \
        (f" {'x orig':>7s}" if original else "") + f" {'v-viol':>7s} {'ms/wp':>7s}"
    print(head)
    for name, r in rows.items():
        if name.startswith("_"):
            continue
        if "max_step" not in r:
            print(f"    {name:28s} {100 * r['exact']:6.1f}% {'':>9s}" +
                  (f" {'':>7s}" if original else "") + f" {'':>7s} {r['ms_per_waypoint']:7.3f}")
            continue
        print(f"    {name:28s} {100 * r['exact']:6.1f}% {r['max_step']:9.4f}" +
              (f" {r.get('step_ratio', float('nan')):6.2f}x" if original else "") +
              f" {r['velocity_violations']:7d} {r['ms_per_waypoint']:7.3f}")


def section_replays(use_pink, seeds=range(5), steps=300, dt=0.04):
    robot = difik.load("panda")
    out = {}
    for s in seeds:
        q_traj, T, jump0 = replay(robot, steps, s)
        rows = run_all(robot, T, q_traj[0], dt, use_pink, jump0)
        out[s] = rows
        print(f"  replay {s} (original: largest step {jump0:.4f} rad):")
        print_rows(rows)
        print(f"    solve_path time / batched solve of the same targets: "
              f"{rows['_time_ratio']:.1f}x (first call, the NLP built: "
              f"{rows['solve_path']['first_call_s']:.2f} s)")
    return out


def section_line(use_pink):
    robot = difik.load("panda")
    q0 = panda_start(robot)
    T = robot.fk(q0).repeat(100, 1, 1)
    T[:, 1, 3] += torch.linspace(0.0, 0.4, 100, dtype=torch.float64)
    rows = run_all(robot, T, q0, 0.05, use_pink)
    print("  straight line, 0.4 m in 100 waypoints (dt = 0.05 s):")
    print_rows(rows, original=False)
    print(f"    solve_path's first call (its NLP built): {rows['solve_path']['first_call_s']:.2f} s")
    return rows


def section_reach():
    robot = difik.load("panda")
    q0 = panda_start(robot)
    N, dt = 60, 0.1
    T = robot.fk(q0).repeat(N, 1, 1)
    T[:, 0, 3] += torch.linspace(0.0, 1.2, N, dtype=torch.float64)
    t = time.perf_counter()
    res = ik.solve_path(robot, T, q0=q0, dt=dt)
    el = time.perf_counter() - t
    j = judge(robot, T, res.q, q0, dt)
    after = res.first_failure if res.first_failure is not None else N
    honest = not bool(res.success[after:].any()) and j["velocity_violations"] == 0
    out = {"fraction": res.fraction, "first_failure": res.first_failure, "reason": res.reason,
           "out_of_reach": int(sum(r == "out of reach" for r in res.reasons)),
           "honest": honest, "exact_before": bool(res.success[:after].all()), "s": el, **j}
    print(f"  a line leaving the reach (1.2 m, {N} waypoints): fraction {res.fraction:.3f}, "
          f"first failure at waypoint {res.first_failure} ({res.reason}), "
          f"{out['out_of_reach']} waypoints out of reach; nothing after it flagged success and "
          f"no step over the velocity limits: {'yes' if honest else 'NO'} ({el:.2f} s)")
    return out


def section_enclosure(seed=0):
    from coal_reference import Coal
    from scenes import draw_targets, enclosure

    rng = np.random.default_rng([seed + 30, 1])
    name, world, desc = enclosure(rng)
    while desc["shape"] != "bin":  # an open bin: the hand comes down into it from above
        name, world, desc = enclosure(rng)
    robot = difik.load(name)
    coal = Coal(robot, world)
    q_in, _ = draw_targets(robot, world, desc, coal, 1, torch.Generator().manual_seed(seed),
                           near_share=1.0)
    T_in = robot.fk(q_in[0])
    N, dt = 40, 0.1
    T = T_in.repeat(N, 1, 1)
    T[:, 2, 3] += torch.linspace(0.25, 0.0, N, dtype=torch.float64)  # from above, down into it
    kw = dict(world=world, self_collision=True)
    q0 = ik.solve(robot, T[0], q_ref=q_in[0], generator=torch.Generator().manual_seed(1),
                  **kw).q
    t = time.perf_counter()
    res = ik.solve_path(robot, T, q0=q0, dt=dt, **kw)
    el = time.perf_counter() - t
    clear = coal.clear(res.q.numpy())
    flagged = res.success.numpy()
    dishonest = int((flagged & ~clear).sum())
    out = {"shape": desc["shape"], "waypoints": N, "flagged": int(flagged.sum()),
           "coal_clear": int(clear.sum()), "dishonest": dishonest, "fraction": res.fraction,
           "reason": res.reason, "s": el,
           "min_distance": float(res.min_distance.min())}
    print(f"  into an enclosure ({desc['shape']}, {len(world)} boards), world + self-collision, "
          f"{N} waypoints: {out['flagged']} flagged success, coal finds {N - out['coal_clear']} "
          f"in collision, {dishonest} flagged success in collision (goal 0); fraction "
          f"{res.fraction:.3f}{'' if res.reason is None else ' (' + res.reason + ')'}, "
          f"least clearance {1e3 * out['min_distance']:.1f} mm ({el:.1f} s)")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", nargs="+", default=["replays", "line", "reach", "enclosure"],
                    choices=["replays", "line", "reach", "enclosure"])
    ap.add_argument("--no-pink", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--jit", choices=["eager", "off", "lazy"], default="eager",
                    help="DIFIK_SX_JIT for the run: eager (the compiled C every kernel reaches "
                         "after its first calls, or from the disk cache: the steady state), off "
                         "(CasADi's VM alone), lazy (difik's default: compiled in the background "
                         "once a kernel has spent 0.5 s in the VM)")
    args = ap.parse_args(argv)
    os.environ["DIFIK_SX_JIT"] = "1" if args.jit == "lazy" else args.jit
    torch.set_num_threads(1)
    use_pink = not args.no_pink
    if use_pink:
        try:
            import daqp  # noqa: F401
            import pink  # noqa: F401
        except ImportError:
            print("pink or daqp missing (pip install pin-pink daqp): the pink rows are left out")
            use_pink = False
    report = {}
    t0 = time.perf_counter()
    print(f"difik path benchmark: torch {torch.__version__}, 1 thread, DIFIK_SX_JIT={args.jit}; "
          f"load {os.getloadavg()[0]:.2f} at the start\n")
    goals = {}
    if "replays" in args.sections:
        rows = report["replays"] = section_replays(use_pink)
        sp = [r["solve_path"] for r in rows.values()]
        goals["replays: 100% of waypoints exact"] = all(r["exact"] == 1.0 for r in sp)
        goals["replays: largest step <= 1.5x the original's"] = all(
            r["step_ratio"] <= 1.5 for r in sp)
        goals["replays: 0 velocity-limit violations"] = all(
            r["velocity_violations"] == 0 for r in sp)
        worst = max(r["_time_ratio"] for r in rows.values())
        goals[f"replays: time per waypoint <= 10x a batched solve (worst {worst:.1f}x)"] = \
            worst <= 10
        print()
    if "line" in args.sections:
        report["line"] = section_line(use_pink)
        print()
    if "reach" in args.sections:
        r = report["reach"] = section_reach()
        goals["reach: the rest flagged failure with its reason, no jump"] = r["honest"] and \
            r["exact_before"] and r["fraction"] < 1
        print()
    if "enclosure" in args.sections:
        r = report["enclosure"] = section_enclosure()
        goals["enclosure: 0 waypoints flagged success that coal finds in collision"] = \
            r["dishonest"] == 0
        print()
    if goals:
        print("Goals:")
        for k, v in goals.items():
            print(f"  {'PASS' if v else 'FAIL'}  {k}")
    report["goals"] = goals
    print(f"\n(wall time {time.perf_counter() - t0:.0f} s; load {os.getloadavg()[0]:.2f} at the "
          f"end)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1, default=str)


if __name__ == "__main__":
    main()
