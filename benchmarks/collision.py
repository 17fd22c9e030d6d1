"""Collision benchmark: difik's sphere model and collision-aware IK beside coal's exact meshes.

    python benchmarks/collision.py [--sections distances ik single casadi] [--n 400]
                                   [--ik-n 300] [--jit eager|off|lazy] [--json out.json]

The reference is Pinocchio's geometry model of the same URDF on coal (hpp-fcl), which the ``pin``
wheel ships: the URDF's collision meshes, exact distances (``pin.computeDistances``), the
obstacles as coal shapes attached to the world, the self-collision pairs of
``addAllCollisionPairs`` minus the SRDF's (``removeCollisionPairs``).

- ``distances``: ``--n`` random Panda configurations with a table (box), a post (box) and a ball
  (sphere). difik's robot-world minimum distance must be <= coal's on every one (conservative)
  and within 2 cm of it at the median (tight); of the configurations coal finds in
  self-collision (its SRDF-filtered pairs), difik must flag >= 99%.
- ``ik``: ``--ik-n`` Panda pose targets from configurations coal finds collision-free (half of
  them with the hand low over the table), solved by ``difik.ik.solve`` without and with
  ``world=, self_collision=True``: success, answers flagged success that coal finds in
  collision (must be 0), inside the limits, time relative to the plain solve (goal <= 5x; the
  medians of five interleaved runs of each).
- ``single``: the same targets one call at a time (median; goal <= 5x a plain single call).
- ``casadi``: ``solve_casadi`` with the same world on 20 targets (goal >= 95%, 0 dishonest):
  IPOPT with hard clearance constraints on the sphere model.

Every collision-aware success is judged on the returned ``q`` by difik's model: the spheres,
and where they are closer than the margin, coal on the convex hulls of the collision elements
(the narrow phase, :mod:`difik.narrow`); coal then checks it on the meshes themselves
("dishonest": a success coal finds in collision). The targets come from configurations coal
finds clear on the meshes; the spheres enclose the meshes by ~1 cm, the hulls by a fraction of
a millimetre, so a handful of targets may not be met on difik's model at all: the ``ik``
section says how many failures difik proves out of reach on it, and the success among the
targets whose source configuration is clear on it.

cuRobo publishes (GPU, Franka, batch of 100): collision-free IK in 2.73 ms at 100% against
2.60 ms without collisions; quoted beside difik's CPU figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

import difik
from difik import ik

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


class Coal:
    """Pinocchio + coal on the robot's URDF: exact distances to the boxes and spheres of a
    ``difik.World`` and between the SRDF-filtered self pairs."""

    def __init__(self, robot, world):
        import coal
        import pinocchio as pin

        from difik.reference import Reference
        from difik.urdf import example_robot_data_dir, quiet

        self.pin, self.ref = pin, Reference(robot)
        model = self.ref.model
        share = str(example_robot_data_dir().parent.parent)
        with quiet():
            self.geom = pin.buildGeomFromUrdfString(model, robot.urdf, pin.COLLISION,
                                                    package_dirs=[share])
        self.robot_geoms = list(range(len(self.geom.geometryObjects)))
        # self pairs: all, minus the SRDF's
        self.self_geom = self.geom.copy()
        self.self_geom.addAllCollisionPairs()
        srdf = example_robot_data_dir() / "panda_description" / "srdf" / "panda.srdf"
        with quiet():
            pin.removeCollisionPairs(model, self.self_geom, str(srdf))
        self.self_data = pin.GeometryData(self.self_geom)
        # the world: its obstacles on the universe joint, paired with every robot geometry
        # whose link a coordinate moves (the base is not checked against the world, as in difik)
        self.world_geom = self.geom.copy()
        ids = []
        from difik.world import Box, Sphere

        for o in world:
            if isinstance(o, Box):
                shape, R = coal.Box(*map(float, o.size)), np.asarray(o.rotation, float)
            elif isinstance(o, Sphere):
                shape, R = coal.Sphere(float(o.radius)), np.eye(3)
            else:
                raise NotImplementedError(f"the coal reference takes boxes and spheres, not "
                                          f"{type(o).__name__}")
            go = pin.GeometryObject(o.name, 0, pin.SE3(R, np.asarray(o.center, float)), shape)
            ids.append(self.world_geom.addGeometryObject(go))
        fixed = {"panda_link0"}
        for g in self.robot_geoms:
            frame = model.frames[self.world_geom.geometryObjects[g].parentFrame].name
            if self.world_geom.geometryObjects[g].parentJoint == 0 or frame in fixed:
                continue
            for o in ids:
                self.world_geom.addCollisionPair(pin.CollisionPair(g, o))
        self.world_data = pin.GeometryData(self.world_geom)
        self.data = model.createData()

    def _min(self, geom, gdata, q):
        pin = self.pin
        pin.computeDistances(self.ref.model, self.data, geom, gdata, self.ref.q_pin(q))
        return min(r.min_distance for r in gdata.distanceResults)

    def world_distance(self, q) -> np.ndarray:
        return np.array([self._min(self.world_geom, self.world_data, qi) for qi in
                         np.asarray(q)])

    def self_distance(self, q) -> np.ndarray:
        return np.array([self._min(self.self_geom, self.self_data, qi) for qi in np.asarray(q)])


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
            "median_gap_m": float(np.median(cw - dw)), "p90_gap_m": float(np.percentile(cw - dw, 90)),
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


#: Timed repetitions of each batched solve (``ik`` section): the medians are compared.
TIME_REPS = 5


def section_ik(n: int, seed: int, single_n: int) -> dict:
    robot = difik.load("panda")
    world = table_world()
    q_true, T, coal_ref = ik_targets(robot, world, n, seed)
    # warm-up on the same batch (both solvers build their row-count-specific maps once)
    ik.solve(robot, T, generator=torch.Generator().manual_seed(seed + 1))
    ik.solve(robot, T, world=world, self_collision=True,
             generator=torch.Generator().manual_seed(seed + 1))
    out = {}
    # timed TIME_REPS times, interleaved (the same answers each time: the same generator seed),
    # the medians compared: one shot on this shared machine varies by 1.5x
    tp, ts = [], []
    for _ in range(TIME_REPS):
        t0 = time.perf_counter()
        plain = ik.solve(robot, T, generator=torch.Generator().manual_seed(seed + 1))
        tp.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        safe = ik.solve(robot, T, world=world, self_collision=True,
                        generator=torch.Generator().manual_seed(seed + 1))
        ts.append(time.perf_counter() - t0)
    t_plain, t_safe = float(np.median(tp)), float(np.median(ts))
    for name, res, t in (("plain", plain, t_plain), ("collision-aware", safe, t_safe)):
        q = res.q.numpy()
        cw, cs = coal_ref.world_distance(q), coal_ref.self_distance(q)
        coal_hit = (cw <= 0) | (cs <= 0)
        ok = res.success.numpy()
        out[name] = {"n": n, "success": float(ok.mean()), "coal_in_collision": int(coal_hit.sum()),
                     "dishonest": int((ok & coal_hit).sum()),
                     "low_over_table_in_collision": int(coal_hit[:n // 2].sum()),
                     "inside_limits": bool(robot.within_limits(res.q).all()),
                     "ms_per_target": 1e3 * t / n}
    out["time_ratio"] = t_safe / t_plain
    # why the collision-aware failures fail: the targets come from configurations clear on
    # coal's meshes, but the spheres enclose the meshes by ~1 cm
    d_src = difik.collision.min_distance(robot, q_true, world=world, self_collision=True,
                                         hulls_below=0.0)
    src_clear = (d_src >= 0).numpy()
    ok = safe.success.numpy()
    proven = int(safe.extra.get("infeasible", 0))
    out["analysis"] = {"source_clear_on_model": int(src_clear.sum()),
                       "failures": int((~ok).sum()),
                       "proven_out_of_reach": proven,
                       "failures_with_clear_source": int((~ok & src_clear).sum()),
                       "success_not_proven_out_of_reach": float(ok.sum() / max(n - proven, 1)),
                       "success_clear_source": float(ok[src_clear].mean()),
                       "repaired": int(safe.extra.get("repaired", 0)),
                       "plain_too_close": int(safe.extra.get("in_collision_before", 0))}
    # one call at a time
    k = min(single_n, n)
    ms_p, ms_s, ok_s, hit_s = [], [], 0, 0
    for i in range(k):
        t0 = time.perf_counter()
        ik.solve(robot, T[i])
        ms_p.append(1e3 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        r = ik.solve(robot, T[i], world=world, self_collision=True)
        ms_s.append(1e3 * (time.perf_counter() - t0))
        qi = r.q.numpy()[None]
        hit = bool(coal_ref.world_distance(qi)[0] <= 0 or coal_ref.self_distance(qi)[0] <= 0)
        ok_s += bool(r.success)
        hit_s += bool(r.success) and hit
    out["single"] = {"n": k, "plain_ms_median": float(np.median(ms_p)),
                     "safe_ms_median": float(np.median(ms_s)),
                     "ratio": float(np.median(ms_s) / np.median(ms_p)),
                     "success": ok_s / k, "dishonest": hit_s}
    return out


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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", nargs="+", default=["distances", "ik", "single", "casadi"],
                    choices=["distances", "ik", "single", "casadi"])
    ap.add_argument("--n", type=int, default=400, help="configurations of the distance check")
    ap.add_argument("--ik-n", type=int, default=300, help="IK targets")
    ap.add_argument("--single-n", type=int, default=100, help="targets solved one per call")
    ap.add_argument("--casadi-n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    ap.add_argument("--jit", choices=["eager", "off", "lazy"], default="eager",
                    help="DIFIK_SX_JIT for the solves (as benchmarks/ik.py): eager compiles the "
                         "SX functions of both the plain and the collision-aware solve to C "
                         "before they run, where a C compiler exists")
    args = ap.parse_args(argv)
    os.environ["DIFIK_SX_JIT"] = args.jit
    torch.set_num_threads(1)
    report = {}
    print(f"difik collision benchmark: torch {torch.__version__}, one thread, "
          f"DIFIK_SX_JIT={args.jit}; the reference is coal on the URDF's collision meshes "
          f"(exact); load {os.getloadavg()[0]:.2f} at the start\n")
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
    if "ik" in args.sections or "single" in args.sections:
        r = report["ik"] = section_ik(args.ik_n, args.seed + 10, args.single_n
                                      if "single" in args.sections else 1)
        print(f"Collision-free IK, Panda, {args.ik_n} targets from collision-free configurations "
              "(half with the hand low over the table), 1e-5 m / 1e-4 rad:")
        print(f"  {'':18s} {'success':>8s} {'coal: in collision':>19s} {'dishonest':>10s} "
              f"{'inside limits':>14s} {'ms/target':>10s}")
        for name in ("plain", "collision-aware"):
            v = r[name]
            print(f"  {name:18s} {100 * v['success']:7.1f}% {v['coal_in_collision']:19d} "
                  f"{v['dishonest']:10d} {str(v['inside_limits']):>14s} "
                  f"{v['ms_per_target']:10.3f}")
        print(f"  time, collision-aware / plain: {r['time_ratio']:.2f}x (goal <= 5x; medians of "
              f"{TIME_REPS} interleaved runs)")
        a = r["analysis"]
        print(f"  the collision-aware failures ({a['failures']}): {a['proven_out_of_reach']} "
              "proven out of reach on difik's model (the links rigid with the hand in an "
              "obstacle at the target pose, on the hulls), "
              f"{a['failures_with_clear_source']} with a source configuration clear on "
              f"difik's model ({a['source_clear_on_model']} of {args.ik_n} sources are: spheres, "
              "and the hulls where the spheres touch)")
        print(f"  success among targets not proven out of reach: "
              f"{100 * a['success_not_proven_out_of_reach']:.1f}%; among targets whose source "
              f"is clear on difik's model: {100 * a['success_clear_source']:.1f}%; "
              f"{a['plain_too_close']} plain answers too close on the spheres, "
              f"{a['repaired']} repaired")
        if "single" in args.sections:
            s = r["single"]
            print(f"  one call at a time ({s['n']} targets): plain {s['plain_ms_median']:.3f} ms, "
                  f"collision-aware {s['safe_ms_median']:.3f} ms median ({s['ratio']:.2f}x, goal "
                  f"<= 5x), success {100 * s['success']:.1f}%, dishonest {s['dishonest']}")
        print()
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
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)
    return report


if __name__ == "__main__":
    main()
