"""The SX loop (difik.ik.sx): its arithmetic against independent references, the single-target
front end against the general path, and its inputs."""

import threading
import warnings

import numpy as np
import pytest
import torch

from difik import ik, reference
from difik.errors import InvalidArgumentError, InvalidTargetError, ShapeError
from difik.geometry import log_so3
from difik.ik import sx, sx_math, sx_solve
from difik.ik.numerical import IKOptions

pytest.importorskip("casadi")


def gen(seed):
    return torch.Generator().manual_seed(seed)


def fresh_rows(kern, q, opt):
    L = kern.L
    X = np.zeros((len(q), L.width))
    X[:, L.q] = q
    X[:, L.cost] = np.inf
    X[:, L.mu], X[:, L.nu], X[:, L.fresh] = opt.damping, 2.0, 1.0
    return X


@pytest.mark.parametrize("name, pose", [("panda", True), ("ur5", True), ("so101", False),
                                        ("so101", True), ("planar_3link", False)])
def test_evaluated_rows_hold_the_error_and_jacobian_of_pinocchio(robots, name, pose):
    # A fresh row's first iteration evaluates its seed: its stored error and Jacobian must be
    # the task error and the geometric Jacobian (rows [v; w], base-aligned) at that q. (SO-101's
    # pose rows are 6 > 5 joints: the (J^T J + lam I) form.)
    robot = robots(name)
    opt = IKOptions(rot_weight=0.7)
    kern = sx.kernel(robot, pose, opt, ref=False)
    q = robot.sample(5, gen(1))
    T_t = robot.fk(robot.sample(5, gen(2)))
    tgt = np.concatenate([T_t[:, :3, 3].numpy(), T_t[:, :3, :3].reshape(5, 9).numpy()], 1)
    ws = kern.rows(5)
    ws.state[:] = fresh_rows(kern, q.numpy(), opt)
    ws.tgt[:] = tgt
    X = ws.run(1)
    L, m, n = kern.L, kern.m, kern.n
    J_ref = torch.as_tensor(reference.jacobian(robot, q))
    T = robot.fk(q)
    e_ref = T_t[:, :3, 3] - T[:, :3, 3]
    J_w = J_ref.clone()
    if pose:
        e_ref = torch.cat([e_ref, 0.7 * log_so3(T_t[:, :3, :3] @ T[:, :3, :3].transpose(-1, -2))],
                          -1)
        J_w[:, 3:] *= 0.7
    np.testing.assert_allclose(X[:, L.e], e_ref.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(X[:, L.J].reshape(5, m, n), J_w[:, :m].numpy(), rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(X[:, L.cost], (e_ref ** 2).sum(-1).numpy(), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(X[:, L.q], q.numpy())  # an evaluation moves nothing


def test_full_pose_on_five_joints_takes_the_normal_equations(robots):
    # 6 rows > 5 joints: dq = (J^T J + lam I)^-1 J^T e; reachable poses are solved.
    robot = robots("so101")
    T = robot.fk(robot.sample(8, gen(11)))
    res = ik.solve(robot, T, generator=gen(12))
    assert bool(res.success.all())
    one = ik.solve(robot, T[0], generator=gen(13))
    assert bool(one.success)


def test_one_step_is_the_projected_damped_least_squares_step(robots):
    # The second iteration's candidate, recomputed in numpy: dq = J^T (J J^T + lam I)^-1 e with
    # lam = mu |e|^2 + floor, capped at max_step, clamped to the limits; accepted if it lowers
    # the cost.
    from difik.ik import sx as small

    robot = robots("panda")
    opt = IKOptions()
    kern = sx.kernel(robot, True, opt, ref=False)
    q = robot.sample(4, gen(3))
    T_t = robot.fk(q + 0.05)  # near: every step is accepted
    tgt = np.concatenate([T_t[:, :3, 3].numpy(), T_t[:, :3, :3].reshape(4, 9).numpy()], 1)
    ws = kern.rows(4)
    ws.state[:] = fresh_rows(kern, q.numpy(), opt)
    ws.tgt[:] = tgt
    X1 = ws.run(1).copy()
    X2 = ws.run(1)
    L = kern.L
    J, e = X1[:, L.J].reshape(4, 6, 7), X1[:, L.e]
    lam = X1[:, L.mu] * X1[:, L.cost] + small._FLOOR
    y = np.linalg.solve(J @ J.transpose(0, 2, 1) + lam[:, None, None] * np.eye(6), e[..., None])
    dq = np.einsum("rji,rj->ri", J, y[..., 0])
    dq *= (opt.max_step / np.maximum(np.abs(dq).max(-1), opt.max_step))[:, None]
    q_c = np.clip(X1[:, L.q] + dq, kern.lower, kern.upper)
    np.testing.assert_allclose(X2[:, L.q], q_c, rtol=0, atol=1e-12)
    assert (X2[:, L.cost] < X1[:, L.cost]).all()


def test_rotation_log_near_pi_matches_geometry(robots):
    ca = pytest.importorskip("casadi")
    M = ca.SX.sym("M", 3, 3)
    f = ca.Function("log3", [M], [sx_math._log3(ca, M)])
    g = gen(4)
    axes = torch.randn(6, 3, generator=g, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    angles = torch.tensor([0.0, 1e-9, 0.3, 3.0, np.pi - 1e-7, np.pi], dtype=torch.float64)
    from difik.geometry import skew

    R = torch.linalg.matrix_exp(skew(axes * angles[:, None]))
    want = log_so3(R)
    for i in range(6):
        got = np.asarray(f(R[i].numpy())).ravel()
        np.testing.assert_allclose(got, want[i].numpy(), rtol=0, atol=1e-9)


def test_single_call_matches_the_general_path(robots):
    # The single-target front end (no batch machinery) returns what the general path returns for
    # the same target and the same random stream: q, errors, flags, shapes and dtypes.
    robot = robots("panda")
    T = robot.fk(robot.sample(6, gen(5)))
    for i in range(6):
        one = ik.solve(robot, T[i], generator=gen(10 + i))
        batch = ik.solve(robot, T[i:i + 1], generator=gen(10 + i))
        assert one.q.shape == (7,) and one.success.shape == () and one.pos_err.shape == ()
        assert one.success.dtype == torch.bool and one.iterations.dtype == torch.int64
        assert one.q.dtype == torch.float64 and one.pos_err.dtype == torch.float64
        torch.testing.assert_close(one.q, batch.q[0], rtol=0, atol=0)
        assert bool(one.success) == bool(batch.success[0])
        # and the errors are the independent recomputation's
        pe, re, ok = ik.result.evaluate(robot, T[i], "pose", one.q, 1e-5, 1e-4)
        torch.testing.assert_close(one.pos_err, pe, rtol=0, atol=1e-15)
        torch.testing.assert_close(one.rot_err, re, rtol=0, atol=1e-14)
        assert bool(ok) == bool(one.success)


def test_plain_batches_take_the_fast_front_end_with_the_general_paths_answers(robots):
    # Plain 1-D batches (poses, positions, dicts, q0 and q_ref of (dof,) or (N, dof)) skip the
    # torch front end: the same answers, flags, errors and shapes as the general path
    # (build_problem and solve_problem) from the same random stream.
    from difik.ik import numerical

    panda, bax, so = robots("panda"), robots("baxter"), robots("so101")
    T = panda.fk(panda.sample(5, gen(30)))
    frames = ["left_gripper", "right_gripper"]
    Tb = bax.fk(bax.sample(3, gen(31)), frame=frames)
    Ts = so.fk(so.sample(4, gen(32)))
    q0 = panda.clamp(panda.sample(5, gen(33)) * 0.1)
    # q_ref alone: Baxter's head (no frame moves it) keeps q_ref, clamped into its limits
    head = bax.joint_names.index("head_pan")
    qr = bax.sample(1, gen(35))[0]
    qr[head] = bax.upper[head] + 0.3
    cases = [(panda, T, {}), (panda, T[:, :3, 3], {}), (panda, T, {"q0": q0}),
             (panda, T[:, :3, 3], {"q0": q0[0], "q_ref": q0[0]}),
             (bax, {f: Tb[:, j] for j, f in enumerate(frames)}, {}),
             (bax, {f: Tb[:, j] for j, f in enumerate(frames)}, {"q_ref": qr}),
             (bax, {f: Tb[0, j] for j, f in enumerate(frames)}, {"q_ref": qr}),
             (so, Ts, {"rotation": "best_effort"})]
    for robot, target, kw in cases:
        fast = ik.solve(robot, target, generator=gen(34), **kw)
        assert fast.extra["path"] == "lean"
        problem = numerical.build_problem(robot, target, kw.get("q0"), q_ref=kw.get("q_ref"),
                                          rotation=kw.get("rotation", "full"))
        opt = IKOptions(warm_iterations=40) if "q0" not in kw and "q_ref" in kw else IKOptions()
        ref = numerical.solve_problem(robot, problem, opt, gen(34), 0.0)
        numerical._hold_unused(robot, ref, problem.seeds[:, 0] if problem.seeds.shape[1]
                               else None, frames=problem.frames, batch=problem.batch)
        torch.testing.assert_close(fast.q, ref.q, rtol=0, atol=0)
        if "q_ref" in kw and robot is bax:
            assert torch.all(fast.q[..., head] == bax.upper[head])
        for a in ("success", "iterations", "pos_err", "rot_err"):
            x, y = getattr(fast, a), getattr(ref, a)
            assert x.shape == y.shape and x.dtype == y.dtype and torch.equal(x, y), a
        assert torch.equal(fast.extra["seeds_used"], ref.extra["seeds_used"])
    # what the general path refuses, it still refuses (its messages)
    bad = T.clone()
    bad[3, 0, 3] = float("nan")
    with pytest.raises(InvalidTargetError, match=r"batch index \(3,\)"):
        ik.solve(panda, bad)
    bad = T.clone()
    bad[2, :3, :3] *= 1.01
    with pytest.raises(InvalidTargetError, match="orthonormal"):
        ik.solve(panda, bad)
    with pytest.raises(ShapeError, match="kind='position'"):
        ik.solve(panda, T[0, :3, :3])
    with pytest.raises(ShapeError):
        ik.solve(panda, T, q0=q0[:3])
    bad_q0 = q0.clone()
    bad_q0[1, 2] = float("inf")
    with pytest.raises(InvalidArgumentError, match="NaN or inf"):
        ik.solve(panda, T, q0=bad_q0)


def test_single_call_tracking_matches_the_general_path(robots):
    robot = robots("so101")
    q = robot.sample(3, gen(6))
    p = robot.fk(q)[:, :3, 3]
    q0 = robot.clamp(q + 0.05)
    for i in range(3):
        one = ik.solve(robot, p[i], q0=q0[i], q_ref=q0[i])
        batch = ik.solve(robot, p[i:i + 1], q0=q0[i:i + 1], q_ref=q0[i:i + 1])
        torch.testing.assert_close(one.q, batch.q[0], rtol=0, atol=0)
        assert bool(one.success) and float(one.rot_err) == 0.0


def test_one_frame_dict_targets_on_a_tree_single_and_batched(robots):
    # {frame: T} with one frame: a single call returns (1,) errors, and in a batch each row's
    # success is its own (an unreachable row fails alone).
    robot = robots("baxter")
    q = robot.sample(5, gen(21))
    T = robot.fk(q, frame="left_gripper")
    T[0, 0, 3] += 5.0  # 5 m off: out of reach
    one = ik.solve(robot, {"left_gripper": T[1]}, generator=gen(1))
    assert one.pos_err.shape == (1,) and one.rot_err.shape == (1,) and bool(one.success)
    batch = ik.solve(robot, {"left_gripper": T}, generator=gen(1))
    assert batch.pos_err.shape == (5, 1)
    assert batch.success.tolist() == [False, True, True, True, True]
    pe, re, ok = ik.result.evaluate(robot, {"left_gripper": T}, "frames", batch.q, 1e-5, 1e-4,
                                    frames=["left_gripper"], kinds=["pose"], best=[False])
    assert torch.equal(ok, batch.success)
    torch.testing.assert_close(batch.pos_err, pe, rtol=0, atol=1e-15)


def test_frames_on_disjoint_coordinates_are_solved_group_by_group(robots):
    # Baxter's grippers share no joint: two groups, each solved alone, answers merged; a hand's
    # fingertips: one group per finger; a frame pair sharing joints: one group; the centre of
    # mass ties everything together.
    from difik.ik.numerical import frame_groups
    robot = robots("baxter")
    g = frame_groups(robot, ["left_gripper", "right_gripper"])
    assert [x[0] for x in g] == [[0], [1]]
    assert not set(g[0][1].tolist()) & set(g[1][1].tolist())
    assert frame_groups(robot, ["left_gripper", "left_lower_forearm"]) is None
    assert frame_groups(robot, ["left_gripper", "com"]) is None
    hand = robots("allegro_right")
    tips = [f for f in hand.leaves if f.endswith("_tip")]
    assert len(frame_groups(hand, tips)) == len(tips) == 4
    # the merged answer: every frame on its target, flags and errors recomputed by FK; a
    # target whose right hand is out of reach still gets its left hand solved
    frames = ["left_gripper", "right_gripper"]
    q = robot.sample(6, gen(22))
    T = robot.fk(q, frame=frames)
    T[0, 1, 0, 3] += 5.0
    for tg in ({f: T[:, i] for i, f in enumerate(frames)},):
        res = ik.solve(robot, tg, generator=gen(2))
        pe, re, ok = ik.result.evaluate(robot, tg, "frames", res.q, 1e-5, 1e-4, frames=frames,
                                        kinds=["pose", "pose"], best=[False, False])
        assert torch.equal(ok, res.success) and res.success.tolist() == [False] + [True] * 5
        torch.testing.assert_close(res.pos_err, pe, rtol=0, atol=1e-15)
        assert float(res.pos_err[0, 0]) <= 1e-5 and float(res.rot_err[0, 0]) <= 1e-4
    for i in range(1, 6):  # single calls too
        one = ik.solve(robot, {f: T[i, j] for j, f in enumerate(frames)}, generator=gen(3))
        assert bool(one.success) and one.pos_err.shape == (2,)
    # each group's loop runs on its arm's 7 coordinates alone (other tests may have built
    # whole-robot kernels of one gripper on this robot too)
    for f in frames:
        arm = [k for k in sx.kernels(robot) if k.frames == [f] and k.coords is not None]
        assert arm and all(k.n == 7 for k in arm)
    # q_ref: each arm's answer is its own group's minimiser, the unused joints held at q_ref
    q_ref = robot.clamp(q[1] + 0.05)
    a = ik.solve(robot, {f: T[1, j] for j, f in enumerate(frames)}, q0=q_ref, q_ref=q_ref)
    assert bool(a.success)
    unused = robot.joint_names.index("head_pan")
    assert float(a.q[unused]) == float(q_ref[unused])
    assert float((a.q - q[1]).abs().max()) < 0.2  # near the configuration the targets came from


def test_a_single_call_runs_the_groups_side_by_side(robots):
    # One target of independent groups: one kernel whose row is the groups' rows one after the
    # other, and whose blocks are theirs, bit for bit.
    robot = robots("baxter")
    frames = ["left_gripper", "right_gripper"]
    opt = IKOptions()
    from difik.ik.numerical import frame_groups
    groups = frame_groups(robot, frames)
    kern = sx.groups_kernel(robot, opt, groups, frames,
                            ["pose", "pose"], [1.0, 1.0])
    assert [k.frames for k in kern.groups] == [["left_gripper"], ["right_gripper"]]
    assert [k.n for k in kern.groups] == [7, 7] and kern.n == 14
    q = robot.sample(5, gen(80))
    T = robot.fk(robot.clamp(q + 0.2), frame=frames).numpy()
    tgt = np.concatenate([np.concatenate([T[:, i, :3, 3], T[:, i, :3, :3].reshape(5, 9)], 1)
                          for i in range(2)], 1)
    ws = kern.rows(5)
    kern.table.nearest_rows(tgt[:1], 3)  # (a table lookup of one target works)
    ws.state[:] = kern.fresh_row
    ws.state[:, kern.q_cols] = q.numpy()[:, kern.coords]
    ws.tgt[:] = tgt
    parts = []
    for k, (o, t, c) in zip(kern.groups, kern.slices):
        w = k.rows(5)
        w.state[:] = ws.state[:, o:o + k.L.width]
        w.tgt[:] = tgt[:, t:t + 12 * k.F]
        parts.append(w)
    for b in (("first", sx.FIRST), sx.SINGLE_BLOCK, 1):
        X = ws.run(b).copy()
        np.testing.assert_array_equal(X, np.concatenate([w.run(b) for w in parts], 1))
    # a single call: both hands solved; a hand out of reach leaves the other one solved
    for i in range(1, 5):
        one = ik.solve(robot, {f: torch.from_numpy(T[i, j]) for j, f in enumerate(frames)},
                       generator=gen(81))
        assert bool(one.success) and one.extra["path"] == "lean"
        assert float(one.pos_err.max()) <= 1e-5 and float(one.rot_err.max()) <= 1e-4
    far = {f: torch.from_numpy(T[0, j]).clone() for j, f in enumerate(frames)}
    far["right_gripper"][0, 3] += 5.0
    res = ik.solve(robot, far, generator=gen(82))
    assert not bool(res.success)
    assert float(res.pos_err[0]) <= 1e-5 and float(res.rot_err[0]) <= 1e-4
    assert float(res.pos_err[1]) > 3.0
    pe, re, ok = ik.result.evaluate(robot, far, "frames", res.q[None], 1e-5, 1e-4, frames=frames,
                                    kinds=["pose", "pose"], best=[False, False])
    torch.testing.assert_close(res.pos_err, pe[0], rtol=0, atol=1e-15)
    assert bool(robot.within_limits(res.q))
    # groups out of the dict's order (the left arm's two frames one group): errors per frame in
    # the dict's order
    three = ["left_gripper", "right_gripper", "left_lower_forearm"]
    T3 = robot.fk(q[3], frame=three)
    tg = {"left_gripper": T3[0], "right_gripper": T3[1], "left_lower_forearm": T3[2, :3, 3]}
    r3 = ik.solve(robot, tg, generator=gen(83))
    pe, re, ok = ik.result.evaluate(robot, tg, "frames", r3.q[None], 1e-5, 1e-4, frames=three,
                                    kinds=["pose", "pose", "position"], best=[False] * 3)
    assert bool(r3.success) and bool(ok[0])
    torch.testing.assert_close(r3.pos_err, pe[0], rtol=0, atol=1e-15)
    torch.testing.assert_close(r3.rot_err, re[0], rtol=0, atol=1e-15)
    # warm: from q0 near the answer, the hands move, the head stays where q0 has it
    q0 = robot.clamp(q[2] + 0.05)
    warm = ik.solve(robot, {f: torch.from_numpy(T[2, j]) for j, f in enumerate(frames)}, q0=q0)
    assert bool(warm.success)
    head = robot.joint_names.index("head_pan")
    assert float(warm.q[head]) == float(q0[head])


def test_a_single_targets_seed_lookup_is_the_batch_lookup(robots):
    # SeedTable.nearest of one target (a few array operations) returns the entries, in the
    # order, that the same target gets in a batch: in its cell, in the whole table (a target far
    # outside the workspace), with and without a rotation, one entry and several.
    from difik.ik.seeds import SeedTable

    robot = robots("panda")
    ik.solve(robot, robot.fk(robot.sample(1, gen(40)))[0])
    table = robot.data.ik["seed_table"]
    T = robot.fk(robot.sample(40, gen(41))).numpy()
    T[30:, :3, 3] += 5.0
    for i in range(40):
        for k in (1, 3, 6, 12):
            for R in (T[i:i + 1, :3, :3], None):
                one = table.nearest(T[i:i + 1, :3, 3], R, k, 0.7)
                two = SeedTable.nearest(table, np.repeat(T[i:i + 1, :3, 3], 2, 0),
                                        None if R is None else np.repeat(R, 2, 0), k, 0.7)
                np.testing.assert_array_equal(one, two[:1])


def test_a_single_targets_groups_seed_lookup_is_the_batch_lookup(robots):
    # The groups' table of one target (each gripper's rows straight from its frame's table)
    # returns the seeds that the same target gets in a batch (through each group's
    # FramesTable): poses and a position, in and out of the workspace, one seed and several.
    from difik.ik import sx
    from difik.ik.numerical import frame_groups

    robot = robots("baxter")
    frames = ["left_gripper", "right_gripper"]
    T = robot.fk(robot.sample(20, gen(42)), frame=frames).numpy()
    T[15:, 1, :3, 3] += 5.0
    opt = ik.IKOptions()
    for kinds in (["pose", "pose"], ["position", "pose"]):
        kern = sx.groups_kernel(robot, opt, frame_groups(robot, frames), frames, kinds,
                                [1.0, 1.0])
        assert kern.table.one is not None
        for i in range(20):
            tgt = np.concatenate([np.concatenate([T[i, j, :3, 3], T[i, j, :3, :3].ravel()])
                                  for j in range(2)])[None]
            for k in (1, 3, 12):
                one = kern.table.nearest_rows(tgt, k, 0.7)
                two = kern.table.nearest_rows(np.repeat(tgt, 2, 0), k, 0.7)
                np.testing.assert_array_equal(one, two[:1])


def test_single_call_inputs_are_refused_as_in_batches(robots):
    robot = robots("panda")
    T = robot.fk(robot.sample(1, gen(7)))[0]
    with pytest.raises(ShapeError, match="kind='position'"):
        ik.solve(robot, T[:3, :3])
    bad = T.clone()
    bad[0, 3] = float("nan")
    with pytest.raises(InvalidTargetError, match="NaN"):
        ik.solve(robot, bad)
    bad = T.clone()
    bad[:3, :3] *= 1.01
    with pytest.raises(InvalidTargetError, match="orthonormal"):
        ik.solve(robot, bad)
    bad = T.clone()
    bad[:3, 0] *= -1.0
    with pytest.raises(InvalidTargetError, match="reflection"):
        ik.solve(robot, bad)
    with pytest.raises(ShapeError, match="dof = 7"):
        ik.solve(robot, T, q0=torch.zeros(6, dtype=torch.float64))
    with pytest.raises(InvalidArgumentError, match="NaN"):
        ik.solve(robot, T, q_ref=torch.full((7,), float("nan"), dtype=torch.float64))
    with pytest.raises(InvalidArgumentError, match="num_seeds"):
        ik.solve(robot, T, num_seeds=0)
    with pytest.raises(ShapeError, match=r"\(\*batch, 4, 4\) poses"):
        ik.solve(robot, T[:3, 3], kind="pose")


def test_single_calls_in_float32_and_from_numpy(robots):
    robot = robots("panda", torch.float32)
    T = robot.fk(robot.sample(1, gen(8)))[0]
    res = ik.solve(robot, T, generator=gen(9))  # the general path (float32 result)
    assert res.q.dtype == torch.float32 and bool(res.success)
    robot64 = robots("panda")
    T64 = robot64.fk(robot64.sample(1, gen(8)))[0]
    res = ik.solve(robot64, T64.numpy(), generator=gen(9))
    assert res.q.dtype == torch.float64 and bool(res.success)


def test_threads_share_a_kernel(robots):
    # Each thread has its own row workspaces: concurrent solves on one robot do not mix.
    robot = robots("panda")
    T = robot.fk(robot.sample(24, gen(10)))
    ik.solve(robot, T[0])  # build the kernel and the table once
    out = [None] * 24

    def work(lo):
        g = gen(lo)
        for i in range(lo, lo + 12):
            out[i] = ik.solve(robot, T[i], generator=g)

    ts = [threading.Thread(target=work, args=(lo,)) for lo in (0, 12)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for i, r in enumerate(out):
        assert bool(r.success)
        pe, re, _ = ik.result.evaluate(robot, T[i], "pose", r.q, 1e-5, 1e-4)
        assert float(pe) <= 1e-5 and float(re) <= 1e-4


@pytest.mark.parametrize("ref", [False, True])
def test_first_blocks_equal_their_iterations(robots, ref):
    # The first block of a solve starts with the seeds' evaluation alone (the step folded away
    # for rows known to be fresh): the same state as that many generic iterations.
    robot = robots("panda")
    opt = IKOptions()
    kern = sx.kernel(robot, True, opt, ref=ref)
    q = robot.sample(6, gen(14))
    T_t = robot.fk(robot.clamp(q + 0.1))
    tgt = np.concatenate([T_t[:, :3, 3].numpy(), T_t[:, :3, :3].reshape(6, 9).numpy()], 1)
    out = []
    for blocks in ([("first", sx.FIRST_WARM)], [1] * sx.FIRST_WARM):
        ws = kern.rows(6)
        ws.state[:] = kern.fresh_row
        ws.state[:, kern.L.q] = q.numpy()
        ws.tgt[:] = tgt
        if ref:
            ws.q_ref[:] = q.numpy()
        for b in blocks:
            X = ws.run(b)
        out.append(X.copy())
    np.testing.assert_array_equal(out[0], out[1])


def test_single_calls_wrap_continuous_joints_and_solve_prismatic_ones(robots):
    import math

    from test_ik_numerical import PRISMATIC_URDF

    import difik

    robot = robots("planar_3link")  # continuous joints
    q_true = robot.sample(4, gen(15))
    p = robot.fk(q_true)[:, :3, 3]
    for i in range(4):
        q0 = q_true[i] + 2 * math.pi * torch.tensor([3.0, -5.0, 7.0], dtype=torch.float64)
        res = ik.solve(robot, p[i], q0=q0, num_seeds=0, restarts=False)
        assert bool(res.success) and int(res.iterations) == 0  # wrapped: at the solution
        assert bool(((res.q >= -math.pi) & (res.q < math.pi)).all())
    robot = difik.load(PRISMATIC_URDF)
    T = robot.fk(robot.sample(4, gen(16)))
    for i in range(4):
        assert bool(ik.solve(robot, T[i], generator=gen(17 + i)).success)


def test_the_two_loops_take_the_same_steps(robots):
    """The PyTorch loop (large batches) and the SX loop (everything else) are one step rule
    written twice: from the same warm seeds, without random seeds or restarts, they return the
    same answers after the same number of iterations."""
    from difik.ik import numerical

    robot = robots("panda")
    g = gen(40)
    q_true = robot.sample(16, g)
    T = robot.fk(q_true)
    q0 = robot.clamp(q_true + 0.15 * torch.randn(16, 7, generator=g, dtype=torch.float64))
    opt = IKOptions(num_seeds=0, restarts=False)
    problem = numerical.build_problem(robot, T, q0)
    q_torch, it_torch, _ = numerical._solve_problem(problem, opt, None)
    res = ik.solve(robot, T, q0=q0, options=opt)
    assert res.extra["path"] == "lean" and bool(res.success.all())
    torch.testing.assert_close(res.q, q_torch, rtol=0, atol=1e-10)
    torch.testing.assert_close(res.iterations, it_torch, rtol=0, atol=0)


# -- the compiled backend (difik.jit): the same answers as the VM, and the VM as the fallback

from difik import jit

needs_cc = pytest.mark.skipif(jit.compiler() is None or jit.mode() == "off",
                              reason="no C compiler (or DIFIK_SX_JIT=0): the VM alone")


def on_backend(robot, backend):
    ks = sx.kernels(robot)
    assert ks
    for k in ks:
        assert k.use_backend(backend), f"{backend} unavailable: {k.jit.state}"


def both_backends(robot, calls):
    """``calls()`` -> list of IKResult, on the VM and then compiled (same generators)."""
    calls()  # build the kernels
    out = {}
    for b in ("vm", "c"):
        on_backend(robot, b)
        out[b] = calls()
    on_backend(robot, "vm")
    return out["vm"], out["c"]


def assert_same(vm, c):
    assert len(vm) == len(c)
    for a, b in zip(vm, c):
        torch.testing.assert_close(b.q, a.q, rtol=0, atol=0)
        assert torch.equal(b.iterations, a.iterations)
        assert torch.equal(b.success, a.success)
        assert torch.equal(b.extra["seeds_used"], a.extra["seeds_used"])
        torch.testing.assert_close(b.pos_err, a.pos_err, rtol=0, atol=1e-15)
        torch.testing.assert_close(b.rot_err, a.rot_err, rtol=0, atol=1e-15)


@needs_cc
@pytest.mark.parametrize("case", ["pose", "position", "batch", "best_effort", "q_ref"])
def test_compiled_and_vm_give_the_same_answers(robots, case):
    # Cold starts with restarts (Panda poses, SO-101 positions), a batch with restarts and
    # growth, best effort (SO-101: candidates compared), q_ref (warm, SO-101 positions).
    name = "panda" if case in ("pose", "batch") else "so101"
    robot = robots(name)
    q = robot.sample(12, gen(50))
    T = robot.fk(q)
    if case == "pose":
        def calls():
            return [ik.solve(robot, T[i], generator=gen(60 + i)) for i in range(12)]
    elif case == "position":
        def calls():
            return [ik.solve(robot, T[i, :3, 3], generator=gen(60 + i)) for i in range(12)]
    elif case == "batch":
        def calls():
            return [ik.solve(robot, T, generator=gen(60))]
    elif case == "best_effort":
        from difik.geometry import skew

        turn = torch.linalg.matrix_exp(skew(0.05 * torch.randn(12, 3, generator=gen(51),
                                                                 dtype=torch.float64)))
        T = T.clone()
        T[:, :3, :3] = T[:, :3, :3] @ turn

        def calls():
            return [ik.solve(robot, T[i], rotation="best_effort", generator=gen(60 + i))
                    for i in range(12)]
    else:
        q0 = robot.clamp(q + 0.1)

        def calls():
            return [ik.solve(robot, T[i, :3, 3], q0=q0[i], q_ref=q0[i]) for i in range(12)]
    vm, c = both_backends(robot, calls)
    assert_same(vm, c)
    assert float(torch.cat([r.success.reshape(-1) for r in vm]).float().mean()) >= 11 / 12


@needs_cc
def test_compiled_and_vm_agree_on_a_floating_humanoid_with_several_frames():
    # The G1 (floating base: the lifted tree) with both hands as positions from its neutral.
    import difik

    g1 = difik.load("g1", floating=True)
    hands = ["left_rubber_hand", "right_rubber_hand"]
    P = g1.fk(g1.sample(4, gen(52)), frame=hands)[..., :3, 3]

    def calls():
        return [ik.solve(g1, {f: P[i, j] for j, f in enumerate(hands)}, q0=g1.neutral(),
                         generator=gen(70 + i)) for i in range(4)]

    vm, c = both_backends(g1, calls)
    assert_same(vm, c)


def test_a_tracking_call_of_two_groups_takes_each_groups_own_steps(robots):
    # q_ref: one target of two hands runs both arms' q_ref rows side by side; without restarts
    # (warm starts that converge) every arm's answer is bit for bit the one its own loop gives
    # (a batch runs a loop per group: the same target twice).
    robot = robots("baxter")
    frames = ["left_gripper", "right_gripper"]
    q = robot.sample(1, gen(84))[0]
    qs = torch.stack([robot.clamp(q + 0.02 * k) for k in range(8)])
    T = robot.fk(qs, frame=frames)
    q_prev = qs[0]
    for k in range(1, 8):
        one = ik.solve(robot, {f: T[k, j] for j, f in enumerate(frames)}, q0=q_prev,
                       q_ref=q_prev)
        two = ik.solve(robot, {f: T[k, j].expand(2, 4, 4) for j, f in enumerate(frames)},
                       q0=q_prev.expand(2, -1), q_ref=q_prev.expand(2, -1))
        assert bool(one.success) and int(one.extra["seeds_used"]) == 1
        torch.testing.assert_close(one.q, two.q[0], rtol=0, atol=0)
        assert int(one.iterations) == int(two.iterations[0])
        q_prev = one.q
    assert any(type(k).__name__ == "GroupsKernel" and k.ref for k in sx.kernels(robot))


@needs_cc
def test_compiled_and_vm_agree_on_a_single_call_of_two_groups():
    # Baxter's two grippers, one target per call: the groups' kernel (and its groups' own
    # kernels, which run the last group open) compiled and in the VM.
    import difik

    robot = difik.load("baxter")  # its own kernels alone are compiled
    frames = ["left_gripper", "right_gripper"]
    T = robot.fk(robot.sample(6, gen(53)), frame=frames)
    T[5, 1, 0, 3] += 5.0  # out of reach: the loop runs to its budget, rows grown

    q0 = robot.clamp(robot.sample(1, gen(54))[0])

    def calls():
        return [ik.solve(robot, {f: T[i, j] for j, f in enumerate(frames)},
                         generator=gen(90 + i)) for i in range(6)] + [
            ik.solve(robot, {f: T[i, j] for j, f in enumerate(frames)}, q0=q0, q_ref=q0,
                     generator=gen(96 + i)) for i in range(2)]

    vm, c = both_backends(robot, calls)
    assert_same(vm, c)
    assert [bool(r.success) for r in vm] == [True] * 5 + [False] + [True] * 2
    assert any(type(k).__name__ == "GroupsKernel" for k in sx.kernels(robot))


@needs_cc
@pytest.mark.parametrize("name, rotation", [("panda", "full"), ("so101", "best_effort")])
def test_compiled_and_vm_trackers_take_the_same_ticks(robots, name, rotation):
    from test_ik_tracker import circle

    robot = robots(name)
    if name == "panda":
        q0 = robot.clamp(torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
                                      dtype=torch.float64))
    else:
        q0 = robot.clamp((robot.lower + robot.upper) / 2)
    T = circle(robot.fk(q0), 0.1 if name == "panda" else 0.04, 100, 1)
    out = {}
    for b in ("vm", "c"):
        tr = ik.Tracker(robot, q0=q0, dt=0.01, rotation=rotation)
        tr.step(T[0])
        for prog in tr._programs.values():
            assert prog.use_backend(b)
        tr.reset(q0)
        out[b] = [tr.step(T[k]) for k in range(len(T))]
    for a, c in zip(out["vm"], out["c"]):
        torch.testing.assert_close(c.q, a.q, rtol=0, atol=0)
        assert torch.equal(c.iterations, a.iterations) and torch.equal(c.success, a.success)
        torch.testing.assert_close(c.pos_err, a.pos_err, rtol=0, atol=1e-15)


def fresh_kernel(robot):
    """A new kernel (not the robot's cached one): a new library, asked for the first time."""
    return sx.Kernel(robot, False, IKOptions(), ref=False)


@needs_cc
def test_a_compiled_library_is_cached_on_disk(robots, tmp_path, monkeypatch):
    monkeypatch.setenv("DIFIK_CACHE_DIR", str(tmp_path))
    robot = robots("planar_3link")
    k1 = fresh_kernel(robot)
    assert k1.backend == "vm" and k1.jit.state == "new"  # nothing cached, nothing compiled
    assert k1.use_backend("c") and k1.jit.compile_s > 0
    assert [p.name for p in tmp_path.glob("*.so")] == [k1.jit.path.name]
    k2 = fresh_kernel(robot)  # a second process: found at once, no compile
    assert k2.backend == "c" and k2.jit.compile_s is None and k2.jit.path == k1.jit.path
    monkeypatch.setenv("DIFIK_SX_CFLAGS", "-O0 -ffp-contract=off")  # other flags: another file
    k3 = fresh_kernel(robot)
    assert k3.backend == "vm" and k3.jit._target() != k1.jit.path


@needs_cc
def test_the_compile_starts_in_the_background_once_it_pays(robots, tmp_path, monkeypatch):
    monkeypatch.setenv("DIFIK_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(jit, "COMPILE_AFTER_S", 0.0)
    robot = robots("planar_3link")
    kern = fresh_kernel(robot)
    p = robot.fk(robot.sample(2, gen(53)))[:, :3, 3].numpy()
    tgt = np.zeros((1, 12))
    q = []
    for i in range(2):
        tgt[0, :3] = p[i]
        out = sx_solve.solve(kern, tgt, np.zeros((1, 0, 3)), None, IKOptions(),
                       kern.sampler(gen(54)))
        q.append((kern.backend, out[0]))  # the backend the next call starts with
        if i == 0:
            assert kern.jit.state in ("queued", "built", "loaded")
            kern.jit._done.wait(120)
    assert [b for b, _ in q] == ["vm", "c"]


def test_no_compiler_means_the_vm_silently(robots, monkeypatch, recwarn):
    monkeypatch.setattr(jit, "_compiler", False)
    robot = robots("planar_3link")
    kern = fresh_kernel(robot)
    assert not kern.use_backend("c") and kern.backend == "vm" and kern.jit.state == "failed"
    assert not [w for w in recwarn if "difik" in str(w.message)]


@pytest.mark.parametrize("failure", ["compiler", "cache"])
def test_a_failed_compile_falls_back_to_the_vm_with_one_warning(robots, tmp_path, monkeypatch,
                                                                failure):
    if failure == "compiler":  # a compiler that exits 1
        monkeypatch.setattr(jit, "_compiler", ("/bin/false", "false 1.0"))
        monkeypatch.setenv("DIFIK_CACHE_DIR", str(tmp_path))
    else:  # a cache directory that cannot be made (a file is in the way)
        monkeypatch.setattr(jit, "_compiler", jit.compiler() or ("/bin/false", "false 1.0"))
        (tmp_path / "file").write_text("")
        monkeypatch.setenv("DIFIK_CACHE_DIR", str(tmp_path / "file" / "sx"))
    monkeypatch.setattr(jit, "_warned", False)
    monkeypatch.setenv("DIFIK_SX_JIT", "1")
    robot = robots("planar_3link")
    p = robot.fk(robot.sample(3, gen(55)))[:, :3, 3]
    want = [ik.solve(robot, p[i], generator=gen(56 + i)) for i in range(3)]
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        kerns = [fresh_kernel(robot) for _ in range(2)]  # two libraries fail: one warning
        used = [k.use_backend("c") for k in kerns]
    assert used == [False, False] and [k.backend for k in kerns] == ["vm", "vm"]
    assert [k.jit.state for k in kerns] == ["failed", "failed"]
    ours = [w for w in record if "difik" in str(w.message)]
    assert len(ours) == 1 and issubclass(ours[0].category, RuntimeWarning)
    assert "virtual machine" in str(ours[0].message)
    got = [ik.solve(robot, p[i], generator=gen(56 + i)) for i in range(3)]  # still solved
    for a, b in zip(want, got):
        torch.testing.assert_close(b.q, a.q, rtol=0, atol=0)


def test_jit_off_by_environment(robots, monkeypatch):
    monkeypatch.setenv("DIFIK_SX_JIT", "0")
    assert jit.mode() == "off"
    kern = fresh_kernel(robots("planar_3link"))
    assert kern.backend == "vm" and not kern.use_backend("c")
