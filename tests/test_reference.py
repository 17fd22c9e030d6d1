"""difik.reference: Pinocchio in difik's conventions."""

import numpy as np
import torch

import difik
from difik.reference import Reference


def test_compare_reports_tiny_errors(robots):
    robot = robots("kinova")
    err = difik.reference.compare(robot, robot.sample(20, generator=torch.Generator().manual_seed(0)))
    assert set(err) == {"fk_pos", "fk_rot", "jacobian"}
    assert max(err.values()) < 1e-12


def test_continuous_joints_map_to_cos_sin(robots):
    robot = robots("kinova")
    ref = Reference(robot)
    assert ref.model.nq == robot.dof + int(robot.continuous.sum())  # nq = 2 per continuous joint
    q = np.linspace(-3, 3, robot.dof)
    qp = ref.q_pin(q)
    for k, (i, nq) in enumerate(zip(ref.idx_q, ref.nq)):
        if robot.continuous[k]:
            assert nq == 2 and np.isclose(qp[i], np.cos(q[k])) and np.isclose(qp[i + 1], np.sin(q[k]))
        else:
            assert nq == 1 and qp[i] == q[k]


def test_joints_off_the_chain_stay_neutral(robots):
    robot = robots("panda")  # the fingers are not on the chain to panda_hand
    ref = Reference(robot)
    assert ref.model.nq == 9
    qp = ref.q_pin(np.ones(7))
    off = sorted(set(range(9)) - set(ref.idx_q))
    np.testing.assert_array_equal(qp[off], ref.q_neutral[off])


def test_module_level_helpers(robots):
    robot = robots("ur5")
    q = robot.sample(2, generator=torch.Generator().manual_seed(1))
    np.testing.assert_allclose(difik.reference.fk(robot, q), robot.fk(q).numpy(), atol=1e-12)
    np.testing.assert_allclose(difik.reference.jacobian(robot, q), robot.jacobian(q).numpy(),
                               atol=1e-12)
