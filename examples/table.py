"""Panda over a table, past a post: IK with and without collisions, drawn.

    python examples/table.py [--targets 4] [--out examples/out/table] [--view [--port 8080]]

A table top, a post standing on it and a ball (``difik.World``, in the Panda's base frame). The
targets are hand poses low over the table, taken from configurations that the sphere model
finds clear; for each, ``difik.ik.solve`` runs without and with ``world=, self_collision=True``.
The script prints both answers' success and clearance (``min_distance``, negative in
penetration, judged as the IK judges it: the spheres, and coal on the convex hulls of the
collision meshes where the spheres touch) and draws them (``table.png``: the arm's collision
spheres and the obstacles, the plain answer on the left, the collision-aware one on the right;
red where the answer is in collision). The spheres stick out of the meshes by ~1 cm, so a clear
answer's spheres may overlap the table in the picture.
"""

import argparse
import os
import time

import torch

import difik
from difik import ik
from difik.world import Box, Sphere


def scene():
    w = difik.World()
    w.add_box("table", center=(0.55, 0.0, 0.1), size=(0.6, 1.0, 0.04))
    w.add_box("post", center=(0.45, -0.3, 0.35), size=(0.06, 0.06, 0.5))
    w.add_sphere("ball", center=(0.35, 0.35, 0.55), radius=0.08)
    return w


def targets(robot, world, k, seed=3):
    """Hand poses within 12 cm over the table top, of configurations clear by 1 cm, whose plain
    IK answer (random seeds) is in collision: the cases collisions change."""
    g = torch.Generator().manual_seed(seed)
    out_T, out_q = [], []
    while len(out_T) < k:
        q = robot.sample(400, g)
        T = robot.fk(q)
        p = T[:, :3, 3]
        over = ((p[:, 0] - 0.55).abs() < 0.28) & (p[:, 1].abs() < 0.48) & (p[:, 2] > 0.13) \
            & (p[:, 2] < 0.24)
        d = difik.collision.min_distance(robot, q, world=world, self_collision=True)
        keep = over & (d > 0.01)
        if not bool(keep.any()):
            continue
        plain = ik.solve(robot, T[keep], generator=g)
        dp = difik.collision.min_distance(robot, plain.q, world=world, self_collision=True,
                                          hulls_below=0.0)  # in collision for the hulls too
        for i in (dp < 0).nonzero().squeeze(-1).tolist():
            if len(out_T) < k:
                out_T.append(T[keep][i])
                out_q.append(q[keep][i])
    return torch.stack(out_T), torch.stack(out_q)


def draw(robot, world, qs_plain, qs_safe, T, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    except ImportError:
        print("(matplotlib is not installed: pip install difik[plots] for the picture)")
        return None
    model = robot.collision
    fig = plt.figure(figsize=(12, 6.2))
    u, v = np.mgrid[0:2 * np.pi:16j, 0:np.pi:9j]
    for col, (qs, title) in enumerate(((qs_plain, "without collisions"),
                                       (qs_safe, "world=, self_collision=True"))):
        ax = fig.add_subplot(1, 2, col + 1, projection="3d")
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4],
                 [1, 3, 7, 5]]
        for o in world:  # the obstacles as the World holds them: boxes and spheres here
            if isinstance(o, Box):
                V = o.center + (corners * (o.size / 2)) @ o.rotation.T
                ax.add_collection3d(Poly3DCollection([V[f] for f in faces], alpha=0.25,
                                                     facecolor="0.5", edgecolor="0.3", lw=0.5))
            elif isinstance(o, Sphere):
                c, r = o.center, o.radius
                ax.plot_surface(c[0] + r * np.cos(u) * np.sin(v),
                                c[1] + r * np.sin(u) * np.sin(v), c[2] + r * np.cos(v),
                                color="C3", alpha=0.3, lw=0)
        with torch.no_grad():
            X = model.sphere_positions(qs).numpy()  # (k, S, 3)
            # judged as the IK judges: the spheres, and the convex hulls where they touch
            d = difik.collision.min_distance(robot, qs, world=world, self_collision=True,
                                             hulls_below=0.0)
        R = model.sphere_radius.numpy()
        for k in range(len(qs)):
            hit = bool(d[k] < 0)
            ax.scatter(X[k, :, 0], X[k, :, 1], X[k, :, 2], s=(R * 900) ** 2 / 60,
                       color="C3" if hit else f"C{k % 3}", alpha=0.35 if not hit else 0.6,
                       depthshade=False, edgecolor="none")
            ax.scatter(*T[k, :3, 3].numpy(), marker="*", s=120, color="k")
        n_hit = int((d < 0).sum())
        ax.set_title(f"{title}: {n_hit} of {len(qs)} in collision (red)", fontsize=10)
        ax.set_xlim(-0.2, 0.9)
        ax.set_ylim(-0.55, 0.55)
        ax.set_zlim(0.0, 1.1)
        ax.set_box_aspect((1.1, 1.1, 1.1))
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.view_init(elev=18, azim=-70)
    fig.suptitle("Panda collision spheres over a table and past a post (stars: the hand "
                 "targets)", fontsize=11)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=4)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "table"))
    ap.add_argument("--view", action="store_true", help="afterwards, show the answers in the "
                    "browser viewer (pip install \"difik[viz]\") until Ctrl-C")
    ap.add_argument("--port", type=int, default=8080)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    robot = difik.load("panda")
    world = scene()
    t0 = time.perf_counter()
    model = robot.collision
    print(f"{model} (fitted in {time.perf_counter() - t0:.1f} s), "
          f"{len(difik.collision.pairs(robot))} self-collision pairs")
    T, q_true = targets(robot, world, args.targets)
    t0 = time.perf_counter()
    plain = ik.solve(robot, T, generator=torch.Generator().manual_seed(1))
    t_plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    safe = ik.solve(robot, T, world=world, self_collision=True,
                    generator=torch.Generator().manual_seed(1))
    t_safe = time.perf_counter() - t0
    dp = difik.collision.min_distance(robot, plain.q, world=world, self_collision=True,
                                      hulls_below=0.0)
    print(f"\n{len(T)} hand targets over the table (plain {1e3 * t_plain / len(T):.1f} ms, "
          f"collision-aware {1e3 * t_safe / len(T):.1f} ms a target):")
    print(f"  {'target':>6s}  {'plain: success':>14s} {'clearance [mm]':>15s}   "
          f"{'collision-aware: success':>24s} {'clearance [mm]':>15s}")
    for k in range(len(T)):
        print(f"  {k:6d}  {str(bool(plain.success[k])):>14s} {1e3 * float(dp[k]):15.1f}   "
              f"{str(bool(safe.success[k])):>24s} {1e3 * float(safe.min_distance[k]):15.1f}")
    path = draw(robot, world, plain.q, safe.q, T, os.path.join(args.out, "table.png"))
    if path:
        print(f"\nwrote {path}")
    if args.view:
        from difik import viz

        viewer = viz.view(robot, port=args.port)
        viewer.show(torch.cat([plain.q, safe.q]))
        print(f"viewer on http://localhost:{args.port} (plain answers, then the collision-aware "
              "ones); Ctrl-C to stop")
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
    ok = safe.success
    print(f"collision-aware: {int(ok.sum())} of {len(T)} clear and on target; every success is "
          f"clear ({'yes' if bool((safe.min_distance[ok] >= 0).all()) else 'NO'})")
    return safe


if __name__ == "__main__":
    main()
