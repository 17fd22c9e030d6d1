"""SO-101 low-cost arm (5 dof: position targets): FK and Jacobian against Pinocchio, numerical IK, CasADi IK, learned IK.

    python examples/so101.py [--quick] [--out examples/out/so101]

Prints one comparison table (success, errors, time per target) and writes
examples/out/so101/summary.json and ik_errors.png. The workflow is in examples/arm_demo.py.
"""

import sys

from arm_demo import run


def main(argv=None):
    return run("so101", argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
