"""Smoke tests: the whole-robot examples run with --quick, check against Pinocchio, and draw."""

import json
import os
import sys

import pytest

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
sys.path.insert(0, EXAMPLES)


@pytest.mark.parametrize("name,picture", [("allegro", "hand.png"), ("baxter", "robot.png")])
def test_tree_example_quick(name, picture, tmp_path):
    module = __import__(name)
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert max(summary["pinocchio_max_error"].values()) < 1e-12
    assert (tmp_path / picture).stat().st_size > 20_000


def test_humanoid_example_quick(tmp_path):
    """The floating G1 reaches with both hands while standing (feet held, CoM over the stance),
    and solves its random four-frame targets; the picture is written."""
    module = __import__("humanoid")
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["nq"] == 36 and summary["nv"] == 35
    for row in summary["reaches"]:
        assert row["success"] and row["feet_pos_err"] < 1e-5 and row["hands_pos_err"] < 1e-5
        assert abs(row["quaternion_norm"] - 1) < 1e-12
    assert summary["success_rate"] >= 0.75
    assert (tmp_path / "humanoid.png").stat().st_size > 20_000
