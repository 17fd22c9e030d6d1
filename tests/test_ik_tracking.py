"""difik.ik.solve for real use: q_ref and tracking, best-effort rotation, several frames, inputs,
and the lean small-batch path."""

import math

import numpy as np
import pytest
import torch

import difik
from difik import ik
from difik.errors import InvalidArgumentError, InvalidTargetError, ShapeError, UnknownLinkError
from difik.geometry import skew

POS_TOL, ROT_TOL = 1e-5, 1e-4


def gen(seed):
    return torch.Generator().manual_seed(seed)


def smooth_trajectory(robot, steps, seed=0, amplitude=0.5):
    """A smooth joint trajectory inside the limits: three sines per joint."""
    g = gen(seed)
    mid, span = (robot.lower + robot.upper) / 2, (robot.upper - robot.lower) / 2
    t = torch.linspace(0, 1, steps, dtype=torch.float64)[:, None]
    phase = torch.rand(3, robot.dof, generator=g, dtype=torch.float64) * 2 * math.pi
    q = mid + amplitude * span * sum(a * torch.sin(2 * math.pi * f * t + phase[i]) for i, (a, f)
                                     in enumerate(((0.5, 1.0), (0.25, 2.0), (0.12, 3.0))))
    return robot.clamp(q)


def perturb_rotation(T, angle, g):
    axis = torch.randn(T.shape[0], 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True) * angle
    out = T.clone()
    out[:, :3, :3] = T[:, :3, :3] @ torch.linalg.matrix_exp(skew(axis))
    return out


def null_projection(robot, q, d, rows=slice(None)):
    """``d`` projected onto the null space of the Jacobian (its ``rows``) at ``q``."""
    J = robot.jacobian(q)[..., rows, :]
    return d - (torch.linalg.pinv(J) @ (J @ d.unsqueeze(-1))).squeeze(-1)


# ------------------------------------------------------------------------------------------------
# q_ref and tracking
# ------------------------------------------------------------------------------------------------


def test_a_q_ref_start_that_a_limit_holds_off_the_target_is_polished(robots):
    # Tick 100 of a fast Panda replay (benchmarks/tracking.py, seed 0): from q0 = q_ref, joint 5
    # runs onto its limit (-2.8973) 3e-4 short of the target, and the null-space steps towards
    # q_ref kept lowering the merit by ever smaller steps for the whole budget (200 iterations,
    # one seed: success False). A row in the band that misses the tolerances after its seed's
    # iterations now polishes the primary task alone: the same seed meets them, 0.12 rad from
    # q0 (a restart from a random seed could land on another branch).
    robot = robots("panda")
    q0 = torch.tensor([1.3367079139650087, -0.3530432693714748, -1.9981849772160984,
                       -1.2343258227618024, -2.8028265171204754, 0.7386192793310272,
                       -1.5416920724961334], dtype=torch.float64)
    T = torch.tensor([[-0.4639682130535851, -0.12933955111668177, -0.8763588179466206,
                       0.2563721770872277],
                      [-0.06703246111400328, -0.9813213157210477, 0.18031950662230362,
                       -0.432936949161976],
                      [-0.8833120323152304, 0.142407007652175, 0.446631948855756,
                       0.875380128035206],
                      [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    res = ik.solve(robot, T, q0=q0, q_ref=q0)
    assert bool(res.success) and int(res.extra["seeds_used"]) == 1
    assert int(res.iterations) < 100  # (the polish from iteration 40, not the budget)
    pe, re, ok = ik.result.evaluate(robot, T, "pose", res.q, POS_TOL, ROT_TOL)
    assert bool(ok) and bool(robot.within_limits(res.q))
    assert float((res.q - q0).abs().max()) < 0.2


def test_a_q_ref_near_a_singularity_is_met_by_polishing(robots):
    # Baxter's left gripper with q_ref at the neutral posture (the elbow straight: singular):
    # from random seeds the null-space steps towards q_ref moved the primary error by as much
    # as they gained, and rows hovered at 1-7e-5 m (15 of 40 generators failed, 4 of 40 before
    # rows in the band stalled after seed_iterations). They now polish the primary task.
    robot = robots("baxter")
    q = robot.sample(4, gen(3))
    T = robot.fk(q, frame="left_gripper")[3]
    for s in range(12):
        res = ik.solve(robot, {"left_gripper": T}, q_ref=robot.neutral(), generator=gen(s))
        assert bool(res.success), s
        p = robot.fk(res.q, frame="left_gripper")
        assert float((p[:3, 3] - T[:3, 3]).norm()) <= POS_TOL, s
        assert bool(robot.within_limits(res.q)), s


def test_tracking_is_continuous(robots):
    robot = robots("panda")
    q_traj = smooth_trajectory(robot, 40, seed=1)
    T = robot.fk(q_traj)
    q_prev, out = q_traj[0], []
    for k in range(len(T)):
        res = ik.solve(robot, T[k], q0=q_prev, q_ref=q_prev)
        assert bool(res.success)
        assert int(res.extra["seeds_used"]) == 1  # the warm start alone
        q_prev = res.q
        out.append(res.q)
    out = torch.stack(out)
    jump = (out[1:] - out[:-1]).abs().max()
    assert jump <= 1.5 * (q_traj[1:] - q_traj[:-1]).abs().max()


def test_trajectory_batch_with_per_row_q0_and_q_ref(robots):
    # The whole trajectory as one batch, each row warm-started from (and kept near) the
    # previous original configuration: as continuous as the step-by-step replay.
    robot = robots("so101")
    q_traj = smooth_trajectory(robot, 60, seed=2)
    p = robot.fk(q_traj)[:, :3, 3]
    prev = torch.cat([q_traj[:1], q_traj[:-1]])
    res = ik.solve(robot, p, q0=prev, q_ref=prev)
    assert bool(res.success.all())
    assert (res.q[1:] - res.q[:-1]).abs().max() <= 1.5 * (q_traj[1:] - q_traj[:-1]).abs().max()


def test_warm_start_takes_few_iterations_of_one_seed(robots):
    robot = robots("panda")
    q = robot.sample(5, gen(3))
    T = robot.fk(q)
    res = ik.solve(robot, T, q0=robot.clamp(q + 0.02))
    assert bool(res.success.all())
    assert int(res.iterations.max()) <= 6  # the winning (and only) seed's steps
    assert res.extra["loop_iterations"] <= 6  # the loop looks at the rows after 5 (sx.FIRST_WARM)
    assert bool((res.extra["seeds_used"] == 1).all())


def test_q_ref_is_preferred_at_no_cost_in_accuracy(robots):
    robot = robots("panda")  # 7 joints for a 6D pose: a 1D family of solutions per target
    q_true = robot.sample(6, gen(4))
    T = robot.fk(q_true)
    q_ref = robot.clamp(q_true + 0.3 * torch.randn(6, 7, generator=gen(5), dtype=torch.float64))
    free = ik.solve(robot, T, generator=gen(6))
    near = ik.solve(robot, T, q0=q_true, q_ref=q_ref)
    assert bool(free.success.all() and near.success.all())
    assert bool((near.pos_err <= POS_TOL).all() and (near.rot_err <= ROT_TOL).all())
    d_near = (near.q - q_ref).norm(dim=-1)
    assert bool((d_near <= (free.q - q_ref).norm(dim=-1) + 1e-9).all())
    assert bool((d_near <= (q_true - q_ref).norm(dim=-1) + 1e-9).all())
    # A local minimiser of 1/2 |q - q_ref|^2 on the solutions: q - q_ref has no component left in
    # the Jacobian's null space (where a joint is not on a limit).
    inside = ((near.q > robot.lower + 1e-6) & (near.q < robot.upper - 1e-6)).all(-1)
    r = null_projection(robot, near.q, near.q - q_ref)
    assert bool((r.norm(dim=-1)[inside] <= 1e-3 * d_near[inside] + 1e-6).all())


def test_q_ref_matches_casadi_closest_solution_locally(robots):
    pytest.importorskip("casadi")
    robot = robots("panda")
    q_true = robot.sample(3, gen(7))
    T = robot.fk(q_true)
    q_ref = robot.clamp(q_true + 0.1)
    ours = ik.solve(robot, T, q0=q_true, q_ref=q_ref)
    cas = ik.solve_casadi(robot, T, q0=q_true, q_ref=q_ref,
                          options=ik.CasadiOptions(pos_tol=POS_TOL, rot_tol=ROT_TOL))
    assert bool(ours.success.all() and cas.success.all())
    d_ours = (ours.q - q_ref).norm(dim=-1)
    d_cas = cas.extra["q_ref_distance"]
    # the same local problem from a nearby start: the same minimiser, to the tolerances
    torch.testing.assert_close(d_ours, d_cas, atol=1e-3, rtol=1e-3)


def test_q_ref_shapes_and_errors(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(4, gen(8)))
    res = ik.solve(robot, T, q_ref=torch.zeros(7, dtype=torch.float64), generator=gen(9))
    assert res.q.shape == (4, 7) and bool(res.success.all())
    with pytest.raises(ShapeError):
        ik.solve(robot, T, q_ref=torch.zeros(3, 7))
    with pytest.raises(InvalidArgumentError, match="q_ref"):
        ik.solve(robot, T, q_ref=torch.full((7,), float("nan")))
    with pytest.raises(InvalidArgumentError, match="ref_gain"):
        ik.solve(robot, T, q_ref=torch.zeros(7), ref_gain=0.0)


# ------------------------------------------------------------------------------------------------
# Best effort
# ------------------------------------------------------------------------------------------------


def so101_off_targets(robot, n, seed):
    q = robot.sample(n, gen(seed))
    return perturb_rotation(robot.fk(q), 0.05, gen(seed + 1))


def test_best_effort_reaches_the_position_and_reports_the_rotation(robots):
    robot = robots("so101")  # 5 joints: most 6D poses are out of reach
    T = so101_off_targets(robot, 8, 10)
    full = ik.solve(robot, T, generator=gen(12), max_iterations=30)
    assert not bool(full.success.any())  # the full pose is not reachable
    res = ik.solve(robot, T, rotation="best_effort", generator=gen(12))
    assert bool(res.success.all())
    assert bool((res.pos_err <= POS_TOL).all())
    assert bool((res.rot_err > ROT_TOL).all())  # what remains, reported
    assert bool(robot.within_limits(res.q).all())
    # honest: recomputed from q
    pos, rot, _ = ik.evaluate(robot, T, "pose", res.q, POS_TOL, ROT_TOL)
    torch.testing.assert_close(res.rot_err, rot)


def test_best_effort_matches_casadi_optimum(robots):
    pytest.importorskip("casadi")
    robot = robots("so101")
    T = so101_off_targets(robot, 6, 40)
    ours = ik.solve(robot, T, rotation="best_effort", generator=gen(14))
    cas = ik.solve_casadi(robot, T, rotation="best_effort",
                          options=ik.CasadiOptions(pos_tol=POS_TOL))
    assert bool(ours.success.all() and cas.success.all())
    # A local method over a few seeds: the optimum on most targets (a target whose best branch
    # few random seeds reach may end on another one; benchmarks/ik.py measures the rate).
    assert int((ours.rot_err <= cas.rot_err + 1e-4).sum()) >= 4


def test_best_effort_on_a_reachable_pose_is_the_full_solution(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(4, gen(15)))
    res = ik.solve(robot, T, rotation="best_effort", generator=gen(16))
    assert bool(res.success.all()) and bool((res.rot_err <= ROT_TOL).all())


def test_rot_weight_zero_says_what_to_use(robots):
    robot = robots("so101")
    T = robot.fk(robot.sample(1, gen(17)))
    with pytest.raises(InvalidArgumentError, match="best_effort"):
        ik.solve(robot, T, rot_weight=0.0)
    with pytest.raises(InvalidArgumentError, match="rotation"):
        ik.solve(robot, T, rotation="some")


# ------------------------------------------------------------------------------------------------
# Inputs
# ------------------------------------------------------------------------------------------------


def test_ambiguous_3x3_target_needs_kind(robots):
    robot = robots("panda")
    p = robot.fk(robot.sample(3, gen(18)))[:, :3, 3]  # (3, 3): three positions, or a rotation?
    with pytest.raises(ShapeError, match="kind='position'"):
        ik.solve(robot, p)
    res = ik.solve(robot, p, kind="position", generator=gen(19))
    assert res.q.shape == (3, 7) and bool(res.success.all())
    with pytest.raises(ShapeError, match="kind='pose'"):
        ik.solve(robot, p, kind="pose")
    with pytest.raises(InvalidArgumentError, match="kind"):
        ik.solve(robot, p, kind="rotation")


def test_nan_target_names_its_batch_index(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(6, gen(20))).reshape(2, 3, 4, 4)
    T[1, 2, 0, 3] = float("nan")
    with pytest.raises(InvalidTargetError, match=r"\(1, 2\)"):
        ik.solve(robot, T)
    p = torch.zeros(4, 3, dtype=torch.float64)
    p[3, 1] = float("inf")
    with pytest.raises(InvalidTargetError, match=r"\(3,\)"):
        ik.solve(robot, p)


# ------------------------------------------------------------------------------------------------
# Several frames
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def baxter():
    return difik.load("baxter")


def test_two_grippers_at_once(baxter):
    frames = ["left_gripper", "right_gripper"]
    q = baxter.sample(4, gen(21))
    T = baxter.fk(q, frame=frames)
    res = ik.solve(baxter, {f: T[:, i] for i, f in enumerate(frames)}, generator=gen(22))
    assert res.pos_err.shape == (4, 2) and res.rot_err.shape == (4, 2)
    assert bool(res.success.all())
    T_got = baxter.fk(res.q, frame=frames)
    assert float((T_got[..., :3, 3] - T[..., :3, 3]).norm(dim=-1).max()) <= POS_TOL


def test_fingertip_positions(robots):
    hand = difik.load("allegro_right")
    tips = hand.leaves
    P = hand.fk(hand.sample(4, gen(23)), frame=tips)[..., :3, 3]
    res = ik.solve(hand, {f: P[:, i] for i, f in enumerate(tips)}, generator=gen(24))
    assert res.pos_err.shape == (4, 4)
    assert bool(res.success.all()) and bool((res.rot_err == 0).all())


def test_several_frames_flags_are_honest_per_frame(baxter):
    frames = ["left_gripper", "right_gripper"]
    T = baxter.fk(baxter.sample(2, gen(25)), frame=frames)
    far = T[:, 1].clone()
    far[:, :3, 3] += torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64)  # out of reach
    res = ik.solve(baxter, {"left_gripper": T[:, 0], "right_gripper": far}, generator=gen(26),
                   max_iterations=40)
    assert not bool(res.success.any())
    assert bool((res.pos_err[:, 1] > 1.0).all())
    # the reachable frame is still reached as well as the joints shared with the other allow
    assert float(res.pos_err[:, 0].max()) < float(res.pos_err[:, 1].min())


def test_several_frames_best_effort_and_weights(baxter):
    frames = ["left_gripper", "right_gripper"]
    T = baxter.fk(baxter.sample(2, gen(27)), frame=frames)
    target = {"left_gripper": T[:, 0], "right_gripper": perturb_rotation(T[:, 1], 0.05, gen(28))}
    res = ik.solve(baxter, target, rotation={"right_gripper": "best_effort"},
                   weights={"left_gripper": 2.0}, generator=gen(29))
    assert bool(res.success.all())
    assert bool((res.rot_err[:, 0] <= ROT_TOL).all())  # judged
    assert bool((res.pos_err <= POS_TOL).all())


def test_several_frames_input_errors(baxter):
    T = baxter.fk(baxter.sample(1, gen(30)), frame="left_gripper")
    with pytest.raises(UnknownLinkError):
        ik.solve(baxter, {"no_such_link": T})
    with pytest.raises(InvalidArgumentError, match="frame"):
        ik.solve(baxter, {"left_gripper": T}, rotation={"right_gripper": "best_effort"})
    with pytest.raises(InvalidArgumentError, match="dict"):
        ik.solve(baxter, T)  # a tree without one end effector


# ------------------------------------------------------------------------------------------------
# The lean path
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["panda", "tiago", "so101"])  # tiago: a prismatic torso joint
def test_lean_chain_kinematics_match_the_kernel(robots, name):
    from difik.ik import seeds as small

    robot = robots(name)
    fk = small.fk_function(robot)
    assert isinstance(fk, small.ChainFK)
    q = robot.sample(5, gen(31))
    T, J = fk(q.numpy())
    T_ref, J_ref = robot.fk_and_jacobian(q)
    np.testing.assert_allclose(T, T_ref.numpy(), atol=1e-14)
    np.testing.assert_allclose(J, J_ref.numpy(), atol=1e-14)
    np.testing.assert_allclose(fk.fk(q.numpy()), T_ref.numpy(), atol=1e-14)


def test_lean_and_batched_paths_both_succeed(robots, monkeypatch):
    from difik.ik import numerical

    robot = robots("panda")
    T = robot.fk(robot.sample(numerical.LEAN_MAX_TARGETS + 1, gen(32)))
    # a CPU robot runs every batch on the SX loop (no hand-over, no cliff) ...
    assert ik.solve(robot, T, generator=gen(33)).extra["path"] == "lean"
    # ... and the PyTorch loop where the CPU limit is set (as on CUDA past LEAN_MAX_TARGETS)
    monkeypatch.setattr(numerical, "CPU_LEAN_MAX_TARGETS", numerical.LEAN_MAX_TARGETS)
    big = ik.solve(robot, T, generator=gen(33))
    small = ik.solve(robot, T[:8], generator=gen(33))
    assert big.extra["path"] == "batched" and small.extra["path"] == "lean"
    assert bool(big.success.all() and small.success.all())
    one = ik.solve(robot, T[0], generator=gen(34))
    assert one.q.shape == (7,) and one.success.shape == () and bool(one.success)


def test_casadi_several_frames(baxter):
    pytest.importorskip("casadi")
    frames = ["left_gripper", "right_gripper"]
    T = baxter.fk(baxter.sample(2, gen(35)), frame=frames)
    res = ik.solve_casadi(baxter, {f: T[:, i] for i, f in enumerate(frames)},
                          options=ik.CasadiOptions(pos_tol=POS_TOL, rot_tol=ROT_TOL))
    assert res.pos_err.shape == (2, 2) and bool(res.success.all())
    hand = difik.load("allegro_right")
    P = hand.fk(hand.sample(3, gen(36)), frame=hand.leaves)[..., :3, 3]  # (3, 3) per frame
    res = ik.solve_casadi(hand, {f: P[:, i] for i, f in enumerate(hand.leaves)}, kind="position",
                          options=ik.CasadiOptions(pos_tol=POS_TOL))
    assert res.pos_err.shape == (3, 4) and bool(res.success.all())
    with pytest.raises(InvalidArgumentError, match="single-frame"):
        ik.solve_casadi(baxter, {"left_gripper": T[:, 0]}, q_ref=torch.zeros(baxter.dof))


def test_casadi_frame_weights_as_in_solve(robots):
    # Two frames that cannot both be met: the weighted frame wins, in IPOPT as in solve.
    pytest.importorskip("casadi")
    panda = robots("panda")
    T = panda.fk(panda.sample(1, gen(37)), frame="panda_hand")[0]
    p4 = panda.fk(panda.sample(1, gen(38)), frame="panda_link4")[0, :3, 3] + 0.3
    target = {"panda_hand": T, "panda_link4": p4}
    errs = {}
    for w in (0.1, 10.0):
        wts = {"panda_hand": w, "panda_link4": 1.0}
        res = ik.solve_casadi(panda, target, weights=wts,
                              options=ik.CasadiOptions(num_seeds=4))
        ref = ik.solve(panda, target, weights=wts, generator=gen(39))
        errs[w] = (float(res.pos_err[0]), float(ref.pos_err[0]))
        assert not bool(res.success)
    assert errs[10.0][0] < 0.3 * errs[0.1][0]  # the hand's error, IPOPT
    assert errs[10.0][1] < 0.3 * errs[0.1][1]  # and solve
    with pytest.raises(InvalidArgumentError, match="several frames"):
        ik.solve_casadi(panda, T, weights={"panda_hand": 2.0})


def test_q_ref_alone_is_the_first_seed(robots):
    # Without q0, q_ref (clamped into the limits) is the first seed, alone for seed_iterations:
    # the answer is the one its own descent reaches, as with q0 = q_ref (bit for bit), not that
    # of whichever random seed finished first; one frame and a dict of two groups, a batch and
    # a single call.
    panda, bax = robots("panda"), robots("baxter")
    frames = ["left_gripper", "right_gripper"]
    qr = panda.sample(1, gen(62))[0]
    qr[3] = panda.upper[3] + 0.2  # outside: clamped as a seed
    Tb = bax.fk(bax.sample(3, gen(63)), frame=frames)
    cases = [(panda, panda.fk(panda.sample(6, gen(64))), qr),
             (panda, panda.fk(panda.sample(1, gen(65)))[0], qr),
             (bax, {f: Tb[:, j] for j, f in enumerate(frames)}, bax.neutral()),
             (bax, {f: Tb[0, j] for j, f in enumerate(frames)}, bax.neutral())]
    for robot, T, q_ref in cases:
        a = ik.solve(robot, T, q_ref=q_ref, generator=gen(66))
        b = ik.solve(robot, T, q0=q_ref, q_ref=q_ref, generator=gen(66), warm_iterations=40)
        assert bool(a.success.all())
        assert torch.equal(a.q, b.q) and torch.equal(a.iterations, b.iterations)
        assert torch.equal(a.extra["seeds_used"], b.extra["seeds_used"])


def test_q_ref_answers_are_near_the_optimal_baselines(robots):
    # UR5 (+-2 pi joints), 16 targets, a random q_ref: the answers' distance to q_ref against
    # solve_casadi's q_ref mode (several starts, each joint's 2 pi copy nearest q_ref). Measured:
    # 1.18x its median; 3.35x before q_ref was the first seed and the turns were taken (random
    # seeds' answers, 36 joints a turn away from their copy nearest q_ref).
    from difik.ik.casadi import joint_distance

    robot = robots("ur5")
    T = robot.fk(robot.sample(16, gen(60)))
    q_ref = robot.sample(1, gen(61))[0]
    res = ik.solve(robot, T, q_ref=q_ref, generator=gen(0))
    assert bool(res.success.all())
    opt = ik.solve_casadi(robot, T, q_ref=q_ref)
    assert bool(opt.success.all())
    d, d_opt = joint_distance(robot, res.q, q_ref), joint_distance(robot, opt.q, q_ref)
    assert float(d.median()) <= 1.5 * float(d_opt.median())
    # no joint a whole turn from its copy nearest q_ref (inside the limits)
    for s in (2 * math.pi, -2 * math.pi):
        x = res.q + s
        inside = (x >= robot.lower) & (x <= robot.upper)
        nearer = (x - q_ref).abs() < (res.q - q_ref).abs() - 1e-12
        assert not bool((inside & nearer).any())
    # the answers are exact (the turns change no pose)
    pe, re, ok = ik.result.evaluate(robot, T, "pose", res.q, POS_TOL, ROT_TOL)
    assert bool(ok.all())
    torch.testing.assert_close(res.pos_err, pe, rtol=0, atol=1e-12)
