"""Tests of training on a time budget (difik.learn.fit, ``difik train``), the time-following
learning-rate schedule, the IK net's built-in Gauss-Newton steps and the shipped models.

Trainings are a few seconds on one core; each trained net must beat an untrained one.
"""

from __future__ import annotations

import math

import pytest
import torch

import difik
from difik import CheckpointError, InvalidArgumentError
from difik.cli import main as cli_main
from difik.learn import (
    EVAL_SEED,
    IKNet,
    evaluate_fk,
    evaluate_ik,
    fit,
    hypothesis_report,
    ik_targets,
    load_model,
    lr_factor,
    pretrained,
    train_fk,
    train_ik,
)
from difik.learn.checkpoint import load_checkpoint_dict
from difik.learn.pretrained import available


pytestmark = pytest.mark.usefixtures("one_thread")


TINY = dict(hidden=(32, 32), batch_size=256, n_norm=2000, checkpoint_every_s=0.5)


# ------------------------------------------------------------------ the schedule


def test_lr_factor_warms_up_then_follows_a_cosine_to_the_final_fraction():
    assert lr_factor(0.0, 0.1, 0.01) == pytest.approx(1e-3)
    assert lr_factor(0.05, 0.1, 0.01) == pytest.approx(0.5)
    assert lr_factor(0.1, 0.1, 0.01) == pytest.approx(1.0)
    assert lr_factor(0.55, 0.1, 0.01) == pytest.approx(0.01 + 0.99 * 0.5)
    assert lr_factor(1.0, 0.1, 0.01) == pytest.approx(0.01)
    assert lr_factor(2.0, 0.1, 0.01) == pytest.approx(0.01)
    xs = [lr_factor(p / 100, 0.1, 0.01) for p in range(10, 101)]
    assert all(a >= b for a, b in zip(xs, xs[1:]))


def test_max_time_s_makes_the_learning_rate_follow_the_time_budget():
    # Regression: epochs=200, max_time_s=40 used to stop at lr 2.7e-5 of an epoch schedule only
    # because of the epoch count; now the budget drives it: a cosine down to lr * gamma**epochs.
    robot = difik.load("planar_2r")
    _, hist = train_ik(robot, n_samples=400, epochs=100_000, hidden=(8,), batch_size=100,
                       lr=1e-2, gamma=0.99, max_time_s=1.0, progress=False)
    assert hist.stopped_early
    assert hist.lr[0] == pytest.approx(1e-2, rel=0.05)  # starts at lr ...
    assert hist.lr[-1] < 0.05 * 1e-2                     # ... and ends near its floor
    assert all(a >= b for a, b in zip(hist.lr, hist.lr[1:]))


def test_without_max_time_s_the_schedule_stays_exponential_per_epoch():
    robot = difik.load("planar_2r")
    _, hist = train_fk(robot, n_samples=300, epochs=3, hidden=(8,), batch_size=100, lr=1e-2,
                       gamma=0.5, progress=False)
    assert hist.lr == pytest.approx([1e-2, 5e-3, 2.5e-3])


# ------------------------------------------------------------------ built-in Gauss-Newton steps


@pytest.fixture(scope="module")
def panda_net():
    robot = difik.load("panda")
    torch.manual_seed(0)
    model, _ = train_ik(robot, n_samples=2000, epochs=2, hidden=(32, 32), n_hypotheses=4,
                        progress=False)
    return robot, model


def test_gauss_newton_steps_reduce_the_error_and_keep_the_limits(panda_net):
    robot, model = panda_net
    targets = ik_targets(robot, 200, seed=77)
    e0 = evaluate_ik(model, robot, targets=targets)
    model.refine_steps = 6
    try:
        e6 = evaluate_ik(model, robot, targets=targets)
    finally:
        model.refine_steps = 0
    assert e6.pos_mean < 0.3 * e0.pos_mean and e6.rot_mean < 0.3 * e0.rot_mean
    assert e6.within_limits == 1.0
    assert model(targets, steps=6).shape == (200, 7)


def test_gauss_newton_converges_quadratically_from_near_a_solution(panda_net):
    robot, model = panda_net
    q_true = robot.sample(50, generator=torch.Generator().manual_seed(3))
    # keep the solutions strictly inside the (slightly shrunk) output box
    q_true = torch.clamp(q_true, model.out_lo.double() + 0.05, model.out_hi.double() - 0.05)
    T = robot.fk(q_true)
    q0 = (q_true + 0.02 * torch.randn(q_true.shape, generator=torch.Generator().manual_seed(4),
                                      dtype=q_true.dtype)).float()
    q = model.gauss_newton(q0, T.float(), steps=6)
    pos, rot = difik.geometry.pose_errors(T, robot.fk(q.double()))
    assert float(pos.max()) < 1e-5 and float(rot.max()) < 1e-4  # float32 output
    assert bool(robot.within_limits(q.double()).all())


def test_gauss_newton_needs_the_robot():
    robot = difik.load("planar_2r")
    net = IKNet(joint_types=robot.joint_types, lower=robot.lower.tolist(),
                upper=robot.upper.tolist(), hidden=(8,), target="position", axes=(0, 1),
                refine_steps=2)
    with pytest.raises(InvalidArgumentError, match="attach"):
        net(torch.zeros(3, 3))
    with pytest.raises(InvalidArgumentError, match="refine_steps"):
        IKNet(joint_types=robot.joint_types, lower=robot.lower.tolist(),
              upper=robot.upper.tolist(), refine_steps=-1)


def test_hypothesis_report_counts_good_hypotheses_and_their_spread(panda_net):
    robot, model = panda_net
    targets = ik_targets(robot, 100, seed=78)
    r = hypothesis_report(model, robot, targets, steps=6)
    assert r["K"] == 4 and r["n"] == 100 and r["inside_limits"] == 1.0
    assert r["pos_mean_mm"] <= r["all_pos_mean_mm"]  # the best of K is never worse than the mean
    assert 0 < r["good_per_target"] <= 4
    assert r["pos_median_mm"] <= r["pos_p90_mm"]
    assert math.isnan(r["diversity_rad"]) or r["diversity_rad"] > 0


# ------------------------------------------------------------------ fit and the command


def test_fit_ik_beats_an_untrained_net_and_resumes_the_same_schedule(tmp_path):
    robot = difik.load("planar_2r")
    out = tmp_path / "ik.pt"
    model, hist = fit(robot, "ik", minutes=0.04, out=out, progress=False, log=None, **TINY)
    untrained = IKNet(**model.config).attach(robot)  # fresh init, same architecture
    t = ik_targets(robot, 500, seed=EVAL_SEED, target="position")
    assert evaluate_ik(model, robot, targets=t).pos_mean < \
        0.5 * evaluate_ik(untrained, robot, targets=t).pos_mean
    ck = load_checkpoint_dict(out, robot)
    st = ck["train_state"]
    assert st["elapsed_s"] >= 0.04 * 60 and st["step"] == hist.config["steps"] > 0
    assert load_model(out, robot).config == model.config
    # resume: the same run continued to a longer total budget
    model2, _ = fit(robot, "ik", minutes=0.06, resume=out, out=out, progress=False,
                        log=None)
    st2 = load_checkpoint_dict(out, robot)["train_state"]
    assert st2["step"] > st["step"] and st2["elapsed_s"] >= 0.06 * 60
    assert model2.config["hidden"] == [32, 32]  # the checkpoint's architecture


def test_fit_fk_beats_an_untrained_net(tmp_path):
    robot = difik.load("planar_3r")
    model, _ = fit(robot, "fk", minutes=0.04, lr=1e-2, progress=False, log=None, **TINY)
    from difik.learn import FKNet

    untrained = FKNet(**model.config)
    assert evaluate_fk(model, robot, n=500).pos_mae < 0.5 * evaluate_fk(untrained, robot,
                                                                         n=500).pos_mae


def test_fit_rejects_bad_options_and_a_wrong_checkpoint(tmp_path):
    robot = difik.load("planar_2r")
    with pytest.raises(InvalidArgumentError, match="kind"):
        fit(robot, "xx", minutes=0.01)
    with pytest.raises(InvalidArgumentError, match="unknown option"):
        fit(robot, "ik", minuts=0.01)
    with pytest.raises(InvalidArgumentError, match="minutes"):
        fit(robot, "ik", minutes=0, log=None)
    with pytest.raises(InvalidArgumentError, match="lr_final"):
        fit(robot, "ik", lr_final=2, log=None)
    out = tmp_path / "fk.pt"
    fit(robot, "fk", minutes=0.005, out=out, progress=False, log=None, **TINY)
    with pytest.raises(CheckpointError, match="not ik"):
        fit(robot, "ik", minutes=0.01, resume=out, log=None)
    with pytest.raises(CheckpointError, match="trained for robot"):
        fit(difik.load("planar_3r"), "fk", minutes=0.01, resume=out, log=None)
    plain = tmp_path / "plain.pt"
    difik.learn.save(load_model(out, robot), plain)
    with pytest.raises(CheckpointError, match="no training state"):
        fit(robot, "fk", minutes=0.01, resume=plain, log=None)


def test_difik_train_command_writes_a_checkpoint_and_prints_held_out_figures(tmp_path, capsys):
    out = tmp_path / "r2.pt"
    rc = cli_main(["train", "ik", "planar_2r", "--minutes", "0.03", "--out", str(out),
                   "--hidden", "32", "32", "--batch-size", "256", "--eval", "300",
                   "--no-progress", "--refine-steps", "2", "--report", str(tmp_path / "r.json")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "held-out IK (300 targets" in text and "2 built-in Gauss-Newton steps" in text
    model = load_model(out, difik.load("planar_2r"))
    assert model.refine_steps == 2 and model.config["hidden"] == [32, 32]
    import json

    rep = json.loads((tmp_path / "r.json").read_text())
    assert set(rep["held_out"]) == {"steps_0", "steps_2"}
    assert rep["held_out"]["steps_2"]["pos_mean_mm"] <= rep["held_out"]["steps_0"]["pos_mean_mm"]


def test_difik_train_reports_difik_errors(capsys, tmp_path):
    rc = cli_main(["train", "ik", "no_such_robot", "--minutes", "0.01", "--out",
                   str(tmp_path / "x.pt")])
    assert rc == 2 and "unknown robot" in capsys.readouterr().err


# ------------------------------------------------------------------ shipped models


def test_pretrained_panda_models_load_and_answer():
    robot = difik.load("panda")
    ik = pretrained("panda")
    assert isinstance(ik, IKNet) and ik.refine_steps > 0
    t = ik_targets(robot, 200, seed=EVAL_SEED + 1)
    m = evaluate_ik(ik, robot, targets=t)
    assert m.within_limits == 1.0 and m.pos_mean < 6.66e-3 and m.rot_mean < math.radians(2.03)
    # The net alone (no step on the FK): below IKFlow's published 6.66 mm / 2.03 deg (shipped:
    # 5.59 mm / 1.27 deg on 2000 targets; loose on these 200).
    alone = evaluate_ik(lambda target: ik(target, steps=0), robot, targets=t)
    assert alone.within_limits == 1.0 and alone.pos_mean < 6.66e-3
    assert alone.rot_mean < math.radians(1.6)
    fk = pretrained("panda", kind="fk")
    assert evaluate_fk(fk, robot, n=200, seed=EVAL_SEED + 1).pos_mae < 2e-3


def test_pretrained_refuses_another_robot_and_unknown_names():
    assert ("panda", "ik") in available()
    with pytest.raises(CheckpointError, match="trained for robot"):
        pretrained("panda", robot=difik.load("ur5"))
    with pytest.raises(InvalidArgumentError, match="panda"):
        pretrained("no_such_robot")
    with pytest.raises(InvalidArgumentError, match="kind"):
        pretrained("panda", kind="dynamics")


def test_pretrained_ur5_ik_alone_within_its_goal():
    """The UR5 IK net alone (steps=0) within the goal of 10 mm / 2 deg mean (shipped: 6.82 mm /
    1.37 deg on 2000 held-out targets; loose on these 200), inside the limits; its steps bring it
    under a millimetre."""
    robot = difik.load("ur5")
    ik = pretrained("ur5")
    assert ik.target == "pose" and ik.refine_steps == 4
    t = ik_targets(robot, 200, seed=EVAL_SEED + 1)
    alone = evaluate_ik(lambda target: ik(target, steps=0), robot, targets=t)
    assert alone.within_limits == 1.0 and alone.pos_mean < 10e-3
    assert alone.rot_mean < math.radians(2.0)
    refined = evaluate_ik(ik, robot, targets=t)
    assert refined.within_limits == 1.0 and refined.pos_mean < 1e-3
    with pytest.raises(CheckpointError, match="trained for robot"):
        pretrained("ur5", robot=difik.load("panda"))


def test_pretrained_so101_ik_alone_reaches_positions():
    """The SO-101 model takes positions (5 joints): the net alone within 5 mm mean (shipped:
    1.14 mm on 2000 held-out targets; loose on these 200), inside the limits."""
    robot = difik.load("so101")
    ik = pretrained("so101")
    assert ik.target == "position"
    t = ik_targets(robot, 200, seed=EVAL_SEED + 1, target="position")
    assert t.shape == (200, 3)
    alone = evaluate_ik(lambda target: ik(target, steps=0), robot, targets=t)
    assert alone.within_limits == 1.0 and alone.pos_mean < 3e-3
    refined = evaluate_ik(ik, robot, targets=t)
    assert refined.pos_mean < 0.5e-3


def test_pretrained_fk_models_load_and_answer():
    """Every shipped FK net: its held-out position MAE, loosely (shipped: Panda 1.30 mm, UR5
    2.26 mm, SO-101 0.560 mm)."""
    loose = {"panda": 2e-3, "ur5": 3.5e-3, "so101": 1e-3}
    names = [n for n, k in available() if k == "fk"]
    assert {"panda", "ur5", "so101"} <= set(names)
    for name in names:
        robot = difik.load(name)
        fk = pretrained(name, kind="fk")
        assert evaluate_fk(fk, robot, n=200, seed=EVAL_SEED + 1).pos_mae < loose[name]
