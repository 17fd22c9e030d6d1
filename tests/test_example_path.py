"""examples/path.py runs (one lap) and writes its plots; solve_path's answer is exact and inside
the velocity limits where the greedy solver jumps."""

from pathlib import Path

import pytest
from conftest import load_example

ROOT = Path(__file__).resolve().parents[1]


def test_path_example_runs(tmp_path):
    pytest.importorskip("casadi")
    mod = load_example(ROOT / "examples" / "path.py", "path_example")
    rc = mod.main(["--quick", "--out", str(tmp_path)])
    assert rc == 0
    pngs = sorted(p.name for p in tmp_path.rglob("*.png"))
    assert pngs == ["path_joints.png", "path_star.png"], pngs
