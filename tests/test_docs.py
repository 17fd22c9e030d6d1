"""The documentation site builds without a single warning.

Runs ``sphinx-build -W --keep-going -q -b html docs <tmp>`` (what ``docs/conf.py`` and the README
describe) in a subprocess: a broken cross-reference, a page left out of the toctree, a missing
image or a docstring that reStructuredText cannot parse fails the test, with the build log.
sphinx, furo and myst-parser are in the ``test`` extra (and the ``docs`` extra).
"""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NEEDED = {"sphinx": "sphinx", "furo": "furo", "myst_parser": "myst-parser"}


def test_docs_build_without_warnings(tmp_path):
    missing = [pkg for mod, pkg in NEEDED.items() if importlib.util.find_spec(mod) is None]
    if missing:
        msg = (f"the docs build needs {', '.join(missing)}: pip install -e \".[docs]\" "
               "(they are in the test extra too)")
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    out = tmp_path / "html"
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
           str(ROOT / "docs"), str(out)]
    run = subprocess.run(cmd, check=False, cwd=ROOT, capture_output=True, text=True,
                         timeout=900)
    log = (run.stdout + run.stderr).strip()
    if run.returncode != 0:
        pytest.fail(f"{' '.join(cmd)} exited with {run.returncode}:\n{log}", pytrace=False)
    assert (out / "index.html").is_file()
    assert (out / "api.html").is_file()
