"""Loading robots, their description, sampling, and every bad-input error."""

import math

import numpy as np
import pytest
import torch
from conftest import BUNDLED, ERD_ROBOTS
from urdfgen import random_urdf

import difik
from difik import errors

EXPECTED_DOF = {"panda": 7, "ur3": 6, "ur5": 6, "ur10": 6, "kinova": 6, "xarm7": 7, "z1": 6,
                "so100": 5, "so101": 5, "talos_left_arm": 6, "tiago": 8, "baxter_left": 7,
                "planar_2r": 2, "planar_3r": 3, "planar_3link": 3, "spatial_5r": 5}


@pytest.mark.parametrize("name", ERD_ROBOTS + BUNDLED)
def test_known_robots_load(robots, name):
    robot = robots(name)
    assert robot.dof == EXPECTED_DOF[name]
    assert len(robot.joint_names) == robot.dof
    assert robot.lower.shape == robot.upper.shape == (robot.dof,)
    assert bool((robot.lower <= robot.upper).all())
    assert name in difik.known_robots()


def test_tiago_has_its_prismatic_torso(robots):
    robot = robots("tiago")
    assert robot.joint_names[0] == "torso_lift_joint" and robot.joint_types[0] == "prismatic"


def test_planar_3link_geometry(robots):
    robot = robots("planar_3link")
    assert robot.joint_types == ["continuous"] * 3
    t = torch.tensor([0.3, -0.7, 1.1], dtype=torch.float64)
    x = torch.cos(t[0]) + torch.cos(t[0] + t[1]) + torch.cos(t.sum())
    y = torch.sin(t[0]) + torch.sin(t[0] + t[1]) + torch.sin(t.sum())
    torch.testing.assert_close(robot.fk(t)[:3, 3], torch.stack([x, y, torch.zeros(())]),
                               atol=1e-15, rtol=0)


def test_load_from_path_and_text(tmp_path):
    text = random_urdf(0, n_movable=3)
    p = tmp_path / "arm.urdf"
    p.write_text(text)
    a = difik.load(str(p), ee="tool")
    b = difik.load(p, ee="tool")
    c = difik.load(text, ee="tool")
    assert a.fingerprint == b.fingerprint == c.fingerprint


def test_load_with_xml_declaration_and_single_leaf():
    text = '<?xml version="1.0" encoding="utf-8"?>\n' + random_urdf(1, 3, with_branch=False)
    robot = difik.load(text)  # a single leaf: it is the end effector
    assert robot.ee == "tool"


def test_parser_noise_is_silenced(capfd):
    difik.load("tiago")
    out, err = capfd.readouterr()
    assert "Unknown attribute" not in err + out


def test_base_and_ee_choice(robots):
    robot = difik.load("panda", ee="panda_link7", base="panda_link2")
    assert robot.joint_names == [f"panda_joint{i}" for i in range(3, 8)]
    full = robots("panda")
    q = full.sample(4, generator=torch.Generator().manual_seed(0))
    sub = difik.load("panda", ee="panda_link7")
    T02 = difik.load("panda", ee="panda_link2").fk(q[:, :2])
    torch.testing.assert_close(T02 @ robot.fk(q[:, 2:]), sub.fk(q), atol=1e-14, rtol=0)


def test_sample_inside_limits(robots):
    for name in ["panda", "kinova", "tiago", "planar_3link"]:
        robot = robots(name)
        q = robot.sample(2000, generator=torch.Generator().manual_seed(0))
        assert q.shape == (2000, robot.dof)
        assert robot.within_limits(q).all()
        cont = robot.continuous
        if cont.any():
            assert float(q[:, cont].min()) >= -math.pi and float(q[:, cont].max()) <= math.pi
            assert float(q[:, cont].max()) > 3.0  # covers the full turn
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    torch.testing.assert_close(robots("ur5").sample(3, g1), robots("ur5").sample(3, g2))


def test_clamp_wraps_continuous_and_clamps_bounded(robots):
    robot = robots("kinova")
    q = torch.full((robot.dof,), 10.0, dtype=torch.float64)
    c = robot.clamp(q)
    assert robot.within_limits(c)
    cont = robot.continuous
    torch.testing.assert_close(c[cont], torch.full_like(c[cont], 10.0 - 4 * math.pi))
    torch.testing.assert_close(c[~cont], robot.upper[~cont])


# ------------------------------------------------------------------ bad input


def test_unknown_robot_lists_known_names():
    with pytest.raises(errors.UnknownRobotError) as ei:
        difik.load("pandaa")
    assert isinstance(ei.value, KeyError)
    msg = str(ei.value)
    assert "pandaa" in msg and "panda" in msg and "planar_3link" in msg


def test_missing_file_names_the_path(tmp_path):
    path = str(tmp_path / "nope.urdf")
    with pytest.raises(errors.RobotFileNotFoundError) as ei:
        difik.load(path)
    assert isinstance(ei.value, FileNotFoundError) and path in str(ei.value)


@pytest.mark.parametrize("text", ["<robot name='x'><link name='a'></robot>", "<robot/>",
                                  "<notxml"])
def test_malformed_urdf(text):
    with pytest.raises(errors.URDFParseError, match="parse|no <link>|no joints"):
        difik.load(text)


def test_unknown_ee_lists_links():
    with pytest.raises(errors.UnknownLinkError) as ei:
        difik.load("panda", ee="hand")
    assert isinstance(ei.value, KeyError)
    assert "panda_hand" in str(ei.value) and "panda_link7" in str(ei.value)


def test_base_not_ancestor_lists_ancestors():
    with pytest.raises(errors.UnknownLinkError, match="ancestor") as ei:
        difik.load("panda", base="panda_leftfinger")
    assert "panda_link0" in str(ei.value)


def test_several_leaves_load_the_whole_tree_and_fk_asks_for_a_frame():
    robot = difik.load(random_urdf(0, n_movable=3))  # tool + side branch
    assert robot.ee is None and not robot.is_chain
    assert set(robot.leaves) >= {"tool"} and len(robot.leaves) == 2
    with pytest.raises(errors.AmbiguousEndEffectorError) as ei:
        robot.fk(robot.sample(2))
    assert isinstance(ei.value, ValueError)
    assert set(ei.value.candidates) == set(robot.leaves) and "frame=" in str(ei.value)
    assert robot.fk(robot.sample(2), frame="tool").shape == (2, 4, 4)


def test_unsupported_joint_on_chain():
    # A floating joint below the root is refused (one from the root link is a free flyer:
    # tests/test_floating.py).
    text = ("<robot name='f'><link name='a'/><link name='b'/><link name='c'/>"
            "<joint name='j' type='revolute'><parent link='a'/><child link='b'/>"
            "<axis xyz='0 0 1'/><limit lower='-1' upper='1' effort='1' velocity='1'/></joint>"
            "<joint name='free' type='floating'>"
            "<parent link='b'/><child link='c'/></joint></robot>")
    with pytest.raises(errors.UnsupportedJointError, match="floating"):
        difik.load(text, ee="c")


def test_chain_without_movable_joint():
    text = ("<robot name='f'><link name='a'/><link name='b'/><joint name='j' type='fixed'>"
            "<parent link='a'/><child link='b'/></joint></robot>")
    with pytest.raises(errors.URDFParseError, match="no movable joint"):
        difik.load(text)


@pytest.mark.parametrize("shape", [(1,), (5, 1), (7, 6), (3, 8)])
def test_q_wrong_width_says_dof(robots, shape):
    robot = robots("panda")
    with pytest.raises(errors.ShapeError) as ei:
        robot.fk(torch.zeros(shape, dtype=torch.float64))
    assert "7" in str(ei.value) and str(shape) in str(ei.value)
    with pytest.raises(ValueError):
        robot.jacobian(torch.zeros(shape, dtype=torch.float64))


def test_q_scalar_refused(robots):
    with pytest.raises(errors.ShapeError):
        robots("panda").fk(torch.tensor(0.5))


@pytest.mark.parametrize("bad", [["a"] * 7, np.array(["x"] * 7), {"q": 1},
                                 torch.zeros(7, dtype=torch.bool),
                                 torch.zeros(7, dtype=torch.complex64)])
def test_q_not_numeric(robots, bad):
    with pytest.raises(errors.InputTypeError) as ei:
        robots("panda").fk(bad)
    assert isinstance(ei.value, TypeError) and "numeric" in str(ei.value)


@pytest.mark.parametrize("n", [0, -3])
def test_sample_refuses_n_below_one(robots, n):
    with pytest.raises(errors.InvalidArgumentError, match="n >= 1"):
        robots("panda").sample(n)


def test_sample_refuses_non_integer(robots):
    with pytest.raises(errors.InputTypeError):
        robots("panda").sample(2.5)


def test_errors_are_difik_errors():
    for cls in (errors.UnknownRobotError, errors.RobotFileNotFoundError, errors.URDFParseError,
                errors.UnknownLinkError, errors.ShapeError, errors.InputTypeError,
                errors.InvalidTargetError, errors.CheckpointError):
        assert issubclass(cls, errors.DifikError)
