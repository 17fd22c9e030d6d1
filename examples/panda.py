"""Franka Emika Panda (7 dof): FK and Jacobian against Pinocchio, numerical IK, CasADi IK, learned IK.

    python examples/panda.py [--quick] [--out examples/out/panda] [--view [--port 8080]]

Prints one comparison table (success, errors, time per target) and writes
examples/out/panda/summary.json and ik_errors.png; --view then plays the IK answers in the browser
viewer. The workflow is in examples/arm_demo.py.
"""

import sys

from arm_demo import run


def main(argv=None):
    return run("panda", argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
