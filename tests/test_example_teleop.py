"""examples/teleop.py runs (one lap, difik alone) and writes its plots."""

from pathlib import Path

from conftest import load_example

ROOT = Path(__file__).resolve().parents[1]


def test_teleop_example_runs(tmp_path):
    mod = load_example(ROOT / "examples" / "teleop.py", "teleop_example")
    rc = mod.main(["--quick", "--no-pink", "--out", str(tmp_path)])
    assert rc in (None, 0)
    pngs = sorted(p.name for p in tmp_path.rglob("*.png"))
    assert any("circle" in p for p in pngs) and any("figure8" in p for p in pngs), pngs
