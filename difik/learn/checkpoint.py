"""Checkpoints of the learned models: architecture + weights + the robot they belong to.

A checkpoint is a ``torch.save`` of plain data (read back with ``weights_only=True``, so loading
never runs code from the file)::

    {"format": "difik.learn", "version": 1, "kind": "fk" | "ik", "config": {...},
     "state_dict": {...}, "robot": {"name": ..., "fingerprint": ..., "dof": ...},
     "dtype": "float32"}

``load_model(path, robot)`` refuses a checkpoint made for another robot (another
``Robot.fingerprint``: other kinematics or limits) and any file that is not a complete checkpoint,
with a :class:`difik.CheckpointError` that says which. ``load_model(path)`` loads the robot the
checkpoint names: when :func:`save` knew the robot (an IK net's attached one, or ``robot=``),
``"robot"`` also holds its ``source`` (the URDF file, the URDF text, ``ee`` and ``base``), else
the name alone is tried with ``difik.load``; only a robot whose fingerprint matches is taken.
"""

from __future__ import annotations

import os

import torch

from ..errors import CheckpointError, InputTypeError
from .models import FKNet, IKNet

FORMAT = "difik.learn"
VERSION = 1
_CLASSES = {"fk": FKNet, "ik": IKNet}


def _robot_source(robot) -> dict | None:
    """What rebuilds ``robot`` with ``difik.load`` (plain data), or None for an MJCF robot or a
    floating one (their own loaders: the checkpoint then names the robot only)."""
    if getattr(robot, "source_format", "urdf") != "urdf" or getattr(robot, "floating", False):
        return None
    return {"path": robot.urdf_path, "urdf": robot.urdf,
            "ee": robot.ee if robot.is_chain else None, "base": robot.base}


def save(model, path, extra: dict | None = None, robot=None) -> None:
    """Write ``model`` (an :class:`FKNet` or :class:`IKNet`) to ``path``.

    ``extra``: more plain entries stored beside the model (``difik train`` keeps its optimiser
    state there, under ``"train_state"``); :func:`load_model` ignores them. ``robot``: the
    :class:`difik.Robot` it was trained for (default: an IK net's attached robot); its source
    (URDF file, text, ``ee``, ``base``) is stored so that ``load_model(path)`` rebuilds it. The
    file is written to a temporary name and renamed, so a reader never sees half a checkpoint.
    """
    if not isinstance(model, (FKNet, IKNet)):
        raise InputTypeError(f"save() takes an FKNet or IKNet, got {type(model).__name__}")
    dtype = next(model.parameters()).dtype
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    info = {"name": model.robot_name, "fingerprint": model.fingerprint, "dof": model.dof}
    robot = getattr(model, "robot", None) if robot is None else robot
    if robot is not None and getattr(robot, "fingerprint", None) == model.fingerprint:
        source = _robot_source(robot)
        if source is not None:
            info["source"] = source
    ckpt = dict(extra or {})
    ckpt.update({"format": FORMAT, "version": VERSION, "kind": model.kind,
                 "config": model.config, "state_dict": state, "robot": info,
                 "dtype": str(dtype).replace("torch.", "")})
    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def _error(path, message, **fields) -> CheckpointError:
    err = CheckpointError(f"{os.fspath(path)}: {message}")
    err.path = os.fspath(path)
    for k, v in fields.items():
        setattr(err, k, v)
    return err


def load_checkpoint_dict(path, robot) -> dict:
    """The checked content of a checkpoint for ``robot`` (the dict :func:`save` wrote); raises
    as :func:`load_model`. ``robot=None``: not checked against a robot (:func:`checkpoint_robot`
    finds it)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any failure to read is the file's fault
        raise _error(path, f"not a readable difik checkpoint ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise _error(path, "not a difik.learn checkpoint (no 'format': 'difik.learn' entry)")
    if ckpt.get("version") != VERSION:
        raise _error(path, f"checkpoint version {ckpt.get('version')!r}; this difik reads "
                           f"version {VERSION}")
    missing = [k for k in ("kind", "config", "state_dict", "robot", "dtype") if k not in ckpt]
    if missing:
        raise _error(path, f"incomplete checkpoint: missing {', '.join(missing)}")
    info = ckpt["robot"]
    if not isinstance(info, dict) or "fingerprint" not in info:
        raise _error(path, "incomplete checkpoint: no robot fingerprint")
    if robot is not None and info["fingerprint"] != robot.fingerprint:
        expected = {"name": robot.name, "fingerprint": robot.fingerprint, "dof": robot.dof}
        raise _error(
            path, f"trained for robot {info.get('name')!r} (fingerprint {info['fingerprint']}, "
                  f"dof {info.get('dof')}), not for robot {robot.name!r} (fingerprint "
                  f"{robot.fingerprint}, dof {robot.dof}): the kinematics or limits differ",
            expected=expected, found=dict(info))
    if ckpt["kind"] not in _CLASSES:
        raise _error(path, f"unknown model kind {ckpt['kind']!r}; expected one of "
                           f"{', '.join(_CLASSES)}")
    return ckpt


def checkpoint_robot(path, ckpt: dict):
    """The robot a checked checkpoint names, rebuilt with ``difik.load``: from its stored source
    (the URDF file when it is still there, else the stored URDF text, with the stored ``ee`` and
    ``base``), else from its name; the first whose fingerprint is the checkpoint's. Raises
    CheckpointError when none is."""
    from ..errors import DifikError  # noqa: PLC0415
    from ..load import load  # noqa: PLC0415

    info = ckpt["robot"]
    name, want = info.get("name"), info["fingerprint"]
    src = info.get("source") if isinstance(info.get("source"), dict) else {}
    kw = {"ee": src.get("ee"), "base": src.get("base")}
    tries = []
    if isinstance(src.get("path"), str) and os.path.isfile(src["path"]):
        tries.append((src["path"], kw, f"the URDF file {src['path']}"))
    if isinstance(src.get("urdf"), str):
        tries.append((src["urdf"], kw, "the URDF text stored in the checkpoint"))
    if isinstance(name, str):
        tries.append((name, {}, f"difik.load({name!r})"))
    seen = []
    for source, kwargs, what in tries:
        try:
            robot = load(source, **kwargs)
        except DifikError as exc:
            seen.append(f"{what}: {type(exc).__name__}")
            continue
        if robot.fingerprint == want:
            return robot
        seen.append(f"{what}: fingerprint {robot.fingerprint}")
    raise _error(path, f"trained for robot {name!r} (fingerprint {want}, dof {info.get('dof')}), "
                       f"which could not be rebuilt ({'; '.join(seen) or 'no source stored'}): "
                       f"pass robot= the robot it was trained for",
                 found=dict(info))


def load_model(path, robot=None, device=None):
    """Read a checkpoint written by :func:`save`, for ``robot``.

    Args:
        path: the checkpoint file.
        robot: the :class:`difik.Robot` it was trained for; None: the robot the checkpoint
            names (:func:`checkpoint_robot`: its stored URDF file or text, or ``difik.load`` of
            its name, float64 on the CPU), checked by fingerprint like a given one.
        device: where to put the model (default: the robot's).

    Returns the :class:`FKNet` or :class:`IKNet` in eval mode, in its saved dtype, on ``device``
    (default: the robot's); an IK net gets ``robot`` attached.

    Raises:
        CheckpointError (ValueError): the file is not a difik checkpoint (corrupt, truncated,
            another format, a missing field), or it was trained for another robot (the message
            names both robots and fingerprints; the error has ``path``, ``expected`` and
            ``found`` fields), or (``robot=None``) its robot cannot be rebuilt.
        FileNotFoundError: no file at ``path``.
    """
    path = os.fspath(path)
    ckpt = load_checkpoint_dict(path, robot)
    if robot is None:
        robot = checkpoint_robot(path, ckpt)
    cls = _CLASSES[ckpt["kind"]]
    dtype = {"float32": torch.float32, "float64": torch.float64}.get(ckpt["dtype"])
    if dtype is None:
        raise _error(path, f"unknown dtype {ckpt['dtype']!r}")
    try:
        model = cls(**ckpt["config"])
        model.load_state_dict(ckpt["state_dict"])
    except Exception as exc:
        raise _error(path, f"the architecture and weights do not fit together "
                           f"({type(exc).__name__}: {str(exc)[:300]})") from exc
    model = model.to(dtype=dtype, device=robot.device if device is None else device).eval()
    if isinstance(model, IKNet):
        model.attach(robot if device is None else robot.to(device=device))
    return model
