"""R3 arm of the learned-FK study: learned FK, its Jacobian, noisy data and LM IK on ``planar_3r``.

    python examples/r3.py [--quick] [--out examples/out/r3]

A thin wrapper of examples/learned_fk_study.py with ``--robot r3`` (every option of that script
applies); writes summary.json and r3_planar_3r.png into --out.
"""

import sys

from learned_fk_study import main as study


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    return study(["--robot", "r3", "--out", "examples/out/r3", *argv])


if __name__ == "__main__":
    main()
