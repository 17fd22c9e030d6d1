"""Workpiece placement for a Panda by gradient descent through the IK, against random search.

    python examples/placement.py [--quick] [--iterations N] [--out examples/out/placement]

A workpiece carries several tool poses (a grid of points on a plate, the tool pointing down at
it, some tilted), rigidly attached to its base pose ``B(x, y, z, yaw)`` on the table in front of
the robot. The objective, maximised, is

    f = min_k manipulability(q_k) - c * sum_{k, j} relu(margin - d_kj)^2,

with ``q_k`` the IK answer for target ``B T_k``, ``manipulability = sqrt(det(J J^T))`` and
``d_kj`` the distance of joint j to its nearer limit as a fraction of its range; a placement
whose targets are not all reached scores ``-1 - total error``. Gradient ascent on
``(x, y, z, yaw)`` differentiates ``f`` through ``difik.ik.solve`` (the implicit gradient: no
unrolled iterations), warm-starting every solve at the previous answers, with a backtracking step;
it starts from the best of ``--starts`` random placements (8; they count as solves: the IK branch
matters on a redundant arm, so one start is a lottery) and, when its step collapses, re-solves the
current placement from random seeds and keeps the better branch; when that fails too, the basin
is done and a new local run starts from the best of 4 random placements (the best over all runs
is the answer).
Random search draws placements uniformly in the same box and solves each one from random seeds,
with the same number of IK solves (one solve = one batched call for all targets).

Prints the objective before and after, the iterations, and how far the gradient path beats random
search; writes ``summary.json``, ``placement.png`` (the robot at a few targets before and after)
and ``objective.png`` (best objective against IK solves) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import torch

import difik
from difik.threads import torch_threads

#: The search box of the placement: x, y, z [m], yaw [rad] (base frame of the robot).
BOX_LO = (0.25, -0.45, 0.0, -math.pi)
BOX_HI = (0.75, 0.45, 0.45, math.pi)
MARGIN, LIMIT_WEIGHT = 0.1, 5.0
#: Below this step (in units of 5 cm / 0.2 rad) the gradient path tries a new IK branch.
MIN_STEP = 0.02
#: Temperature of the smooth minimum whose gradient the path follows.
SOFTMIN = 0.003
#: Random placements a new local run starts from the best of, once a basin is exhausted.
RESTART_STARTS = 4


def rot_z(a):
    c, s = torch.cos(a), torch.sin(a)
    o, i = torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, -s, o, s, c, o, o, o, i], -1).reshape(*a.shape, 3, 3)


def rot_x(a):
    c, s = torch.cos(a), torch.sin(a)
    o, i = torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([i, o, o, o, c, -s, o, s, c], -1).reshape(*a.shape, 3, 3)


def pose(R, p):
    top = torch.cat([R, p[..., None]], -1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def workpiece_targets(dtype=torch.float64):
    """``(K, 4, 4)`` tool poses in the workpiece frame: a 3 x 2 grid on a 0.3 x 0.2 m plate,
    0.1 m above it, the tool's z axis pointing down, tilted by up to 0.4 rad about the plate's x."""
    xs, ys = (-0.15, 0.0, 0.15), (-0.1, 0.1)
    T = []
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            tilt = torch.tensor(0.4 * (j - 0.5) * (1 if i != 1 else -1), dtype=dtype)
            R = rot_x(torch.tensor(math.pi, dtype=dtype)) @ rot_x(tilt)
            T.append(pose(R, torch.tensor([x, y, 0.1], dtype=dtype)))
    return torch.stack(T)


def placement_pose(theta):
    """``theta = (x, y, z, yaw)`` -> ``B (4, 4)`` (differentiable)."""
    return pose(rot_z(theta[3]), theta[:3])


def objective(robot, q, reached, pos_err, rot_err):
    """The objective ``f`` (a 0-dim tensor, differentiable in ``q``) and its parts."""
    J = robot.jacobian(q)
    manip = torch.linalg.det(J @ J.transpose(-1, -2)).clamp_min(0).sqrt()
    span = robot.upper - robot.lower
    d = torch.minimum(q - robot.lower, robot.upper - q) / span
    penalty = LIMIT_WEIGHT * torch.relu(MARGIN - d).pow(2).sum()
    f = manip.min() - penalty
    # The gradient is taken of a smooth minimum (the hard one has a kink where two targets tie,
    # and its gradient then zig-zags between them); steps are accepted on the hard objective.
    smooth = -SOFTMIN * torch.logsumexp(-manip / SOFTMIN, 0) - penalty
    if not bool(reached.all()):  # a placement that does not reach every target loses
        f = -1.0 - (pos_err.sum() + rot_err.sum()).detach() + 0.0 * f
        smooth = 0.0 * smooth
    return f, smooth, manip.detach(), penalty.detach()


def solve(robot, targets, generator, q0=None, num_seeds=8):
    return difik.ik.solve(robot, targets, q0=q0, num_seeds=num_seeds, generator=generator)


def gradient_path(robot, local, starts, max_solves, generator, log):
    """Backtracking gradient ascent through the IK; returns the history and the final state."""
    scale = torch.tensor([0.05, 0.05, 0.05, 0.2], dtype=torch.float64)  # step units [m, m, m, rad]
    lo, hi = torch.tensor(BOX_LO, dtype=torch.float64), torch.tensor(BOX_HI, dtype=torch.float64)

    def evaluate(theta, q0):
        th = theta.clone().requires_grad_(True)
        T = placement_pose(th) @ local
        sol = solve(robot, T, generator, q0=q0, num_seeds=8 if q0 is None else 2)
        f, smooth, manip, pen = objective(robot, sol.q, sol.success, sol.pos_err, sol.rot_err)
        grad = torch.autograd.grad(smooth, th, allow_unused=True)[0]
        return float(f.detach()), (torch.zeros(4, dtype=theta.dtype) if grad is None else grad), \
            sol.q.detach(), manip, pen

    def random_start(k):
        """The best of ``k`` random placements, each solved from random seeds."""
        best = None
        for _ in range(k):
            theta_s = lo + torch.rand(4, generator=generator, dtype=torch.float64) * (hi - lo)
            state = (theta_s, *evaluate(theta_s, None))
            if best is None or state[1] > best[1]:
                best = state
        return best

    # The start: the best of `starts` random placements (the IK answer of a redundant arm is one
    # point of a self-motion manifold, and the objective depends on the branch it lands on, so a
    # single start is a lottery).
    solves = min(starts, max_solves)
    cur = best = random_start(solves)
    first = cur
    step, it, rebranched, runs = 1.0, 0, False, 1
    history = [(solves, best[1])]
    while solves < max_solves:
        it += 1
        theta, f, grad, q = cur[:4]
        if step < MIN_STEP or float(grad.norm()) == 0.0:
            if rebranched:
                # This basin is done: a new local run from the best of a few random placements.
                k = min(RESTART_STARTS, max_solves - solves)
                cur, step, rebranched, runs = random_start(k), 1.0, False, runs + 1
                solves += k
                best = cur if cur[1] > best[1] else best
                history.append((solves, best[1]))
                continue
            # The step collapsed (a local optimum of this branch, or a kink of the min): re-solve
            # the placement from random seeds and keep the better branch.
            cand, rebranched, step = (theta, *evaluate(theta, None)), True, 1.0
        else:
            direction = grad * scale * scale  # gradient in the scaled coordinates theta / scale
            th = theta + step * direction / float((direction / scale).norm())
            th = torch.minimum(torch.maximum(th, lo), hi)
            cand = (th, *evaluate(th, q))
        solves += 1
        if cand[1] > f:
            cur, step, rebranched = cand, min(step * 1.5, 2.0), False
        else:
            step *= 0.5
        best = cur if cur[1] > best[1] else best
        history.append((solves, best[1]))
        if log and (it % 5 == 0 or solves >= max_solves):
            print(f"  iteration {it:3d}  solves {solves:3d}  local run {runs}  f {cur[1]:.5f}  "
                  f"best {best[1]:.5f}  step {step:.3f}  "
                  f"theta {[round(v, 3) for v in cur[0].tolist()]}")

    def as_dict(state):
        theta, f, _, q, manip, pen = state
        return dict(theta=theta.tolist(), f=f, q=q, manip=manip, penalty=float(pen))

    return history, as_dict(first), as_dict(best), it, runs


def random_search(robot, local, n_solves, generator):
    lo, hi = torch.tensor(BOX_LO, dtype=torch.float64), torch.tensor(BOX_HI, dtype=torch.float64)
    best, history = None, []
    with torch.no_grad():
        for k in range(n_solves):
            theta = lo + torch.rand(4, generator=generator, dtype=torch.float64) * (hi - lo)
            sol = solve(robot, placement_pose(theta) @ local, generator)
            f, _, manip, pen = objective(robot, sol.q, sol.success, sol.pos_err, sol.rot_err)
            if best is None or float(f) > best["f"]:
                best = dict(theta=theta.tolist(), f=float(f), q=sol.q, manip=manip,
                            penalty=float(pen))
            history.append((k + 1, best["f"]))
    return history, best


def draw(robot, local, states, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 5))
    for n, (title, st) in enumerate(states):
        ax = fig.add_subplot(1, len(states), n + 1, projection="3d")
        T = (placement_pose(torch.tensor(st["theta"], dtype=torch.float64)) @ local).detach()
        with torch.no_grad():
            pts = robot.link_poses(st["q"])[..., :3, 3]
        for k in (0, 2, 5):  # the robot at three of the targets
            x, y, z = pts[k].T.numpy()
            ax.plot(x, y, z, "-o", lw=2, ms=3, label=f"target {k}")
        corners = torch.tensor([[-0.2, -0.15, 0, 1], [0.2, -0.15, 0, 1], [0.2, 0.15, 0, 1],
                                [-0.2, 0.15, 0, 1], [-0.2, -0.15, 0, 1]], dtype=torch.float64)
        plate = (placement_pose(torch.tensor(st["theta"], dtype=torch.float64)) @ corners.T).T
        ax.plot(*plate[:, :3].T.detach().numpy(), "k-", lw=1)
        tp = T[:, :3, 3].numpy()
        ax.scatter(tp[:, 0], tp[:, 1], tp[:, 2], c="red", marker="x", s=40, label="targets")
        ax.set_title(f"{title}\nmin manipulability {float(st['manip'].min()):.4f}, "
                     f"f = {st['f']:.4f}", fontsize=9)
        ax.set_xlim(-0.2, 0.9), ax.set_ylim(-0.55, 0.55), ax.set_zlim(0, 0.9)
        ax.set_box_aspect((1.1, 1.1, 0.9))
        ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_zlabel("z [m]")
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_history(gd, rs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(*zip(*gd), "-", label="gradient through the IK (best so far)")
    ax.plot(*zip(*rs), "-", label="random search (best so far)")
    ax.set_xlabel("IK solves (one batched call for all targets)")
    ax.set_ylabel("objective f")
    ax.set_ylim(bottom=min(0.0, max(-0.2, min(v for _, v in gd + rs))))
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few solves: a smoke test")
    ap.add_argument("--solves", type=int, default=60, help="IK solves of each method")
    ap.add_argument("--starts", type=int, default=8,
                    help="random placements the gradient path starts from the best of")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join("examples", "out", "placement"))
    ap.add_argument("--threads", type=int, default=1, help="torch threads (restored afterwards)")
    args = ap.parse_args(argv)
    n_solves, starts = (6, 2) if args.quick else (args.solves, args.starts)
    os.makedirs(args.out, exist_ok=True)
    with torch_threads(args.threads):
        robot = difik.load("panda")
        local = workpiece_targets()
        t0 = time.perf_counter()
        print(f"gradient ascent through difik.ik.solve, {n_solves} IK solves "
              f"({local.shape[0]} targets each), from the best of {starts} random placements")
        gd, first, last, iters, runs = gradient_path(robot, local, starts, n_solves,
                                               torch.Generator().manual_seed(args.seed), True)
        t_gd = time.perf_counter() - t0
        t0 = time.perf_counter()
        rs, best = random_search(robot, local, n_solves,
                                 torch.Generator().manual_seed(args.seed + 1))
        t_rs = time.perf_counter() - t0
    gain = last["f"] - best["f"]
    print(f"\nobjective before {first['f']:.5f} (min manipulability "
          f"{float(first['manip'].min()):.5f}, limit penalty {first['penalty']:.5f})")
    print(f"objective after  {last['f']:.5f} (min manipulability "
          f"{float(last['manip'].min()):.5f}, limit penalty {last['penalty']:.5f}), "
          f"{iters} iterations, {runs} local run(s), {gd[-1][0]} IK solves, {t_gd:.1f} s")
    print(f"random search    {best['f']:.5f} (best of {n_solves} placements, {t_rs:.1f} s)")
    rel = gain / abs(best["f"]) if best["f"] != 0 else float("inf")
    print(f"gradient path - random search = {gain:+.5f} ({100 * rel:+.1f}% of random search's "
          f"objective)")
    png = os.path.join(args.out, "placement.png")
    draw(robot, local, [("before (best random start)", first), ("after gradient ascent", last),
                        ("best random placement", best)], png)
    plot_history(gd, rs, os.path.join(args.out, "objective.png"))
    summary = {
        "solves": n_solves, "iterations": iters, "local_runs": runs, "targets": int(local.shape[0]),
        "before": {"theta": first["theta"], "f": first["f"],
                   "min_manipulability": float(first["manip"].min())},
        "after": {"theta": last["theta"], "f": last["f"],
                  "min_manipulability": float(last["manip"].min())},
        "random_search": {"theta": best["theta"], "f": best["f"],
                          "min_manipulability": float(best["manip"].min())},
        "gain_over_random": gain, "time_s": {"gradient": t_gd, "random": t_rs},
    }
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"wrote {png}, objective.png and summary.json in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
