"""Inverse kinematics: batched numerical IK and the CasADi/IPOPT baseline."""

from .result import IKResult, evaluate
from .casadi import CasadiOptions, build_casadi_ik, solve_casadi
from .numerical import IKOptions, solve
from .tracker import Tracker, TrackerOptions
