"""Floating bases against Pinocchio's free flyer: FK, Jacobians, integrate/difference, IK."""

import math
import re

import numpy as np
import pytest
import torch

import difik
from difik.floating import matrix_to_quat, quat_exp, quat_to_matrix
from difik.reference import Reference

pin = pytest.importorskip("pinocchio")

G1_FEET_HANDS = ["left_ankle_roll_link", "right_ankle_roll_link", "left_rubber_hand",
                 "right_rubber_hand"]


@pytest.fixture(scope="module")
def g1():
    return difik.load("g1", floating=True)


def random_q(robot, n, seed=0, spread=1.0):
    """Joints uniform in their limits, a random base pose (any orientation, a random scale of
    the quaternion: difik normalises it)."""
    gen = torch.Generator().manual_seed(seed)
    q = robot.sample(n, generator=gen)
    q[:, :3] = spread * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    quat = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    q[:, 3:7] = quat * (0.5 + torch.rand(n, 1, generator=gen, dtype=torch.float64))
    return q


@pytest.mark.parametrize("name", ["g1", "talos", "panda"])
def test_every_frame_and_jacobian_against_pinocchio_free_flyer(name):
    robot = difik.load(name, floating=True)
    assert robot.floating and robot.nq == robot.n_joints + 7 and robot.nv == robot.n_joints + 6
    q = random_q(robot, 6, seed=1)
    frames = robot.leaves if robot.ee is None else [robot.ee, robot.frames[1]]
    err = difik.reference.compare(robot, q, jacobian_frames=frames)
    assert err["fk_pos"] < 1e-12 and err["fk_rot"] < 1e-12 and err["jacobian"] < 1e-12, err
    pts = [[0.05, -0.1, 0.2]] * len(frames)
    err = difik.reference.compare(robot, q, jacobian_frames=frames, points=pts)
    assert err["jacobian"] < 1e-12, err


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_large_batches_pose_the_base_inside_the_tree_kernel(g1, dtype):
    """From SOA_MIN_BATCH configurations on, every frame's world pose comes out of the tree
    kernel's pass with the base pose as its root (not a product after it): Pinocchio's poses to
    1e-12 in float64, and the product's to the dtype's rounding."""
    from difik.floating import _homogeneous, _in_world
    from difik.kinematics import SOA_MIN_BATCH

    robot = g1 if dtype == torch.float64 else g1.to(torch.float32)
    q = random_q(g1, 2 * SOA_MIN_BATCH + 7, seed=3).to(dtype)
    eye = torch.eye(4, dtype=dtype).expand(len(q), 4, 4)
    assert robot.fixed._poses_on_root(robot.split(q)[2], robot.fixed.frames, eye) is not None
    T = robot.frame_poses(q)
    p, R, qj = robot.split(q)
    after = _in_world(_homogeneous(R, p), robot.fixed.frame_poses(qj))
    tol = 1e-14 if dtype == torch.float64 else 2e-6
    assert T.shape == after.shape and float((T - after).abs().max()) < tol
    if dtype == torch.float64:
        err = difik.reference.compare(robot, q, jacobian_frames=["pelvis"])
        assert err["fk_pos"] < 1e-12 and err["fk_rot"] < 1e-12, err
    # autograd and small batches keep the product after the kernel, with the same numbers
    small = robot.frame_poses(q[:5])
    assert float((small - T[:5]).abs().max()) < tol


@pytest.mark.parametrize("point", [None, [0.05, -0.1, 0.2]])
def test_large_batch_jacobians_run_the_base_inside_the_chain_kernels(g1, point):
    """Several frames' Jacobians at a large batch come from the chain kernels with the base pose
    as their root (world columns, the base's six filled after): the same numbers as each frame's
    own Jacobian (the product after the kernel), which Pinocchio checks in the test above."""
    from difik.kinematics import SOA_MIN_BATCH

    q = random_q(g1, SOA_MIN_BATCH + 44, seed=5)
    p, R, qj = g1.split(q)
    from difik.floating import _homogeneous

    pts = None if point is None else [point] * len(G1_FEET_HANDS)
    assert g1.fixed._jacobians_on_root(qj, G1_FEET_HANDS, pts, _homogeneous(R, p), 6) is not None
    T, J = g1.fk_and_jacobian(q, frame=G1_FEET_HANDS, point=pts)
    assert J.shape == (len(q), len(G1_FEET_HANDS), 6, g1.nv)
    for k, f in enumerate(G1_FEET_HANDS):
        Tk, Jk = g1.fk_and_jacobian(q, frame=f, point=point)
        assert float((T[:, k] - Tk).abs().max()) < 1e-14
        assert float((J[:, k] - Jk).abs().max()) < 1e-14
    err = difik.reference.compare(g1, q[:8], jacobian_frames=G1_FEET_HANDS)
    assert err["jacobian"] < 1e-12, err


def test_shapes_and_the_base_frame(g1):
    q = random_q(g1, 3)
    assert g1.fk(q, frame="pelvis").shape == (3, 4, 4)
    assert g1.jacobian(q, frame=G1_FEET_HANDS).shape == (3, 4, 6, g1.nv)
    assert g1.jacobian(q[0], frame="pelvis").shape == (6, g1.nv)
    T = g1.fk(q, frame="pelvis")
    R = quat_to_matrix(q[:, 3:7])
    assert torch.allclose(T[:, :3, :3], R, atol=1e-15) and torch.equal(T[:, :3, 3], q[:, :3])
    # The base's own Jacobian: R_b for the linear velocity from the body twist, R_b for w.
    J = g1.jacobian(q, frame="pelvis")
    assert torch.allclose(J[:, :3, :3], R, atol=1e-15)
    assert torch.allclose(J[:, 3:, 3:6], R, atol=1e-15)
    assert J[:, :, 6:].abs().max() == 0
    assert g1.joint_names[:7] == ["base_x", "base_y", "base_z", "base_qx", "base_qy", "base_qz",
                                  "base_qw"]
    assert len(g1.velocity_names) == g1.nv and g1.velocity_limits.shape == (g1.nv,)


def test_the_quaternion_is_normalised_wherever_it_is_read(g1):
    q = random_q(g1, 4)
    q2 = q.clone()
    q2[:, 3:7] *= 3.7
    assert torch.allclose(g1.frame_poses(q), g1.frame_poses(q2), atol=1e-14)
    assert torch.allclose(g1.jacobian(q, frame="left_rubber_hand"),
                          g1.jacobian(q2, frame="left_rubber_hand"), atol=1e-14)
    bad = q.clone()
    bad[0, 3:7] = 0
    assert not bool(g1.within_limits(bad)[0]) and bool(g1.within_limits(q).all())
    c = g1.clamp(q2)
    assert torch.allclose(c[:, 3:7].norm(dim=-1), torch.ones(4, dtype=torch.float64))


@pytest.mark.parametrize("value", [0.0, math.nan, math.inf, -math.inf])
def test_bad_base_quaternions_are_refused_by_name(g1, value):
    """A zero, NaN or infinite base quaternion has no rotation: every call that reads q says
    which coordinates are wrong instead of returning NaN poses."""
    q = random_q(g1, 3)
    q[1, 3:7] = 0.0
    q[1, 3 + 2] = value  # (0, 0, value, 0): zero for value 0, non-finite otherwise
    calls = [lambda: g1.fk(q, frame="pelvis"), lambda: g1.frame_poses(q),
             lambda: g1.jacobian(q, frame="left_rubber_hand"), lambda: g1.com(q),
             lambda: g1.com_jacobian(q), lambda: g1.integrate(q, torch.zeros(3, g1.nv,
                                                                              dtype=q.dtype))]
    for call in calls:
        with pytest.raises(difik.InvalidArgumentError, match=r"q\[\.\.\., 3:7\].*q\[1, 3:7\]"):
            call()
    with pytest.raises(difik.InvalidArgumentError, match=r"3:7"):
        g1.fk(q[1], frame="pelvis")  # unbatched
    # NaN in a joint still propagates, as on a fixed base; a non-unit quaternion is normalised
    ok = random_q(g1, 1)[0]
    ok[3:7] *= 1e-3
    ok[-1] = math.nan
    assert torch.isfinite(g1.fk(ok, frame="pelvis")).all()


def test_jacobian_matches_finite_differences_along_integrate(g1):
    """The Jacobian's columns are the velocities of Pinocchio's integrate (body twist)."""
    q = random_q(g1, 3, seed=4)
    gen = torch.Generator().manual_seed(5)
    v = torch.randn(3, g1.nv, generator=gen, dtype=torch.float64)
    h = 1e-6
    for f in ("left_rubber_hand", "pelvis"):
        T1 = g1.fk(g1.integrate(q, h * v), frame=f)
        T0 = g1.fk(g1.integrate(q, -h * v), frame=f)
        J = g1.jacobian(q, frame=f)
        dp = (T1[:, :3, 3] - T0[:, :3, 3]) / (2 * h)
        assert torch.allclose(dp, (J[:, :3] @ v[..., None])[..., 0], atol=1e-8)
        dR = (T1[:, :3, :3] - T0[:, :3, :3]) / (2 * h)
        W = dR @ g1.fk(q, frame=f)[:, :3, :3].transpose(-1, -2)
        w = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
        assert torch.allclose(w, (J[:, 3:] @ v[..., None])[..., 0], atol=1e-8)


def test_integrate_difference_and_neutral_against_pinocchio(g1):
    ref = Reference(g1)
    q = random_q(g1, 40, seed=2)
    q[:, 3:7] /= q[:, 3:7].norm(dim=-1, keepdim=True)
    gen = torch.Generator().manual_seed(3)
    v = 2 * torch.randn(40, g1.nv, generator=gen, dtype=torch.float64)
    q1 = g1.integrate(q, v)
    d = g1.difference(q, q1)
    for b in range(40):
        qp = pin.integrate(ref.model, ref.q_pin(q[b].numpy()), v[b].numpy())
        assert np.abs(qp - ref.q_pin(q1[b].numpy())).max() < 1e-13  # the quaternion's sign too
        dp = pin.difference(ref.model, ref.q_pin(q[b].numpy()), qp)
        assert np.abs(dp - d[b].numpy()).max() < 1e-11
    # integrate(q, difference(q, q1)) is q1 (the pose: the quaternion up to sign)
    back = g1.integrate(q, d)
    assert torch.allclose(g1.frame_poses(back), g1.frame_poses(q1), atol=1e-12)
    assert torch.allclose(q1[:, 3:7].norm(dim=-1), torch.ones(40, dtype=torch.float64),
                          atol=1e-15)
    n = g1.neutral()
    assert np.abs(ref.q_pin(n.numpy()) - pin.neutral(ref.model)).max() == 0
    assert torch.equal(g1.sample(5)[:, :7], n[:7].expand(5, 7))
    with pytest.raises(difik.ShapeError, match="nv = 35"):
        g1.integrate(q, v[:, :-1])


def test_rotations_round_trip():
    gen = torch.Generator().manual_seed(0)
    w = 3 * torch.randn(500, 3, generator=gen, dtype=torch.float64)
    w[:5] *= 1e-9
    w[5] = torch.tensor([math.pi, 0, 0])
    quat = quat_exp(w)
    R = quat_to_matrix(quat)
    back = matrix_to_quat(R)
    assert torch.allclose(quat_to_matrix(back), R, atol=1e-14)
    assert torch.allclose(back.abs(), quat.abs(), atol=1e-14)


def test_a_urdf_floating_joint_floats_like_pinocchio():
    panda = difik.load("panda")
    head = re.search(r"<robot[^>]*>", panda.urdf).group(0)
    text = panda.urdf.replace(
        head, head + "<link name=\"world\"/><joint name=\"free\" type=\"floating\">"
        "<parent link=\"world\"/><child link=\"panda_link0\"/></joint>", 1)
    assert "\"free\"" in text
    r = difik.load(text, ee="panda_hand")
    assert r.floating and r.base == "panda_link0" and r.nq == 14
    err = difik.reference.compare(r, random_q(r, 4))
    assert max(err.values()) < 1e-12, err
    with pytest.raises(difik.InvalidArgumentError, match="already floats"):
        difik.load(text, ee="panda_hand", floating=True)
    fixed = difik.load(text, ee="panda_hand", floating=False)
    assert not fixed.floating and fixed.dof == 7
    with pytest.raises(difik.InputTypeError, match="floating"):
        difik.load("panda", floating="yes")


def test_whole_body_ik_on_the_g1(g1):
    """Both feet and both hands as poses from the neutral start; the base moves on SE(3)."""
    gen = torch.Generator().manual_seed(7)
    n = 6
    q = g1.sample(n, generator=gen)
    q[:, :3] = 0.2 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    q[:, 3:7] = quat_exp(0.3 * torch.randn(n, 3, generator=gen, dtype=torch.float64))
    P = g1.fk(q, frame=G1_FEET_HANDS)
    target = {f: P[:, i] for i, f in enumerate(G1_FEET_HANDS)}
    res = difik.ik.solve(g1, target, q0=g1.neutral(), generator=torch.Generator().manual_seed(0))
    assert res.q.shape == (n, g1.nq)
    assert res.success.float().mean() >= 5 / 6
    assert torch.allclose(res.q[:, 3:7].norm(dim=-1), torch.ones(n, dtype=torch.float64),
                          atol=1e-15)
    # the flags are true: FK of the answer
    got = g1.fk(res.q, frame=G1_FEET_HANDS)
    for i in range(4):
        pos = (got[:, i, :3, 3] - P[:, i, :3, 3]).norm(dim=-1)
        assert torch.allclose(pos, res.pos_err[:, i], atol=1e-12)
        assert bool((pos[res.success] <= 1e-5).all())
    assert bool(g1.within_limits(res.q).all())


def test_a_base_turned_far_from_the_start(g1):
    """Targets whose base is turned by 2.5 rad (and pitched past the chart's 90 degrees)."""
    q = g1.neutral().expand(2, g1.nq).clone()
    q[0, 3:7] = quat_exp(torch.tensor([0.0, 0.0, 2.5], dtype=torch.float64))
    q[1, 3:7] = quat_exp(torch.tensor([0.0, 1.9, 0.0], dtype=torch.float64))
    q[:, :3] = torch.tensor([0.5, -0.3, 0.8])
    P = g1.fk(q, frame=G1_FEET_HANDS)
    res = difik.ik.solve(g1, {f: P[:, i] for i, f in enumerate(G1_FEET_HANDS)},
                         q0=g1.neutral(), generator=torch.Generator().manual_seed(1))
    assert bool(res.success.all()), res


def test_feet_hold_while_an_unreachable_hand_reaches(g1):
    q0 = g1.neutral()
    P = g1.fk(q0, frame=G1_FEET_HANDS)
    far = P[2].clone()
    far[:3, 3] += torch.tensor([3.0, 0.0, 0.0], dtype=torch.float64)  # out of reach
    target = {G1_FEET_HANDS[0]: P[0], G1_FEET_HANDS[1]: P[1], G1_FEET_HANDS[2]: far[:3, 3],
              G1_FEET_HANDS[3]: P[3]}
    res = difik.ik.solve(g1, target, q0=q0, weights={G1_FEET_HANDS[0]: 1e3,
                                                     G1_FEET_HANDS[1]: 1e3},
                         num_seeds=0, restarts=False)
    assert not bool(res.success)
    assert float(res.pos_err[0]) < 1e-4 and float(res.pos_err[1]) < 1e-4
    assert float(res.pos_err[2]) > 1.0


def test_a_target_gradient_flows_through_the_floating_answer(g1):
    """d FK(q*(t)) / d t = I for a reachable position target: the implicit gradient through
    the lifted chart back onto the free flyer."""
    q0 = g1.neutral()
    P = g1.fk(q0, frame=G1_FEET_HANDS)
    hand = (P[2, :3, 3] + torch.tensor([0.05, 0.02, -0.03], dtype=torch.float64)).requires_grad_()
    target = {G1_FEET_HANDS[0]: P[0], G1_FEET_HANDS[1]: P[1], G1_FEET_HANDS[2]: hand,
              G1_FEET_HANDS[3]: P[3]}
    res = difik.ik.solve(g1, target, q0=q0)
    assert bool(res.success)
    p = g1.fk(res.q, frame=G1_FEET_HANDS[2])[:3, 3]
    rows = [torch.autograd.grad(p[i], hand, retain_graph=True)[0] for i in range(3)]
    assert torch.allclose(torch.stack(rows), torch.eye(3, dtype=torch.float64), atol=1e-6)


def test_unused_coordinates_keep_their_start():
    """A two-hand Talos solve without q0 leaves the legs at neutral (not at a random seed)."""
    talos = difik.load("talos")
    q = talos.sample(3, generator=torch.Generator().manual_seed(2))
    frames = ["gripper_left_base_link", "gripper_right_base_link"]
    P = talos.fk(q, frame=frames)
    res = difik.ik.solve(talos, {f: P[:, i] for i, f in enumerate(frames)},
                         generator=torch.Generator().manual_seed(0))
    assert bool(res.success.all())
    legs = [i for i, n in enumerate(talos.joint_names) if "leg" in n]
    assert legs and res.q[:, legs].abs().max() == 0
    q0 = talos.sample(1, generator=torch.Generator().manual_seed(9))[0]
    res = difik.ik.solve(talos, {f: P[0, i] for i, f in enumerate(frames)}, q0=q0)
    assert torch.equal(res.q[legs], q0[legs])
    # with q_ref alone they keep q_ref, inside the limits (a leg past its limit is clamped),
    # on the single-call path and on the general one (a target that asks for a gradient)
    q_ref = q0.clone()
    q_ref[legs[0]] = talos.upper[legs[0]] + 0.5
    want = talos.clamp(q_ref)[legs]
    assert float(want[0]) == float(talos.upper[legs[0]])
    for grad in (False, True):
        tgt = {f: P[0, i].clone().requires_grad_(grad) for i, f in enumerate(frames)}
        res = difik.ik.solve(talos, tgt, q_ref=q_ref, generator=torch.Generator().manual_seed(0))
        assert torch.equal(res.q.detach()[legs], want), grad
        assert bool(talos.within_limits(res.q.detach()))


def test_floating_ik_bad_inputs(g1):
    P = g1.fk(g1.neutral(), frame="left_rubber_hand")
    q0 = g1.neutral().clone()
    q0[3:7] = 0
    with pytest.raises(difik.InvalidArgumentError, match="quaternion"):
        difik.ik.solve(g1, {"left_rubber_hand": P}, q0=q0)
    with pytest.raises(difik.InvalidArgumentError, match="robot.fixed.collision"):
        g1.collision
    with pytest.raises(difik.ShapeError):
        difik.ik.solve(g1, {"left_rubber_hand": P}, q0=g1.neutral()[:-1])


def test_casadi_moves_the_floating_base_too():
    robot = difik.load("panda", floating=True)
    q = robot.sample(2, generator=torch.Generator().manual_seed(0))
    q[:, :3] = torch.tensor([0.1, -0.2, 0.3])
    T = robot.fk(q)
    res = difik.ik.solve_casadi(robot, T, q0=robot.neutral())
    assert bool(res.success.all())
    assert torch.allclose(robot.fk(res.q), T, atol=1e-6)
    assert torch.allclose(res.q[:, 3:7].norm(dim=-1), torch.ones(2, dtype=torch.float64))


def test_the_tracker_on_a_floating_robot_holds_feet_and_com_while_a_hand_moves(g1):
    # Feet held as poses, the CoM's projection held, the left hand on a circle: every tick
    # exact (recomputed by FK here), the joints inside their velocity limits, the base on the
    # manifold (unit quaternion), and each tick's answer a solution solve also accepts.
    q0 = g1.neutral()
    feet = ["left_ankle_roll_link", "right_ankle_roll_link"]
    hand = "left_rubber_hand"
    P = g1.fk(q0, frame=feet + [hand])
    c = g1.com(q0)[:2]
    dt = 0.01
    tr = difik.ik.Tracker(g1, q0=q0, dt=dt)
    q_prev = q0
    vmax = g1.velocity_limits[6:]
    for k in range(60):
        a = 2 * math.pi * k / 60
        p_hand = P[2, :3, 3] + torch.tensor([0.0, 0.05 * math.sin(a), 0.05 * (1 - math.cos(a))],
                                            dtype=torch.float64)
        tgt = {feet[0]: P[0], feet[1]: P[1], hand: p_hand, "com_xy": c}
        res = tr.step(tgt)
        q = res.q
        assert bool(res.success), k
        for i, f in enumerate(feet):
            p_err, r_err = difik.geometry.pose_errors(P[i], g1.fk(q, frame=f))
            assert float(p_err) <= 1e-5 and float(r_err) <= 1e-4
        assert float((g1.fk(q, frame=hand)[:3, 3] - p_hand).norm()) <= 1e-5
        assert float((g1.com(q)[:2] - c).norm()) <= 1e-5
        assert float(q[3:7].norm()) == pytest.approx(1.0, abs=1e-12)
        assert bool(((q[7:] - q_prev[7:]).abs() <= vmax * dt + 1e-12).all())
        q_prev = q
    check = difik.ik.solve(g1, tgt, q0=q, num_seeds=0, max_iterations=1)
    assert bool(check.success)
    tr.reset(q0)
    assert torch.equal(tr.q, q0)
    with pytest.raises(difik.InputTypeError, match="World"):
        difik.ik.Tracker(g1, q0, world="floor")
    with pytest.raises(difik.ShapeError, match="nv|twist"):
        difik.ik.Tracker(g1, q0, velocity_limits=torch.ones(g1.nq))


@pytest.mark.parametrize("name", ["g1", "talos"])
def test_centre_of_mass_against_pinocchio_free_flyer(name):
    """With a free flyer every link is a body of Pinocchio's model, so pin.centerOfMass and
    pin.jacobianCenterOfMass count what difik counts."""
    robot = difik.load(name, floating=True)
    ref = Reference(robot)
    q = random_q(robot, 4, seed=11)
    c, Jc = robot.com(q), robot.com_jacobian(q)
    assert c.shape == (4, 3) and Jc.shape == (4, 3, robot.nv)
    for b in range(4):
        qp = ref.q_pin(q[b].numpy())
        c_ref = pin.centerOfMass(ref.model, ref.data, qp)
        J_ref = ref._coords(np.vstack([pin.jacobianCenterOfMass(ref.model, ref.data, qp),
                                       np.zeros((3, ref.model.nv))]))[:3]
        assert np.abs(c[b].numpy() - c_ref).max() < 1e-12
        assert np.abs(Jc[b].numpy() - J_ref).max() < 1e-12


def test_large_batches_take_the_same_answers_as_single_configurations(g1):
    """Large batches run the tree kernel's frame-major pass and the floating Jacobian's
    batch-innermost products: the same numbers as one configuration at a time."""
    q = random_q(g1, 4096, seed=12)
    P = g1.frame_poses(q)
    T, J = g1.fk_and_jacobian(q, frame=g1.leaves, point=[0.01, 0.02, -0.03])
    for b in (0, 1777, 4095):
        assert torch.allclose(P[b], g1.frame_poses(q[b]), atol=1e-14)
        Tb, Jb = g1.fk_and_jacobian(q[b], frame=g1.leaves, point=[0.01, 0.02, -0.03])
        assert torch.allclose(T[b], Tb, atol=1e-14) and torch.allclose(J[b], Jb, atol=1e-14)


def _moved_world(p, R):
    """The test world (a floor, a ball, a turned box) in the frame of the base pose (p, R)."""
    Rt = R.T.numpy()
    pt = -(R.T @ p).numpy()
    up = np.array([0.0, 0.0, 1.0])
    rot = np.array([[0.8, -0.6, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0]])
    return (difik.World()
            .add_halfspace("floor", normal=Rt @ up, offset=0.05 - up @ p.numpy())
            .add_sphere("ball", center=Rt @ np.array([0.5, 0.1, 0.4]) + pt, radius=0.08)
            .add_box("box", center=Rt @ np.array([0.3, -0.3, 0.3]) + pt, size=(0.2, 0.1, 0.3),
                     rotation=Rt @ rot))


def test_floating_distances_are_the_fixed_robots_with_the_world_moved_into_the_base_frame():
    # The floating robot's spheres posed by its base: self pairs as the fixed robot's, world
    # pairs as the fixed robot's against the world moved into the base frame (every link checked,
    # the base moves them all); differentiable in the base pose too.
    robot = difik.load("panda", floating=True)
    g = torch.Generator().manual_seed(5)
    q = robot.neutral().repeat(5, 1)
    q[:, 7:] = robot.fixed.sample(5, g)
    q[:, :3] = torch.tensor([[0.0, 0.0, 0.0], [0.1, -0.2, 0.3], [0.5, 0.4, -0.1],
                             [0.0, 0.0, 0.1], [-0.3, 0.2, 0.2]], dtype=torch.float64)
    quat = torch.randn(5, 4, generator=g, dtype=torch.float64)
    q[:, 3:7] = quat / quat.norm(dim=-1, keepdim=True)
    world = _moved_world(torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64))
    d = difik.collision.distances(robot, q, world=world, self_collision=True)
    p, R, qj = robot.split(q)
    for i in range(len(q)):
        ref = difik.collision.distances(robot.fixed, qj[i], world=_moved_world(p[i], R[i]),
                                        self_collision=True, include_fixed_links=True)
        assert ref.pairs == d.pairs
        torch.testing.assert_close(d.values[i], ref.values, atol=1e-13, rtol=0)
    assert bool((d.values < 0).any())  # some pairs in contact: the test sees both signs
    # the one verdict (spheres, then coal on the hulls near contact), the lifted robot's
    m = difik.collision.min_distance(robot, q, world=world, hulls_below=0.02)
    assert bool((m >= d.min - 1e-12).all())
    qg = q.clone().requires_grad_(True)
    difik.collision.min_distance(robot, qg, world=world).sum().backward()
    assert bool(torch.isfinite(qg.grad).all()) and float(qg.grad[:, :3].abs().sum()) > 0


def test_collision_aware_ik_on_a_floating_robot_keeps_it_above_the_floor():
    # A floating Panda whose hand is asked 5 cm under a floor its base stands 20 cm above:
    # the plain solve moves the base and puts links through the floor; the collision-aware
    # solve is honest (no success in collision), and a target above the floor it reaches clear.
    robot = difik.load("panda", floating=True)
    q0 = robot.neutral()
    q0[7:] = robot.fixed.clamp(torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
                                            dtype=torch.float64))
    q0[2] = 0.2
    floor = difik.World().add_halfspace("floor", normal=(0, 0, 1), offset=0.0)
    assert float(difik.collision.min_distance(robot, q0, world=floor, self_collision=False)) > 0
    T = robot.fk(q0)
    low = T.clone()
    low[2, 3] = -0.05
    plain = difik.ik.solve(robot, low, q0=q0)
    assert bool(plain.success)
    assert float(difik.collision.min_distance(robot, plain.q, world=floor,
                                              self_collision=False)) < 0
    aware = difik.ik.solve(robot, low, q0=q0, world=floor)
    d = difik.collision.min_distance(robot, aware.q, world=floor, self_collision=False,
                                     hulls_below=0.0)
    assert not bool(aware.success) or float(d) >= 0
    assert float(aware.min_distance) == pytest.approx(float(d), abs=1e-9)
    up = T.clone()
    up[:3, 3] += torch.tensor([0.1, 0.05, 0.1], dtype=torch.float64)
    ok = difik.ik.solve(robot, up, q0=q0, world=floor)
    assert bool(ok.success) and float(ok.min_distance) >= 0


def test_the_trackers_numpy_chart_is_difiks_chart():
    from difik.floating import from_chart, to_chart
    from difik.ik import tracker_floating as tf

    robot = difik.load("panda", floating=True)
    g = torch.Generator().manual_seed(9)
    for _ in range(20):
        q = robot.neutral()
        q[:3] = torch.randn(3, generator=g, dtype=torch.float64)
        quat = torch.randn(4, generator=g, dtype=torch.float64)
        q[3:7] = quat / quat.norm()
        q[7:] = robot.fixed.sample(1, g)[0]
        p0 = torch.randn(3, generator=g, dtype=torch.float64)
        R0 = quat_to_matrix(torch.randn(4, generator=g, dtype=torch.float64))
        qL = to_chart(p0, R0, q)
        np.testing.assert_allclose(tf._to_chart(p0.numpy(), R0.numpy(), q.numpy()), qL.numpy(),
                                   atol=1e-13)
        np.testing.assert_allclose(tf._from_chart(p0.numpy(), R0.numpy(), q[3:7].numpy(),
                                                  qL.numpy()),
                                   from_chart(p0, R0, q[3:7], qL).numpy(), atol=1e-13)


def test_the_floating_tracker_keeps_a_world_clear(g1):
    # The left hand driven 30 cm forward into a box, the feet held: the Tracker on the floating
    # G1 stops at the margin (the hulls' distance by coal, as solve judges it), flags the ticks
    # it cannot reach as failures, and every tick it calls a success is exact and clear.
    q0 = g1.neutral()
    feet = ["left_ankle_roll_link", "right_ankle_roll_link"]
    hand = "left_rubber_hand"
    P = g1.fk(q0, frame=feet + [hand])
    p0 = P[2, :3, 3]
    world = difik.World().add_box("box", center=(float(p0[0]) + 0.25, float(p0[1]),
                                                 float(p0[2])), size=(0.1, 0.3, 0.3))
    tr = difik.ik.Tracker(g1, q0=q0, dt=0.01, world=world, margin=0.01)
    succeeded = failed = 0
    for k in range(60):
        p = p0 + torch.tensor([0.3 * k / 59, 0.0, 0.0], dtype=torch.float64)
        res = tr.step({feet[0]: P[0], feet[1]: P[1], hand: p})
        d = float(difik.collision.min_distance(g1, res.q, world=world, self_collision=False,
                                               hulls_below=0.01))
        assert d >= 0.01 - 1e-9, k  # never into the box
        assert float(res.min_distance) == pytest.approx(d, abs=1e-9)
        if bool(res.success):
            succeeded += 1
            assert float((g1.fk(res.q, frame=hand)[:3, 3] - p).norm()) <= 1e-5
        else:
            failed += 1
    assert succeeded > 20 and failed > 10  # reached the box's face, then held off it
    assert "fixed chart" in res.extra["chart"]
    # a base turned past the chart's reach: the chart is made again, the answers stay exact
    tr = difik.ik.Tracker(g1, q0=q0, dt=0.01, world=world)
    T = g1.fk(q0, frame="pelvis")
    for k in range(1, 41):
        a = 1.4 * k / 40
        R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]],
                         dtype=torch.float64)
        Tk = T.clone()
        Tk[:3, :3] = R
        res = tr.step({"pelvis": Tk})
        assert bool(res.success), k
        p_err, r_err = difik.geometry.pose_errors(Tk, g1.fk(res.q, frame="pelvis"))
        assert float(p_err) <= 1e-5 and float(r_err) <= 1e-4
    assert not tr._floating._level  # the chart turned with the base
    assert abs(float(tr._floating._chart[1][0, 2])) > 0.5
    # the distances in the new chart: the world's, by the floating robot's own query
    assert float(res.min_distance) == pytest.approx(float(difik.collision.min_distance(
        g1, res.q, world=world, self_collision=False, hulls_below=0.0)), abs=1e-9)


def test_a_layout_that_differs_only_in_values_compiles_nothing_again(g1):
    # The whole-body call (feet poses, hand positions, com_xy, q0 = q_ref): its kernel is built
    # once; other values (and the support region's second call, com_xy) reuse it.
    from difik.ik.sx import kernels

    q0 = g1.neutral()
    feet = ["left_ankle_roll_link", "right_ankle_roll_link"]
    hands = ["left_rubber_hand", "right_rubber_hand"]
    P = g1.fk(q0, frame=feet + hands)
    base = {feet[0]: P[0], feet[1]: P[1], hands[0]: P[2, :3, 3], hands[1]: P[3, :3, 3],
            "com_xy": g1.com(q0)[:2]}
    assert bool(difik.ik.solve(g1, base, q0=q0, q_ref=q0).success)
    built = {id(k) for k in kernels(g1)}
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        off = 0.05 * (torch.rand(2, 3, generator=g, dtype=torch.float64) - 0.5)
        tgt = {**base, hands[0]: P[2, :3, 3] + off[0], hands[1]: P[3, :3, 3] + off[1],
               "com_xy": g1.com(q0)[:2] + 0.005 * off[0, :2]}
        assert bool(difik.ik.solve(g1, tgt, q0=q0, q_ref=q0).success)
    assert {id(k) for k in kernels(g1)} == built
    # another layout (a frame more) is a kernel more
    difik.ik.solve(g1, {**base, "head_link": g1.fk(q0, frame="head_link")[:3, 3]}, q0=q0,
                   q_ref=q0)
    assert len({id(k) for k in kernels(g1)} - built) == 1
