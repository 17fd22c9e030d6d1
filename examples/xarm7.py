"""UFactory xArm7 (7 dof): FK and Jacobian against Pinocchio, numerical IK, CasADi IK, learned IK.

    python examples/xarm7.py [--quick] [--out examples/out/xarm7]

Prints one comparison table (success, errors, time per target) and writes
examples/out/xarm7/summary.json and ik_errors.png. The workflow is in examples/arm_demo.py.
"""

import sys

from arm_demo import run


def main(argv=None):
    return run("xarm7", argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
