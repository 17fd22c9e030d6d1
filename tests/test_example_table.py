"""examples/table.py runs: the collision-aware answers are clear, the picture is written."""

from pathlib import Path

from conftest import load_example

ROOT = Path(__file__).resolve().parents[1]


def test_table_example_runs(tmp_path):
    mod = load_example(ROOT / "examples" / "table.py", "table_example")
    safe = mod.main(["--targets", "3", "--out", str(tmp_path)])
    assert bool((safe.min_distance[safe.success] >= 0).all())  # every success is clear
    assert int(safe.success.sum()) >= 2
    assert (tmp_path / "table.png").exists()
