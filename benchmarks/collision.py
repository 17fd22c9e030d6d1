"""Collision benchmark: difik's sphere model and collision-aware IK beside coal's exact meshes,
on many scenes drawn at random, judged on the worst one.

    python benchmarks/collision.py [--sections distances scenes casadi] [--scenes KIND ...]
                                   [--ik-n 100] [--single-n 40] [--n 400] [--casadi-n 20]
                                   [--seed 0] [--threads 1] [--jit eager|off|lazy]
                                   [--json out.json]
    python benchmarks/collision.py --sections broadphase    # C against numpy, a few seconds
    nice python benchmarks/collision.py --sections scenes --ik-n 60     # ~1-1.5 min here

The reference (:mod:`coal_reference`, class ``Coal``) is Pinocchio's geometry model of the same
URDF on coal (hpp-fcl), which the ``pin`` wheel ships, for any robot difik loads by name: the
URDF's collision meshes, exact distances (``pin.computeDistances``), every kind of obstacle of a
``difik.World`` as coal shapes on the world (boxes, spheres, capsules, half-spaces; a point
cloud as a ball on every point), paired with every link a coordinate moves; the self pairs of
``addAllCollisionPairs`` minus the SRDF's (:func:`difik.collision.find_srdf`) minus the pairs of
two links no coordinate moves.

- ``distances``: ``--n`` random Panda configurations with the fixed table, post and ball
  (``table_world``). difik's robot-world minimum distance must be <= coal's on every one
  (conservative) and within 2 cm of it at the median (tight); of the configurations coal finds
  in self-collision (its SRDF-filtered pairs), difik must flag >= 99%.
- ``scenes``: one scene of each kind of ``--scenes`` (default all; :mod:`scenes`), drawn from
  ``numpy.random.default_rng([seed + 10, kind])``. Each kind is a function of the generator
  returning a robot, a ``difik.World`` and its parameters:

  - ``table``: a Panda; a table top (centre, size drawn around (0.55, 0, 0.1), 0.6 x 1.0 x
    0.04 m), a post of drawn width and height standing on it, a ball of radius 6-10 cm above.
  - ``enclosure``: a Panda; an open bin (a floor and four walls, inner 30-45 x 30-50 cm,
    12-25 cm deep, its floor 5-25 cm up) or a shelf (two sides, a back, 3-4 boards 22-32 cm
    apart), 1-3 cm boards, at a drawn place and yaw in front of it; close targets have the hand
    inside the bin or the shelf's lowest compartment.
  - ``wall_cloud``: a UR5 over a floor (a half-space 0-5 cm under its base) beside a wall
    (30-45 cm from its base axis, either side, yaw +-0.35 rad), and a cloud of 450 points
    (radius 0.8-2 cm) on the surfaces of 1-3 clutter boxes (8-25 cm) away from the wall.
  - ``second_robot``: a Panda facing a second arm (a UR5 or a Panda, 0.75-1.1 m away, drawn
    bearing and yaw) standing still in a random configuration: capsules of a drawn radius
    (5-8 cm) between its consecutive link origins (``Robot.fk`` of its chain), a ball on its
    hand, a box for its base.
  - ``baxter_arms``: Baxter, no obstacles, self-collision only; targets for both grippers
    (``{"left_gripper": T_l, "right_gripper": T_r}``), close targets with the two arms within
    8-12 cm of each other on coal's meshes (crossed, or the grippers together).

  Targets (``--ik-n`` per scene): FK of random configurations that coal finds clear of the
  world and of itself, half of them close (the hand's origin within 10 cm of an obstacle's
  surface, or as above). Each scene's row: plain ``difik.ik.solve`` and collision-aware
  ``difik.ik.solve(..., world=w, self_collision=True)`` success; successes coal finds in
  collision ("dishonest"; the collision-aware goal is 0) and all answers coal finds in
  collision; the batched time per target of each and their ratio (the medians of
  ``TIME_REPS`` interleaved runs on the same targets and seeds); the first ``--single-n``
  targets one call at a time (``solve(robot, T[i], ...)``, after an untimed pass over the same
  targets), plain and collision-aware interleaved: the median and the MEAN time ratio, success
  and dishonest answers. Then the goals, each judged on the WORST scene: 0 dishonest answers
  anywhere (batched and single); >= 99% collision-aware success (batched and single); batched
  ratio <= 5x (stretch <= 2x); single-call mean ratio <= 5x; PASS or FAIL each.
- ``casadi``: ``solve_casadi`` with the fixed table world on ``--casadi-n`` Panda targets (goal
  >= 95%, 0 dishonest): IPOPT with hard clearance constraints on the sphere model.

Every collision-aware success is judged on the returned ``q`` by difik's model: the spheres,
and where they are closer than the margin, coal on the convex hulls of the collision elements
(the narrow phase, :mod:`difik.narrow`); coal then checks it on the meshes themselves. The
targets come from configurations coal finds clear on the meshes; the spheres enclose the
meshes by ~1 cm, the hulls by a fraction of a millimetre, so a few targets may not be met on
difik's model at all: ``clear-src`` says how many sources are clear on it and the success among
those (a diagnosis; the goal counts every target).

Timings run on ``--threads`` torch threads (default 1) with ``DIFIK_SX_JIT=eager``; on a
shared machine prefix ``nice`` and compare ratios, not milliseconds. cuRobo publishes (GPU,
Franka, batch of 100): collision-free IK in 2.73 ms at 100% against 2.60 ms without collisions;
quoted beside difik's CPU figures.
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

from coal_reference import Coal  # noqa: E402,F401  (the reference; tests import it from here)
from scenes import SCENES, draw_targets, fk_targets, target_row  # noqa: E402

CUROBO = {"collision-free IK, batch 100 (GPU)": "2.73 ms, 100%",
          "IK without collisions, batch 100 (GPU)": "2.60 ms"}


def table_world():
    """The benchmark's scene in the Panda's base frame: a table top under the hand's
    workspace, a post standing on it, a ball above it."""
    w = difik.World()
    w.add_box("table", center=(0.55, 0.0, 0.1), size=(0.6, 1.0, 0.04))
    w.add_box("post", center=(0.45, -0.3, 0.35), size=(0.06, 0.06, 0.5))
    w.add_sphere("ball", center=(0.35, 0.35, 0.55), radius=0.08)
    return w


def section_distances(n: int, seed: int) -> dict:
    robot = difik.load("panda")
    world = table_world()
    coal_ref = Coal(robot, world)
    q = robot.sample(n, torch.Generator().manual_seed(seed))
    difik.collision.min_distance(robot, q[:2], world=world, self_collision=True)  # the fit
    t0 = time.perf_counter()
    dw = difik.collision.min_distance(robot, q, world=world, self_collision=False)
    t_world = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds = difik.collision.min_distance(robot, q, world=None, self_collision=True)
    t_self = time.perf_counter() - t0
    t0 = time.perf_counter()
    cw = coal_ref.world_distance(q.numpy())
    cs = coal_ref.self_distance(q.numpy())
    t_coal = time.perf_counter() - t0
    t0 = time.perf_counter()  # the narrow phase on every pair (the IK asks it near contact only)
    hw = difik.collision.min_distance(robot, q, world=world, self_collision=False,
                                      hulls_below=1.0).numpy()
    t_hull = time.perf_counter() - t0
    dw, ds = dw.numpy(), ds.numpy()
    hit = cs <= 0
    # conservative: never above coal's clearance; in penetration (coal < 0: depths differ in
    # kind, see difik.collision) difik must say so (<= 0)
    cons = np.where(cw > 0, dw <= cw + 1e-9, dw <= 0)
    return {"n": n, "conservative": float(cons.mean()),
            "world_contacts_coal": int((cw <= 0).sum()),
            "median_gap_m": float(np.median(cw - dw)),
            "p90_gap_m": float(np.percentile(cw - dw, 90)),
            "coal_self_collisions": int(hit.sum()),
            "flagged": float((ds[hit] <= 0).mean()) if hit.any() else float("nan"),
            "false_alarms": float((ds[~hit] <= 0).mean()),
            "hulls_conservative": float(np.where(cw > 0, hw <= cw + 1e-9, hw <= 1e-9).mean()),
            "hulls_median_gap_m": float(np.median(cw - hw)),
            "ms_per_config_hulls_world": 1e3 * t_hull / n,
            "ms_per_config_difik": 1e3 * (t_world + t_self) / n,
            "ms_per_config_coal": 1e3 * t_coal / n}


def ik_targets(robot, world, n: int, seed: int):
    """Pose targets of configurations that coal finds collision-free (world and self), half of
    them with the hand within 12 cm over the table top."""
    coal_ref = Coal(robot, world)
    g = torch.Generator().manual_seed(seed)
    low, other = [], []
    table = world["table"]
    top = float(table.center[2] + table.size[2] / 2)
    while len(low) < n // 2 or len(other) < n - n // 2:
        q = robot.sample(200, g)
        T = robot.fk(q)
        z = T[:, 2, 3].numpy()
        over = (np.abs(T[:, 0, 3].numpy() - 0.55) < 0.28) & (np.abs(T[:, 1, 3].numpy()) < 0.48)
        cw = coal_ref.world_distance(q.numpy())
        cs = coal_ref.self_distance(q.numpy())
        free = (cw > 0.0) & (cs > 0.0)
        for i in np.nonzero(free)[0]:
            if over[i] and z[i] - top < 0.12 and len(low) < n // 2:
                low.append(q[i])
            elif not (over[i] and z[i] - top < 0.12) and len(other) < n - n // 2:
                other.append(q[i])
    q = torch.stack(low + other)
    return q, robot.fk(q), coal_ref


#: Timed repetitions of each batched solve (``scenes`` section): the medians are compared.
TIME_REPS = 5


_ROBOTS: dict = {}


def _robot(name):
    """One robot object per name for the whole run (difik caches its compiled solvers on it)."""
    if name not in _ROBOTS:
        _ROBOTS[name] = difik.load(name)
    return _ROBOTS[name]


def _coal_hit(ref, q) -> np.ndarray:
    q = np.asarray(q)
    return (ref.world_distance(q) <= 0) | (ref.self_distance(q) <= 0)


def section_scene(kind: str, seed: int, n: int, single_n: int) -> dict:
    """One scene of ``kind`` drawn from ``seed``: its targets solved without and with the
    world and self-collision, in batches and one call at a time, judged by coal."""
    t_start = time.perf_counter()
    rng = np.random.default_rng([seed, list(SCENES).index(kind)])
    name, world, desc = SCENES[kind](rng)
    robot = _robot(name)
    ref = Coal(robot, world)
    g = torch.Generator().manual_seed(int(rng.integers(2 ** 31)))
    q_src, near = draw_targets(robot, world, desc, ref, n, g)
    T = fk_targets(robot, q_src, desc)
    w = world if len(world) else None
    aware = dict(world=w, self_collision=True)
    t_targets = time.perf_counter() - t_start
    s = seed + 1

    def gen():
        return torch.Generator().manual_seed(s)

    # warm-up on the same batch (both solvers build their row-count-specific maps once)
    ik.solve(robot, T, generator=gen())
    ik.solve(robot, T, generator=gen(), **aware)
    tp, ts = [], []
    for _ in range(TIME_REPS):  # interleaved; the same answers each time (the same seed)
        t0 = time.perf_counter()
        plain = ik.solve(robot, T, generator=gen())
        tp.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        safe = ik.solve(robot, T, generator=gen(), **aware)
        ts.append(time.perf_counter() - t0)
    t_plain, t_safe = float(np.median(tp)), float(np.median(ts))
    out = {"robot": name, "scene": kind, "n": n, "near": int(near.sum()),
           "obstacles": len(world), "desc": {k: v for k, v in desc.items() if k != "arms"},
           "coal_self_pairs": len(ref.self_pairs)}
    for key, res, t in (("plain", plain, t_plain), ("aware", safe, t_safe)):
        hit = _coal_hit(ref, res.q.numpy())
        ok = res.success.numpy()
        out[key] = {"success": float(ok.mean()), "coal_in_collision": int(hit.sum()),
                    "dishonest": int((ok & hit).sum()),
                    "near_in_collision": int(hit[near].sum()),
                    "inside_limits": bool(robot.within_limits(res.q).all()),
                    "ms_per_target": 1e3 * t / n}
    out["batch_ratio"] = t_safe / t_plain
    # the targets whose source is clear on difik's own model (spheres, hulls where they touch)
    d_src = difik.collision.min_distance(robot, q_src, world=w, self_collision=True,
                                         hulls_below=0.0)
    src_clear = (d_src >= 0).numpy()
    ok = safe.success.numpy()
    out["aware"].update({"source_clear_on_model": int(src_clear.sum()),
                         "success_clear_source": float(ok[src_clear].mean())
                         if src_clear.any() else float("nan"),
                         "proven_out_of_reach": int(safe.extra.get("infeasible", 0))})
    # one call at a time, plain and aware interleaved per target, after an untimed pass over
    # the same targets (a call down a path not taken before compiles its kernels first with
    # DIFIK_SX_JIT=eager: 0.5-1 s once per process, not what the ratio is about)
    k = min(single_n, n)
    for i in range(k):
        ik.solve(robot, target_row(T, i))
        ik.solve(robot, target_row(T, i), **aware)
    ms_p, ms_s, q_s, ok_s = [], [], [], []
    for i in range(k):
        Ti = target_row(T, i)
        t0 = time.perf_counter()
        ik.solve(robot, Ti)
        ms_p.append(1e3 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        r = ik.solve(robot, Ti, **aware)
        ms_s.append(1e3 * (time.perf_counter() - t0))
        q_s.append(r.q.numpy())
        ok_s.append(bool(r.success))
    ok_s = np.array(ok_s)
    hit_s = _coal_hit(ref, np.stack(q_s)) if k else np.zeros(0, bool)
    ms_p, ms_s = np.array(ms_p), np.array(ms_s)
    out["single"] = {"n": k, "plain_ms_median": float(np.median(ms_p)),
                     "aware_ms_median": float(np.median(ms_s)),
                     "plain_ms_mean": float(ms_p.mean()), "aware_ms_mean": float(ms_s.mean()),
                     "aware_ms_max": float(ms_s.max()),
                     "median_ratio": float(np.median(ms_s) / np.median(ms_p)),
                     "mean_ratio": float(ms_s.mean() / ms_p.mean()),
                     "success": float(ok_s.mean()), "dishonest": int((ok_s & hit_s).sum())}
    out["wall_s"] = time.perf_counter() - t_start
    out["targets_s"] = t_targets
    return out


#: The goals, each judged on the worst scene: (name, per-scene value, worst of them, test).
GOALS = (
    ("0 dishonest (collision-aware answers flagged success that coal finds in collision)",
     lambda r: r["aware"]["dishonest"] + r["single"]["dishonest"], max, lambda v: v == 0),
    (">= 99% collision-aware success (targets from configurations clear on coal)",
     lambda r: min(r["aware"]["success"], r["single"]["success"]), min, lambda v: v >= 0.99),
    ("batched time, collision-aware / plain <= 5x", lambda r: r["batch_ratio"], max,
     lambda v: v <= 5.0),
    ("batched time, collision-aware / plain <= 2x (stretch)", lambda r: r["batch_ratio"], max,
     lambda v: v <= 2.0),
    ("single-call mean time, collision-aware / plain <= 5x",
     lambda r: r["single"]["mean_ratio"], max, lambda v: v <= 5.0),
)


def _fmt_goal(i, v):
    return f"{100 * v:.1f}%" if i == 1 else (f"{v:d}" if i == 0 else f"{v:.2f}x")


def print_scenes(rows: list) -> dict:
    print("Collision-aware IK by scene (targets: FK of configurations coal finds clear of the "
          "world and of itself, half of them close; 1e-5 m / 1e-4 rad; ratios: "
          "collision-aware / plain on the same targets):")
    cols = (  # (width, header, second header line, the cell of a row)
        (7, "robot", "", lambda r: r["robot"]),
        (12, "scene", "", lambda r: r["scene"]),
        (4, "n", "", lambda r: f"{r['n']}"),
        (4, "near", "", lambda r: f"{r['near']}"),
        (6, "plain", "succ", lambda r: f"{100 * r['plain']['success']:.1f}%"),
        (6, "aware", "succ", lambda r: f"{100 * r['aware']['success']:.1f}%"),
        (11, "clear-src", "n: succ", lambda r: f"{r['aware']['source_clear_on_model']}: "
                                               f"{100 * r['aware']['success_clear_source']:.1f}%"),
        (9, "dishonest", "pl/aw", lambda r: f"{r['plain']['dishonest']}/"
                                            f"{r['aware']['dishonest']}"),
        (7, "(hit)", "pl/aw", lambda r: f"{r['plain']['coal_in_collision']}/"
                                        f"{r['aware']['coal_in_collision']}"),
        (11, "batch ms/t", "pl/aw", lambda r: f"{r['plain']['ms_per_target']:.2f}/"
                                              f"{r['aware']['ms_per_target']:.2f}"),
        (7, "batch", "ratio", lambda r: f"{r['batch_ratio']:.2f}x"),
        (6, "single", "n", lambda r: f"{r['single']['n']}"),
        (12, "1-call ms", "med pl/aw", lambda r: f"{r['single']['plain_ms_median']:.2f}/"
                                                 f"{r['single']['aware_ms_median']:.2f}"),
        (7, "median", "ratio", lambda r: f"{r['single']['median_ratio']:.2f}x"),
        (7, "mean", "ratio", lambda r: f"{r['single']['mean_ratio']:.2f}x"),
        (6, "1-call", "succ", lambda r: f"{100 * r['single']['success']:.1f}%"),
        (4, "dis", "", lambda r: f"{r['single']['dishonest']}"),
        (5, "wall", "s", lambda r: f"{r['wall_s']:.0f}"),
    )
    left = 2  # robot, scene: left-aligned
    for k in (1, 2):
        print("  " + " ".join(f"{c[k]:{'<' if i < left else '>'}{c[0]}}"
                              for i, c in enumerate(cols)))
    for r in rows:
        print("  " + " ".join(f"{c[3](r):{'<' if i < left else '>'}{c[0]}}"
                              for i, c in enumerate(cols)))
    print("  (clear-src: the targets whose source configuration is clear on difik's own model "
          "too (spheres, hulls where they touch), and the collision-aware success among them; "
          "dishonest: successes coal finds in collision, plain/aware; "
          "(hit): answers coal finds in collision, plain/aware; batch ratio: medians of "
          f"{TIME_REPS} interleaved runs)")
    goals = {}
    print("Goals, each judged on the worst scene:")
    for i, (text, value, worst, test) in enumerate(GOALS):
        vals = [value(r) for r in rows]
        v = worst(vals)
        tied = [r["scene"] for r, x in zip(rows, vals) if x == v]
        at = "every scene" if len(tied) == len(rows) > 1 else ", ".join(tied)
        ok = bool(test(v))
        goals[text] = {"pass": ok, "worst": v, "worst_scene": at,
                       "per_scene": {r["scene"]: x for r, x in zip(rows, vals)}}
        print(f"  {'PASS' if ok else 'FAIL'}  {text}: worst {_fmt_goal(i, v)} ({at})")
    print()
    return goals


def section_casadi(n: int, seed: int) -> dict:
    robot = difik.load("panda")
    world = table_world()
    q_true, T, coal_ref = ik_targets(robot, world, n, seed)
    t0 = time.perf_counter()
    from difik.ik.casadi import build_casadi_clearance_ik

    build_casadi_clearance_ik(robot, world, True)  # the NLP, built once per robot and world
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = ik.solve_casadi(robot, T, world=world, self_collision=True)
    t = time.perf_counter() - t0
    q = res.q.numpy()
    coal_hit = (coal_ref.world_distance(q) <= 0) | (coal_ref.self_distance(q) <= 0)
    ok = res.success.numpy()
    src_clear = (difik.collision.min_distance(robot, q_true, world=world, self_collision=True,
                                              hulls_below=0.0) >= 0).numpy()
    return {"n": n, "success": float(ok.mean()), "dishonest": int((ok & coal_hit).sum()),
            "inside_limits": bool(robot.within_limits(res.q).all()),
            "min_distance_min_of_successes": float(res.min_distance[res.success].min())
            if ok.any() else float("nan"),
            "constrained": int(res.extra["constrained"].sum()),
            "source_clear_on_model": int(src_clear.sum()),
            "success_clear_source": float(ok[src_clear].mean()) if src_clear.any() else 1.0,
            "ms_per_target": 1e3 * t / n, "build_s": t_build}


def section_broadphase(seed: int) -> list:
    """The broad phase in C (``difik/collision/cnear.py``) against its numpy fallback, interleaved
    in one process: ``PairSet.near(X, 0.02)`` on the table scene (self pairs and the world) for
    2 and 144 configurations, the median of 15 calls each."""
    from difik.collision.cpu import _kinematics, _pair_set

    w = (difik.World().add_box("table", center=(0.55, 0, 0.1), size=(0.6, 1.0, 0.04))
         .add_sphere("ball", center=(0.35, 0.35, 0.55), radius=0.08))
    rows = []
    print("Broad phase, C against its numpy fallback (the same pairs; near(X, 0.02 m)):")
    for name in ("panda", "baxter"):
        robot = difik.load(name)
        kin, ps = _kinematics(robot), _pair_set(robot, w, True)
        if ps.compiled() is None:
            print(f"  {name}: no C compiler here: the numpy search runs")
            continue
        for R in (2, 144):
            X = kin.positions(robot.sample(R, torch.Generator().manual_seed(seed)).numpy())
            tc, tn = [], []
            for _ in range(16):
                t = time.perf_counter()
                ps.near(X, 0.02, False)
                tc.append(time.perf_counter() - t)
                t = time.perf_counter()
                ps.near_numpy(X, 0.02, False)
                tn.append(time.perf_counter() - t)
            c, n = 1e3 * float(np.median(tc[1:])), 1e3 * float(np.median(tn[1:]))
            rows.append(dict(robot=name, sphere_pairs=len(ps.I), rows=R, c_ms=c, numpy_ms=n))
            print(f"  {name:7s} {len(ps.I):6d} sphere pairs, {R:4d} configurations: C {c:7.3f} ms, "
                  f"numpy {n:7.3f} ms ({n / c:4.1f}x)")
    print()
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", nargs="+", default=["distances", "scenes", "casadi"],
                    choices=["distances", "scenes", "casadi", "broadphase"])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES),
                    help="scene kinds of the scenes section (default: all)")
    ap.add_argument("--n", type=int, default=400, help="configurations of the distance check")
    ap.add_argument("--ik-n", type=int, default=100, help="IK targets per scene (batched)")
    ap.add_argument("--single-n", type=int, default=40,
                    help="of them, the targets solved one per call, per scene")
    ap.add_argument("--casadi-n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: reproducible timings on a shared "
                         "machine)")
    ap.add_argument("--json")
    ap.add_argument("--jit", choices=["eager", "off", "lazy"], default="eager",
                    help="DIFIK_SX_JIT for the solves (as benchmarks/ik.py): eager compiles the "
                         "SX functions of both the plain and the collision-aware solve to C "
                         "before they run, where a C compiler exists")
    args = ap.parse_args(argv)
    os.environ["DIFIK_SX_JIT"] = args.jit
    torch.set_num_threads(args.threads)
    report = {"threads": torch.get_num_threads(), "jit": args.jit, "seed": args.seed}
    t_run = time.perf_counter()
    print(f"difik collision benchmark: torch {torch.__version__}, {torch.get_num_threads()} "
          f"thread(s), DIFIK_SX_JIT={args.jit}, seed {args.seed}; the reference is coal on the "
          f"URDF's collision meshes (exact); load {os.getloadavg()[0]:.2f} at the start\n")
    if "distances" in args.sections:
        d = report["distances"] = section_distances(args.n, args.seed)
        print(f"Distances, {d['n']} random Panda configurations, table + post + ball:")
        print(f"  robot-world: difik <= coal on {100 * d['conservative']:.1f}% (goal 100%; where "
              f"coal finds contact ({d['world_contacts_coal']}), difik <= 0), "
              f"coal - difik median {100 * d['median_gap_m']:.2f} cm (goal <= 2 cm), p90 "
              f"{100 * d['p90_gap_m']:.2f} cm")
        print(f"  the narrow phase (coal on the convex hulls, where the IK finds the spheres "
              f"too close): <= coal on {100 * d['hulls_conservative']:.1f}%, median "
              f"{1e3 * d['hulls_median_gap_m']:.2f} mm below the meshes "
              f"({d['ms_per_config_hulls_world']:.2f} ms a configuration on all world pairs)")
        print(f"  self-collision: coal finds {d['coal_self_collisions']}, difik flags "
              f"{100 * d['flagged']:.1f}% of them (goal >= 99%); difik flags "
              f"{100 * d['false_alarms']:.1f}% of the others")
        print(f"  time per configuration: difik {d['ms_per_config_difik']:.3f} ms (batched), "
              f"coal {d['ms_per_config_coal']:.2f} ms\n")
    if "broadphase" in args.sections:
        report["broadphase"] = section_broadphase(args.seed)
    if "scenes" in args.sections:
        rows = []
        for kind in args.scenes:
            rows.append(section_scene(kind, args.seed + 10, args.ik_n, args.single_n))
            r = rows[-1]
            print(f"  ({r['scene']}: {r['robot']}, {r['obstacles']} obstacles, {r['near']} close "
                  f"targets, targets drawn in {r['targets_s']:.0f} s, scene {r['wall_s']:.0f} s)",
                  flush=True)
        report["scenes"] = rows
        report["goals"] = print_scenes(rows)
    if "casadi" in args.sections:
        try:
            c = report["casadi"] = section_casadi(args.casadi_n, args.seed + 20)
            print(f"solve_casadi with the world and self-collision (hard constraints), "
                  f"{c['n']} targets: success {100 * c['success']:.1f}% (goal >= 95%), "
                  f"dishonest {c['dishonest']}, inside limits {c['inside_limits']}, "
                  f"{c['constrained']} needed the constraints, "
                  f"{c['ms_per_target']:.1f} ms/target (the NLP built once: "
                  f"{c['build_s']:.1f} s); success among the {c['source_clear_on_model']} "
                  f"targets whose source is clear on difik's model: "
                  f"{100 * c['success_clear_source']:.1f}%\n")
        except (TypeError, NotImplementedError, difik.errors.DifikError) as exc:
            print(f"solve_casadi with collisions: not available ({exc})\n")
    print("cuRobo (published, GPU): " + "; ".join(f"{k}: {v}" for k, v in CUROBO.items()))
    report["wall_s"] = time.perf_counter() - t_run
    print(f"(wall time {report['wall_s']:.0f} s; load {os.getloadavg()[0]:.2f} at the end)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1, default=_json_default)
    return report


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON: {type(o).__name__}")


if __name__ == "__main__":
    main()
