"""Where every link of a robot sits: links that are frames are posed by FK; the others (a
finger on a 7-dof chain, a link above the base, another branch of a chain robot) are held where
their joints' zero, clamped into the limits, puts them, rigid on their nearest ancestor among
``robot.frames``. Also the rigid groups (links no coordinate moves relative to each other) and
the groups joined by one joint, from the URDF (an MJCF robot's come from MuJoCo's bodies:
:mod:`difik.mjcf_collision`; :mod:`difik.collision` picks). Used by the collision model and the
centre of mass."""

from __future__ import annotations

import math

import numpy as np

from .shapes import Placement
from .urdf import _mimic_of, origin_matrix, parse_urdf, root_link

__all__ = ["Placement", "group_ids", "placements", "rigid_groups"]


def _joint_motion(j, value: float) -> np.ndarray:
    T = np.eye(4)
    axis = np.asarray(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=np.float64)
    axis = axis / max(np.linalg.norm(axis), 1e-300)
    if j.type in ("revolute", "continuous"):
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(value) * K + (1 - math.cos(value)) * K @ K
    elif j.type == "prismatic":
        T[:3, 3] = value * axis
    return T


def _reference_value(j, values: dict) -> float:
    """0 clamped into the joint's limits; a mimic joint follows its master's value."""
    m = _mimic_of(j)
    if m is not None and m[0] in values:
        return m[1] * values[m[0]] + m[2]
    if j.type not in ("revolute", "prismatic"):  # fixed, continuous (and floating, planar)
        return 0.0
    lim = j.limit
    lo = getattr(lim, "lower", None) if lim is not None else None
    hi = getattr(lim, "upper", None) if lim is not None else None
    v = 0.0
    if lo is not None and hi is not None and lo <= hi and not (lo == 0 and hi == 0):
        v = min(max(v, float(lo)), float(hi))
    return v


def placements(robot) -> dict[str, Placement]:
    """Every URDF link's :class:`Placement` (links not among ``robot.frames`` held at their
    joints' zero, clamped into the limits; an MJCF robot's bodies:
    :func:`difik.mjcf_collision.placements`)."""
    model = parse_urdf(robot.urdf)
    parent_joint = {j.child: j for j in model.joints}
    children: dict[str, list] = {}
    for j in model.joints:
        children.setdefault(j.parent, []).append(j)
    # T_root_link at the reference values, depth first (masters of mimic joints may come later:
    # two passes settle them)
    values: dict[str, float] = {}
    for _ in range(2):
        T_root = {}
        stack = [(root_link(model), np.eye(4))]
        while stack:
            link, T = stack.pop()
            T_root[link] = T
            for j in children.get(link, []):
                v = _reference_value(j, values)
                values[j.name] = v
                stack.append((j.child, T @ origin_matrix(j.origin) @ _joint_motion(j, v)))
    frames = set(robot.frames)
    t = robot.tree
    moving_frame = {f: int(t.frame_joint[i]) >= 0 for i, f in enumerate(t.frame_names)}
    out = {}
    for link in T_root:
        a = link
        while a not in frames and a in parent_joint:
            a = parent_joint[a].parent
        if a not in frames:  # above the base, or in another branch: rigid with the base
            a = robot.base
        T = np.linalg.inv(T_root[a]) @ T_root[link]
        out[link] = Placement(a, T, moving_frame[a])
    return out


def rigid_groups(robot) -> dict[str, int]:
    """Links that no coordinate moves relative to each other share a group id: joined by fixed
    joints, or by joints that are not coordinates of ``robot`` (nor mimic joints of them)."""
    model = parse_urdf(robot.urdf)
    moving = set(robot.tree.joint_names)
    return group_ids([link.name for link in model.links],
                     [(j.child, j.parent) for j in model.joints if j.name not in moving])


def group_ids(nodes, joins) -> dict:
    """``{node: group id}`` of the classes that the ``(a, b)`` pairs of ``joins`` join (union
    find), ids numbered in the order of ``nodes``."""
    group = {n: n for n in nodes}

    def find(a):
        while group[a] != a:
            group[a] = group[group[a]]
            a = group[a]
        return a

    for a, b in joins:
        group[find(a)] = find(b)
    ids: dict = {}
    return {n: ids.setdefault(find(n), len(ids)) for n in nodes}


def _adjacent_groups(robot, groups) -> set[tuple[int, int]]:
    model = parse_urdf(robot.urdf)
    out = set()
    for j in model.joints:
        a, b = groups[j.parent], groups[j.child]
        if a != b:
            out.add((min(a, b), max(a, b)))
    return out
