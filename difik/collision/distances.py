"""Signed distances of the checked pairs, batched and differentiable (torch), and the least of
them, optionally measured again on the convex hulls near contact (:mod:`difik.collision.cpu`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import InputTypeError, InvalidArgumentError
from ..world import World
from . import cpu
from .model import CollisionModel, _check_pairs, check_request
from .pairs import self_pairs


# --------------------------------------------------------------------------------------------
# Distances
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Distances:
    """Signed distances [m] of the checked pairs (negative: penetration).

    Attributes:
        values: ``(*batch, P)``: self pairs first (``(link_a, link_b)``), then world pairs
            (``(link, obstacle)``, obstacle by obstacle).
        pairs: the ``P`` names.
        is_world: ``(P,)`` bool, True for ``(link, obstacle)`` pairs.
    """

    values: torch.Tensor
    pairs: list
    is_world: torch.Tensor

    @property
    def min(self) -> torch.Tensor:
        """``(*batch,)`` the smallest distance (+inf when no pair is checked)."""
        if self.values.shape[-1] == 0:
            return self.values.new_full(self.values.shape[:-1], math.inf)
        return self.values.amin(-1)

    @property
    def closest(self) -> torch.Tensor:
        """``(*batch,)`` index into ``pairs`` of the closest pair (-1 when none is checked)."""
        if self.values.shape[-1] == 0:
            return torch.full(self.values.shape[:-1], -1, dtype=torch.long,
                              device=self.values.device)
        return self.values.argmin(-1)

    @property
    def closest_pair(self):
        """The closest pair's names: one tuple for a single configuration, else a list over the
        flattened batch."""
        idx = self.closest.reshape(-1).tolist()
        names = [self.pairs[i] if i >= 0 else None for i in idx]
        return names[0] if self.values.dim() == 1 else names

    def __getitem__(self, pair) -> torch.Tensor:
        """``(*batch,)`` the distance of one named pair (either order for a self pair)."""
        for k, p in enumerate(self.pairs):
            if tuple(pair) == p or (not bool(self.is_world[k]) and tuple(pair)[::-1] == p):
                return self.values[..., k]
        raise InvalidArgumentError(f"pair {tuple(pair)!r} is not checked; the pairs are: "
                                   f"{', '.join(map(str, self.pairs[:50]))}")


def distances(robot, q, world: World | None = None, self_collision=True,
              include_fixed_links: bool = False, model: CollisionModel | None = None
              ) -> Distances:
    """Signed distance of every checked pair, batched and differentiable.

    Args:
        robot: a :class:`difik.Robot` (its ``robot.collision`` spheres).
        q: ``(*batch, dof)`` configurations.
        world: obstacles (:class:`difik.World`) or None.
        self_collision: True for the robot's pairs (:func:`pairs`), False for none, or a list of
            ``(link_a, link_b)`` pairs.
        include_fixed_links: check the links no coordinate moves against the world too.
        model: the spheres (default ``robot.collision``; another :class:`CollisionModel` of
            the robot, e.g. with other ``max_spheres``).

    Returns:
        :class:`Distances`: ``values (*batch, P)`` [m], ``pairs``, ``min``, ``closest``.
    """
    if getattr(robot, "floating", False):
        return _floating_distances(robot, q, world, self_collision, model)
    if model is None:
        model = robot.collision
    elif not isinstance(model, CollisionModel) or model.robot.fingerprint != robot.fingerprint:
        raise InputTypeError("model must be a difik.collision.CollisionModel of this robot")
    q = robot.as_q(q)
    if world is not None and not isinstance(world, World):
        raise InputTypeError(f"world must be a difik.World or None, got {type(world).__name__}")
    check_request(robot, world, self_collision, include_fixed_links=include_fixed_links,
                  model=model)
    X = model.sphere_positions(q)
    return _pair_values(robot, model, q, X, X, world, self_collision, include_fixed_links)


def _pair_values(robot, model, q, X, Xw, world, self_collision, include_fixed_links):
    """The :class:`Distances` of sphere centres ``X (*batch, S, 3)`` (the self pairs') and
    ``Xw`` (the same centres in the world's frame, for the world pairs)."""
    if self_collision is True:
        self_p = tuple(self_pairs(robot, model=model).pairs)
    elif self_collision is False or self_collision is None:
        self_p = ()
    else:
        self_p = tuple(_check_pairs(model, self_collision))
    values, names = [], []
    if self_p:
        values.append(model._self_values(X, self_p))
        names += list(self_p)
    n_self = len(names)
    if world is not None and len(world):
        v, wn = model._world_values(Xw, world, include_fixed_links)
        values.append(v)
        names += wn
    if values:
        vals = torch.cat(values, -1) if len(values) > 1 else values[0]
    else:
        vals = q.new_zeros(*q.shape[:-1], 0)
    is_world = torch.zeros(len(names), dtype=torch.bool, device=q.device)
    is_world[n_self:] = True
    return Distances(vals, names, is_world)


def _floating_distances(robot, q, world, self_collision, model):
    """:func:`distances` of a floating robot: the fixed-base robot's spheres (``robot.fixed``,
    in the base frame) posed by the base pose of each ``q``; the self pairs' distances are the
    fixed robot's (rigid motion keeps them), the world's are those of the posed spheres, every
    link checked (the base moves them all): the fixed robot's distances with the world moved
    into its base frame."""
    fixed = robot.fixed
    if model is None:
        model = fixed.collision
    elif not isinstance(model, CollisionModel) or model.robot.fingerprint != fixed.fingerprint:
        raise InputTypeError("model must be a difik.collision.CollisionModel of robot.fixed "
                             "(the floating robot's links in its base frame)")
    q = robot.as_q(q)
    if world is not None and not isinstance(world, World):
        raise InputTypeError(f"world must be a difik.World or None, got {type(world).__name__}")
    check_request(fixed, world, self_collision, include_fixed_links=True, model=model)
    p, R, qj = robot.split(q)
    X = model.sphere_positions(qj)  # (*batch, S, 3) in the base frame
    Xw = X if world is None or not len(world) else (
        p[..., None, :] + (R[..., None, :, :] @ X[..., None])[..., 0])  # posed by the base
    return _pair_values(fixed, model, q, X, Xw, world, self_collision, True)


def min_distance(robot, q, world: World | None = None, self_collision=True,
                 include_fixed_links: bool = False, model: CollisionModel | None = None,
                 hulls_below: float | None = None) -> torch.Tensor:
    """``(*batch,)`` the smallest signed distance [m] over the checked pairs (negative:
    penetration; +inf when nothing is checked), differentiable in ``q``. Arguments as
    :func:`distances`, and:

    Args:
        hulls_below: a distance [m]: the link pairs (and link-obstacle pairs) that the spheres
            put closer than this are measured again by coal on the convex hulls of their
            collision elements (:mod:`difik.narrow`), and take the larger of the two values,
            still a lower bound of the meshes' own distance and far tighter near contact
            (point clouds keep their spheres). ``difik.ik.solve(..., margin=m)`` reports
            ``min_distance`` with ``hulls_below=m``. Not differentiable: ``q`` must not require
            grad; the robot's own pairs and model only (``model=None``,
            ``include_fixed_links=False``).
    """
    if hulls_below is None:
        return distances(robot, q, world=world, self_collision=self_collision,
                         include_fixed_links=include_fixed_links, model=model).min
    below = float(hulls_below)
    if not math.isfinite(below):
        raise InvalidArgumentError(f"hulls_below must be a finite distance [m], got "
                                   f"{hulls_below!r}")
    if model is not None or include_fixed_links:
        raise InvalidArgumentError("hulls_below= takes the robot's own collision model and "
                                   "pairs (model=None, include_fixed_links=False)")
    q = robot.as_q(q)
    if q.requires_grad and torch.is_grad_enabled():
        raise InvalidArgumentError("hulls_below= is not differentiable: pass a q that does "
                                   "not require grad (or leave hulls_below=None)")
    if getattr(robot, "floating", False):  # the lifted robot, its base frame the world's
        from ..floating import lifted, to_chart

        z = torch.zeros(3, dtype=q.dtype, device=q.device)
        q = to_chart(z, torch.eye(3, dtype=q.dtype, device=q.device), q)
        robot = lifted(robot)
    if world is not None and not isinstance(world, World):
        raise InputTypeError(f"world must be a difik.World, got {type(world).__name__}")
    check_request(robot, world, self_collision)
    kin = cpu._kinematics(robot)
    pairs = cpu._pair_set(robot, world, bool(self_collision))
    nar = cpu._narrow(robot, kin, pairs)
    q_np = q.detach().reshape(-1, robot.dof).cpu().double().numpy()
    d = cpu._measure(pairs, nar, kin, below)(q_np)
    return torch.as_tensor(d, dtype=robot.dtype, device=robot.device).reshape(q.shape[:-1])


def distance_function(robot, world, self_collision: bool):
    """``q (R, dof) -> (R, P)`` the signed distances of the checked pairs (differentiable), and
    the pair names; raises when nothing is checked."""
    def fn(q):
        return distances(robot, q, world=world, self_collision=self_collision).values

    return fn
