"""``difik train`` under torchrun with two CPU processes (DistributedDataParallel over gloo).

Two ranks train a small arm for a few seconds; the checkpoint rank 0 writes must load, beat an
untrained net, and both ranks must end with bit-identical weights (each writes its weights'
sha256 under ``--hash-dir``).
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

import difik
from difik.learn import EVAL_SEED, IKNet, evaluate_ik, ik_targets, load_model
from difik.learn.checkpoint import load_checkpoint_dict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch without distributed")
def test_torchrun_two_cpu_ranks_train_one_model(tmp_path):
    out, hashes = tmp_path / "r2.pt", tmp_path / "hashes"
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "difik", "train", "ik", "planar_2r", "--minutes", "0.05", "--out", str(out),
           "--hidden", "32", "32", "--batch-size", "256", "--lr", "1e-2", "--eval", "200",
           "--no-progress", "--checkpoint-every", "1", "--hash-dir", str(hashes)]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "x 2 rank(s)" in proc.stdout and proc.stdout.count("held-out IK") == 1  # rank 0 only
    h0 = (hashes / "rank0.sha256").read_text()
    h1 = (hashes / "rank1.sha256").read_text()
    assert h0 == h1 and len(h0.strip()) == 64

    robot = difik.load("planar_2r")
    st = load_checkpoint_dict(out, robot)["train_state"]
    assert st["world_size"] == 2 and st["samples"] == 2 * 256 * st["step"]
    model = load_model(out, robot)
    untrained = IKNet(**model.config).attach(robot)
    t = ik_targets(robot, 500, seed=EVAL_SEED, target="position")
    assert evaluate_ik(model, robot, targets=t).pos_mean < \
        0.5 * evaluate_ik(untrained, robot, targets=t).pos_mean
