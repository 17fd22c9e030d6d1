"""``python -m difik ...`` runs the ``difik`` command (:mod:`difik.cli`)."""

import sys

from .cli import main

sys.exit(main())
