"""Franka Panda: kinematics checked against Pinocchio, numerical IK, CasADi IK, learned IK.

    python examples/panda.py [--quick] [--out examples/out/panda]
"""

import sys

from arm_demo import run


def main(argv=None):
    return run("panda", argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
