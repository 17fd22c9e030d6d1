"""The learned IK as the seed of the numerical IK.

``refine(robot, model, target)`` is ``difik.ik.solve(robot, target, q0=model(target))``.
"""

from __future__ import annotations

import time

import torch


def refine(robot, model, target, all_hypotheses: bool = False, num_seeds: int = 0,
           **options):
    """Solve IK for ``target`` from ``model``'s answer: a :class:`difik.ik.IKResult`.

    Args:
        robot: the :class:`difik.Robot` (the solve runs in its dtype, on its device).
        model: an :class:`IKNet` for that robot.
        target: ``(*batch, 4, 4)`` poses or ``(*batch, 3)`` positions, of the model's kind.
        all_hypotheses: seed with every one of the model's K hypotheses (``(*batch, K, dof)``)
            instead of only the best.
        num_seeds: random seeds run beside the network's (default 0: the network's only; stalled
            rows are still re-seeded at random when ``restarts`` is on, so a bad guess costs time,
            not success).
        **options: other :class:`difik.ik.IKOptions` fields (``pos_tol``, ``max_iterations``...).

    ``time_s`` of the result includes the network's inference; ``extra["network_time_s"]`` is that
    part alone.
    """
    from .. import ik  # noqa: PLC0415 (the learned models do not need the solver to import)

    t0 = time.perf_counter()
    with torch.no_grad():
        q0 = model.hypotheses(target) if all_hypotheses else model(target)
    q0 = q0.to(dtype=robot.dtype, device=robot.device)
    t_net = time.perf_counter() - t0
    result = ik.solve(robot, target, q0=q0, num_seeds=num_seeds, **options)
    result.time_s += t_net
    result.extra["network_time_s"] = t_net
    return result
