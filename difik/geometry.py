"""Pose errors, rotation helpers and IK-target validation.

Errors follow difik's conventions: position error = Euclidean distance [m]; rotation error = the
angle of ``R_target^T R`` [rad], computed as ``atan2(|axis part|, (trace - 1) / 2)``, which is
accurate near 0 and near pi, unlike ``acos`` of the trace (whose float error near 0 is ~sqrt(eps)).
"""

from __future__ import annotations

import numpy as np
import torch

from .errors import InputTypeError, InvalidTargetError, ShapeError

#: Largest ``max |R^T R - I|`` accepted for a target rotation, and the bottom row's tolerance.
ORTHONORMAL_TOL = 1e-5


def skew(v: torch.Tensor) -> torch.Tensor:
    """``(*batch, 3)`` -> ``(*batch, 3, 3)`` cross-product matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*v.shape[:-1], 3, 3)


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Angle [rad] of rotation matrices ``(*batch, 3, 3)``, stable over [0, pi]."""
    s = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], -1).norm(dim=-1)
    c = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0
    return torch.atan2(s, c)


def rotation_error(R_target: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Angle of ``R_target^T R`` [rad]: ``(*batch, 3, 3)`` x2 -> ``(*batch,)``."""
    return rotation_angle(R_target.transpose(-1, -2) @ R)


def log_so3(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``(*batch, 3)`` of ``R (*batch, 3, 3)`` (axis * angle), stable near 0 and pi."""
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                       R[..., 1, 0] - R[..., 0, 1]], -1)
    s = vee.norm(dim=-1)
    c = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0
    theta = torch.atan2(s, c)
    # theta / (2 sin theta) = theta / s; its limit at 0 is 1/2 (series: 1/2 + theta^2/12).
    small = s < 1e-7
    scale = torch.where(small, 0.5 + theta * theta / 12.0, theta / torch.where(small, 1.0, s))
    w = vee * scale[..., None]
    # Near pi the antisymmetric part vanishes: take the axis from the symmetric part instead.
    near_pi = c < -2.0 + 1e-6
    if bool(near_pi.any()):
        # R = I + sin(t) K + (1 - cos t) K^2 with K^2 = a a^T - I, so the symmetric part gives
        # a a^T = (S - cos(t) I) / (1 - cos t); its column with the largest diagonal is ~ a.
        cos_t = (c * 0.5)[..., None, None]
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        S = (R + R.transpose(-1, -2)) * 0.5
        aa = (S - cos_t * eye) / (1.0 - cos_t).clamp_min(1e-12)
        k = torch.argmax(torch.diagonal(aa, dim1=-2, dim2=-1), dim=-1)
        col = torch.gather(aa, -1, k[..., None, None].expand(*R.shape[:-2], 3, 1)).squeeze(-1)
        axis = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        # The sign of the axis: agree with the (small) antisymmetric part.
        sign = torch.where((axis * vee).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        w = torch.where(near_pi[..., None], axis * sign * theta[..., None], w)
    return w


def pose_errors(T_target: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pos_err [m], rot_err [rad])``, each ``(*batch,)``, between poses ``(*batch, 4, 4)``."""
    pos = (T[..., :3, 3] - T_target[..., :3, 3]).norm(dim=-1)
    return pos, rotation_error(T_target[..., :3, :3], T[..., :3, :3])


def _first_bad(mask: torch.Tensor, batch: tuple) -> tuple:
    """The batch index (a tuple) of the first True entry of ``mask (*batch)``."""
    flat = int(mask.reshape(-1).nonzero()[0, 0])
    return tuple(int(i) for i in torch.unravel_index(torch.tensor(flat), batch)) if batch else ()


def as_target(target, dtype: torch.dtype, device, name: str = "target", kind: str | None = None):
    """Validate an IK target and return ``(tensor, kind)``.

    ``kind`` is ``"pose"`` for ``(*batch, 4, 4)`` homogeneous transforms or ``"position"`` for
    ``(*batch, 3)`` points. A ``(..., 3, 3)`` tensor is ambiguous (rotation matrices, which are
    not IK targets, or rows of positions) and is refused unless ``kind="position"`` is given.

    Raises:
        ShapeError: other shapes, a shape that does not match the stated ``kind``, or an
            ambiguous ``(..., 3, 3)`` target without ``kind``.
        InvalidTargetError: NaN/inf (the message names the first bad batch index), a rotation
            that is not orthonormal to ``ORTHONORMAL_TOL`` (or is a reflection), or a bottom row
            that is not ``[0, 0, 0, 1]``.
        InvalidArgumentError: ``kind`` not None, "pose" or "position".
        InputTypeError: a target that is not real numeric, or a float16/bfloat16 one (not
            supported: use float32 or float64).
    """
    from .errors import InvalidArgumentError

    if kind not in (None, "pose", "position"):
        raise InvalidArgumentError(f"kind must be None, 'pose' or 'position', got {kind!r}")
    if not isinstance(target, torch.Tensor):
        try:
            target = torch.as_tensor(target)
        except Exception as exc:
            raise InputTypeError(f"{name} must be a numeric tensor or array, "
                                 f"got {type(target).__name__}") from exc
    if target.dtype == torch.bool or target.is_complex() or not (
            target.is_floating_point() or target.dtype in (torch.int32, torch.int64)):
        raise InputTypeError(f"{name} must be real numeric, got dtype {target.dtype}")
    if target.dtype in (torch.float16, torch.bfloat16):
        # Their rounding (relative 5e-4 and 4e-3) leaves a rotation far outside ORTHONORMAL_TOL:
        # name the dtype rather than call the user's rotation "not orthonormal".
        raise InputTypeError(
            f"{name} has dtype {target.dtype}: float16 and bfloat16 targets are not supported "
            f"(their rounding, 5e-4 and 4e-3 relative, leaves a rotation far from orthonormal "
            f"at {ORTHONORMAL_TOL:g}); pass float32 or float64 targets, e.g. {name}.double() "
            f"(the robot computes in {dtype})")
    t = target.to(dtype=dtype, device=device)
    shape = tuple(t.shape)
    is_pose = t.dim() >= 2 and shape[-2:] == (4, 4)
    is_pos = t.dim() >= 1 and shape[-1] == 3
    if kind is None:
        if t.dim() >= 2 and shape[-2:] == (3, 3):
            raise ShapeError(name, shape,
                             "an unambiguous target: a (..., 3, 3) tensor could be rotation "
                             "matrices or rows of 3 positions; pass kind='position' for "
                             "positions, or (..., 4, 4) poses (rotations alone are not targets)")
        if is_pose:
            kind = "pose"
        elif is_pos:
            kind = "position"
        else:
            raise ShapeError(name, shape, "(*batch, 4, 4) poses or (*batch, 3) positions")
    elif kind == "pose" and not is_pose:
        raise ShapeError(name, shape, "(*batch, 4, 4) poses (kind='pose')")
    elif kind == "position" and not is_pos:
        raise ShapeError(name, shape, "(*batch, 3) positions (kind='position')")
    batch = shape[:-2] if kind == "pose" else shape[:-1]
    finite = torch.isfinite(t)
    if not bool(finite.all()):
        bad = ~finite.reshape(*batch, -1).all(-1)
        raise InvalidTargetError(f"{name} contains NaN or inf at batch index "
                                 f"{_first_bad(bad, batch)} ({int(bad.sum())} of "
                                 f"{max(bad.numel(), 1)} targets); every target must be finite")
    if kind == "pose":
        R = t[..., :3, :3].detach().double()  # checks only: keep no graph (and no warning)
        eye = torch.eye(3, dtype=torch.float64, device=R.device)
        dev = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2))
        det = torch.linalg.det(R)
        bottom = t[..., 3, :].detach().double() - torch.tensor([0.0, 0.0, 0.0, 1.0],
                                                               dtype=torch.float64, device=R.device)
        if dev.numel() and float(dev.max()) > ORTHONORMAL_TOL:
            raise InvalidTargetError(
                f"{name} rotation is not orthonormal: max |R^T R - I| = {float(dev.max()):.2e} > "
                f"{ORTHONORMAL_TOL:g} (first at batch index "
                f"{_first_bad(dev > ORTHONORMAL_TOL, batch)})")
        if det.numel() and float(det.min()) < 0:
            raise InvalidTargetError(f"{name} rotation has determinant < 0 (a reflection) at "
                                     f"batch index {_first_bad(det < 0, batch)}")
        if bottom.numel() and float(bottom.abs().max()) > ORTHONORMAL_TOL:
            raise InvalidTargetError(f"{name} bottom row must be [0, 0, 0, 1]")
    return t, kind


def nearest_turn(q, q_ref, lo, hi):
    """``q`` moved, element by element, by the multiple of 2 pi that brings it closest to
    ``q_ref`` while staying inside ``[lo, hi]`` (the distance is separable and convex in the
    multiple, so the clamped rounding is the optimum). For revolute angles, in which FK is 2
    pi-periodic: it changes no pose."""
    two_pi = 2.0 * np.pi
    k = np.round((q_ref - q) / two_pi)
    k = np.clip(k, np.ceil((lo - q) / two_pi - 1e-12), np.floor((hi - q) / two_pi + 1e-12))
    return q + two_pi * k
