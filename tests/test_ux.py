"""Regression tests of issue 22's frictions, one per friction, each named after it: what a user
meets at the terminal, in a log file or in an error message."""

from __future__ import annotations

import io
import math
import os
import re
import sys

import pytest
import torch

import difik
from difik import CheckpointError, InputTypeError, InvalidArgumentError, URDFParseError
from difik.cli import main as cli_main
from difik.learn import (
    IKNet,
    fit,
    held_out_report,
    load_model,
    save,
    train_fk,
    train_ik,
)
from difik.learn import progress as learn_progress
from difik.learn.budget import format_report
from difik.learn.train import metric_label

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = dict(hidden=(16, 16), batch_size=128, n_norm=500, checkpoint_every_s=60.0)

TWO_LINK = """<robot name="{name}">
  <link name="base"/><link name="l1"/><link name="tip"/>
  <joint name="j1" type="{type}"><parent link="base"/><child link="l1"/>
    <axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="tip"/>
    <origin xyz="0.5 0 0"/><axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
</robot>"""


# ------------------------------------------------------------------ the command


class _ClosedPipe(io.TextIOBase):
    """A stdout whose reader has gone (``difik robots | head`` after head exits): writing (or,
    when ``buffered``, flushing) raises BrokenPipeError; its descriptor is a pipe of our own."""

    def __init__(self, buffered: bool):
        self.buffered = buffered
        self.r, self.w = os.pipe()

    def write(self, text):
        if not self.buffered:
            raise BrokenPipeError(32, "Broken pipe")
        return len(text)

    def flush(self):
        if self.buffered:
            raise BrokenPipeError(32, "Broken pipe")

    def fileno(self):
        return self.w


@pytest.mark.parametrize("buffered", [False, True])
def test_difik_piped_into_a_closed_reader_exits_quietly(monkeypatch, buffered):
    # `difik robots | head` ended in a BrokenPipeError traceback (from print, or from the
    # interpreter's last flush when the output was still buffered).
    pipe = _ClosedPipe(buffered)
    monkeypatch.setattr(sys, "stdout", pipe)
    try:
        assert cli_main(["fk", "planar_2r", "0", "0"]) == 1  # no exception
        # the rest of the output (and the interpreter's last flush) goes to devnull
        assert os.path.samestat(os.fstat(pipe.w), os.stat(os.devnull))
    finally:
        os.close(pipe.r)
        os.close(pipe.w)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_a_gpu_is_a_difik_error_listing_the_devices(capsys, tmp_path):
    # device="cuda" without a GPU was torch's raw driver error at the first tensor.
    with pytest.raises(InvalidArgumentError, match=r"CUDA is not available.*available "
                                                   r"devices: cpu"):
        difik.load("planar_2r", device="cuda")
    robot = difik.load("planar_2r")
    for call in (lambda: robot.to("cuda"), lambda: robot.to(device="cuda:1"),
                 lambda: train_fk(robot, n_samples=50, epochs=1, device="cuda", progress=False)):
        with pytest.raises(InvalidArgumentError, match="torch.cuda.is_available"):
            call()
    with pytest.raises(InvalidArgumentError, match="not a torch device name"):
        robot.to(device="gpu")
    assert robot.to("cpu", torch.float32).dtype == torch.float32  # a device first, as tensors
    rc = cli_main(["train", "ik", "planar_2r", "--minutes", "0.01", "--out",
                   str(tmp_path / "x.pt"), "--device", "cuda"])
    assert rc == 2 and "CUDA is not available" in capsys.readouterr().err


# ------------------------------------------------------------------ training logs


def _lines(text, desc):
    return [(float(m.group(1)), int(m.group(2))) for m in re.finditer(
        re.escape(desc) + r": ([\d.]+)/[\d.]+ s, step (\d+)", text)]


def test_fit_writes_plain_lines_with_the_true_final_step_when_stderr_is_no_terminal(capsys):
    # `difik train ... > log` wrote one line of carriage returns ending at a stale step=1209
    # (1484 were taken).
    _, hist = fit(difik.load("planar_2r"), "ik", minutes=0.03, progress=True, **TINY)
    cap = capsys.readouterr()
    steps = hist.config["steps"]
    assert "\r" not in cap.out and "\r" not in cap.err
    lines = _lines(cap.out, "train ik planar_2r")
    assert len(lines) >= 3  # periodic lines, not only the last
    assert lines[-1][1] == steps and f"trained {steps} steps" in cap.out
    assert [s for _, s in lines] == sorted(s for _, s in lines)


def test_fit_without_progress_still_prints_periodic_lines(capsys):
    # --no-progress printed nothing between the start and the end.
    _, hist = fit(difik.load("planar_2r"), "ik", minutes=0.03, progress=False, **TINY)
    out = capsys.readouterr().out
    lines = _lines(out, "train ik planar_2r")
    assert len(lines) >= 2 and lines[0][1] < hist.config["steps"] == lines[-1][1]
    assert fit(difik.load("planar_2r"), "ik", minutes=0.005, progress=False, log=None,
               **TINY) and capsys.readouterr().out == ""  # log=None: silent


def test_fit_bar_on_a_terminal_ends_at_the_true_step(monkeypatch, capsys):
    monkeypatch.setattr(learn_progress, "interactive", lambda stream=None: True)
    _, hist = fit(difik.load("planar_2r"), "ik", minutes=0.02, progress=True, **TINY)
    err = capsys.readouterr().err
    assert "\r" in err  # tqdm's bar
    assert err.rsplit("\r", 1)[-1].count(f"step={hist.config['steps']}") == 1


def test_train_lines_off_a_terminal_name_the_metric_and_its_unit(monkeypatch, capsys):
    # The bar's label was metric.replace("_m", ""): "val_posedian", "val_posae".
    monkeypatch.setattr(learn_progress, "LINE_EVERY_S", 0.0)
    robot = difik.load("planar_2r")
    train_fk(robot, n_samples=200, epochs=2, hidden=(8,), batch_size=100)
    train_ik(robot, n_samples=200, epochs=2, hidden=(8,), batch_size=100, n_hypotheses=2)
    err = capsys.readouterr().err
    assert "\r" not in err and "posedian" not in err and "posae" not in err
    assert re.search(r"train_fk planar_2r: epoch 2/2, .*val_pos_mae [\d.e-]+ m", err)
    assert re.search(r"train_ik planar_2r: epoch 2/2, .*val_pos_median [\d.e-]+ m", err)
    assert metric_label("val_pos_median_m") == ("val_pos_median", " m")
    assert metric_label("train_loss_m2") == ("train_loss", " m^2")
    train_fk(robot, n_samples=200, epochs=1, hidden=(8,), progress=False)
    assert capsys.readouterr().err == ""


def test_summary_says_why_there_is_no_diversity_instead_of_nan():
    robot = difik.load("planar_2r")
    net = IKNet(joint_types=robot.joint_types, lower=robot.lower.tolist(),
                upper=robot.upper.tolist(), hidden=(8,), target="position", axes=(0, 1),
                n_hypotheses=1).attach(robot)
    rep = held_out_report(net, robot, n=50)
    assert math.isnan(rep["steps_0"]["diversity_rad"])
    text = format_report(rep, "ik")
    assert "nan" not in text and "diversity n/a (one hypothesis per target)" in text
    rep["steps_0"].update(K=8)
    assert "diversity n/a (no target has two of its 8 hypotheses" in format_report(rep, "ik")
    rep["steps_0"].update(diversity_rad=0.5)
    assert "diversity 0.500 rad" in format_report(rep, "ik")


# ------------------------------------------------------------------ checkpoints


def test_load_model_without_robot_loads_the_robot_the_checkpoint_names(tmp_path):
    # load_model(path) required robot= although the checkpoint names its robot.
    named = difik.load("spatial_5r")
    fk, _ = train_fk(named, n_samples=200, epochs=1, hidden=(8,), progress=False)
    save(fk, tmp_path / "fk.pt")  # no robot known to save: the name alone
    assert load_model(tmp_path / "fk.pt").fingerprint == named.fingerprint
    # URDF text under a name difik.load does not know: rebuilt from the stored text
    custom = difik.load(TWO_LINK.format(name="custom_arm", type="revolute"))
    ik, _ = train_ik(custom, n_samples=200, epochs=1, hidden=(8,), n_hypotheses=2,
                     progress=False)
    save(ik, tmp_path / "ik.pt")  # the attached robot's source is stored
    loaded = load_model(tmp_path / "ik.pt")
    assert loaded.robot.fingerprint == custom.fingerprint and loaded.robot.name == "custom_arm"
    t = difik.learn.ik_targets(custom, 5, target="position")
    with torch.no_grad():
        assert torch.equal(loaded(t), ik(t))
    with pytest.raises(CheckpointError, match="trained for robot"):  # a given robot: as before
        load_model(tmp_path / "ik.pt", named)
    fk2, _ = train_fk(custom, n_samples=100, epochs=1, hidden=(8,), progress=False)
    save(fk2, tmp_path / "fk2.pt")  # nothing to rebuild it from
    with pytest.raises(CheckpointError, match="pass robot="):
        load_model(tmp_path / "fk2.pt")


# ------------------------------------------------------------------ messages


def test_urdf_joint_type_typo_lists_the_types_and_suggests_the_closest():
    with pytest.raises(URDFParseError) as info:
        difik.load(TWO_LINK.format(name="r", type="revolut"))
    msg = str(info.value)
    assert "did you mean 'revolute'?" in msg and "'j1'" in msg
    assert all(t in msg for t in ("revolute", "continuous", "prismatic", "fixed"))
    assert info.value.suggestion == "revolute" and info.value.joint == "j1"
    with pytest.raises(URDFParseError, match="not a URDF joint type; difik supports"):
        difik.load(TWO_LINK.format(name="r", type="banana"))  # nothing close: no guess


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_target_is_refused_naming_its_dtype(dtype):
    # A float16 target was refused with "target rotation is not orthonormal".
    robot = difik.load("panda")
    T = robot.fk(robot.sample(2, torch.Generator().manual_seed(0)))
    for target in (T.to(dtype), T[0].to(dtype), T[:, :3, 3].to(dtype)):
        with pytest.raises(InputTypeError, match=f"{dtype}.*float32 or float64"):
            difik.ik.solve(robot, target)
    assert difik.ik.solve(robot, T.float()).success.all()  # float32 stays accepted


# ------------------------------------------------------------------ surprises


def test_tree_repr_names_its_leaves_and_the_ee_that_loads_the_chain():
    # difik.load(".../panda.urdf") is an 8-dof tree with ee=None, difik.load("panda") the arm.
    arm = difik.load("panda")
    tree = difik.load(arm.urdf_path)
    assert not tree.is_chain and tree.ee is None and tree.dof == 8  # unchanged behaviour
    text = repr(tree)
    assert "whole tree" in text and "panda_leftfinger" in text and "panda_hand_tcp" in text
    assert "frame=" in text and "ee=<frame>" in text
    assert "difik.load('panda') is this file's chain to ee='panda_hand'" in text
    assert "whole tree" not in repr(arm)
    assert "... (29 leaves)" in repr(difik.load("baxter"))
    assert "whole tree" in (difik.load.__doc__ or "") and "8-dof" in difik.load.__doc__


def test_solve_is_reproducible_under_torch_manual_seed():
    robot = difik.load("panda")
    T = robot.fk(robot.sample(4, torch.Generator().manual_seed(5)))
    kw = dict(seed_table=False, num_seeds=4)  # random seeds only
    torch.manual_seed(0)
    a = difik.ik.solve(robot, T, **kw)
    torch.manual_seed(0)
    b = difik.ik.solve(robot, T, **kw)
    assert torch.equal(a.q, b.q) and torch.equal(a.iterations, b.iterations)
    c = difik.ik.solve(robot, T, **kw)  # the global stream moved on: other seeds, other answers
    assert not torch.equal(a.q, c.q)
    g = difik.ik.solve(robot, T, generator=torch.Generator().manual_seed(1), **kw)
    torch.manual_seed(123)
    h = difik.ik.solve(robot, T, generator=torch.Generator().manual_seed(1), **kw)
    assert torch.equal(g.q, h.q)  # a passed generator: the global seed plays no part
