"""examples/humanoid_teleop.py runs (one lap, difik alone): every tick exact, the CoM inside the
support polygon, the plot written."""

from pathlib import Path

from conftest import load_example

ROOT = Path(__file__).resolve().parents[1]


def test_humanoid_teleop_example_runs(tmp_path):
    mod = load_example(ROOT / "examples" / "humanoid_teleop.py", "humanoid_teleop_example")
    rc = mod.main(["--quick", "--no-pink", "--out", str(tmp_path)])
    assert rc == 0
    assert (tmp_path / "humanoid_teleop.png").is_file()
