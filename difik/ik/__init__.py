"""Inverse kinematics: batched numerical IK (collision-aware on request), the tracker for control
loops, IK along a whole path, and the CasADi/IPOPT baseline."""

from .result import IKResult, evaluate
from .casadi import CasadiOptions, build_casadi_ik, solve_casadi
from .problem import IKOptions
from .solve import solve
from .tracker import Tracker, TrackerOptions
from .path import PathOptions, PathResult, solve_path
from .support import Support
