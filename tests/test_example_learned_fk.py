"""Smoke test of examples/learned_fk_study.py: the quick run writes every file, sane numbers."""

import json
import math
from pathlib import Path

import pytest
from conftest import load_example, numbers

pytest.importorskip("matplotlib")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "learned_fk_study.py"

#: Quick-run ceilings on the plain net's test MAE [m]. The quick nets ((64, 64, 64), 30 / 30 / 40
#: epochs) reach 3.2e-4 / 2.6e-3 / 2.1e-2 m on R2 / R3 / R5 with seed 0; predicting the mean
#: position gives 0.13 / 0.16 / 0.16 m. The ceilings (about 15x, 8x and 4x the measured values,
#: R5's still half the mean predictor's) say the nets learned the map, with margin for platforms.
QUICK_FK_MAE_MAX = {"r2": 5e-3, "r3": 2e-2, "r5": 8e-2}

#: difik.ik.solve with its defaults (4 starts + restarts) solves every reachable target at 1e-5 m
#: in the quick run (200 per arm); 95 % leaves room for a platform's unlucky seeds.
IK_SUCCESS_MIN = 0.95


def _load_example():
    return load_example(EXAMPLE, "learned_fk_study_example")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("learned_fk_study")
    mod = _load_example()
    returned = mod.main(["--quick", "--out", str(out), "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    return mod, out, returned, summary


def test_writes_every_file(quick_run):
    mod, out, _, summary = quick_run
    assert set(summary["robots"]) == set(mod.ROBOTS) == {"r2", "r3", "r5"}
    for key, name in mod.ROBOTS.items():
        png = out / f"{key}_{name}.png"
        assert summary["robots"][key]["figure"] == png.name
        assert png.stat().st_size > 10_000, png


def test_summary_numbers_are_finite(quick_run):
    _, _, returned, summary = quick_run
    assert summary["robots"].keys() == returned["robots"].keys()
    values = list(numbers(summary["robots"]))
    assert len(values) > 100
    assert all(math.isfinite(v) for v in values)
    for key, res in summary["robots"].items():
        for variant in ("plain", "noisy", "jacobian"):
            for split in ("test", "other_seed"):
                m = res["fk"][variant][split]
                for k in ("pos_mae_m", "jac_mse", "jac_rel_frobenius"):
                    assert isinstance(m[k], float) and m[k] > 0, (key, variant, split, k)
        assert res["n_samples"] == 10_000 and res["n_test"] == 2_000


def test_quick_learned_fk_beats_the_mean_position(quick_run):
    _, _, _, summary = quick_run
    for key, res in summary["robots"].items():
        mae = res["fk"]["plain"]["test"]["pos_mae_m"]
        assert mae < QUICK_FK_MAE_MAX[key], (key, mae)


def test_metrics_agree_with_evaluate_fk(quick_run):
    # Where the net learned exactly the task's coordinates, the example's metrics are
    # difik.learn.evaluate_fk's on the same configurations.
    _, _, _, summary = quick_run
    for key, res in summary["robots"].items():
        assert "evaluate_fk_max_rel_diff" in res["fk"]["plain"], key
        for variant, fk in res["fk"].items():
            if "evaluate_fk_max_rel_diff" in fk:
                assert fk["evaluate_fk_max_rel_diff"] < 1e-6, (key, variant)


def test_lm_ik_success(quick_run):
    _, _, _, summary = quick_run
    for key, res in summary["robots"].items():
        ik = res["ik"]["default"]
        assert ik["success_rate"] >= IK_SUCCESS_MIN, (key, ik)
        assert ik["pos_median_m"] <= ik["pos_tol_m"], (key, ik)
        # Unlimited joints: a single LM start converges (the +-pi limits can trap one).
        assert res["ik"]["one_start_unlimited"]["success_rate"] >= IK_SUCCESS_MIN, key
