"""Every URDF shipped by example-robot-data: every chain from the root to a leaf (with a movable
joint) agrees with Pinocchio to 1e-12 in float64. This is the "URDFs from the wild" test."""

import glob
import warnings

import pytest
import torch

import difik
from difik.reference import compare
from difik.urdf import example_robot_data_dir, leaves, parse_urdf

FILES = sorted(glob.glob(str(example_robot_data_dir() / "**" / "*.urdf"), recursive=True))
# Not robots: ur3.urdf is an empty xacro stub, quadrotor_base.urdf a single link.
NO_CHAIN = ("ur3.urdf", "quadrotor_base.urdf")
# Rigid bodies: every joint is fixed.
ALL_FIXED = ("iris_simple.urdf",)


def test_the_package_ships_many_robots():
    assert len(FILES) > 50


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.split("robots/")[-1])
def test_every_chain_matches_pinocchio(path):
    text = open(path, encoding="utf-8").read()
    if path.endswith(NO_CHAIN):
        with pytest.raises(difik.URDFParseError):
            difik.load(text)
        return
    model = parse_urdf(text)
    checked = 0
    for ee in leaves(model):
        try:
            # alex_psyonic_hands.urdf: mimic joints name masters that do not exist (tests/test_tree.py)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                robot = difik.load(text, ee=ee, missing_mimic="independent")
        except difik.URDFParseError as exc:  # a sensor frame bolted to the root
            assert "no movable joint" in str(exc)
            continue
        err = compare(robot, robot.sample(4, generator=torch.Generator().manual_seed(0)))
        assert max(err.values()) < 1e-12, (ee, err)
        checked += 1
    assert checked > 0 or path.endswith(ALL_FIXED)
