"""Two checkouts of difik side by side: the same calls in each, in alternating processes;
their answers compared bit for bit and their timings as ratios (a redesign must move code, not
results).

    python scripts/compare_trees.py BEFORE_DIR AFTER_DIR [--rounds 4] [--out DIR]

``BEFORE_DIR`` and ``AFTER_DIR`` are project roots (e.g. ``git worktree add ../before main``).
Each round runs one process per tree (the order alternates), one thread each; the table gives
the largest difference of every output between the trees, and the median time of each call.
Both trees run with ``DIFIK_SX_JIT=eager`` (unless set): their SX kernels compiled before the
timed calls, so neither is timed in CasADi's VM.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def work(tag: str) -> None:
    """The calls, on the difik that ``PYTHONPATH`` gives; outputs to ``tag.npz``, times (the
    best of a few repetitions) to ``tag.json``."""
    import torch

    import difik
    from difik import ik

    torch.set_num_threads(1)
    out, tim = {}, {}

    def g(s):
        return torch.Generator().manual_seed(s)

    def timed(name, f, reps=3):
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            r = f()
            ts.append(time.perf_counter() - t)
        tim[name] = min(ts)
        return r

    panda, ur5 = difik.load("panda"), difik.load("ur5")
    baxter, so101 = difik.load("baxter"), difik.load("so101")
    qs = panda.sample(1000, g(1))
    T = panda.fk(qs)
    ik.solve(panda, T[:10], generator=g(0))
    out["panda_batch"] = timed("panda_batch_1000",
                               lambda: ik.solve(panda, T, generator=g(2))).q.numpy()
    out["panda_single"] = timed("panda_single_50", lambda: np.stack(
        [ik.solve(panda, T[i], generator=g(3 + i)).q.numpy() for i in range(50)]))
    qr = panda.sample(1, g(5))[0]
    out["panda_qref"] = timed("panda_qref_50", lambda: ik.solve(
        panda, T[:50], q_ref=qr, generator=g(6)).q.numpy())
    Tu = ur5.fk(ur5.sample(100, g(7)))
    out["ur5_batch"] = timed("ur5_batch_100", lambda: ik.solve(ur5, Tu, generator=g(8)).q.numpy())
    Ts = so101.fk(so101.sample(50, g(9)))
    out["so101_best"] = timed("so101_best_50", lambda: ik.solve(
        so101, Ts, rotation="best_effort", generator=g(10)).q.numpy())
    qb = baxter.sample(50, g(11))
    Tb = {f: baxter.fk(qb, frame=f) for f in ("left_gripper", "right_gripper")}
    out["baxter_dict"] = timed("baxter_dict_50",
                               lambda: ik.solve(baxter, Tb, generator=g(12)).q.numpy())
    w = (difik.World().add_box("table", center=(0.55, 0, 0.1), size=(0.6, 1.0, 0.04))
         .add_sphere("ball", center=(0.35, 0.35, 0.55), radius=0.08))
    qc = panda.sample(400, g(13))
    dc = difik.collision.min_distance(panda, qc, world=w, self_collision=True)
    Tc = panda.fk(qc[dc > 0.01][:100])
    kw = dict(world=w, self_collision=True)
    ik.solve(panda, Tc[:5], generator=g(0), **kw)
    r = timed("panda_collision_100", lambda: ik.solve(panda, Tc, generator=g(14), **kw))
    out["panda_collision"], out["panda_collision_d"] = r.q.numpy(), r.min_distance.numpy()
    out["panda_collision_single"] = timed("panda_collision_single_20", lambda: np.stack(
        [ik.solve(panda, Tc[i], generator=g(15 + i), **kw).q.numpy() for i in range(20)]))
    T0 = panda.fk(qs[0])

    def circle():  # a Tracker following a 5 cm circle at 100 Hz
        tr, qq = ik.Tracker(panda, qs[0], dt=0.01), []
        for k in range(200):
            Tk = T0.clone()
            a = 2 * np.pi * k / 200
            Tk[:3, 3] += torch.tensor([0.0, 0.05 * np.cos(a) - 0.05, 0.05 * np.sin(a)],
                                      dtype=torch.float64)
            qq.append(tr.step(Tk).q.numpy())
        return np.stack(qq)

    out["tracker_circle"] = timed("tracker_circle_200", circle, reps=2)
    out["casadi"] = timed("casadi_5", lambda: ik.solve_casadi(panda, T[:5]).q.numpy(), reps=1)
    p32 = difik.load("panda", dtype=torch.float32)
    q32 = p32.sample(100000, g(16))
    p32.fk(q32[:10])
    timed("fk_panda_100k_f32", lambda: p32.fk(q32))
    timed("jac_panda_100k_f32", lambda: p32.jacobian(q32))
    out["fk_panda"] = panda.fk(qs).numpy()
    talos = difik.load("talos")
    qt = talos.sample(10000, g(17))
    out["talos_frames"] = timed("talos_frames_10k", lambda: talos.frame_poses(qt)).numpy()[:100]
    np.savez(tag + ".npz", **out)
    with open(tag + ".json", "w") as f:
        json.dump(tim, f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--out", default=None, help="folder for the outputs (default: a temp dir)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return work(args.worker)
    out = os.path.abspath(args.out or tempfile.mkdtemp(prefix="difik-compare-"))
    os.makedirs(out, exist_ok=True)
    trees = {"before": os.path.abspath(args.before), "after": os.path.abspath(args.after)}
    runs = {k: [] for k in trees}
    for r in range(args.rounds):
        order = list(trees.items()) if r % 2 == 0 else list(reversed(trees.items()))
        for k, path in order:
            tag = os.path.join(out, f"{k}_{r}")
            # compiled kernels in both trees (the default compiles lazily, after 0.5 s in the
            # VM: a tree whose libraries are not cached yet would be timed in the VM)
            env = dict(os.environ, PYTHONPATH=path)
            env.setdefault("DIFIK_SX_JIT", "eager")
            subprocess.run([sys.executable, os.path.abspath(__file__), args.before, args.after,
                            "--worker", tag], env=env, check=True, cwd=out)
            runs[k].append(tag)
    a, b = np.load(runs["before"][0] + ".npz"), np.load(runs["after"][0] + ".npz")
    print(f"answers, {trees['before']} against {trees['after']}: largest |difference|")
    for key in a.files:
        x, y = a[key], b[key]
        d = float(np.nanmax(np.abs(x - y))) if x.shape == y.shape else float("nan")
        same = "identical" if np.array_equal(x, y, equal_nan=True) else ""
        print(f"  {key:26s} {str(x.shape):16s} {d:9.3g}  {same}")
    times = {k: [json.load(open(t + ".json")) for t in v] for k, v in runs.items()}
    print(f"time, median of {args.rounds} rounds [ms], after / before")
    for name in times["before"][0]:
        mb = 1e3 * float(np.median([t[name] for t in times["before"]]))
        ma = 1e3 * float(np.median([t[name] for t in times["after"]]))
        print(f"  {name:28s} before {mb:9.2f}  after {ma:9.2f}  ratio {ma / mb:5.2f}")


if __name__ == "__main__":
    main()
