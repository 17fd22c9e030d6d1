"""Smoke test of examples/planar_3link.py: the quick run writes every file, with sane numbers."""

import json
import math
from pathlib import Path

import pytest
from conftest import load_example, numbers

pytest.importorskip("matplotlib")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "planar_3link.py"

#: The quick run trains 10 % of the epochs; its best network (the SiLU/cosine run, 200 epochs)
#: reaches a grid MSE of ~3e-3 m^2 with seed 0, an untrained one ~2 m^2. 1e-2 m^2 (about 0.14 m
#: RMS per coordinate) says the network learned the map, with margin for platform differences.
QUICK_GRID_MSE_MAX = 1e-2


def _load_example():
    return load_example(EXAMPLE, "planar_3link_example")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("planar_3link")
    mod = _load_example()
    returned = mod.main(["--quick", "--out", str(out)])
    return mod, out, returned


def test_writes_every_file(quick_run):
    mod, out, _ = quick_run
    names = [r["name"] for r in mod.RUNS]
    assert len(names) == 7 and mod.N_ORIGINAL_RUNS == 6
    expected = {f"loss_{n}.png" for n in names} | {f"pred_{n}.png" for n in names}
    expected |= {"arm.png", "summary.json"}
    written = {p.name for p in out.iterdir()}
    assert expected <= written, f"missing: {sorted(expected - written)}"
    for name in expected:
        assert (out / name).stat().st_size > 1000, name


def test_summary_numbers_are_finite(quick_run):
    _, out, returned = quick_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["best_run"] == returned["best_run"]
    assert set(summary["runs"]) == {r["name"] for r in _load_example().RUNS}
    for name, run in summary["runs"].items():
        for key in ("train_mse", "val_mse", "grid_mse", "train_sse"):
            assert isinstance(run[key], float) and math.isfinite(run[key]), (name, key, run[key])
    for section in ("runs", "reach", "refinement", "original_comparison"):
        values = list(numbers(summary[section]))
        assert values, section
        assert all(math.isfinite(v) for v in values), section


def test_best_network_learned_the_map(quick_run):
    _, out, _ = quick_run
    summary = json.loads((out / "summary.json").read_text())
    best = summary["runs"][summary["best_run"]]
    assert best["grid_mse"] < QUICK_GRID_MSE_MAX, best


def test_reach_of_the_bounded_networks(quick_run):
    _, out, _ = quick_run
    reach = json.loads((out / "summary.json").read_text())["reach"]
    half_pi = reach[f"{math.pi / 2:.6g}"]
    # |t_i| <= pi/2 leaves the targets near the base unreachable (the closed-form scan).
    assert 0.5 < half_pi["grid_reachable_fraction"] < 1.0
    assert half_pi["grid_mse_floor"] > 0.0


def test_numerical_ik_refines_the_network(quick_run):
    _, out, _ = quick_run
    ref = json.loads((out / "summary.json").read_text())["refinement"]
    seeded = ref["network_seed_only"]
    assert seeded["mse_after"] < 1e-3 * ref["mse_before"], ref
    assert seeded["success_rate"] >= 0.95, ref
