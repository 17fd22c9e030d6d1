"""FK and Jacobians: against Pinocchio (float64, 1e-12), autograd, finite differences, gradcheck,
float32, batch shapes, and both kernel paths."""

import numpy as np
import pytest
import torch
from conftest import ALL_ROBOTS
from urdfgen import random_urdf

import difik
from difik import kinematics
from difik.reference import Reference

TOL64 = 1e-12


def _check_against_pinocchio(robot, q):
    ref = Reference(robot)
    T_ref, J_ref = ref.fk_and_jacobian(q)
    T, J = robot.fk_and_jacobian(q)
    np.testing.assert_allclose(T.numpy(), T_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(J.numpy(), J_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(robot.fk(q).numpy(), T_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(robot.jacobian(q).numpy(), J_ref, atol=TOL64, rtol=0)


@pytest.mark.parametrize("name", ALL_ROBOTS)
@pytest.mark.parametrize("n", [7, 300])  # small-batch path and structure-of-arrays path
def test_matches_pinocchio(robots, name, n):
    robot = robots(name)
    q = robot.sample(n, generator=torch.Generator().manual_seed(n))
    _check_against_pinocchio(robot, q)


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("n", [5, 300])
def test_generated_urdfs_match_pinocchio(seed, n):
    robot = difik.load(random_urdf(seed, n_movable=3 + seed % 5), ee="tool")
    q = robot.sample(n, generator=torch.Generator().manual_seed(seed))
    # also outside the limits: the kinematics hold everywhere
    q = q + 0.5 * torch.randn(q.shape, generator=torch.Generator().manual_seed(1), dtype=q.dtype)
    _check_against_pinocchio(robot, q)


def test_generated_urdfs_cover_every_joint_type():
    types = set()
    for seed in range(12):
        robot = difik.load(random_urdf(seed, n_movable=3 + seed % 5), ee="tool")
        types |= set(robot.joint_types)
    assert types == {"revolute", "continuous", "prismatic"}


@pytest.mark.parametrize("name", ["panda", "tiago", "kinova", "planar_3link"])
def test_small_and_large_batch_paths_agree(robots, name):
    robot = robots(name)
    q = robot.sample(kinematics.SOA_MIN_BATCH, generator=torch.Generator().manual_seed(3))
    T_soa, J_soa = robot.fk_and_jacobian(q)  # SoA path (batch >= SOA_MIN_BATCH)
    T_small = torch.cat([robot.fk(q[i:i + 8]) for i in range(0, len(q), 8)])
    J_small = torch.cat([robot.jacobian(q[i:i + 8]) for i in range(0, len(q), 8)])
    torch.testing.assert_close(T_soa, T_small, atol=1e-14, rtol=0)
    torch.testing.assert_close(J_soa, J_small, atol=1e-14, rtol=0)


def _autograd_jacobian(robot, q):
    """Geometric Jacobian from autograd of fk: v = dp/dq, [w]_x = dR/dq R^T."""
    def pos(qq):
        return robot.fk(qq)[:3, 3]

    def rot(qq):
        return robot.fk(qq)[:3, :3]

    Jv = torch.autograd.functional.jacobian(pos, q)  # (3, dof)
    dR = torch.autograd.functional.jacobian(rot, q)  # (3, 3, dof)
    R = rot(q)
    W = torch.einsum("ijk,lj->ilk", dR, R)  # dR R^T: skew per joint
    Jw = torch.stack([W[2, 1], W[0, 2], W[1, 0]])
    return torch.cat([Jv, Jw])


@pytest.mark.parametrize("name", ["panda", "tiago", "kinova", "spatial_5r"])
def test_jacobian_equals_autograd_of_fk(robots, name):
    robot = robots(name)
    for q in robot.sample(3, generator=torch.Generator().manual_seed(0)):
        torch.testing.assert_close(robot.jacobian(q), _autograd_jacobian(robot, q),
                                   atol=1e-12, rtol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_equals_finite_differences(seed):
    robot = difik.load(random_urdf(seed, n_movable=6), ee="tool")
    q = robot.sample(1, generator=torch.Generator().manual_seed(seed))[0]
    J = robot.jacobian(q)
    h = 1e-6
    R = robot.fk(q)[:3, :3]
    for i in range(robot.dof):
        e = torch.zeros_like(q)
        e[i] = h
        Tp, Tm = robot.fk(q + e), robot.fk(q - e)
        dp = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        W = ((Tp[:3, :3] - Tm[:3, :3]) / (2 * h)) @ R.T
        torch.testing.assert_close(J[:3, i], dp, atol=1e-8, rtol=0)
        torch.testing.assert_close(J[3:, i], torch.stack([W[2, 1], W[0, 2], W[1, 0]]),
                                   atol=1e-8, rtol=0)


@pytest.mark.parametrize("n", [2, 300])
def test_gradcheck(n):
    robot = difik.load(random_urdf(4, n_movable=4), ee="tool")
    q = robot.sample(n, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    if n > 2:  # keep gradcheck's cost down on the large path: check a projection
        w = torch.randn(n, 4, 4, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda x: (robot.fk(x) * w).sum(), (q,))
        assert torch.autograd.gradcheck(lambda x: robot.jacobian(x).square().sum(), (q,))
    else:
        assert torch.autograd.gradcheck(robot.fk, (q,))
        assert torch.autograd.gradcheck(robot.jacobian, (q,))
        assert torch.autograd.gradgradcheck(robot.fk, (q,))


def test_double_backward_through_jacobian(robots):
    """A loss on the Jacobian (e.g. manipulability) can be differentiated."""
    robot = robots("panda")
    q = robot.sample(4, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    loss = torch.linalg.det(robot.jacobian(q) @ robot.jacobian(q).transpose(-1, -2)).sum()
    (g,) = torch.autograd.grad(loss, q)
    assert torch.isfinite(g).all() and g.abs().max() > 0


@pytest.mark.parametrize("name", ["panda", "ur5", "tiago", "planar_3link"])
@pytest.mark.parametrize("n", [7, 300])
def test_float32_matches_float64(robots, name, n):
    r64, r32 = robots(name), robots(name, torch.float32)
    q = r64.sample(n, generator=torch.Generator().manual_seed(0))
    T64, J64 = r64.fk_and_jacobian(q)
    T32, J32 = r32.fk_and_jacobian(q.float())
    assert T32.dtype == J32.dtype == torch.float32
    scale = max(1.0, float(T64[..., :3, 3].abs().max()))
    torch.testing.assert_close(T32.double(), T64, atol=5e-6 * scale, rtol=0)
    torch.testing.assert_close(J32.double(), J64, atol=5e-6 * scale, rtol=0)


@pytest.mark.parametrize("batch", [(), (1,), (5,), (2, 3), (0,)])
def test_batch_shapes(robots, batch):
    robot = robots("panda")
    q = torch.rand(*batch, robot.dof, dtype=torch.float64)
    T, J = robot.fk_and_jacobian(q)
    assert T.shape == (*batch, 4, 4)
    assert J.shape == (*batch, 6, robot.dof)
    assert robot.link_poses(q).shape == (*batch, len(robot.link_names), 4, 4)
    if q.numel():
        flat = q.reshape(-1, robot.dof)
        torch.testing.assert_close(T.reshape(-1, 4, 4), robot.fk(flat))
        torch.testing.assert_close(J.reshape(-1, 6, robot.dof), robot.jacobian(flat))


def test_link_poses_match_pinocchio(robots):
    import pinocchio as pin

    robot = robots("panda")
    ref = Reference(robot)
    q = robot.sample(3, generator=torch.Generator().manual_seed(0))
    poses = robot.link_poses(q)
    assert robot.link_names[0] == robot.base and robot.link_names[-1] == robot.ee
    torch.testing.assert_close(poses[:, -1], robot.fk(q), atol=1e-14, rtol=0)
    for b in range(3):
        pin.framesForwardKinematics(ref.model, ref.data, ref.q_pin(q[b].numpy()))
        for k, link in enumerate(robot.link_names):
            oMf = ref.data.oMf[ref.model.getFrameId(link, pin.FrameType.BODY)]
            np.testing.assert_allclose(poses[b, k].numpy(), oMf.homogeneous, atol=1e-12)


def test_numpy_and_list_inputs(robots):
    robot = robots("ur5")
    q = np.zeros(6)
    torch.testing.assert_close(robot.fk(q), robot.fk(torch.zeros(6, dtype=torch.float64)))
    torch.testing.assert_close(robot.fk([0.0] * 6), robot.fk(q))
    assert robot.fk(np.zeros((2, 6), dtype=np.float32)).dtype == torch.float64


def test_nan_in_q_gives_nan_pose(robots):
    robot = robots("panda")
    for n in (3, 300):
        q = robot.sample(n, generator=torch.Generator().manual_seed(0))
        q[1, 3] = float("nan")
        T, J = robot.fk_and_jacobian(q)
        assert torch.isnan(T[1, :3]).any() and torch.isnan(J[1]).any()
        assert torch.isfinite(T[0]).all() and torch.isfinite(J[2]).all()


def test_to_returns_new_robot(robots):
    robot = robots("panda")
    r32 = robot.to(dtype=torch.float32)
    assert r32 is not robot and r32.dtype == torch.float32 and robot.dtype == torch.float64
    assert r32.lower.dtype == torch.float32 and r32.fk(torch.zeros(7)).dtype == torch.float32
    assert r32.fingerprint == robot.fingerprint


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(robots):
    robot = robots("panda")
    rc = robot.to(device="cuda")
    q = robot.sample(500, generator=torch.Generator().manual_seed(0))
    T, J = rc.fk_and_jacobian(q.cuda())
    torch.testing.assert_close(T.cpu(), robot.fk(q), atol=1e-12, rtol=0)
    torch.testing.assert_close(J.cpu(), robot.jacobian(q), atol=1e-12, rtol=0)
