"""difik: differentiable kinematics, numerical and learned IK for robot arms, in PyTorch.

The conventions (shapes, Jacobian frame, units) are documented once, in :mod:`difik.robot`.
"""

from . import collision, errors, ik, learn, mjcf, reference
from .errors import (
    AmbiguousEndEffectorError,
    CheckpointError,
    DifikError,
    InputTypeError,
    InvalidArgumentError,
    InvalidTargetError,
    MissingCollisionGeometryError,
    RobotFileNotFoundError,
    ShapeError,
    UnknownLinkError,
    UnknownRobotError,
    UnsupportedJointError,
    URDFParseError,
)
from .load import load
from .robot import Robot
from .urdf import known_names as known_robots
from .world import World

__version__ = "0.2.0"

__all__ = [
    "AmbiguousEndEffectorError",
    "CheckpointError",
    "DifikError",
    "InputTypeError",
    "InvalidArgumentError",
    "InvalidTargetError",
    "MissingCollisionGeometryError",
    "Robot",
    "RobotFileNotFoundError",
    "ShapeError",
    "URDFParseError",
    "UnknownLinkError",
    "UnknownRobotError",
    "UnsupportedJointError",
    "World",
    "collision",
    "errors",
    "ik",
    "learn",
    "known_robots",
    "load",
    "reference",
]
