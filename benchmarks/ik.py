"""Numerical IK benchmark: difik.ik.solve against Pinocchio, pytorch-kinematics and CasADi.

    python benchmarks/ik.py [--sections single tracking best-effort frames sizes batch casadi
                             trac]
                            [--n 1000] [--trac-n 10000] [--quick] [--threads N]
                            [--solvers difik pytorch-kinematics pytorch-kinematics-readme]
                            [--sequential 100] [--single-n 300] [--json out.json]

Sections (``--sections``, default all; e.g. ``--sections single tracking`` for a quick look):

- ``single``: one Panda pose target per call, cold start (random reachable targets, 1e-5 m /
  1e-4 rad): difik against a damped-least-squares loop in Python over Pinocchio (log3 error,
  frame Jacobian, clamping, a random restart every 50 iterations) and pytorch-kinematics'
  ``PseudoInverseIK`` called per target; success, median and mean wall time per call and the
  median thread CPU time per call (the machine is shared: CPU time is the steadier figure), and
  difik's one-per-call figures at TRAC-IK's tolerance (1e-5 m and rad) on Panda and UR5 beside
  TRAC-IK's published ones.
- ``tracking``: the end-effector poses (Panda) and positions (SO-101) of a smooth 300-step joint
  trajectory replayed one call per step, ``solve(T_k, q0=q_prev, q_ref=q_prev)``: success, the
  largest joint jump between consecutive answers against the original trajectory's, time per
  call; and the same trajectory as one batch with per-row ``q0 = q_ref`` (the previous original
  configuration).
- ``best-effort``: SO-101 pose targets 0.05 rad off a reachable one, ``rotation="best_effort"``:
  position success and the rotation error against CasADi/IPOPT's optimum (min rotation error
  subject to the position, hard limits).
- ``frames``: Baxter's two grippers (pose pairs) and the Allegro hand's four fingertips
  (positions), each solved as one several-frame IK, as a batch and one target per call.
- ``sizes``: the cost per target of one cold-start Panda solve against the batch size, from a
  single ``(4, 4)`` target to 5000, and which loop ran (no cliff where the loops hand over).
- ``compiled``: one target per call on the SX loop's two backends in one process, CasADi's
  virtual machine against the compiled C of :mod:`difik.jit` (Panda pose, Baxter's two
  grippers, SO-101 best effort, the G1's feet and hands from its neutral, the Tracker's tick on
  the Panda circle), alternating; medians, compile times, and whether the answers are identical.

``--jit`` (default ``eager``) sets ``DIFIK_SX_JIT`` for the other sections: ``eager`` compiles
each kernel before its first call (the steady state of a machine with a C compiler), ``off``
keeps CasADi's virtual machine, ``lazy`` is the library's default (the VM until a kernel has
been used for a while, then compiled in the background, or at once from the disk cache).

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
   rate and mean time per target. TRAC-IK's published Panda figure is 99.88% at 0.37 ms, solving
   one target per call; difik's figure is amortised over a batch, and ``--sequential`` targets are
   also solved one per call for the latency.

Adding a solver (e.g. CasADi): write ``solve_NAME(robot, targets, seed) -> SolverRun`` and register
it in ``SOLVERS``; it then appears in the table, the ratios and the JSON.
"""

from __future__ import annotations

import argparse
import json
import math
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


# ------------------------------------------------------------------------------------------------
# One target per call, tracking, best effort, several frames
# ------------------------------------------------------------------------------------------------

TRAC_IK = {"panda": (99.88, 0.37), "ur5": (99.17, 0.37)}  # published: solve rate %, ms per call


def pinocchio_dls(ref, T_t, rng, pos_tol=TIGHT[0], rot_tol=TIGHT[1], max_iter=400, restart=50,
                  damping=1e-6):
    """One target by a damped-least-squares loop in Python over Pinocchio: log3 error, the frame
    Jacobian (LOCAL_WORLD_ALIGNED), clamping to the limits, a random restart every ``restart``
    iterations. Returns ``(q, success)``."""
    import numpy as np
    import pinocchio as pin

    m, d = ref.model, ref.data
    lo, hi = ref.robot.lower.double().numpy(), ref.robot.upper.double().numpy()
    q = lo + rng.random(len(lo)) * (hi - lo)
    p_t, R_t = T_t[:3, 3], T_t[:3, :3]
    eye = np.eye(6)
    for it in range(max_iter):
        if it and it % restart == 0:
            q = lo + rng.random(len(lo)) * (hi - lo)
        qp = ref.q_pin(q)
        pin.framesForwardKinematics(m, d, qp)
        M = d.oMf[ref.ee_id]
        e = np.concatenate([p_t - M.translation, pin.log3(R_t @ M.rotation.T)])
        if np.linalg.norm(e[:3]) <= pos_tol and np.linalg.norm(e[3:]) <= rot_tol:
            return q, True
        J = pin.computeFrameJacobian(m, d, qp, ref.ee_id, pin.LOCAL_WORLD_ALIGNED)[:, ref.idx_v]
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + damping * eye, e), lo, hi)
    return q, False


def _per_call(fn, items):
    """Run ``fn(item) -> bool`` per item: (success rate, median / mean wall ms, median CPU ms)."""
    import numpy as np

    wall, cpu, ok = [], [], 0
    for it in items:
        t0, c0 = time.perf_counter(), time.thread_time()
        ok += bool(fn(it))
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return {"n": len(items), "success": ok / max(len(items), 1),
            "ms_median": 1e3 * float(np.median(wall)), "ms_mean": 1e3 * float(np.mean(wall)),
            "cpu_ms_median": 1e3 * float(np.median(cpu))}


def single_call(robot, n: int, seed: int, pk_n: int) -> dict:
    """One target per call, cold start: difik, the Pinocchio loop, pytorch-kinematics."""
    import numpy as np

    from difik.reference import Reference

    _, targets = random_targets(robot, n, seed)
    g = torch.Generator().manual_seed(seed + 1)
    ik.solve(robot, targets[0], generator=g)  # warm-up
    out = {"difik": _per_call(lambda T: ik.solve(robot, T, generator=g).success, targets)}
    ref = Reference(robot)
    rng = np.random.default_rng(seed)
    T_np = targets.double().numpy()
    out["pinocchio DLS loop (Python)"] = _per_call(lambda T: pinocchio_dls(ref, T, rng)[1], T_np)
    if pk_n:
        import pytorch_kinematics as pk

        chain = _pk_chain(robot)
        lim = torch.tensor(chain.get_joint_limits(), dtype=torch.float64)
        solver = pk.PseudoInverseIK(chain, pos_tolerance=TIGHT[0], rot_tolerance=TIGHT[1],
                                    num_retries=10, joint_limits=lim.T,
                                    early_stopping_any_converged=True)

        def pk_one(T):
            sol = solver.solve(pk.Transform3d(matrix=T[None].double(), dtype=torch.float64))
            err = torch.where(sol.converged, -1.0, sol.err_pos + sol.err_rot)
            q = sol.solutions[0, err[0].argmin()]
            return bool(verify(robot, T[None], q[None].to(robot.dtype))["success_tight"] == 1.0)

        out["pytorch-kinematics PseudoInverseIK"] = _per_call(pk_one, targets[:pk_n])
    return out


def single_call_trac(name: str, n: int, seed: int) -> dict:
    """difik one target per call at TRAC-IK's tolerance (1e-5 m and rad)."""
    robot = difik.load(name, dtype=torch.float64)
    _, targets = random_targets(robot, n, seed)
    g = torch.Generator().manual_seed(seed + 1)
    ik.solve(robot, targets[0], generator=g, rot_tol=1e-5)
    return _per_call(lambda T: ik.solve(robot, T, generator=g, rot_tol=1e-5).success, targets)


def smooth_trajectory(robot, steps: int, seed: int = 0, amplitude: float = 0.6):
    """A smooth joint trajectory inside the limits: three sines per joint (periods 1, 1/2, 1/3
    of the whole), centred in the joint ranges."""
    g = torch.Generator().manual_seed(seed)
    mid, span = (robot.lower + robot.upper) / 2, (robot.upper - robot.lower) / 2
    t = torch.linspace(0, 1, steps, dtype=torch.float64)[:, None]
    phase = torch.rand(3, robot.dof, generator=g, dtype=torch.float64) * 2 * torch.pi
    q = mid + amplitude * span * sum(a * torch.sin(2 * torch.pi * f * t + phase[i]) for i, (a, f)
                                     in enumerate(((0.5, 1.0), (0.25, 2.0), (0.12, 3.0))))
    return robot.clamp(q)


def tracking(name: str, steps: int, seed: int, rotation: str = "full") -> dict:
    """Replay a smooth trajectory's end-effector targets one call per step (q0 = q_ref = the
    previous answer), and as one batch with per-row q0 = q_ref."""
    import numpy as np

    robot = difik.load(name, dtype=torch.float64)
    q_traj = smooth_trajectory(robot, steps, seed)
    T = robot.fk(q_traj)
    target = T if robot.dof >= 6 else T[..., :3, 3]
    q_prev, out, cpu, wall, ok = q_traj[0], [], [], [], 0
    ik.solve(robot, target[0], q0=q_prev, q_ref=q_prev, rotation=rotation)  # warm-up
    for k in range(steps):
        t0, c0 = time.perf_counter(), time.thread_time()
        res = ik.solve(robot, target[k], q0=q_prev, q_ref=q_prev, rotation=rotation)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
        ok += int(res.success)
        q_prev = res.q
        out.append(res.q)
    out = torch.stack(out)
    jump_orig = float((q_traj[1:] - q_traj[:-1]).abs().max())
    prev = torch.cat([q_traj[:1], q_traj[:-1]])
    t0 = time.perf_counter()
    batch = ik.solve(robot, target, q0=prev, q_ref=prev, rotation=rotation)
    t_batch = time.perf_counter() - t0
    return {"robot": name, "kind": "pose" if robot.dof >= 6 else "position", "steps": steps,
            "success": ok / steps, "max_jump": float((out[1:] - out[:-1]).abs().max()),
            "max_jump_original": jump_orig,
            "max_deviation_from_original": float((out - q_traj).abs().max()),
            "ms_median": 1e3 * float(np.median(wall)), "cpu_ms_median": 1e3 * float(np.median(cpu)),
            "batch_success": float(batch.success.float().mean()),
            "batch_max_jump": float((batch.q[1:] - batch.q[:-1]).abs().max()),
            "batch_ms_per_step": 1e3 * t_batch / steps}


def rotated(T, angle: float, seed: int):
    """Poses with their rotation turned by ``angle`` [rad] about random axes."""
    from difik.geometry import skew

    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(T.shape[0], 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True) * angle
    out = T.clone()
    out[:, :3, :3] = T[:, :3, :3] @ torch.linalg.matrix_exp(skew(axis))
    return out


def best_effort(n: int, seed: int, casadi_n: int) -> dict:
    """SO-101 targets 0.05 rad off a reachable pose: position first, rotation best effort."""
    robot = difik.load("so101", dtype=torch.float64)
    _, T = random_targets(robot, n, seed)
    T = rotated(T, 0.05, seed + 1)
    # warm-up: the first call builds the seed table and the best-effort loop (compiled C)
    ik.solve(robot, T, rotation="best_effort", generator=torch.Generator().manual_seed(seed + 2))
    t0 = time.perf_counter()
    res = ik.solve(robot, T, rotation="best_effort", generator=torch.Generator().manual_seed(seed))
    dt = time.perf_counter() - t0
    full = ik.solve(robot, T, generator=torch.Generator().manual_seed(seed), max_iterations=50)
    out = {"n": n, "position_success": res.success_rate, "ms_per_target": 1e3 * dt / n,
           "rot_err_median": float(res.rot_err.median()),
           "full_pose_success": full.success_rate}
    out["single_ms_median"], out["single_success"] = single_calls(
        robot, [T[i] for i in range(min(n, 50))], rotation="best_effort")
    if casadi_n:
        k = min(casadi_n, n)
        t0 = time.perf_counter()
        cas = ik.solve_casadi(robot, T[:k], rotation="best_effort",
                              options=ik.CasadiOptions(pos_tol=TIGHT[0]))
        out["casadi_ms_per_target"] = 1e3 * (time.perf_counter() - t0) / k
        out["casadi_n"] = k
        out["casadi_position_success"] = cas.success_rate
        d = res.rot_err[:k] - cas.rot_err
        both = res.success[:k] & cas.success
        out["within_1e-4_of_casadi"] = float(((d <= 1e-4) & both).float().mean())
        out["better_than_casadi_by_more_than_1e-6"] = float((d < -1e-6).float().mean())
        out["max_excess_over_casadi"] = float(d.max())
    return out


def single_calls(robot, targets, **kw):
    """Median wall time [ms] of one ``solve`` call per target (after a warm-up call), and the
    success rate."""
    import numpy as np

    ik.solve(robot, targets[0], **kw)
    ms, ok = [], 0
    for t in targets:
        t0 = time.perf_counter()
        ok += int(ik.solve(robot, t, **kw).success)
        ms.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(ms)), ok / len(targets)


def batch_sizes(robot, sizes, seed: int, per_size: int = 64) -> list:
    """Per-target wall time of plain cold-start solves of each batch size, and which loop ran:
    the cost per target must fall or hold as the batch grows. A size below ``per_size`` solves
    ``per_size`` targets in batches of that size (different targets: a batch's cost is its
    hardest target's, so one batch of a few says little); the best of three passes."""
    _, T = random_targets(robot, max(max(sizes), per_size), seed)
    ik.solve(robot, T[:8])
    out = []
    for k in sizes:
        calls = max(1, per_size // max(k, 1))
        best = math.inf
        for _ in range(3):
            ok = 0
            t0 = time.perf_counter()
            for i in range(calls):
                res = ik.solve(robot, T[i] if k == 0 else T[i * k:(i + 1) * k])
                ok += float(res.success.float().sum())
            best = min(best, time.perf_counter() - t0)
        out.append({"batch": "(4, 4)" if k == 0 else k,
                    "ms_per_target": 1e3 * best / (calls * max(k, 1)),
                    "path": res.extra["path"], "success": ok / (calls * max(k, 1))})
    return out


def several_frames(n: int, seed: int) -> dict:
    out = {}
    baxter = difik.load("baxter")
    frames = ["left_gripper", "right_gripper"]
    q = baxter.sample(n, torch.Generator().manual_seed(seed))
    T = baxter.fk(q, frame=frames)
    # warm-up (the layout's SX loop and seed tables are built on first use): a few targets
    ik.solve(baxter, {f: T[:4, i] for i, f in enumerate(frames)})
    t0 = time.perf_counter()
    res = ik.solve(baxter, {f: T[:, i] for i, f in enumerate(frames)},
                   generator=torch.Generator().manual_seed(seed + 1))
    out["baxter two grippers (poses)"] = {
        "n": n, "success": res.success_rate, "ms_per_target": 1e3 * (time.perf_counter() - t0) / n,
        "max_pos_err": float(res.pos_err.max()), "max_rot_err": float(res.rot_err.max())}
    out["baxter two grippers (poses)"]["single_ms_median"], \
        out["baxter two grippers (poses)"]["single_success"] = single_calls(
            baxter, [{f: T[i, j] for j, f in enumerate(frames)} for i in range(min(n, 50))])
    k = min(10, n)
    t0 = time.perf_counter()
    cas = ik.solve_casadi(baxter, {f: T[:k, i] for i, f in enumerate(frames)},
                          options=ik.CasadiOptions(pos_tol=TIGHT[0], rot_tol=TIGHT[1]))
    out[f"baxter two grippers, CasADi/IPOPT (first {k})"] = {
        "n": k, "success": cas.success_rate, "ms_per_target": 1e3 * (time.perf_counter() - t0) / k,
        "max_pos_err": float(cas.pos_err.max()), "max_rot_err": float(cas.rot_err.max())}
    hand = difik.load("allegro_right")
    tips = hand.leaves
    P = hand.fk(hand.sample(n, torch.Generator().manual_seed(seed + 2)), frame=tips)[..., :3, 3]
    ik.solve(hand, {f: P[:4, i] for i, f in enumerate(tips)})  # warm-up
    t0 = time.perf_counter()
    res = ik.solve(hand, {f: P[:, i] for i, f in enumerate(tips)},
                   generator=torch.Generator().manual_seed(seed + 3))
    out["allegro four fingertips (positions)"] = {
        "n": n, "success": res.success_rate, "ms_per_target": 1e3 * (time.perf_counter() - t0) / n,
        "max_pos_err": float(res.pos_err.max()), "max_rot_err": 0.0}
    out["allegro four fingertips (positions)"]["single_ms_median"], \
        out["allegro four fingertips (positions)"]["single_success"] = single_calls(
            hand, [{f: P[i, j] for j, f in enumerate(tips)} for i in range(min(n, 50))])
    return out


G1_FRAMES = ["left_ankle_roll_link", "right_ankle_roll_link", "left_rubber_hand",
             "right_rubber_hand"]


def compiled_problems(n: int, seed: int) -> dict:
    """The single-call problems of the ``compiled`` section: ``{name: (robot, [target], kw)}``."""
    out = {}
    panda = difik.load("panda")
    _, T = random_targets(panda, n, seed)
    out["Panda pose, cold start"] = (panda, [T[i] for i in range(n)], {})
    baxter = difik.load("baxter")
    frames = ["left_gripper", "right_gripper"]
    T = baxter.fk(baxter.sample(n, torch.Generator().manual_seed(seed + 1)), frame=frames)
    out["Baxter two grippers (poses)"] = (
        baxter, [{f: T[i, j] for j, f in enumerate(frames)} for i in range(n)], {})
    so101 = difik.load("so101")
    _, T = random_targets(so101, n, seed + 2)
    T = rotated(T, 0.05, seed + 3)
    out["SO-101 pose, rotation='best_effort'"] = (so101, [T[i] for i in range(n)],
                                                 {"rotation": "best_effort"})
    g1 = difik.load("g1", floating=True)
    P = g1.fk(g1.sample(n, torch.Generator().manual_seed(seed + 4)), frame=G1_FRAMES)
    out["G1 feet and hands (4 poses), q0 = neutral"] = (
        g1, [{f: P[i, j] for j, f in enumerate(G1_FRAMES)} for i in range(n)],
        {"q0": g1.neutral()})
    return out


def compiled(n: int, seed: int, reps: int) -> dict:
    """One target per call on the SX loop's two backends in one process: CasADi's virtual
    machine and the compiled C of :mod:`difik.jit` (the same kernels, targets and random
    streams), alternating ``reps`` times; medians over every call. The answers must be
    identical (q, iterations)."""
    import numpy as np

    from difik import jit
    from difik.ik import sx

    out = {}
    for name, (robot, targets, kw) in compiled_problems(n, seed).items():
        t0 = time.perf_counter()
        ik.solve(robot, targets[0], **kw)  # builds the kernels
        build_s = time.perf_counter() - t0
        kerns = sx.kernels(robot)
        t0 = time.perf_counter()
        ok = all(k.use_backend("c") for k in kerns)
        wait_s = time.perf_counter() - t0
        compile_s = [k.jit.compile_s for k in kerns]
        row = {"n": n, "kernel_build_s": build_s, "compiled": ok,
               "compile_s": None if any(c is None for c in compile_s) else sum(compile_s),
               "wait_s": wait_s, "instructions": sum(sum(f.n_instructions() for f in
                                                         k.jit._sx.values()) for k in kerns),
               "flags": " ".join(kerns[0].jit.flags) if ok else ""}
        if not ok:
            out[name] = row
            why = "no C compiler" if jit.compiler() is None else (
                "DIFIK_SX_JIT=0" if jit.mode() == "off" else "the compile failed")
            print(f"- {name}: no compiled backend ({why}): the VM alone")
            continue
        wall, cpu, answers = {"vm": [], "c": []}, {"vm": [], "c": []}, {}
        for _ in range(reps):
            for b in ("vm", "c"):
                for k in kerns:
                    k.use_backend(b)
                got = []
                for i, t in enumerate(targets):
                    g = torch.Generator().manual_seed(seed + i)
                    t0, c0 = time.perf_counter(), time.thread_time()
                    r = ik.solve(robot, t, generator=g, **kw)
                    cpu[b].append(time.thread_time() - c0)
                    wall[b].append(time.perf_counter() - t0)
                    got.append((r.q, r.iterations, r.success))
                answers.setdefault(b, got)
        same = all(torch.equal(a[0], c[0]) and torch.equal(a[1], c[1])
                   for a, c in zip(answers["vm"], answers["c"]))
        row.update({f"{b}_ms_median": 1e3 * float(np.median(wall[b])) for b in wall})
        row.update({f"{b}_cpu_ms_median": 1e3 * float(np.median(cpu[b])) for b in cpu})
        row["identical"] = same
        row["success"] = float(np.mean([bool(a[2].all()) for a in answers["c"]]))
        out[name] = row
        cs = row["compile_s"]
        print(f"- {name}: {row['instructions']} instructions ({row['flags']}), compile "
              f"{'cached' if cs is None else f'{cs:.1f} s'}, kernel build "
              f"{build_s:.1f} s", flush=True)
    # the Tracker's tick: the Panda circle of benchmarks/tracking.py, both backends
    panda = difik.load("panda")
    q0 = panda.clamp(torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64))
    T0 = panda.fk(q0)
    a = 2 * math.pi * torch.arange(1000, dtype=torch.float64) / 1000
    T = T0.expand(1000, 4, 4).clone()
    T[:, 0, 3] += 0.15 * (torch.cos(a) - 1)
    T[:, 1, 3] += 0.15 * torch.sin(a)
    tr = ik.Tracker(panda, q0=q0, dt=0.01)
    tr.step(T[0])
    progs = list(tr._programs.values())
    ok = all(p.use_backend("c") for p in progs)
    wall, qs = {"vm": [], "c": []}, {}
    for _ in range(reps if ok else 0):
        for b in ("vm", "c"):
            for p in progs:
                p.use_backend(b)
            tr.reset(q0)
            got = []
            for k in range(len(T)):
                t0 = time.perf_counter()
                got.append(tr.step(T[k]).q)
                wall[b].append(time.perf_counter() - t0)
            qs.setdefault(b, torch.stack(got))
    if ok:
        out["Tracker tick, Panda circle (1000 ticks)"] = {
            "n": len(T), "compiled": True, "identical": torch.equal(qs["vm"], qs["c"]),
            "vm_ms_median": 1e3 * float(np.median(wall["vm"])),
            "c_ms_median": 1e3 * float(np.median(wall["c"])), "success": 1.0,
            "compile_s": progs[0].jit.compile_s,
            "instructions": sum(f.n_instructions() for f in progs[0].jit._sx.values())}
    return out


SECTIONS = ("single", "tracking", "best-effort", "frames", "sizes", "batch", "casadi", "trac",
            "compiled")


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
    ap.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=list(SECTIONS),
                    help="which parts to run (default: all)")
    ap.add_argument("--single-n", type=int, default=300,
                    help="targets of the one-per-call comparison (pytorch-kinematics: 1/10)")
    ap.add_argument("--steps", type=int, default=300, help="steps of the tracking replays")
    ap.add_argument("--best-n", type=int, default=100, help="SO-101 best-effort targets")
    ap.add_argument("--frames-n", type=int, default=100, help="Baxter / Allegro targets")
    ap.add_argument("--compiled-n", type=int, default=50,
                    help="targets per problem of the compiled-against-VM section")
    ap.add_argument("--compiled-reps", type=int, default=3,
                    help="alternations of the two backends in the compiled section")
    ap.add_argument("--jit", choices=["eager", "off", "lazy"], default="eager",
                    help="DIFIK_SX_JIT for the sections (see the module docs)")
    args = ap.parse_args(argv)
    os.environ["DIFIK_SX_JIT"] = args.jit
    if args.quick:
        args.n, args.trac_n, args.sequential = min(args.n, 200), min(args.trac_n, 1000), \
            min(args.sequential, 20)
        args.casadi_n = min(args.casadi_n, 20)
        args.single_n, args.steps = min(args.single_n, 50), min(args.steps, 100)
        args.best_n, args.frames_n = min(args.best_n, 20), min(args.frames_n, 20)
    torch.set_num_threads(args.threads)

    robot = difik.load(args.robot, dtype=torch.float64)
    load = os.getloadavg()
    print(f"# IK benchmark: {args.robot} ({robot.dof} joints), float64, CPU "
          f"({platform.processor() or platform.machine()}), torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, {os.cpu_count()} cores, load average "
          f"{load[0]:.2f} at the start, DIFIK_SX_JIT={args.jit}")
    report = {"robot": args.robot, "threads": torch.get_num_threads(), "load_average": load,
              "side_by_side": {}, "trac_ik": None}
    run_sections(args, robot, report)
    print(f"\n(load average at the end: {os.getloadavg()[0]:.2f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=str)
        print(f"wrote {args.json}")


def run_sections(args, robot, report):
    sec = set(args.sections)
    if "single" in sec:
        k = args.single_n
        print(f"\n## One {args.robot} pose target per call, cold start: {k} random reachable "
              f"targets, 1e-5 m / 1e-4 rad\n")
        r = single_call(robot, k, args.seed + 300, max(k // 10, 5))
        report["single"] = r
        ref = r["pinocchio DLS loop (Python)"]
        rows = [[name, v["n"], f"{100 * v['success']:.1f}%", f"{v['ms_median']:.2f}",
                 f"{v['ms_mean']:.2f}", f"{v['cpu_ms_median']:.2f}",
                 f"{v['cpu_ms_median'] / ref['cpu_ms_median']:.2f}x"] for name, v in r.items()]
        print(markdown_table(["solver", "targets", "success", "ms/call median", "ms/call mean",
                              "CPU ms/call median", "CPU time vs the Pinocchio loop"], rows))
        rows = []
        for name in ("panda", "ur5"):
            t = single_call_trac(name, k, args.seed + 400)
            report.setdefault("single_trac", {})[name] = t
            rate, ms = TRAC_IK[name]
            rows.append([name, f"{100 * t['success']:.2f}%", f"{t['ms_median']:.2f}",
                         f"{t['ms_mean']:.2f}", f"{rate}%", f"{ms}"])
        print(f"\nOne target per call at TRAC-IK's tolerance (1e-5 m and 1e-5 rad), {k} targets:\n")
        print(markdown_table(["robot", "difik success", "difik ms/call median",
                              "difik ms/call mean", "TRAC-IK (published)",
                              "TRAC-IK ms (published)"], rows))
    if "tracking" in sec:
        print(f"\n## Tracking: a smooth {args.steps}-step joint trajectory's end-effector targets, "
              "one call per step, q0 = q_ref = the previous answer\n")
        rows = []
        for name in ("panda", "so101"):
            t = tracking(name, args.steps, args.seed + 500)
            report.setdefault("tracking", {})[name] = t
            rows.append([name, t["kind"], f"{100 * t['success']:.1f}%",
                         f"{t['max_jump']:.4f} / {t['max_jump_original']:.4f}",
                         f"{t['max_jump'] / t['max_jump_original']:.2f}",
                         f"{t['ms_median']:.2f}", f"{t['cpu_ms_median']:.2f}",
                         f"{100 * t['batch_success']:.1f}%",
                         f"{t['batch_max_jump'] / t['max_jump_original']:.2f}",
                         f"{t['batch_ms_per_step']:.3f}"])
        print(markdown_table(["robot", "targets", "success", "max jump / original's [rad]",
                              "ratio", "ms/call median", "CPU ms/call median",
                              "one batch: success", "one batch: jump ratio",
                              "one batch: ms/step"], rows))
    if "best-effort" in sec:
        print(f"\n## Best effort: {args.best_n} SO-101 pose targets 0.05 rad off a reachable "
              "one, rotation='best_effort', against CasADi/IPOPT's optimum\n")
        b = best_effort(args.best_n, args.seed + 600, args.best_n)
        report["best_effort"] = b
        rows = [["difik, rotation='best_effort'", f"{100 * b['position_success']:.1f}%",
                 f"{b['rot_err_median']:.4f}",
                 f"{100 * b.get('within_1e-4_of_casadi', float('nan')):.1f}%",
                 f"{b['ms_per_target']:.2f}", f"{b['single_ms_median']:.2f}"]]
        if "casadi_n" in b:
            rows.append([f"CasADi/IPOPT (min rotation s.t. position), {b['casadi_n']} targets",
                         f"{100 * b['casadi_position_success']:.1f}%", "", "",
                         f"{b['casadi_ms_per_target']:.1f}", ""])
        print(markdown_table(["solver", "position reached (1e-5 m)", "rot err median [rad]",
                              "rot err within 1e-4 rad of CasADi's", "ms/target (batch)",
                              "ms/call, one target per call (median of 50; goal <= 0.5)"],
                             rows))
        print(f"\n(the full pose with rotation='full': {100 * b['full_pose_success']:.0f}% "
              f"reached; difik below CasADi's rotation error by > 1e-6 rad on "
              f"{100 * b.get('better_than_casadi_by_more_than_1e-6', 0):.0f}%, largest excess "
              f"{b.get('max_excess_over_casadi', float('nan')):.2e} rad)")
    if "frames" in sec:
        print(f"\n## Several frames at once: {args.frames_n} random reachable targets each, "
              "1e-5 m / 1e-4 rad\n")
        f = several_frames(args.frames_n, args.seed + 700)
        report["frames"] = f
        rows = [[k, v["n"], f"{100 * v['success']:.1f}%", f"{v['max_pos_err']:.1e}",
                 f"{v['max_rot_err']:.1e}", f"{v['ms_per_target']:.2f}",
                 f"{v['single_ms_median']:.2f}" if "single_ms_median" in v else ""]
                for k, v in f.items()]
        print(markdown_table(["robot, frames", "targets", "success (every frame)",
                              "max pos err [m]", "max rot err [rad]", "ms/target (batch)",
                              "ms/call, one target per call (median of 50)"], rows))
    if "sizes" in sec:
        print("\n## Cost per target against the batch size (Panda, cold start: 64 targets in batches "
              "of each size below 64, best of three passes)\n")
        rows = batch_sizes(robot, [0, 1, 2, 4, 8, 16, 32, 64, 65, 100, 256, 1000, 1024, 1025, 2000,
                                   5000],
                           args.seed + 800)
        report["sizes"] = rows
        print(markdown_table(["batch", "ms/target", "loop", "success"],
                             [[r["batch"], f"{r['ms_per_target']:.3f}", r["path"],
                               f"{100 * r['success']:.1f}%"] for r in rows]))
    if "compiled" in sec:
        print(f"\n## Compiled C against CasADi's virtual machine: one target per call, "
              f"{args.compiled_n} targets x {args.compiled_reps} alternations, medians\n")
        c = compiled(args.compiled_n, args.seed + 900, args.compiled_reps)
        report["compiled"] = c
        rows = []
        for k, v in c.items():
            if "c_ms_median" not in v:
                rows.append([k, "", "", "", "no compiled backend", ""])
                continue
            rows.append([k, f"{v['vm_ms_median']:.3f}", f"{v['c_ms_median']:.3f}",
                         f"{v['vm_ms_median'] / v['c_ms_median']:.1f}x",
                         "yes" if v["identical"] else "NO",
                         "cached" if v["compile_s"] is None else f"{v['compile_s']:.1f}"])
        print()
        print(markdown_table(["problem", "VM ms/call median", "C ms/call median", "speed-up",
                              "identical answers", "compile [s]"], rows))
    if "batch" in sec:
        batch_section(args, robot, report)
    if "casadi" in sec and args.casadi_n:
        casadi_section(args, robot, report)
    if "trac" in sec and args.trac_n:
        trac_section(args, robot, report)


def batch_section(args, robot, report):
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


def casadi_section(args, robot, report):
    import ik_casadi

    _, targets = random_targets(robot, args.n, args.seed)
    k = min(args.casadi_n, args.n)
    print(f"\n## CasADi/IPOPT on the first {k} of the same targets, tolerance "
          f"{ik_casadi.POS_TOL:g} m / {ik_casadi.ROT_TOL:g} rad\n")
    q_ref = robot.sample(k, generator=torch.Generator().manual_seed(args.seed + 2000))
    ik_casadi.compare_on_targets(robot, targets[:k], q_ref, args.seed)


def trac_section(args, robot, report):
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
    rows.append(["TRAC-IK (published, Panda, one target per call)", "99.88%", "0.37"])
    print(markdown_table(["solver", "solve rate", "ms/target"], rows))


if __name__ == "__main__":
    main()
