"""Universal Robots UR5: kinematics checked against Pinocchio, numerical IK, CasADi IK, learned IK.

    python examples/ur5.py [--quick] [--out examples/out/ur5]
"""

import sys

from arm_demo import run


def main(argv=None):
    return run("ur5", argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
