"""difik's exceptions.

Every error raised for bad user input is one of these. Each subclasses the built-in exception a
caller would expect (``ValueError``, ``KeyError``, ``FileNotFoundError``, ``TypeError``), so
``except ValueError`` keeps working, and keeps the offending data as fields.
"""

from __future__ import annotations

from typing import Sequence


class DifikError(Exception):
    """Base class of every difik exception."""


class UnknownRobotError(DifikError, KeyError):
    """A robot name that is neither bundled, nor from example-robot-data, nor a file."""

    def __init__(self, name: str, known: Sequence[str]):
        self.name = name
        self.known = tuple(known)
        super().__init__(
            f"unknown robot {name!r}: not a file path, not URDF text, and not one of the known "
            f"robots: {', '.join(self.known)}"
        )

    def __str__(self) -> str:  # KeyError would quote the message
        return self.args[0]


class RobotFileNotFoundError(DifikError, FileNotFoundError):
    """A URDF (or MJCF: ``what="MJCF file"``) path that does not exist; ``hint`` is appended."""

    def __init__(self, path: str, what: str = "URDF file", hint: str = ""):
        self.path = path
        super().__init__(f"{what} not found: {path}{hint}")

    def __str__(self) -> str:
        return self.args[0]


class URDFParseError(DifikError, ValueError):
    """URDF text that could not be parsed."""


class MJCFError(URDFParseError):
    """An MJCF that MuJoCo cannot compile (MuJoCo's message and the file), or whose structure
    difik cannot represent (several free joints, a free joint below another body). A
    ``URDFParseError`` (and ``ValueError``), so ``except URDFParseError`` catches any robot file
    that does not load."""


class UnsupportedJointError(DifikError, ValueError):
    """A joint type on the chain that difik does not support (floating, planar)."""

    def __init__(self, joint: str, joint_type: str, detail: str | None = None):
        self.joint = joint
        self.joint_type = joint_type
        super().__init__(
            f"joint {joint!r} has type {joint_type!r}; " + (detail or (
                "difik supports revolute, continuous, prismatic and fixed joints on the chain"))
        )


class UnknownLinkError(DifikError, KeyError):
    """An end-effector, base or frame link that is not in the robot (or not on a valid chain);
    ``candidates`` lists the valid names, the closest first where they were ranked."""

    def __init__(self, link: str, candidates: Sequence[str], what: str = "link"):
        self.link = link
        self.candidates = tuple(candidates)
        super().__init__(
            f"unknown {what} {link!r}; choose one of: {', '.join(self.candidates)}"
        )

    def __str__(self) -> str:
        return self.args[0]


class AmbiguousEndEffectorError(DifikError, ValueError):
    """A tree with several leaves asked for "the" end effector (``fk(q)`` without ``frame=``)."""

    def __init__(self, candidates: Sequence[str], frames: Sequence[str] = ()):
        self.candidates = tuple(candidates)
        self.frames = tuple(frames)
        super().__init__(
            "the robot is a tree with several leaf links, so there is no default end effector; "
            "pass frame= a frame or a list of frames (or load the chain with difik.load(..., "
            "ee=...)); its leaves: " + ", ".join(self.candidates)
            + (f"; every frame: {', '.join(self.frames)}" if self.frames else "")
        )


class ShapeError(DifikError, ValueError):
    """An input tensor with the wrong shape."""

    def __init__(self, name: str, got: tuple, expected: str):
        self.name = name
        self.got = tuple(got)
        self.expected = expected
        super().__init__(f"{name} has shape {self.got}; expected {expected}")


class CollisionFileNotFoundError(DifikError, FileNotFoundError):
    """A file the collision model needs (a link's mesh, an SRDF) that cannot be found;
    ``tried`` lists where it was looked for."""

    def __init__(self, what: str, path: str, tried: Sequence[str] = (), hint: str = ""):
        self.what = what
        self.path = path
        self.tried = tuple(tried)
        where = f" (looked in: {', '.join(self.tried)})" if self.tried else ""
        super().__init__(f"{what} not found: {path}{where}{hint}")

    def __str__(self) -> str:
        return self.args[0]


class MissingCollisionGeometryError(DifikError, ValueError):
    """A collision query (``world=``, ``self_collision=True``) on a robot whose links have no
    collision geometry to check; ``links`` are the links that would have to carry it."""

    def __init__(self, message: str, links: Sequence[str] = ()):
        self.links = tuple(links)
        super().__init__(message)


class InputTypeError(DifikError, TypeError):
    """An input that is not numeric (or not convertible to a tensor)."""


class InvalidArgumentError(DifikError, ValueError):
    """An argument outside its valid range (e.g. ``sample(n)`` with n < 1)."""


class InvalidTargetError(DifikError, ValueError):
    """An IK target that is not finite or whose rotation is not orthonormal."""


class CheckpointError(DifikError, ValueError):
    """A checkpoint file that is corrupt or belongs to another robot."""


class MissingExtraError(DifikError, ImportError):
    """An optional dependency that is not installed; the message names the pip command."""

    def __init__(self, extra: str, module: str | None, command: str):
        self.extra = extra
        self.module = module
        self.command = command
        super().__init__(f"the {extra!r} extra is needed here (module {module!r} is missing); "
                         f"install it with: {command}")


class PortInUseError(DifikError, OSError):
    """A server port that another process already listens on."""

    def __init__(self, host: str, port: int, free_port: int | None):
        self.host = host
        self.port = port
        self.free_port = free_port
        hint = f"; port {free_port} is free: try --port {free_port}" if free_port else ""
        super().__init__(f"port {port} on {host} is already in use{hint}")

    def __str__(self) -> str:  # OSError would format (errno, strerror)
        return self.args[0]
