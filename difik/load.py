"""``difik.load``: picks the loader for a source (a robot name, a URDF path or text, an MJCF, a
pytorch-kinematics chain) and builds the :class:`difik.Robot` (or
:class:`difik.floating.FloatingRobot`) over its description."""

from __future__ import annotations

import numpy as np
import torch

from . import mjcf, pk_chain
from .errors import InputTypeError, InvalidArgumentError
from .floating import make_robot
from .robot import Robot
from .urdf import (build_chain_spec, build_tree_spec, leaves, parse_urdf, resolve_source,
                   root_link, tree_structure)


def load(source, ee: str | None = None, base: str | None = None, dtype: torch.dtype = torch.float64,
         device="cpu", missing_mimic: str = "error", floating: bool | None = None) -> "Robot":
    """Load a robot: a chain from ``base`` to ``ee``, or the whole tree.

    Args:
        source: a bundled robot name (``robots/``, e.g. ``"planar_3link"``), an example-robot-data
            name (``"panda"``, ``"baxter"``, ... see ``difik.known_robots()``), a path to a URDF
            file, or URDF text; or an MJCF (:mod:`difik.mjcf`, extra ``mjcf``): a ``.xml`` file
            whose root is ``<mujoco>``, MJCF text, a ``mujoco.MjModel``, ``"menagerie:NAME"``; or a
            pytorch-kinematics ``Chain`` (the whole tree) or ``SerialChain`` (the chain to its
            last frame), with pytorch-kinematics' own numbers (:mod:`difik.pk_chain`).
        ee: end-effector link: the robot is the chain from ``base`` to it (only its joints are
            coordinates). Default: the named robot's default chain; for a URDF with one leaf,
            the chain to it; else the whole tree (every movable joint but mimic ones), whose
            ``ee`` is None. So a name and its file differ: ``difik.load("panda")`` is the
            7-dof arm to ``panda_hand``, ``difik.load(".../panda.urdf")`` the 8-dof tree with
            both fingers (``ee=None``; ``fk`` then needs ``frame=``); ``repr(robot)`` of a
            tree names its leaves, and ``ee="panda_hand"`` loads the file as the chain.
        base: base link. Default: the root link (or the named robot's).
        dtype: ``torch.float64`` (default, exact) or ``torch.float32``.
        device: where the kinematics run (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``); one
            this machine does not have raises InvalidArgumentError naming those it has.
        missing_mimic: what a ``<mimic joint=...>`` naming a joint that does not exist means:
            an error (``"error"``, the default), or an independent joint (``"independent"``, with
            a warning; one URDF of example-robot-data, ``alex_psyonic_hands.urdf``, needs it).
        floating: True puts the base on a free-flyer root (:class:`difik.floating.FloatingRobot`:
            ``q = [x, y, z, qx, qy, qz, qw, joints]``, Pinocchio's convention); None (default)
            does what the source says (a URDF ``floating`` joint from the root link, or an MJCF
            ``freejoint``, floats; anything else is fixed); False fixes a floating source's base
            at the origin. True on a source whose root already floats is an error.

    Raises:
        UnknownRobotError: a name that is no bundled robot, no example-robot-data robot, no
            file and no URDF text (a ``KeyError``; the message lists the known names).
        RobotFileNotFoundError: a path that does not exist (a ``FileNotFoundError``).
        URDFParseError: a URDF or MJCF that cannot be read (a ``ValueError``).
        UnknownLinkError: an ``ee`` or ``base`` that is not a link of the robot (a ``KeyError``;
            the message lists the links, closest first).
        UnsupportedJointError: a joint difik does not model (a ``ValueError``).
        InvalidArgumentError: a device this machine does not have (a ``ValueError``).
    """
    if floating is not None and not isinstance(floating, bool):
        raise InputTypeError(f"floating must be True, False or None, got {floating!r}")
    if pk_chain.is_pk_chain(source):  # a pytorch-kinematics Chain / SerialChain as it is
        return pk_chain.load(source, ee=ee, base=base, dtype=dtype, device=device,
                             floating=floating)
    if mjcf.is_mjcf_source(source):  # MJCF never reaches the URDF parser
        return mjcf.load(source, ee=ee, base=base, dtype=dtype, device=device, floating=floating)
    src = resolve_source(source)
    model = parse_urdf(src.text)
    base = base if base is not None else src.default_base
    free = floating_root(model)
    if free is not None:
        if floating:
            raise InvalidArgumentError(
                f"{src.name!r} already floats: its joint {free.name!r} (type floating) joins "
                f"{free.child!r} to {free.parent!r}; drop floating=True (or pass floating=False "
                "to fix the base)")
        base = free.child if base is None or base == free.parent else base
        floating = floating is None
    chain_spec = None
    if ee is None and src.default_ee is not None and not src.whole:
        ee = src.default_ee
    if ee is None and not src.whole:
        tree_structure(model)  # clear errors for broken trees before anything else
        lv = leaves(model) if base is None or base == root_link(model) else []
        if len(lv) == 1:  # a single leaf: the chain to it, as before trees existed
            ee = lv[0]
    if ee is not None:
        chain_spec = build_chain_spec(model, base, ee)
        tree = build_tree_spec(model, chain_spec.base, chain_spec.ee,
                               only_joints=set(chain_spec.joint_names), missing_mimic=missing_mimic)
    else:
        tree = build_tree_spec(model, base, src.default_ee, missing_mimic=missing_mimic)
    return make_robot(tree=tree, urdf=src.text, name=src.name, dtype=dtype, device=device,
                      chain_spec=chain_spec, urdf_path=src.path, floating=bool(floating))


def floating_root(model):
    """The URDF's ``floating`` joint when it joins the root link to the rest (a free-flyer
    written in the URDF), else None; a floating joint anywhere else is refused."""
    from .errors import UnsupportedJointError

    free = [j for j in model.joints if j.type == "floating"]
    if not free:
        return None
    root = root_link(model)
    from_root = [j for j in model.joints if j.parent == root]
    if len(free) > 1 or free[0].parent != root or len(from_root) > 1:
        where = ", ".join(f"{j.name!r} ({j.parent} -> {j.child})" for j in free)
        raise UnsupportedJointError(free[0].name, "floating", detail=(
            f"difik floats the root only: one floating joint, the only joint of the root link "
            f"{root!r} (a world link); this URDF has {where}"
            + (f" beside {len(from_root) - 1} other joint(s) of {root!r}"
               if len(from_root) > 1 and free[0].parent == root else "")))
    O = free[0].origin
    if O is not None and (np.any(np.asarray(getattr(O, "xyz", [0, 0, 0]) or [0, 0, 0]) != 0) or
                          np.any(np.asarray(getattr(O, "rpy", [0, 0, 0]) or [0, 0, 0]) != 0)):
        raise UnsupportedJointError(free[0].name, "floating", detail=(
            "a floating joint with a non-identity <origin> is not supported: put the offset into "
            "the child's joints"))
    return free[0]
