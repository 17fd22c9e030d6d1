"""Tracking replays shared by examples/panda.py and examples/so101.py.

A smooth joint trajectory gives end-effector targets; ``difik.ik.solve`` is called once per step
with ``q0 = q_ref = the previous answer`` (the tracking mode), and the joint angles it returns
are plotted against the original ones.
"""

from __future__ import annotations

import math
import os
import time

import torch

import difik
from difik.geometry import skew


def smooth_trajectory(robot, steps: int, seed: int = 0, amplitude: float = 0.6):
    """``(steps, dof)``: three sines per joint (periods 1, 1/2, 1/3 of the whole), centred in the
    joint ranges, inside the limits."""
    g = torch.Generator().manual_seed(seed)
    mid, span = (robot.lower + robot.upper) / 2, (robot.upper - robot.lower) / 2
    t = torch.linspace(0, 1, steps, dtype=torch.float64)[:, None]
    phase = torch.rand(3, robot.dof, generator=g, dtype=torch.float64) * 2 * math.pi
    q = mid + amplitude * span * sum(a * torch.sin(2 * math.pi * f * t + phase[i]) for i, (a, f)
                                     in enumerate(((0.5, 1.0), (0.25, 2.0), (0.12, 3.0))))
    return robot.clamp(q)


def handheld(T: torch.Tensor, seed: int = 0, pos_jitter: float = 0.002,
             rot_jitter: float = 0.05) -> torch.Tensor:
    """Poses ``(steps, 4, 4)`` as a handheld controller (phone, VR) would send them: a slow,
    smooth tremor of ``pos_jitter`` [m] on the position and ``rot_jitter`` [rad] on the
    rotation (a few random sines per axis), so most of them are off what a 5-joint arm reaches."""
    g = torch.Generator().manual_seed(seed)
    n = T.shape[0]
    t = torch.linspace(0, 1, n, dtype=torch.float64)[:, None]

    def tremor(scale):
        freq = 2.0 + 6.0 * torch.rand(3, 3, generator=g, dtype=torch.float64)
        phase = 2 * math.pi * torch.rand(3, 3, generator=g, dtype=torch.float64)
        w = sum(torch.sin(2 * math.pi * freq[k] * t + phase[k]) for k in range(3)) / 3
        return scale * w  # (n, 3)

    out = T.clone()
    out[:, :3, 3] += tremor(pos_jitter)
    out[:, :3, :3] = T[:, :3, :3] @ torch.linalg.matrix_exp(skew(tremor(rot_jitter)))
    return out


def replay(robot, targets, q_start, rotation: str = "full") -> dict:
    """One ``solve`` per step, warm-started and kept near the previous answer."""
    q_prev, qs, ok, ms, pos, rot = q_start, [], 0, [], [], []
    difik.ik.solve(robot, targets[0], q0=q_prev, q_ref=q_prev, rotation=rotation)  # warm-up
    for k in range(targets.shape[0]):
        t0 = time.perf_counter()
        res = difik.ik.solve(robot, targets[k], q0=q_prev, q_ref=q_prev, rotation=rotation)
        ms.append(1e3 * (time.perf_counter() - t0))
        ok += int(res.success)
        pos.append(float(res.pos_err))
        rot.append(float(res.rot_err))
        q_prev = res.q
        qs.append(res.q)
    ms.sort()
    return {"q": torch.stack(qs), "success": ok / len(qs), "ms_median": ms[len(ms) // 2],
            "max_pos_err": max(pos), "median_rot_err": sorted(rot)[len(rot) // 2]}


def plot_joints(robot, q_orig, q_rep, path: str, title: str):
    """Joint angles over the steps, original (dashed) and replayed (solid), one panel per joint."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib is not installed: pip install difik[plots] for the plot)")
        return None
    n = robot.dof
    cols = 2 if n > 4 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(10, 1.9 * rows + 0.6), sharex=True,
                             squeeze=False)
    steps = torch.arange(q_orig.shape[0])
    for j in range(rows * cols):
        ax = axes[j // cols][j % cols]
        if j >= n:
            ax.axis("off")
            continue
        ax.plot(steps, q_orig[:, j], "k--", lw=1.2, label="original")
        ax.plot(steps, q_rep[:, j], "C1", lw=1.4, alpha=0.85, label="replayed (IK)")
        lo, hi = float(robot.lower[j]), float(robot.upper[j])
        ax.axhline(lo, color="0.7", lw=0.8)
        ax.axhline(hi, color="0.7", lw=0.8)
        ax.set_ylabel(f"{robot.joint_names[j]} [rad]", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("step")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tracking_summary(name, res, q_orig) -> dict:
    q = res["q"]
    jump = float((q[1:] - q[:-1]).abs().max())
    jump_orig = float((q_orig[1:] - q_orig[:-1]).abs().max())
    return {"steps": q.shape[0], "success": res["success"], "max_jump": jump,
            "max_jump_original": jump_orig, "jump_ratio": jump / jump_orig,
            "max_deviation_from_original": float((q - q_orig).abs().max()),
            "ms_per_call_median": res["ms_median"], "max_pos_err_m": res["max_pos_err"],
            "median_rot_err_rad": res["median_rot_err"]}


def print_tracking(label, s):
    print(f"\n{label}: {s['steps']} steps, success {100 * s['success']:.1f}%, largest joint jump "
          f"{s['max_jump']:.4f} rad (original {s['max_jump_original']:.4f}, ratio "
          f"{s['jump_ratio']:.2f}), largest deviation from the original "
          f"{s['max_deviation_from_original']:.3f} rad, {s['ms_per_call_median']:.2f} ms per "
          f"call (median), max position error {s['max_pos_err_m']:.1e} m, median rotation error "
          f"{s['median_rot_err_rad']:.1e} rad")
