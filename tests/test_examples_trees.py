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
