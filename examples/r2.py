"""R2 arm of the learned-FK study: learned FK, its Jacobian, noisy data and LM IK on ``planar_2r``.

    python examples/r2.py [--quick] [--out examples/out/r2]

A thin wrapper of examples/learned_fk_study.py with ``--robot r2`` (every option of that script
applies); writes summary.json and r2_planar_2r.png into --out.
"""

import sys

from learned_fk_study import main as study


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    return study(["--robot", "r2", "--out", "examples/out/r2", *argv])


if __name__ == "__main__":
    main()
