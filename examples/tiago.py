"""PAL TIAGo arm with its prismatic torso (8 dof): FK and Jacobian against Pinocchio, numerical IK, CasADi IK, learned IK.

    python examples/tiago.py [--quick] [--out examples/out/tiago]

Prints one comparison table (success, errors, time per target) and writes
examples/out/tiago/summary.json and ik_errors.png. The workflow is in examples/arm_demo.py.
"""

import sys

from arm_demo import run


def main(argv=None):
    return run("tiago", argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
