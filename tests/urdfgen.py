"""Random URDFs for the agreement tests: every joint type, rpy offsets, non-unit axes, fixed joints
inside the chain, and a side branch off the chain."""

from __future__ import annotations

import numpy as np


def random_urdf(seed: int, n_movable: int = 6, with_branch: bool = True) -> str:
    rng = np.random.default_rng(seed)
    lines = [f'<robot name="random_{seed}">', '  <link name="base"/>']
    parent = "base"
    k = 0
    types = ["revolute", "continuous", "prismatic"]
    n_fixed = 0
    i = 0
    branch_at = int(rng.integers(1, n_movable)) if with_branch else -1
    while k < n_movable:
        i += 1
        if rng.random() < 0.25:
            jtype = "fixed"
            n_fixed += 1
        else:
            jtype = types[int(rng.integers(0, 3))] if k > 0 else "revolute"
            k += 1
        child = f"link{i}"
        xyz = rng.uniform(-0.3, 0.3, 3)
        rpy = rng.uniform(-np.pi, np.pi, 3)
        axis = rng.normal(size=3) * rng.uniform(0.3, 3.0)  # not unit length
        if rng.random() < 0.3:  # a coordinate axis, sometimes negative
            axis = np.zeros(3)
            axis[int(rng.integers(0, 3))] = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 2)
        lines.append(f'  <link name="{child}"/>')
        lines.append(f'  <joint name="j{i}" type="{jtype}">')
        lines.append(f'    <parent link="{parent}"/><child link="{child}"/>')
        lines.append('    <origin xyz="%r %r %r" rpy="%r %r %r"/>' % (*map(float, xyz), *map(float, rpy)))
        if jtype != "fixed":
            lines.append('    <axis xyz="%r %r %r"/>' % tuple(map(float, axis)))
        if jtype in ("revolute", "prismatic"):
            lo = -float(rng.uniform(0.5, 3.0))
            hi = float(rng.uniform(0.5, 3.0))
            if jtype == "prismatic":
                lo, hi = lo / 5, hi / 5
            lines.append(f'    <limit lower="{lo!r}" upper="{hi!r}" effort="1" velocity="1"/>')
        lines.append('  </joint>')
        if k == branch_at and with_branch:
            # a side branch: two links hanging off this link, with a movable joint
            lines.append(f'  <link name="side{i}"/><joint name="side_j{i}" type="revolute">'
                         f'<parent link="{child}"/><child link="side{i}"/>'
                         '<origin xyz="0.1 0 0" rpy="0 0.3 0"/><axis xyz="0 1 0"/>'
                         '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>')
            branch_at = -1
        parent = child
    lines.append('  <link name="tool"/>')
    lines.append(f'  <joint name="tool_joint" type="fixed"><parent link="{parent}"/><child link="tool"/>'
                 '<origin xyz="0.05 0.02 0.1" rpy="0.1 -0.2 0.3"/></joint>')
    lines.append("</robot>")
    return "\n".join(lines)


def random_tree(seed: int, n_links: int = 14) -> str:
    """A random kinematic tree: every joint type, branches anywhere, fixed joints mid-tree,
    non-unit axes, rpy offsets, and mimic joints (multipliers, offsets, a mimic of a mimic)."""
    rng = np.random.default_rng(1000 + seed)
    lines = [f'<robot name="tree_{seed}">', '  <link name="root"/>']
    links = ["root"]
    movable = []
    for i in range(1, n_links + 1):
        parent = links[int(rng.integers(0, len(links)))]
        child = f"l{i}"
        r = rng.random()
        jtype = "fixed" if r < 0.2 else ("prismatic" if r < 0.35 else
                                          ("continuous" if r < 0.45 else "revolute"))
        xyz = rng.uniform(-0.3, 0.3, 3)
        rpy = rng.uniform(-np.pi, np.pi, 3)
        axis = rng.normal(size=3) * rng.uniform(0.3, 3.0)
        lines.append(f'  <link name="{child}"/>')
        lines.append(f'  <joint name="j{i}" type="{jtype}">')
        lines.append(f'    <parent link="{parent}"/><child link="{child}"/>')
        lines.append('    <origin xyz="%r %r %r" rpy="%r %r %r"/>' % (*map(float, xyz), *map(float, rpy)))
        if jtype != "fixed":
            lines.append('    <axis xyz="%r %r %r"/>' % tuple(map(float, axis)))
            if movable and rng.random() < 0.3:
                master = movable[int(rng.integers(0, len(movable)))]
                a = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 2.0))
                b = float(rng.uniform(-0.3, 0.3))
                lines.append(f'    <mimic joint="{master}" multiplier="{a!r}" offset="{b!r}"/>')
            movable.append(f"j{i}")
        if jtype in ("revolute", "prismatic"):
            lo, hi = -float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.5, 2.0))
            if jtype == "prismatic":
                lo, hi = lo / 5, hi / 5
            lines.append(f'    <limit lower="{lo!r}" upper="{hi!r}" effort="1" velocity="1"/>')
        lines.append('  </joint>')
        links.append(child)
    lines.append("</robot>")
    return "\n".join(lines)
