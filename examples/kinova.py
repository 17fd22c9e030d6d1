"""Kinova Jaco j2s6s200 (6 dof, three continuous joints): FK and Jacobian against Pinocchio, numerical IK, CasADi IK, learned IK.

    python examples/kinova.py [--quick] [--out examples/out/kinova]

Prints one comparison table (success, errors, time per target) and writes
examples/out/kinova/summary.json and ik_errors.png. The workflow is in examples/arm_demo.py.
"""

import sys

from arm_demo import run


def main(argv=None):
    return run("kinova", argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
