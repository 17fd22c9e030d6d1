"""Neural FK and IK models trained against the kinematic chain.

- :func:`train_fk`: an MLP forward kinematics (sin/cos joint encoding, 6D rotation head), from
  ``robot.fk`` samples, optionally Jacobian-supervised (Sobolev).
- :func:`train_ik`: an MLP inverse kinematics trained *through* the differentiable ``robot.fk``
  (self-supervised), outputs inside the joint limits, optionally with several hypotheses.
- :func:`evaluate_fk`, :func:`evaluate_ik` and the error helpers in :mod:`difik.learn.metrics`.
- :func:`save`, :func:`load_model`: checkpoints tied to the robot's fingerprint.
- :func:`refine`: the network's answer as the seed of ``difik.ik.solve``.
- :func:`fit`: training on a time budget with fresh samples (single process or DDP), what
  ``difik train ik|fk ROBOT --minutes M`` runs; :func:`held_out_report` its final figures.
- :func:`pretrained`: the models shipped with difik (``pretrained("panda")``,
  ``pretrained("panda", kind="fk")``).

Shapes and units follow :mod:`difik.robot`.
"""

from .budget import EVAL_SEED, FitConfig, fit, held_out_report, lr_factor
from .checkpoint import load_model, save
from .data import FKData, fk_data, ik_targets, sample_configurations, split_indices
from .metrics import (
    FKMetrics,
    IKMetrics,
    evaluate_fk,
    evaluate_ik,
    hypothesis_report,
    jacobian_errors,
    model_jacobian,
    position_errors,
)
from .models import (
    ACTIVATIONS,
    FKNet,
    IKNet,
    JointEncoding,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)
from .pretrained import pretrained
from .refine import refine
from .train import FKConfig, History, IKConfig, train_fk, train_ik

__all__ = [
    "ACTIVATIONS",
    "EVAL_SEED",
    "FKConfig",
    "FKData",
    "FKMetrics",
    "FKNet",
    "FitConfig",
    "History",
    "IKConfig",
    "IKMetrics",
    "IKNet",
    "JointEncoding",
    "evaluate_fk",
    "evaluate_ik",
    "fit",
    "fk_data",
    "held_out_report",
    "hypothesis_report",
    "ik_targets",
    "jacobian_errors",
    "load_model",
    "lr_factor",
    "matrix_to_rotation_6d",
    "model_jacobian",
    "position_errors",
    "pretrained",
    "refine",
    "rotation_6d_to_matrix",
    "sample_configurations",
    "save",
    "split_indices",
    "train_fk",
    "train_ik",
]
