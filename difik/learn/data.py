"""Data for the learned models, sampled from the robot's own chain.

Everything is seeded (a ``torch.Generator`` per call), so the same seed gives the same data on
every run and device; a dataset "drawn with another seed" is the same call with another ``seed``.
Labels are computed by the robot in its own dtype (float64 by default: exact) and then cast to the
training dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import InvalidArgumentError


def generator(seed: int) -> torch.Generator:
    """A CPU generator seeded with ``seed`` (``Robot.sample`` draws on the CPU)."""
    return torch.Generator().manual_seed(int(seed))


def sample_configurations(robot, n: int, seed: int = 0) -> torch.Tensor:
    """``(n, dof)`` configurations uniform inside the limits, reproducible from ``seed``."""
    return robot.sample(n, generator=generator(seed))


@dataclass
class FKData:
    """Configurations and their end-effector labels.

    Attributes:
        q: ``(N, dof)`` [rad or m].
        position: ``(N, 3)`` end-effector position [m] (noisy when ``noise_std > 0``).
        rotation: ``(N, 3, 3)`` end-effector rotation.
        jacobian: ``(N, 6, dof)`` the chain's Jacobian (difik convention), or None.
    """

    q: torch.Tensor
    position: torch.Tensor
    rotation: torch.Tensor
    jacobian: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.q.shape[0]

    def subset(self, idx: torch.Tensor) -> "FKData":
        return FKData(self.q[idx], self.position[idx], self.rotation[idx],
                      None if self.jacobian is None else self.jacobian[idx])

    def to(self, dtype=None, device=None) -> "FKData":
        def mv(t):
            return None if t is None else t.to(dtype=dtype, device=device)

        return FKData(mv(self.q), mv(self.position), mv(self.rotation), mv(self.jacobian))


def fk_data(robot, n: int, seed: int = 0, jacobian: bool = False, noise_std: float = 0.0,
            chunk: int = 65536) -> FKData:
    """``n`` configurations drawn with ``seed`` and their FK (and Jacobian) labels.

    Args:
        noise_std: [m] standard deviation of Gaussian noise added to the *positions* (the
            robustness study of training on noisy measurements); rotations and Jacobians stay
            exact. The noise is drawn from its own generator (``seed + 1``).
    """
    if noise_std < 0:
        raise InvalidArgumentError(f"noise_std must be >= 0 [m], got {noise_std}")
    q = sample_configurations(robot, n, seed)
    Ts, Js = [], []
    with torch.no_grad():
        for s in range(0, n, chunk):
            if jacobian:
                T, J = robot.fk_and_jacobian(q[s:s + chunk])
                Js.append(J)
            else:
                T = robot.fk(q[s:s + chunk])
            Ts.append(T)
    T = torch.cat(Ts)
    pos = T[:, :3, 3].clone()
    if noise_std > 0:
        noise = torch.randn(pos.shape, generator=generator(seed + 1), dtype=torch.float64)
        pos = pos + (noise_std * noise).to(dtype=pos.dtype, device=pos.device)
    return FKData(q, pos, T[:, :3, :3].clone(), torch.cat(Js) if jacobian else None)


def ik_targets(robot, n: int, seed: int = 0, target: str = "pose") -> torch.Tensor:
    """Reachable IK targets: FK of ``n`` configurations drawn with ``seed``.

    Returns ``(n, 4, 4)`` poses (``target="pose"``) or ``(n, 3)`` positions (``"position"``).
    """
    if target not in ("pose", "position"):
        raise InvalidArgumentError(f"target must be 'pose' or 'position', got {target!r}")
    with torch.no_grad():
        T = robot.fk(sample_configurations(robot, n, seed))
    return T if target == "pose" else T[:, :3, 3].clone()


def split_indices(n: int, val_fraction: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A random ``(train_idx, val_idx)`` split of ``range(n)``; ``val_fraction`` in [0, 1)."""
    if not 0.0 <= val_fraction < 1.0:
        raise InvalidArgumentError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = torch.randperm(n, generator=generator(seed))
    n_val = int(round(n * val_fraction))
    if n - n_val < 1:
        raise InvalidArgumentError(f"{n} samples leave nothing to train on at "
                                   f"val_fraction={val_fraction}")
    return perm[n_val:], perm[:n_val]


def position_normalisation(p: torch.Tensor, rel_tol: float = 1e-9):
    """``(offset (3,), scale (3,), axes)`` of positions ``(N, 3)`` [m]: the mean, the std per
    coordinate, and the coordinates that vary (a planar arm's constant z is left out; its scale
    is set to 1)."""
    p = p.detach().double().cpu()
    offset = p.mean(0)
    std = p.std(0) if p.shape[0] > 1 else torch.zeros(3, dtype=p.dtype)
    size = float(std.max()) if std.numel() else 0.0
    axes = [i for i in range(3) if float(std[i]) > rel_tol * max(size, 1e-12) and
            float(std[i]) > 1e-12]
    if not axes:
        raise InvalidArgumentError("the end-effector positions do not vary: nothing to learn")
    scale = torch.where(torch.tensor([i in axes for i in range(3)]), std, torch.ones(3,
                        dtype=std.dtype))
    return offset.tolist(), scale.tolist(), axes
