"""Sphinx configuration of difik's documentation site (furo, MyST Markdown pages, autodoc).

Build: ``pip install -e ".[docs]" && sphinx-build -b html docs docs/_build/html``;
``tests/test_docs.py`` builds it with ``-W --keep-going`` (warnings are errors).
"""

import os
import re
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)  # the checkout's difik, also without an installed package

import difik

project = "difik"
author = "the difik developers"
copyright = "the difik developers"
release = difik.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# MyST: GitHub-style heading anchors, so that links such as ``benchmarks.md#whole-robots`` resolve
# on the site and on GitHub alike. No syntax extensions: the pages are plain CommonMark + tables
# (what GitHub renders), plus ```{toctree}``` / ```{eval-rst}``` / ```{include}``` fences.
myst_heading_anchors = 3

# autodoc + napoleon: docstrings are Google style (Args:/Returns:/Raises:).
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# Attributes: sections as field lists, so that attributes also documented by autodoc (``#:``
# comments) are not described twice.
napoleon_use_ivar = True
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"show-inheritance": False}
# The viewer's extra (viser, yourdfpy, trimesh) is imported lazily by difik.viz; mocking it keeps
# the build independent of the extra.
autodoc_mock_imports = ["viser", "yourdfpy", "trimesh"]

html_theme = "furo"
html_title = f"difik {release}"
html_static_path = ["_static"]
html_css_files = ["wrap.css"]  # code blocks wrap at the page's width
# No network during the build: no intersphinx, no remote images.

# difik's module docstrings open with an indented code sketch after a plain paragraph (readable
# in ``help()``); reStructuredText would read it as a block quote, where ``(*batch, 3)`` starts
# an emphasis. Such a block is marked literal (``::``) here, before napoleon parses the docstring:
# a paragraph ending in ":" gets "::", any other gets a "::" line of its own (rendered as nothing).
_SECTION = re.compile(r"^\s*(Args|Arguments|Parameters|Returns?|Raises|Yields?|Attributes|"
                      r"Examples?|Notes?|Warnings?|See Also|References|Todo|Methods|"
                      r"Keyword Args|Other Parameters)\s*:\s*$")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def _literal_blocks(app, what, name, obj, options, lines):
    out: list[str] = []
    for i, line in enumerate(lines):
        starts_block = line.strip() and i >= 2 and not lines[i - 1].strip()
        prev = next((j for j in range(len(out) - 1, -1, -1) if out[j].strip()), None)
        if starts_block and prev is not None:
            p = out[prev]
            if (_indent(line) > _indent(p) and not p.rstrip().endswith("::")
                    and not _SECTION.match(p)
                    and not p.lstrip().startswith((".. ", "- ", "* ", ">>>"))):
                if p.rstrip().endswith(":"):
                    out[prev] = p.rstrip() + ":"
                else:
                    out.extend(["::", ""])
        out.append(line)
    lines[:] = out


def setup(app):
    app.connect("autodoc-process-docstring", _literal_blocks, priority=100)
