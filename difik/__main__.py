"""``python -m difik ...``: the same as the ``difik`` command."""

import sys

from .cli import main

sys.exit(main())
