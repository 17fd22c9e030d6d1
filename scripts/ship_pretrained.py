"""Turn checkpoints of ``difik train`` into the models shipped in ``difik/learn/checkpoints/``.

    python scripts/ship_pretrained.py ROBOT KIND TRAIN_CHECKPOINT --command "difik train ..."
        [--machine "..."] [--n 2000]

Drops the optimiser state (halves the file), keeps the weights, the architecture and the robot
fingerprint, stores the training's time, steps, samples and the command that produced it under
``"training"``, measures the held-out figures (``difik.learn.held_out_report``, seed
``difik.learn.EVAL_SEED``) and writes them into ``figures.json`` beside the checkpoints.
"""

from __future__ import annotations

import argparse
import json
import os

import torch

import difik
import difik.learn as learn
from difik.learn.checkpoint import load_checkpoint_dict
from difik.learn.pretrained import CHECKPOINT_DIR, PRETRAINED


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("robot")
    ap.add_argument("kind", choices=["ik", "fk"])
    ap.add_argument("checkpoint")
    ap.add_argument("--command", required=True, help="the command that trained it")
    ap.add_argument("--machine", default="a 2-core CPU shared with other jobs, one thread")
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--note", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)
    robot = difik.load(args.robot)
    ck = load_checkpoint_dict(args.checkpoint, robot)
    st = ck["train_state"]
    model = learn.load_model(args.checkpoint, robot)
    training = {"command": args.command, "train_minutes": st["elapsed_s"] / 60.0,
                "steps": st["step"], "samples": st["samples"], "world_size": st["world_size"],
                "threads": 1, "machine": args.machine, "options": st["config"],
                "note": args.note}
    out = os.path.join(CHECKPOINT_DIR, PRETRAINED[(args.robot, args.kind)])
    os.makedirs(CHECKPOINT_DIR, exist_ok=True)
    learn.save(model, out, extra={"training": training})
    report = learn.held_out_report(learn.load_model(out, robot), robot, n=args.n)
    print(learn.budget.format_report(report, args.kind))
    fig_path = os.path.join(CHECKPOINT_DIR, "figures.json")
    figures = {}
    if os.path.exists(fig_path):
        with open(fig_path) as fh:
            figures = json.load(fh)
    figures[f"{args.robot}/{args.kind}"] = {
        "file": os.path.basename(out), "size_bytes": os.path.getsize(out),
        "held_out": report, "eval_seed": learn.EVAL_SEED, "training": training}
    with open(fig_path, "w") as fh:
        json.dump(figures, fh, indent=1)
    print(f"wrote {out} ({os.path.getsize(out) / 1e6:.2f} MB) and {fig_path}")


if __name__ == "__main__":
    main()
