"""The learned models shipped with difik: ``pretrained("panda")``, ``pretrained("ur5")``,
``pretrained("so101")`` (position targets) and ``pretrained(name, kind="fk")``
(:func:`available` lists them).

The checkpoints live in ``difik/learn/checkpoints/`` (package data), next to ``MODELS.md`` and
``figures.json``: the command that produced each one and the held-out figures it reaches. Each
carries its robot's fingerprint, so loading it for other kinematics raises
:class:`difik.CheckpointError`.
"""

from __future__ import annotations

import os

from ..errors import InvalidArgumentError

#: ``(robot name, kind) -> file name`` of the shipped checkpoints.
PRETRAINED = {("panda", "ik"): "panda_ik.pt", ("panda", "fk"): "panda_fk.pt",
              ("ur5", "ik"): "ur5_ik.pt", ("ur5", "fk"): "ur5_fk.pt",
              ("so101", "ik"): "so101_ik.pt", ("so101", "fk"): "so101_fk.pt"}

CHECKPOINT_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "checkpoints")


def available() -> list[tuple[str, str]]:
    """The ``(robot name, kind)`` pairs :func:`pretrained` can load."""
    return sorted(PRETRAINED)


def pretrained_path(name: str, kind: str = "ik") -> str:
    """The file of the shipped checkpoint for ``(name, kind)``; raises like :func:`pretrained`."""
    if kind not in ("ik", "fk"):
        raise InvalidArgumentError(f"kind must be 'ik' or 'fk', got {kind!r}")
    key = (str(name), kind)
    if key not in PRETRAINED:
        have = ", ".join(f"{n} (kind={k!r})" for n, k in available())
        raise InvalidArgumentError(f"no pretrained {kind} model for {name!r}; the shipped models "
                                   f"are: {have}")
    return os.path.join(CHECKPOINT_DIR, PRETRAINED[key])


def pretrained(name: str, kind: str = "ik", robot=None, device=None):
    """The shipped model for robot ``name``: an :class:`difik.learn.IKNet` (``kind="ik"``, with
    its built-in Gauss-Newton steps and the robot attached) or an :class:`difik.learn.FKNet`
    (``kind="fk"``), in eval mode.

    Args:
        name: a robot name with a shipped model (:func:`available`).
        kind: ``"ik"`` or ``"fk"``.
        robot: the :class:`difik.Robot` to use (default ``difik.load(name)``); one with other
            kinematics or limits raises :class:`difik.CheckpointError`.
        device: where to put the model (default: the robot's).

    Raises:
        InvalidArgumentError: no shipped model for ``(name, kind)`` (the message lists those
            there are).
        CheckpointError: ``robot`` is not the robot the model was trained for.
    """
    path = pretrained_path(name, kind)
    if robot is None:
        from ..load import load  # noqa: PLC0415

        robot = load(name)
    from .checkpoint import load_model  # noqa: PLC0415

    return load_model(path, robot, device=device)
