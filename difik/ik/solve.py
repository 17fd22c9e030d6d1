"""``difik.ik.solve``: the one entry point of numerical IK. It picks the path: a floating robot
through its lifted fixed-base robot (:mod:`difik.ik.floating`), a collision-aware solve
(``world=``, ``self_collision=True``) through :mod:`difik.ik.clearance`, everything else
through the plain solve of :mod:`difik.ik.numerical`."""

from __future__ import annotations

import time

import torch

from . import clearance, floating, numerical, support
from .problem import IKOptions
from .result import IKResult


def solve(robot, target, q0=None, q_ref=None, options: IKOptions | None = None,
          generator: torch.Generator | None = None, *, kind: str | None = None,
          rotation="full", weights: dict | None = None, world=None, self_collision: bool = False,
          margin: float = 0.0, **overrides) -> IKResult:
    """Numerical IK with joint limits: ``target (*batch, 4, 4) | (*batch, 3) | {frame: ...}`` ->
    IKResult.

    Args:
        robot: a :class:`difik.Robot`; the solve runs in its dtype and on its device (the lean
            loop for small batches and the modes below runs in float64 numpy on the CPU).
        target: end-effector poses ``T_base_ee (*batch, 4, 4)``, or positions ``(*batch, 3)`` [m]
            for position-only IK, or several frames at once: a dict ``{frame: pose (*batch, 4, 4)
            or position (*batch, 3)}`` (names from ``robot.frames``; success needs every frame).
            A single target gives unbatched results.
        q0: optional initial guesses ``(*batch, dof)`` or ``(*batch, seeds, dof)``. With ``q0``
            its seeds run alone for ``warm_iterations`` iterations; random seeds
            (``num_seeds``, restarts) join only a target still open after them.
        q_ref: optional reference posture ``(dof,)`` or ``(*batch, dof)``: among the solutions,
            the answer is a local minimiser of ``1/2 |q - q_ref|^2`` (a null-space step once the
            tolerances are met, gain ``ref_gain``; it costs no accuracy). Without ``q0``,
            ``q_ref`` clamped into the limits is the first seed (as ``q0``). Joints whose
            range spans more than a turn (UR5: +-2 pi) take the 2 pi copy nearest ``q_ref``
            inside their limits. Tracking a trajectory:
            ``solve(robot, T_k, q0=q_prev, q_ref=q_prev)`` per step.
        options: :class:`IKOptions` (defaults: 1e-5 m, 1e-4 rad, 4 seeds, ...).
        generator: a CPU ``torch.Generator`` for the random seeds (reproducible results).
            None: torch's global generator, so ``torch.manual_seed(s)`` before a call makes its
            answer reproducible too (a passed generator's answers do not depend on it).
        kind: "pose" or "position": how to read the target; needed for a ``(..., 3, 3)`` tensor
            (rows of positions), which is refused as ambiguous otherwise. A dict per frame for
            several frames.
        rotation: "full" (the pose within both tolerances) or "best_effort": the position is the
            primary task and the rotation error is minimised in the freedom left (a prioritised
            null-space step); ``success`` then means ``pos_err <= pos_tol`` inside the limits
            and ``rot_err`` reports the rotation error that remains. A dict ``{frame: ...}``
            for several frames.
        weights: several frames only: ``{frame: weight}`` (default 1) scaling that frame's error
            rows (only matters when not every frame can be reached).
        world: a :class:`difik.World` of obstacles in the base frame: answers keep every link
            (but those no coordinate moves) at least ``margin`` from them
            (:mod:`difik.ik.clearance`).
        self_collision: keep the robot's self-collision pairs (:func:`difik.collision.pairs`)
            at least ``margin`` apart too.
        margin: the clearance [m] (>= 0) that ``success`` requires with ``world`` or
            ``self_collision``, measured on the robot's conservative sphere model.
        **overrides: fields of :class:`IKOptions` to override, e.g. ``pos_tol=1e-4``.

    Returns:
        :class:`IKResult` with ``q (*batch, dof)`` inside the limits, ``success``, ``pos_err``
        [m], ``rot_err`` [rad] recomputed by FK of the returned ``q`` (``(*batch, F)`` errors for
        several frames, in the dict's order), and ``iterations`` (of the winning seed).
        ``extra`` holds ``loop_iterations`` (of the loop; the SX loop looks at its rows after
        blocks of iterations and counts whole blocks), ``evaluations`` (FK + Jacobian
        rows computed), ``seeds_used`` ``(*batch)`` (seeds tried per target, restarts included)
        and ``path`` ("lean" or "batched"). With ``world`` or ``self_collision``,
        ``min_distance (*batch,)`` [m] is the returned ``q``'s least clearance and ``success``
        requires it to be ``>= margin``.

    Raises:
        ShapeError, InvalidTargetError, InputTypeError: see :func:`build_problem` (a NaN/inf
        target raises, naming its batch index; no row is solved);
        InvalidArgumentError: a bad option, NaN/inf in ``q0``/``q_ref``, a bad ``rotation``.

    Cost of the first call: the first solve on a robot compiles its CasADi SX loop and builds
    its seed table (65536 configurations), about 0.3 s for a Panda (more on a busy CPU); both
    are cached on the robot, so later calls take ~0.15 ms per pose. A new robot object
    (``difik.load`` again, ``robot.to(...)``) or new tolerances, damping or target layout
    compile again: warm up with one call before timing or before a control loop starts.
    """
    if isinstance(target, dict) and support.COM_SUPPORT in target:
        target = support.checked(target)
    if getattr(robot, "floating", False):  # the solvers see a fixed-base lifted robot
        return floating.solve(solve, robot, target, q0, q_ref, options, generator, kind=kind,
                              rotation=rotation, weights=weights, world=world,
                              self_collision=self_collision, margin=margin, **overrides)
    if isinstance(target, dict) and support.COM_SUPPORT in target:
        pos_tol = overrides.get("pos_tol", (options or IKOptions()).pos_tol)
        return support.solve(solve, robot, target, q0, q_ref, pos_tol, options=options,
                             generator=generator, kind=kind, rotation=rotation, weights=weights,
                             world=world, self_collision=self_collision, margin=margin,
                             **overrides)
    if world is None and not self_collision:
        return numerical.solve(robot, target, q0, q_ref, options, generator, kind=kind,
                               rotation=rotation, weights=weights, margin=margin, **overrides)
    t_start = time.perf_counter()
    opt = numerical.solve_options(options, overrides, generator, q0, q_ref)
    return clearance.solve(robot, target, q0, q_ref, opt, generator, kind=kind,
                           rotation=rotation, weights=weights, world=world,
                           self_collision=self_collision, margin=margin, t_start=t_start)
