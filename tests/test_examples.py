"""Smoke tests: every per-robot example runs with --quick and writes its files."""

import json
import os
import sys

import pytest

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
sys.path.insert(0, EXAMPLES)

ROBOT_EXAMPLES = ["panda", "ur5", "kinova", "xarm7", "so101", "tiago", "z1"]


@pytest.mark.parametrize("name", ROBOT_EXAMPLES)
def test_robot_example_quick(name, tmp_path):
    module = __import__(name)
    assert module.main(["--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["robot"] == name and summary["inside_limits"]
    assert max(summary["pinocchio_max_error"].values()) < 1e-12
    methods = {r["method"]: r for r in summary["rows"]}
    assert methods["numerical IK (random seeds)"]["success"] > 0.95
    assert methods["learned IK + numerical refinement"]["success"] > 0.95
    assert (tmp_path / "ik_errors.png").stat().st_size > 10_000
