"""The self-collision pairs: every pair of links with geometry, minus adjacent ones, the
SRDF's (or MuJoCo's filters), the pairs proven out of reach and those always in contact
(:mod:`difik.collision` describes each)."""

from __future__ import annotations

import hashlib
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import mjcf_collision
from ..errors import CollisionFileNotFoundError, InputTypeError, InvalidArgumentError
from ..urdf import resolve_mesh_path
from .model import (PAIR_REACH, PAIR_SAMPLES, PAIR_SEED, CollisionModel, _adjacent_groups,
                    _urdf_path, rigid_groups)


# --------------------------------------------------------------------------------------------
# SRDF and the self-collision pairs
# --------------------------------------------------------------------------------------------


def parse_srdf(srdf) -> list[tuple[str, str]]:
    """The ``<disable_collisions link1= link2=/>`` pairs of an SRDF, given as a path or as text.

    Raises:
        CollisionFileNotFoundError: a path that does not exist.
        InvalidArgumentError: text that is not SRDF XML.
    """
    text = _srdf_text(srdf)
    try:
        root = ET.fromstring(re.sub(r"^\s*<\?xml[^>]*\?>", "", text, count=1))
    except ET.ParseError as exc:
        raise InvalidArgumentError(f"srdf is not readable SRDF XML ({exc}); pass the path of an "
                                   ".srdf file or its text") from exc
    out = []
    for el in root.iter("disable_collisions"):
        a, b = el.get("link1"), el.get("link2")
        if a and b:
            out.append((a, b))
    return out


def _srdf_text(srdf) -> str:
    if isinstance(srdf, os.PathLike):
        srdf = os.fspath(srdf)
    if not isinstance(srdf, str):
        raise InputTypeError(f"srdf must be a path or SRDF text (str), got {type(srdf).__name__}")
    if srdf.lstrip().startswith("<"):
        return srdf
    p = Path(srdf)
    if not p.is_file():
        raise CollisionFileNotFoundError("SRDF file", srdf)
    return p.read_text(encoding="utf-8", errors="replace")


def find_srdf(robot) -> Path | None:
    """The SRDF of an example-robot-data robot: in the ``srdf/`` folder of its description
    (found from its URDF path, or from its meshes' ``package://`` paths), the file named like the
    URDF (``ur5_robot.urdf`` -> ``ur5.srdf`` too), else the folder's only SRDF. None if none
    fits."""
    path = _urdf_path(robot)
    stems = []
    folders = []
    if path is not None:
        stems.append(path.stem)
        folders += [path.parent, *list(path.parents)[:3]]
    m = re.search(r"<robot[^>]*\bname\s*=\s*[\"']([^\"']*)[\"']", robot.urdf)
    if m:
        stems.append(m.group(1))
    for fname in re.findall(r"filename\s*=\s*[\"'](package://[^\"']+)[\"']", robot.urdf)[:3]:
        p = resolve_mesh_path(fname)
        if p is not None:
            folders += list(p.parents)[:4]
    stems += [s[: -len("_robot")] for s in stems if s.endswith("_robot")]
    for folder in dict.fromkeys(folders):
        d = folder / "srdf"
        if not d.is_dir():
            continue
        files = sorted(d.glob("*.srdf"))
        for s in stems:
            for f in files:
                if f.stem == s:
                    return f
        if len(files) == 1:
            return files[0]
        return None
    return None


#: Arcs the joint nearest the frame where two chains part is cut into by :func:`reach_bounds`
#: (the joints below it are swept whole).
REACH_ARCS = 16


def _swept_balls(tree, j: int, c: np.ndarray, r: np.ndarray, arcs: int = 1
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Balls that contain the balls ``(c, r)`` of joint ``j``'s moving frame swept over the
    joint's whole range, in the frame of its parent (``P_j · Z_j(theta)``, theta in range):
    ``arcs`` balls per ball for a revolute joint, one per piece of its range."""
    a = int(tree.joint_coord[j])
    ends = tree.joint_scale[j] * np.array([tree.lower[a], tree.upper[a]]) + tree.joint_offset[j]
    lo, hi = float(ends.min()), float(ends.max())
    if tree.joint_types[j] == "prismatic":  # the centre slides along z
        c = c.copy()
        c[:, 2] += 0.5 * (lo + hi)
        r = r + 0.5 * (hi - lo)
    else:  # the centre runs on an arc of the circle about the z axis
        span = min(hi - lo, 2 * math.pi)
        arcs = max(1, int(arcs))
        piece = span / arcs
        rho = np.hypot(c[:, 0], c[:, 1])
        if piece < math.pi:  # an arc of angle a lies within rho sin(a / 2) of its chord's middle
            mids = lo + piece * (np.arange(arcs) + 0.5)
            ang = np.arctan2(c[:, 1], c[:, 0])[None] + mids[:, None]  # (arcs, n)
            k = rho * math.cos(0.5 * piece)
            c = np.stack([k * np.cos(ang), k * np.sin(ang),
                          np.broadcast_to(c[:, 2], ang.shape)], -1).reshape(-1, 3)
            r = np.tile(r + rho * math.sin(0.5 * piece), arcs)
        else:  # about the circle's centre
            c = c.copy()
            c[:, :2] = 0.0
            r = r + rho
    P = tree.joint_P[j]
    return c @ P[:3, :3].T + P[:3, 3], r


def _side_balls(tree, model, link, k: int, path: list) -> np.ndarray:
    """``(n, 4)`` balls ``[centre (3), radius]`` in the frame of joint ``path[k - 1]`` (the base
    when ``k == 0``) that contain every sphere of ``link`` at every configuration within the
    limits: each sphere swept over the range of every joint of ``path[k:]``, from the last up
    (:func:`_swept_balls`; rotations and translations keep balls balls), the last of them
    (``path[k]``) in :data:`REACH_ARCS` pieces."""
    f = tree.frame_names.index(model.anchor[link])
    T = tree.frame_offset[f] @ model.placement[link].T_anchor_link
    c = model.centers[link].detach().cpu().double().numpy() @ T[:3, :3].T + T[:3, 3]
    r = model.radii[link].detach().cpu().double().numpy()
    for j in reversed(path[k:]):
        c, r = _swept_balls(tree, j, c, r, REACH_ARCS if j == path[k] else 1)
    return np.concatenate([c, r[:, None]], 1)


def reach_bounds(robot, pairs, model: CollisionModel | None = None) -> np.ndarray:
    """``(len(pairs),)`` a lower bound [m] of each link pair's sphere distance over every
    configuration within the joint limits (``-inf`` where the bound proves nothing).

    Both links are placed in the frame where their chains part (the last movable joint they
    share, or the base), each sphere inside a ball that holds it over the ranges of the joints
    below that frame (:func:`_side_balls`). The bound is the smallest
    gap between the two sides' balls. Since the spheres contain the collision geometry, a pair
    whose bound is above ``r`` is never within ``r`` of touching: a proof, not a sample."""
    model = robot.collision if model is None else model
    tree = robot.tree
    out = np.full(len(pairs), -np.inf)
    paths = {}
    for n, (a, b) in enumerate(pairs):
        for link in (a, b):
            if link not in paths:
                paths[link] = tree.joint_path(tree.frame_names.index(model.anchor[link]))
        pa, pb = paths[a], paths[b]
        k = 0
        while k < min(len(pa), len(pb)) and pa[k] == pb[k]:
            k += 1
        A, B = _side_balls(tree, model, a, k, pa), _side_balls(tree, model, b, k, pb)
        gap = np.linalg.norm(A[:, None, :3] - B[None, :, :3], axis=-1) - A[:, None, 3] - \
            B[None, :, 3]
        out[n] = float(gap.min()) if gap.size else np.inf
    return out


@dataclass(frozen=True)
class SelfPairs:
    """The self-collision pairs and what each filter removed (pairs as ``(link_a, link_b)`` in
    ``model.links`` order).

    Attributes:
        pairs: the pairs checked.
        candidates: every pair of links with geometry.
        adjacent, disabled, out_of_reach, always: the pairs each filter removed, in that order:
            rigid or adjacent; the SRDF's; proven to stay more than ``reach`` apart at every
            configuration within the limits (:func:`reach_bounds`); in contact in every one of
            ``samples`` random configurations (the SRDF's "Adjacent"/"Default" kind: a pair that
            always touches would fail every answer).
        srdf: the SRDF used (a path, "<text>", or None).
        samples: the random configurations of the always-in-contact filter.
        reach: the clearance [m] ``out_of_reach`` pairs are proven to keep.
        never: pairs of ``pairs`` that no random configuration brought into contact. They stay
            checked (a sample cannot prove two links never meet); the solvers look at them last.
    """

    pairs: list
    candidates: list
    adjacent: list
    disabled: list
    out_of_reach: list
    always: list
    srdf: str | None
    samples: int
    reach: float = 0.0
    never: list = field(default_factory=list)

    @property
    def counts(self) -> dict[str, int]:
        """How many pairs remain after each filter."""
        n = len(self.candidates)
        out = {"all": n}
        for k in ("adjacent", "disabled", "out_of_reach", "always"):
            n -= len(getattr(self, k))
            out[f"after_{k}"] = n
        return out


_PAIR_CACHE: dict = {}


def self_pairs(robot, srdf=None, samples: int = PAIR_SAMPLES, seed: int = PAIR_SEED,
               model: CollisionModel | None = None) -> SelfPairs:
    """The self-collision pairs of ``robot`` and how they were filtered (module docstring).

    Pairs leave the checked set only for a reason that holds at every configuration: adjacency,
    the SRDF, a proof that they stay more than :data:`PAIR_REACH` apart, or contact in every
    sampled configuration.

    Args:
        srdf: None finds the robot's SRDF (:func:`find_srdf`); False uses none; else a path or
            SRDF text.
        samples: random configurations of the always-in-contact filter (0 skips it).
        seed: their seed.
        model: the collision model (default ``robot.collision``).
    """
    model = robot.collision if model is None else model
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0:
        raise InvalidArgumentError(f"samples must be an int >= 0, got {samples!r}")
    memo = (srdf if srdf is None or srdf is False else str(srdf), samples, seed)
    hit = model._pairs.get(memo)
    if hit is not None:
        return hit
    if srdf is None and getattr(robot, "source_format", "urdf") == "mjcf":
        srdf_used, disabled_raw = "<mjcf>", mjcf_collision.disabled_pairs(robot)
    elif srdf is None:
        found = find_srdf(robot)
        srdf_used, disabled_raw = (str(found), parse_srdf(found)) if found else (None, [])
    elif srdf is False:
        srdf_used, disabled_raw = None, []
    else:
        disabled_raw = parse_srdf(srdf)
        srdf_used = "<text>" if str(srdf).lstrip().startswith("<") else str(srdf)
    h = hashlib.sha256(robot.urdf.encode()).hexdigest()
    key = (robot.fingerprint, h, model.tolerance, model.max_spheres, tuple(disabled_raw),
           samples, seed)
    hit = _PAIR_CACHE.get(key)
    if hit is not None:
        model._pairs[memo] = hit
        return hit

    links = model.links
    groups = rigid_groups(robot)
    adjacent_groups = _adjacent_groups(robot, groups)
    candidates = [(a, b) for i, a in enumerate(links) for b in links[i + 1:]]
    adjacent, rest = [], []
    for a, b in candidates:
        ga, gb = groups[a], groups[b]
        if ga == gb or (min(ga, gb), max(ga, gb)) in adjacent_groups:
            adjacent.append((a, b))
        else:
            rest.append((a, b))
    off = {frozenset(p) for p in disabled_raw}
    disabled = [p for p in rest if frozenset(p) in off]
    rest = [p for p in rest if frozenset(p) not in off]
    far = reach_bounds(robot, rest, model) > PAIR_REACH
    out_of_reach = [p for p, f in zip(rest, far) if f]
    rest = [p for p, f in zip(rest, far) if not f]
    never, always = [], []
    if samples > 0 and rest:
        gen = torch.Generator().manual_seed(seed)
        q = robot.sample(samples, generator=gen)
        touch = torch.zeros(len(rest), dtype=torch.long)
        with torch.no_grad():
            for s in range(0, samples, 500):
                d = model._self_values(model.sphere_positions(q[s:s + 500]), tuple(rest))
                touch += (d <= 0).sum(0).cpu()
        always = [p for p, t in zip(rest, touch.tolist()) if t == samples]
        never = [p for p, t in zip(rest, touch.tolist()) if t == 0]
        rest = [p for p in rest if p not in set(always)]
    out = SelfPairs(rest, candidates, adjacent, disabled, out_of_reach, always, srdf_used,
                    samples, PAIR_REACH, never)
    _PAIR_CACHE[key] = model._pairs[memo] = out
    return out


def pairs(robot, srdf=None, samples: int = PAIR_SAMPLES, seed: int = PAIR_SEED
          ) -> list[tuple[str, str]]:
    """The self-collision link pairs checked for ``robot`` (:func:`self_pairs`'s ``pairs``)."""
    return list(self_pairs(robot, srdf=srdf, samples=samples, seed=seed).pairs)
