"""Scene kinds of the collision benchmark, each drawn from a seeded generator.

    robot_name, world, desc = SCENES["table"](np.random.default_rng(0))

Every kind is a function of a ``numpy.random.Generator`` returning the robot's name (for
``difik.load``), a ``difik.World`` in its base frame, and a description: the drawn parameters
(JSON-friendly), ``frames`` (the IK's target frames; None: the end effector), ``hand`` (the
frames whose origins say where the hand is) and ``near`` (what makes a target "close":
``hand_within_m``, the hand's origin within that distance of an obstacle's surface, exact on
difik's fields of the obstacles; ``inside``, the hand's origin inside a box ``(center, size)``
too; or ``arms_within_m``, coal's least distance between the ``arms`` link sets).

- ``table``: a Panda, a table top under its workspace, a post on the table, a ball above it.
- ``enclosure``: a Panda, an open bin (floor and four walls) or a shelf (sides, back, boards) in
  front of it; close targets have the hand inside it.
- ``wall_cloud``: a UR5 over a floor (a half-space just under its base) beside a wall near its
  elbow, and a point cloud of 450 points on the surfaces of one to three clutter boxes.
- ``second_robot``: a Panda facing a second arm (a UR5 or a Panda) that stands still in a random
  configuration, as capsules between its consecutive link origins, a ball on its hand and a box
  for its base.
- ``baxter_arms``: Baxter, no obstacles, self-collision only; targets for both grippers, close
  targets with the arms within 10 cm of each other (crossed or the grippers together).
"""

from __future__ import annotations

import numpy as np
import torch

import difik


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _yaw(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def table(rng):
    """Today's table, post and ball, their sizes and places drawn around the fixed scene's."""
    w = difik.World()
    tc = np.array([_u(rng, 0.50, 0.60), _u(rng, -0.05, 0.05), _u(rng, 0.05, 0.15)])
    ts = np.array([_u(rng, 0.5, 0.7), _u(rng, 0.9, 1.1), _u(rng, 0.03, 0.05)])
    w.add_box("table", center=tc, size=ts)
    top = tc[2] + ts[2] / 2
    ph, pw = _u(rng, 0.35, 0.6), _u(rng, 0.04, 0.08)
    w.add_box("post", center=(_u(rng, 0.38, 0.52), _u(rng, -0.38, -0.22), top + ph / 2),
              size=(pw, pw, ph))
    w.add_sphere("ball", center=(_u(rng, 0.28, 0.42), _u(rng, 0.28, 0.42), _u(rng, 0.45, 0.65)),
                 radius=_u(rng, 0.06, 0.10))
    return "panda", w, {"kind": "table", "frames": None, "hand": ["panda_hand_tcp"],
                        "near": {"hand_within_m": 0.10}, "table_top_m": float(top)}


def enclosure(rng):
    """An open bin (floor + 4 walls) or a shelf (2 sides, a back, 2-3 boards) in front of a
    Panda; close targets reach into it."""
    w = difik.World()
    t = _u(rng, 0.01, 0.03)  # board thickness
    x0, y0 = _u(rng, 0.45, 0.60), _u(rng, -0.20, 0.20)
    yaw = _u(rng, -0.4, 0.4)
    R = _yaw(yaw)

    def box(name, c_local, size):
        c = np.array([x0, y0, 0.0]) + R @ np.asarray(c_local, float)
        w.add_box(name, center=c, size=size, rotation=R)

    if rng.uniform() < 0.5:
        kind = "bin"
        L, W, H = _u(rng, 0.30, 0.45), _u(rng, 0.30, 0.50), _u(rng, 0.12, 0.25)
        z0 = _u(rng, 0.05, 0.25)  # the bin's floor (top face)
        box("bin_floor", (0, 0, z0 - t / 2), (L + 2 * t, W + 2 * t, t))
        box("bin_front", (-(L + t) / 2, 0, z0 + H / 2), (t, W + 2 * t, H))
        box("bin_back", ((L + t) / 2, 0, z0 + H / 2), (t, W + 2 * t, H))
        box("bin_left", (0, (W + t) / 2, z0 + H / 2), (L, t, H))
        box("bin_right", (0, -(W + t) / 2, z0 + H / 2), (L, t, H))
        inside_c, inside_s = (0, 0, z0 + H / 2), (L, W, H)
        params = {"L": L, "W": W, "H": H, "floor_z": z0}
    else:
        kind = "shelf"
        D, W = _u(rng, 0.25, 0.35), _u(rng, 0.5, 0.8)  # depth, width
        x0 += 0.1
        z0 = _u(rng, 0.0, 0.15)  # the lowest board's top
        gaps = [_u(rng, 0.22, 0.32) for _ in range(int(rng.integers(2, 4)))]
        tops = np.concatenate([[z0], z0 + np.cumsum(gaps)])
        Htot = float(tops[-1] - z0)
        for k, zt in enumerate(tops):
            box(f"board_{k}", (0, 0, zt - t / 2), (D, W, t))
        box("shelf_back", ((D + t) / 2, 0, z0 + Htot / 2), (t, W + 2 * t, Htot + t))
        box("shelf_left", (0, (W + t) / 2, z0 + Htot / 2), (D, t, Htot + t))
        box("shelf_right", (0, -(W + t) / 2, z0 + Htot / 2), (D, t, Htot + t))
        # close: the hand in the lower compartment(s), up to the second board
        inside_c = (0, 0, z0 + gaps[0] / 2)
        inside_s = (D, W, gaps[0])
        params = {"D": D, "W": W, "boards_top_z": tops.tolist()}
    c = np.array([x0, y0, 0.0]) + R @ np.asarray(inside_c, float)
    return "panda", w, {"kind": "enclosure", "shape": kind, "yaw": yaw, "board_m": t,
                        **params, "frames": None, "hand": ["panda_hand_tcp"],
                        "near": {"hand_within_m": 0.10,
                                 "inside": {"center": c.tolist(), "size": list(inside_s),
                                            "rotation": R.tolist()}}}


def _box_surface(rng, center, size, n):
    """``n`` points uniform on the surface of an axis-aligned box."""
    size = np.asarray(size, float)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]) * 2
    face = rng.choice(3, n, p=areas / areas.sum())
    p = rng.uniform(-0.5, 0.5, (n, 3)) * size
    p[np.arange(n), face] = np.where(rng.uniform(size=n) < 0.5, -0.5, 0.5) * size[face]
    return np.asarray(center, float) + p


def wall_cloud(rng):
    """A UR5 over a floor beside a wall near its elbow, with a 450-point cloud on clutter."""
    w = difik.World()
    side = 1.0 if rng.uniform() < 0.5 else -1.0
    yaw = _u(rng, -0.35, 0.35)
    dist = _u(rng, 0.30, 0.45)  # the wall's face from the base axis
    th = 0.05
    n = np.array([-np.sin(yaw), np.cos(yaw), 0.0]) * side  # from the base toward the wall
    c = n * (dist + th / 2) + np.array([0.0, 0.0, 0.45])
    R = _yaw(yaw)
    w.add_box("wall", center=c, size=(1.8, th, 1.4), rotation=R)
    floor = _u(rng, -0.05, 0.0)
    w.add_halfspace("floor", normal=(0, 0, 1), offset=floor)
    # clutter on the side away from the wall, in front of the robot
    k = int(rng.integers(1, 4))
    sizes = [rng.uniform(0.08, 0.25, 3) for _ in range(k)]
    centers = []
    for s in sizes:
        ang = np.arctan2(-n[1], -n[0]) + _u(rng, -0.9, 0.9)  # away from the wall
        r = _u(rng, 0.35, 0.6)
        centers.append(np.array([r * np.cos(ang), r * np.sin(ang), floor + s[2] / 2 +
                                 _u(rng, 0.0, 0.3)]))
    areas = np.array([s[0] * s[1] + s[1] * s[2] + s[0] * s[2] for s in sizes])
    counts = np.diff(np.round(np.concatenate([[0], np.cumsum(areas) / areas.sum()]) * 450)
                     ).astype(int)
    pts = np.concatenate([_box_surface(rng, cc, s, m) for cc, s, m in zip(centers, sizes,
                                                                           counts)])
    radius = _u(rng, 0.008, 0.02)
    w.add_points("cloud", pts, radius=radius)
    return "ur5", w, {"kind": "wall_cloud", "wall_side": side, "wall_yaw": yaw,
                      "wall_distance_m": dist, "floor_z": floor, "clutter_boxes": k,
                      "cloud_points": int(len(pts)), "cloud_radius_m": radius,
                      "frames": None, "hand": ["tool0"], "near": {"hand_within_m": 0.10}}


def _segment_distance(p0, p1, x):
    d = p1 - p0
    L2 = float(d @ d)
    t = 0.0 if L2 == 0 else np.clip((x - p0) @ d / L2, 0, 1)
    return float(np.linalg.norm(x - (p0 + t * d)))


def second_robot(rng):
    """A Panda facing a second arm that stands still in a random configuration, modelled as
    capsules along its links (radius drawn), a ball on its hand, a box for its base."""
    other = "ur5" if rng.uniform() < 0.5 else "panda"
    arm = difik.load(other)
    w = difik.World()
    ang = _u(rng, -0.6, 0.6)
    dist = _u(rng, 0.75, 1.0) if other == "ur5" else _u(rng, 0.85, 1.1)
    base = np.array([dist * np.cos(ang), dist * np.sin(ang), 0.0])
    yaw = ang + np.pi + _u(rng, -0.5, 0.5)  # roughly facing the Panda
    R = _yaw(yaw)
    radius = _u(rng, 0.05, 0.08)
    seed = int(rng.integers(2 ** 31))
    g = torch.Generator().manual_seed(seed)
    for _ in range(1000):  # a configuration that stays above the floor and off the Panda's base
        q = arm.sample(1, g)[0]
        P = arm.fk(q, frame=arm.link_names)[:, :3, 3].numpy() @ R.T + base
        keep = [P[0]]
        for p in P[1:]:
            if np.linalg.norm(p - keep[-1]) > 0.01:
                keep.append(p)
        P = np.array(keep)
        column = [_segment_distance(P[i], P[i + 1], np.array([0, 0, z]))
                  for i in range(len(P) - 1) for z in np.linspace(0, 0.45, 10)]
        if P[:, 2].min() > 0.05 and min(column) > radius + 0.25:
            break
    for i in range(len(P) - 1):
        w.add_capsule(f"link_{i}", p0=P[i], p1=P[i + 1], radius=radius)
    w.add_sphere("hand", center=P[-1], radius=radius + _u(rng, 0.0, 0.03))
    w.add_box("base", center=base + np.array([0, 0, 0.05]), size=(0.2, 0.2, 0.1), rotation=R)
    return "panda", w, {"kind": "second_robot", "other": other, "other_base": base.tolist(),
                        "other_yaw": yaw, "other_q": q.tolist(), "capsule_radius_m": radius,
                        "capsules": len(P) - 1, "frames": None, "hand": ["panda_hand_tcp"],
                        "near": {"hand_within_m": 0.10}}


def baxter_arms(rng):
    """Baxter on its own: targets for both grippers, self-collision only; close targets with
    the two arms within ``arms_within_m`` (coal) of each other."""
    robot = difik.load("baxter")
    links = robot.collision.links
    left = [link for link in links if link.startswith(("left_", "l_gripper"))]
    right = [link for link in links if link.startswith(("right_", "r_gripper"))]
    within = _u(rng, 0.08, 0.12)
    return "baxter", difik.World(), {
        "kind": "baxter_arms", "frames": ["left_gripper", "right_gripper"],
        "hand": ["left_gripper", "right_gripper"],
        "near": {"arms_within_m": within}, "arms": [left, right]}


SCENES = {"table": table, "enclosure": enclosure, "wall_cloud": wall_cloud,
          "second_robot": second_robot, "baxter_arms": baxter_arms}


# --------------------------------------------------------------------------------------------
# Targets
# --------------------------------------------------------------------------------------------


def _inside(x, box):
    R = np.asarray(box.get("rotation", np.eye(3)), float)
    local = (x - np.asarray(box["center"], float)) @ R
    return (np.abs(local) <= np.asarray(box["size"], float) / 2).all(-1)


def draw_targets(robot, world, desc, ref, n, gen, near_share=0.5, batch=512, rounds=400):
    """Configurations ``q (n, dof)`` that coal (``ref``) finds clear of the world and of
    itself, the first ``n_near`` of them close (``desc["near"]``), and whether each is close.
    Random samples in the limits (``gen``), a cheap FK test first, coal on the candidates."""
    near = desc["near"]
    hand = desc["hand"]
    want_near = int(round(n * near_share))
    got_near, got_other = [], []
    arms = desc.get("arms")
    chain_l = chain_r = None
    if arms is not None:  # the origins of each arm's links, for the cheap test
        chain_l = [f for f in arms[0] if f in robot.frames]
        chain_r = [f for f in arms[1] if f in robot.frames]
    for _ in range(rounds):
        if len(got_near) >= want_near and len(got_other) >= n - want_near:
            break
        q = robot.sample(batch, gen)
        if arms is not None:
            Pl = robot.fk(q, frame=chain_l)[..., :3, 3].numpy()
            Pr = robot.fk(q, frame=chain_r)[..., :3, 3].numpy()
            gap = np.linalg.norm(Pl[:, :, None] - Pr[:, None], axis=-1).min((1, 2))
            cand = gap < 0.35
        else:
            P = robot.fk(q, frame=hand)[..., :3, 3].numpy().reshape(batch, -1, 3)
            d = world.signed_distance_numpy(P.reshape(-1, 3)).min(1).reshape(batch, -1).min(1)
            cand = (d > 0) & (d < near["hand_within_m"])
            if "inside" in near:
                cand &= _inside(P[:, 0], near["inside"])
        for i in np.nonzero(cand)[0]:
            if len(got_near) >= want_near:
                break
            qi = q[i:i + 1].numpy()
            if arms is not None:
                if ref.self_distance(qi, between=arms)[0] >= near["arms_within_m"]:
                    continue
            if ref.clear(qi)[0]:
                got_near.append(q[i])
        for i in np.nonzero(~cand)[0]:
            if len(got_other) >= n - want_near:
                break
            if ref.clear(q[i:i + 1].numpy())[0]:
                got_other.append(q[i])
    # too few close ones in the rounds: fill up with others
    got_other = got_other[:n - len(got_near)]
    while len(got_near) + len(got_other) < n:
        q = robot.sample(batch, gen)
        for i in range(batch):
            if len(got_near) + len(got_other) >= n:
                break
            if ref.clear(q[i:i + 1].numpy())[0]:
                got_other.append(q[i])
    q = torch.stack(got_near + got_other)
    is_near = np.zeros(n, bool)
    is_near[:len(got_near)] = True
    return q, is_near


def fk_targets(robot, q, desc):
    """The pose targets of ``q``: ``(n, 4, 4)``, or ``{frame: (n, 4, 4)}`` for several frames."""
    frames = desc["frames"]
    if frames is None:
        return robot.fk(q)
    return {f: robot.fk(q, frame=f) for f in frames}


def target_row(T, i):
    """Target ``i`` of ``fk_targets``'s answer (one call's target)."""
    return {f: v[i] for f, v in T.items()} if isinstance(T, dict) else T[i]
