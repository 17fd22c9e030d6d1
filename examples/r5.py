"""R5 arm of the learned-FK study: learned FK, its Jacobian, noisy data and LM IK on ``spatial_5r``.

    python examples/r5.py [--quick] [--out examples/out/r5]

A thin wrapper of examples/learned_fk_study.py with ``--robot r5`` (every option of that script
applies); writes summary.json and r5_spatial_5r.png into --out.
"""

import sys

from learned_fk_study import main as study


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    return study(["--robot", "r5", "--out", "examples/out/r5", *argv])


if __name__ == "__main__":
    main()
