"""Whole robots: kinematic trees, every frame, points on frames, mimic joints.

Every URDF of example-robot-data loaded whole against Pinocchio (every frame's pose, point
Jacobians of several frames), finite differences, autograd, generated random trees, both kernel
paths, and the errors for broken trees and bad arguments."""

import glob

import numpy as np
import pytest
import torch
from urdfgen import random_tree

import difik
from difik import errors, kinematics
from difik.reference import Reference, compare
from difik.urdf import example_robot_data_dir

TOL64 = 1e-12
FILES = sorted(glob.glob(str(example_robot_data_dir() / "**" / "*.urdf"), recursive=True))
NOT_ROBOTS = ("ur3.urdf", "quadrotor_base.urdf", "iris_simple.urdf")  # a stub, rigid bodies
# Its psyonic hands' mimic joints name masters without their "Left_"/"Right_" prefix.
BROKEN_MIMIC = ("alex_psyonic_hands.urdf",)
TREES = ["baxter", "allegro_right", "allegro_left", "talos", "g1", "g1_with_hand", "tiago_dual", "panda_full"]


def _points(n, seed):
    return torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _some_frames(robot, k=4, seed=0):
    rng = np.random.default_rng(seed)
    movable = [f for i, f in enumerate(robot.frames) if robot.tree.frame_joint[i] >= 0]
    leaves = [f for f in robot.leaves if f in movable]
    pick = list(rng.choice(movable, size=min(k, len(movable)), replace=False))
    return list(dict.fromkeys(leaves[:2] + pick))


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.split("robots/")[-1])
def test_every_urdf_loads_whole_and_matches_pinocchio(path):
    text = open(path, encoding="utf-8").read()
    if path.endswith(NOT_ROBOTS):
        with pytest.raises(difik.URDFParseError):
            difik.load(text)
        return
    if path.endswith(BROKEN_MIMIC):
        with pytest.raises(difik.URDFParseError, match="Left_index_q1"):  # the name it meant
            difik.load(text)
        with pytest.warns(UserWarning, match="independent joint"):
            robot = difik.load(text, missing_mimic="independent")
    else:
        robot = difik.load(text)
    if robot.ee is None:  # several leaves: the whole tree
        n_movable = len(robot.tree.joint_names)
        assert robot.dof == n_movable - len(robot.mimic)
    q = robot.sample(3, generator=torch.Generator().manual_seed(0))
    frames = _some_frames(robot)
    err = compare(robot, q, jacobian_frames=frames, points=_points(len(frames), 1).tolist())
    assert max(err.values()) < TOL64, err


@pytest.mark.parametrize("name", TREES)
@pytest.mark.parametrize("n", [5, kinematics.SOA_MIN_BATCH + 3])
def test_named_trees_every_frame_and_multi_frame_jacobians(robots, name, n):
    robot = robots(name)
    q = robot.sample(n, generator=torch.Generator().manual_seed(n))
    ref = Reference(robot)
    rows = slice(0, n, max(1, n // 6))  # Pinocchio on a few rows of the batch
    P = robot.frame_poses(q)
    assert P.shape == (n, len(robot.frames), 4, 4)
    np.testing.assert_allclose(P[rows].numpy(), ref.frame_poses(q[rows]), atol=TOL64, rtol=0)
    frames = _some_frames(robot, k=3, seed=n)
    pts = _points(len(frames), 2)
    T, J = robot.fk_and_jacobian(q, frame=frames, point=pts)
    assert T.shape == (n, len(frames), 4, 4) and J.shape == (n, len(frames), 6, robot.dof)
    for k, f in enumerate(frames):
        J_ref = ref.frame_jacobian(q[rows], f, pts[k].tolist())
        np.testing.assert_allclose(J[rows, k].numpy(), J_ref, atol=TOL64, rtol=0)
        # the single-frame (chain) path and the tree path agree
        torch.testing.assert_close(J[:, k], robot.jacobian(q, frame=f, point=pts[k]),
                                   atol=1e-14, rtol=0)
        torch.testing.assert_close(T[:, k], robot.fk(q, frame=f), atol=1e-14, rtol=0)


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("n", [4, kinematics.SOA_MIN_BATCH])
def test_random_trees_match_pinocchio(seed, n):
    robot = difik.load(random_tree(seed))
    q = robot.sample(n, generator=torch.Generator().manual_seed(seed))
    q = q + 0.3 * torch.randn(q.shape, generator=torch.Generator().manual_seed(1), dtype=q.dtype)
    frames = robot.frames[1:]
    pts = _points(len(frames), seed)
    ref = Reference(robot)
    rows = slice(0, n, max(1, n // 4))
    np.testing.assert_allclose(robot.frame_poses(q)[rows].numpy(), ref.frame_poses(q[rows]),
                               atol=TOL64, rtol=0)
    J = robot.jacobian(q, frame=frames, point=pts)
    for k, f in enumerate(frames):
        np.testing.assert_allclose(J[rows, k].numpy(), ref.frame_jacobian(q[rows], f, pts[k].tolist()),
                                   atol=TOL64, rtol=0)


def test_random_trees_cover_the_cases():
    types, mimic, offsets, chained = set(), 0, 0, 0
    for seed in range(10):
        robot = difik.load(random_tree(seed))
        types |= set(robot.tree.joint_types)
        mimic += len(robot.mimic)
        offsets += sum(m.offset != 0 for m in robot.mimic)
        raw = {j.name: j for j in difik.urdf.parse_urdf(robot.urdf).joints}
        chained += sum(raw[raw[m.joint].mimic.joint].mimic is not None for m in robot.mimic)
        assert robot.ee is None and len(robot.leaves) > 1
    assert types == {"revolute", "continuous", "prismatic"}
    assert mimic > 10 and offsets > 5 and chained > 0  # mimic of a mimic included


def _fd_jacobian(robot, q, frame, point, h=1e-6):
    """Central differences of the point's position and of the frame's rotation."""
    p = torch.as_tensor(point, dtype=q.dtype)
    cols = []
    for i in range(robot.dof):
        e = torch.zeros_like(q)
        e[..., i] = h
        Tp, Tm = robot.fk(q + e, frame=frame), robot.fk(q - e, frame=frame)
        dp = ((Tp[..., :3, :3] @ p + Tp[..., :3, 3]) - (Tm[..., :3, :3] @ p + Tm[..., :3, 3])) / (2 * h)
        T0 = robot.fk(q, frame=frame)
        W = (Tp[..., :3, :3] - Tm[..., :3, :3]) / (2 * h) @ T0[..., :3, :3].transpose(-1, -2)
        w = torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)
        cols.append(torch.cat([dp, w], -1))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("name,frame", [("panda_full", "panda_rightfinger"),
                                        ("talos", "gripper_left_fingertip_3_link"),
                                        ("baxter", "r_gripper_r_finger_tip")])
def test_mimic_jacobians_match_finite_differences(robots, name, frame):
    robot = robots(name)
    assert robot.mimic
    q = robot.sample(3, generator=torch.Generator().manual_seed(0))
    pt = [0.01, -0.02, 0.03]
    torch.testing.assert_close(robot.jacobian(q, frame=frame, point=pt),
                               _fd_jacobian(robot, q, frame, pt), atol=1e-8, rtol=0)


def test_mimic_joints_are_not_coordinates(robots):
    full = robots("panda_full")
    assert full.dof == 8 and "panda_finger_joint2" not in full.joint_names
    (m,) = full.mimic
    assert (m.joint, m.master, m.multiplier, m.offset) == ("panda_finger_joint2",
                                                           "panda_finger_joint1", 1.0, 0.0)
    q = full.sample(4, generator=torch.Generator().manual_seed(0))
    T = full.fk(q, frame=["panda_leftfinger", "panda_rightfinger", "panda_hand"])
    # the fingers open symmetrically about the hand: both move by q_finger along opposite y
    gap = (T[:, 0, :3, 3] - T[:, 1, :3, 3]).norm(dim=-1)
    torch.testing.assert_close(gap, 2 * q[:, 7], atol=1e-12, rtol=0)
    # the arm part agrees with the chain robot
    arm = robots("panda")
    torch.testing.assert_close(full.fk(q), arm.fk(q[:, :7]), atol=1e-15, rtol=0)
    J = full.jacobian(q, frame="panda_rightfinger")
    assert J[..., 7].abs().max() > 0.5  # the master's column carries the mimic finger


def test_jacobian_columns_zero_for_joints_that_do_not_move_the_frame(robots):
    robot = robots("baxter")
    q = robot.sample(2, generator=torch.Generator().manual_seed(0))
    J = robot.jacobian(q, frame=["left_gripper", "right_gripper"])
    left = [i for i, n in enumerate(robot.joint_names) if n.startswith("left_")]
    right = [i for i, n in enumerate(robot.joint_names) if n.startswith("right_")]
    assert J[:, 0, :, right].abs().max() == 0 and J[:, 1, :, left].abs().max() == 0
    assert J[:, 0, :, left].abs().max() > 0.1 and J[:, 1, :, right].abs().max() > 0.1


@pytest.mark.parametrize("n", [3, kinematics.SOA_MIN_BATCH])
def test_autograd_through_tree_paths(n):
    robot = difik.load(random_tree(3))
    frames = robot.leaves[:2]
    q = robot.sample(n, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    T, J = robot.fk_and_jacobian(q, frame=frames, point=[0.1, 0.0, 0.2])
    # dp/dq from autograd equals the Jacobian's v rows at that point
    p = T[..., :3, :3] @ torch.tensor([0.1, 0.0, 0.2], dtype=q.dtype) + T[..., :3, 3]
    for k in range(len(frames)):
        for r in range(3):
            (g,) = torch.autograd.grad(p[:, k, r].sum(), q, retain_graph=True)
            torch.testing.assert_close(g, J[:, k, r].detach(), atol=1e-12, rtol=0)
    (J.square().sum() + T.sum()).backward()
    assert torch.isfinite(q.grad).all()


def test_gradcheck_tree():
    robot = difik.load(random_tree(5))
    q = robot.sample(1, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    fr = robot.leaves[:2]
    assert torch.autograd.gradcheck(lambda x: robot.fk_and_jacobian(x, frame=fr, point=[0.1, 0.2, 0.3]),
                                    (q,))
    # second order: a manipulability-like loss on the Jacobians
    assert torch.autograd.gradgradcheck(
        lambda x: robot.jacobian(x, frame=fr).square().sum((-1, -2)), (q,))


@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2)])
def test_batch_shapes(robots, batch):
    robot = robots("allegro_right")
    q = torch.zeros(*batch, robot.dof, dtype=torch.float64)
    tips = ["link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip"]
    assert robot.frame_poses(q).shape == (*batch, len(robot.frames), 4, 4)
    assert robot.fk(q, frame=tips).shape == (*batch, 4, 4, 4)
    assert robot.fk(q, frame=tips[0]).shape == (*batch, 4, 4)
    assert robot.jacobian(q, frame=tips).shape == (*batch, 4, 6, robot.dof)
    assert robot.jacobian(q, frame=tips[1], point=[0, 0, 0.01]).shape == (*batch, 6, robot.dof)
    pts = torch.zeros(4, 3)
    assert robot.fk_and_jacobian(q, frame=tips, point=pts)[1].shape == (*batch, 4, 6, robot.dof)
    assert robot.frame_poses(torch.zeros(0, robot.dof)).shape == (0, len(robot.frames), 4, 4)


@pytest.mark.parametrize("name", ["talos", "allegro_right"])
@pytest.mark.parametrize("n", [7, kinematics.SOA_MIN_BATCH])
def test_float32_tree_matches_float64(robots, name, n):
    r64, r32 = robots(name), robots(name, torch.float32)
    q = r64.sample(n, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(r32.frame_poses(q).double(), r64.frame_poses(q), atol=2e-5, rtol=0)


def test_frames_order_base_first_depth_first(robots):
    robot = robots("baxter")
    assert robot.frames[0] == robot.base
    # depth first: every frame's parent comes before it, and a subtree is contiguous
    parent = robot.tree.frame_parent
    assert all(parent[i] < i for i in range(1, len(parent)))
    for i in range(len(parent)):  # the descendants of i are the frames right after it
        desc, j = set(), i + 1
        while j < len(parent) and (parent[j] == i or parent[j] in desc):
            desc.add(j)
            j += 1
        assert all(parent[k] != i and parent[k] not in desc for k in range(j, len(parent)))


def test_chain_robots_keep_their_end_effector_and_joints(robots):
    for name, ee, dof in [("panda", "panda_hand", 7), ("baxter_left", "left_gripper", 7),
                          ("baxter_right", "right_gripper", 7), ("talos_left_arm",
                                                                  "gripper_left_base_link", 6)]:
        robot = robots(name)
        assert robot.is_chain and robot.ee == ee and robot.dof == dof
    whole = robots("baxter")
    assert whole.ee is None and whole.dof == 17
    chain = difik.load("baxter", ee="right_gripper")
    assert chain.dof == 7 and chain.joint_names == robots("baxter_right").joint_names


# ------------------------------------------------------------------------------- bad input


def test_unknown_frame_lists_frames_closest_first(robots):
    robot = robots("baxter")
    with pytest.raises(errors.UnknownLinkError) as ei:
        robot.fk(robot.sample(1), frame="left_griper")
    assert isinstance(ei.value, KeyError)
    assert ei.value.candidates[0] == "left_gripper"
    assert set(ei.value.candidates) == set(robot.frames)
    with pytest.raises(errors.UnknownLinkError):
        robot.jacobian(robot.sample(1), frame=["left_gripper", "nope"])


@pytest.mark.parametrize("point,frames", [([0, 0], "left_gripper"), ([[0, 0, 0]] * 2, "left_gripper"),
                                          ([[0, 0, 0]] * 3, ["left_gripper", "right_gripper"]),
                                          (np.zeros((2, 2)), ["left_gripper", "right_gripper"])])
def test_point_of_the_wrong_shape(robots, point, frames):
    robot = robots("baxter")
    with pytest.raises(errors.ShapeError, match="point"):
        robot.jacobian(robot.sample(1), frame=frames, point=point)


def test_point_not_finite(robots):
    robot = robots("panda")
    with pytest.raises(errors.InvalidArgumentError, match="NaN"):
        robot.jacobian(robot.sample(1), point=[0, float("nan"), 0])


def test_frame_of_the_wrong_type(robots):
    robot = robots("panda")
    for bad in (3, [], [1, 2]):
        with pytest.raises(errors.InputTypeError):
            robot.fk(robot.sample(1), frame=bad)


def _urdf(joints, links=("a", "b", "c")):
    body = "".join(f"<link name='{n}'/>" for n in links)
    return f"<robot name='t'>{body}{joints}</robot>"


def _joint(name, parent, child, extra="", jtype="revolute"):
    return (f"<joint name='{name}' type='{jtype}'><parent link='{parent}'/><child link='{child}'/>"
            f"<axis xyz='0 0 1'/><limit lower='-1' upper='1' effort='1' velocity='1'/>{extra}"
            "</joint>")


def test_mimic_master_that_does_not_exist():
    text = _urdf(_joint("j1", "a", "b") + _joint("j2", "b", "c", "<mimic joint='ghost'/>"))
    with pytest.raises(errors.URDFParseError, match="ghost.*j1"):
        difik.load(text)


def test_mimic_cycle():
    text = _urdf(_joint("j1", "a", "b", "<mimic joint='j2'/>") +
                 _joint("j2", "b", "c", "<mimic joint='j1'/>"))
    with pytest.raises(errors.URDFParseError, match="cycle"):
        difik.load(text)


def test_link_with_two_parents():
    text = _urdf(_joint("j1", "a", "c") + _joint("j2", "b", "c") + _joint("j3", "a", "b"))
    with pytest.raises(errors.URDFParseError, match="two parent"):
        difik.load(text)


def test_joint_cycle():
    text = _urdf(_joint("j0", "a", "b") + _joint("j1", "b", "c") + _joint("j2", "c", "b"),
                 links=("a", "b", "c"))
    with pytest.raises(errors.URDFParseError, match="two parent|cycle"):
        difik.load(text)
    text = _urdf(_joint("j1", "b", "c") + _joint("j2", "c", "b"), links=("a", "b", "c"))
    with pytest.raises(errors.URDFParseError, match="cycle|root"):
        difik.load(text)


def test_joint_whose_child_link_is_missing():
    text = _urdf(_joint("j1", "a", "b") + _joint("j2", "b", "nowhere"), links=("a", "b"))
    with pytest.raises(errors.URDFParseError, match="child link 'nowhere'"):
        difik.load(text)


def test_floating_joint_in_a_tree_is_refused():
    text = _urdf(_joint("j1", "a", "b") + _joint("free", "a", "c", jtype="floating"))
    with pytest.raises(errors.UnsupportedJointError, match="floating"):
        difik.load(text)


@pytest.mark.parametrize("name,frame", [("baxter", "right_gripper"),
                                        ("panda_full", "panda_rightfinger"),
                                        ("talos", "gripper_left_fingertip_3_link"),
                                        ("baxter", "base")])
def test_casadi_kinematics_of_tree_frames_match_pinocchio(robots, name, frame):
    from difik import casadi_kinematics as ck

    robot = robots(name)
    q = robot.sample(3, generator=torch.Generator().manual_seed(0)).numpy()
    sk = ck.symbolic_kinematics(robot, frame=frame)
    ref = Reference(robot)
    T_ref = ref.frame_poses(q, [frame])[:, 0]
    J_ref = ref.frame_jacobian(q, frame)
    np.testing.assert_allclose(ck.evaluate_numeric(sk.fk, q), T_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(ck.evaluate_numeric(sk.jacobian, q), J_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(ck.evaluate_numeric(sk.jacobian_autodiff, q), J_ref, atol=1e-11,
                               rtol=0)


def test_chunked_large_batch_pass_matches_the_small_batch_pass(robots, monkeypatch):
    robot = robots("talos")
    q = robot.sample(kinematics.SOA_MIN_BATCH * 3 + 7, generator=torch.Generator().manual_seed(4))
    frames = ["gripper_left_fingertip_3_link", "left_sole_link", "rgbd_optical_frame"]
    monkeypatch.setattr(kinematics, "CACHE_BYTES", 1)  # chunks of SOA_MIN_BATCH: 4 of them
    T, J = robot.fk_and_jacobian(q, frame=frames, point=[0.01, 0.02, 0.03])
    P = robot.frame_poses(q)
    for b0 in range(0, len(q), 100):
        sl = slice(b0, b0 + 100)
        Ts, Js = robot.fk_and_jacobian(q[sl], frame=frames, point=[0.01, 0.02, 0.03])
        torch.testing.assert_close(T[sl], Ts, atol=1e-14, rtol=0)
        torch.testing.assert_close(J[sl], Js, atol=1e-14, rtol=0)
        torch.testing.assert_close(P[sl], robot.frame_poses(q[sl]), atol=1e-14, rtol=0)


def test_tree_kernel_chunked_jacobians_match_the_chain_path(robots, monkeypatch):
    # Robot.jacobian runs a few frames' Jacobians at large batches through their chains; the
    # tree kernel's own chunked Jacobian pass must agree with it.
    robot = robots("baxter")
    monkeypatch.setattr(kinematics, "CACHE_BYTES", 1)
    q = robot.sample(kinematics.SOA_MIN_BATCH * 2 + 5, generator=torch.Generator().manual_seed(5))
    frames = ["left_gripper", "right_gripper", "head"]
    idx = tuple(robot.frame_index(f) for f in frames)
    pts = torch.tensor([[0.0, 0.0, 0.1], [0.01, 0.0, 0.0], [0.0, 0.02, 0.0]], dtype=q.dtype)
    with torch.no_grad():
        T, J = robot._tree_kernel.frames(q, robot._tree_kernel.plan(idx), True, pts)
        T2, J2 = robot.fk_and_jacobian(q, frame=frames, point=pts)
    torch.testing.assert_close(T, T2, atol=1e-14, rtol=0)
    torch.testing.assert_close(J, J2, atol=1e-14, rtol=0)


def test_large_outputs_from_their_own_mapping(monkeypatch):
    # Outputs above kinematics.HUGE_MIN_BYTES come from their own huge-page mapping: the same
    # numbers as from the allocator, zeroed where asked, writable, alive as long as any view.
    robot = difik.load("allegro_right")
    q = robot.sample(600, torch.Generator().manual_seed(3))
    frames = ["link_3.0_tip", "link_7.0_tip"]
    with torch.no_grad():
        T0, J0 = robot.frame_poses(q), robot.jacobian(q, frame=frames)
        monkeypatch.setattr(kinematics, "HUGE_MIN_BYTES", 1 << 12)
        T1, J1 = robot.frame_poses(q), robot.jacobian(q, frame=frames)
    assert torch.equal(T0, T1) and torch.equal(J0, J1)
    z = kinematics.empty_output((300, 7, 6), torch.float64, torch.device("cpu"), zero=True)
    assert z.shape == (300, 7, 6) and not bool(z.any())
    view = z[5]
    del z
    view += 1.0  # the mapping outlives the tensor it was made for
    assert float(view.sum()) == 42.0


def test_runs_split_into_even_steps():
    assert kinematics._runs([]) == []
    assert kinematics._runs([4]) == [(0, 1, 4, 0)]
    # siblings (step 0), consecutive parents (step 1), any even step, then a step down
    assert kinematics._runs([2, 2, 2, 5, 6, 7, 3, 9]) == [
        (0, 3, 2, 0), (3, 6, 5, 1), (6, 8, 3, 6)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["talos", "baxter"])
def test_large_batch_frame_pass_matches_the_small_batch_pass(robots, monkeypatch, name, dtype):
    # The large-batch pass (structure of arrays, frames out of transposing GEMMs, its float32
    # and float64 variants) against the small-batch pass on the same configurations: chunks of
    # SOA_MIN_BATCH with a shorter tail, the whole tree and a few frames (the base among them),
    # bottom rows exactly (0, 0, 0, 1).
    robot = robots(name, dtype)
    monkeypatch.setattr(kinematics, "CACHE_BYTES", 1)
    q = robot.sample(kinematics.SOA_MIN_BATCH * 2 + 9, generator=torch.Generator().manual_seed(6))
    some = [robot.base] + _some_frames(robot, k=5, seed=3)
    tol = 1e-14 if dtype == torch.float64 else 2e-6
    with torch.no_grad():
        for frames in (robot.frames, some, [robot.base]):
            T = robot.fk(q, frame=frames)
            small = torch.cat([robot.fk(q[b0:b0 + 100], frame=frames)
                               for b0 in range(0, len(q), 100)])
            torch.testing.assert_close(T, small, atol=tol, rtol=0)
            bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype).expand_as(T[..., 3, :])
            assert torch.equal(T[..., 3, :], bottom)


def test_large_batch_frame_pass_from_two_threads(robots):
    # Each thread runs the pass in its own buffers: concurrent calls on one robot agree with
    # calls made one at a time.
    from concurrent.futures import ThreadPoolExecutor
    robot = robots("allegro_right", torch.float32)
    qs = [robot.sample(kinematics.SOA_MIN_BATCH * 4, generator=torch.Generator().manual_seed(s))
          for s in range(6)]
    with torch.no_grad():
        alone = [robot.frame_poses(q) for q in qs]
        with ThreadPoolExecutor(2) as ex:
            together = list(ex.map(robot.frame_poses, qs))
    for a, b in zip(alone, together):
        assert torch.equal(a, b)


def test_freed_large_outputs_are_reused_only_when_every_view_is_gone(monkeypatch):
    # A mapping returns to the pool when the last tensor on it dies; the next uninitialised
    # output of its size reuses it; zeroed outputs always map anew; the budget bounds the pool.
    import gc
    monkeypatch.setattr(kinematics, "HUGE_MIN_BYTES", 1 << 12)
    monkeypatch.setattr(kinematics, "POOL_MAX_BYTES", 1 << 24)
    kinematics.release_output_pool()
    cpu = torch.device("cpu")
    a = kinematics.empty_output((1000, 16), torch.float64, cpu)
    a.fill_(7.0)
    view = a[3:5]
    ptr = a.data_ptr()
    del a
    gc.collect()
    b = kinematics.empty_output((1000, 16), torch.float64, cpu)
    assert b.data_ptr() != ptr  # a view still holds the first mapping
    assert float(view.sum()) == 7.0 * 32
    del view
    gc.collect()
    c = kinematics.empty_output((1000, 16), torch.float64, cpu)
    assert c.data_ptr() == ptr  # reused
    del c
    gc.collect()
    z = kinematics.empty_output((1000, 16), torch.float64, cpu, zero=True)
    assert z.data_ptr() != ptr and not bool(z.any())  # zeroed: a fresh mapping
    kinematics.release_output_pool()
    assert kinematics._pool_bytes == 0 and not kinematics._pool
    monkeypatch.setattr(kinematics, "POOL_MAX_BYTES", 0)
    del b, z
    gc.collect()
    assert kinematics._pool_bytes == 0  # over the budget: unmapped, not kept


def test_strided_runs_cover_every_item_in_few_runs():
    # runs across fingers: the k-th link of every finger on consecutive slots of level k
    fp = [0, 1, 5, 9, 13, 13, 2, 6, 10, 14, 14, 3, 7, 11, 15, 15, 4, 8, 12, 16, 16]
    runs = kinematics._strided_runs(fp)
    assert len(runs) == 6 < len(kinematics._runs(fp))
    covered = sorted(a + stride * k for a, stride, count, _, _ in runs for k in range(count))
    assert covered == list(range(len(fp)))
    for a, stride, count, first, step in runs:
        assert step >= 0 and [fp[a + stride * k] for k in range(count)] == [
            first + step * k for k in range(count)]
    assert kinematics._strided_runs([]) == []
    # never more runs than consecutive runs
    for src in ([3, 3, 3, 1, 2], [0, 1, 2, 3], [5, 4, 3, 2], [0, 0, 1, 1, 2, 2]):
        assert len(kinematics._strided_runs(src)) <= len(kinematics._runs(src))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("source", ["allegro_right", "panda_full", "tiago_dual", 0, 3, 5, 8])
def test_frame_pass_matches_the_small_batch_pass_on_more_trees(robots, monkeypatch, source,
                                                               dtype):
    # The frame pass's first level (constant columns, turns and slides read from the offsets),
    # its two-op turns, the joint values from the selecting GEMM (no mimic joints) or the gather
    # (mimic joints: random trees), runs of frames across fingers; chunks with a shorter tail.
    if isinstance(source, int):
        robot = difik.load(random_tree(source), dtype=dtype)
    else:
        robot = robots(source, dtype)
    monkeypatch.setattr(kinematics, "CACHE_BYTES", 1)
    q = robot.sample(kinematics.SOA_MIN_BATCH * 2 + 9, generator=torch.Generator().manual_seed(7))
    tol = 1e-14 if dtype == torch.float64 else 2e-6
    with torch.no_grad():
        T = robot.frame_poses(q)
        small = torch.cat([robot.frame_poses(q[b0:b0 + 100]) for b0 in range(0, len(q), 100)])
    torch.testing.assert_close(T, small, atol=tol, rtol=0)
    assert torch.equal(T[..., 3, :], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype).expand_as(
        T[..., 3, :]))


def test_frame_pass_keeps_nan_in_its_configuration_and_its_joints(robots):
    # A NaN (or inf) joint value makes the frames it moves NaN, in its configuration only: the
    # selecting GEMM (0 * nan = nan) is not used for such a batch.
    robot = robots("allegro_right", torch.float32)
    q = robot.sample(600, generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        clean = robot.frame_poses(q)
        j = robot.joint_names.index("joint_5.0")
        q[5, j], q[7, j] = float("nan"), float("inf")
        T = robot.frame_poses(q)
    moved = [i for i, f in enumerate(robot.frames) if j in robot.chain(f).coord.tolist()]
    still = [i for i in range(len(robot.frames)) if i not in moved]
    assert moved and still
    for b in (5, 7):
        assert torch.isnan(T[b, moved, :3]).any(dim=(-1, -2)).all()
        assert torch.equal(T[b, still], clean[b, still])
    others = [b for b in range(len(q)) if b not in (5, 7)]
    assert torch.equal(T[others], clean[others])
