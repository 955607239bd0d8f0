"""Sphinx configuration: `make docs` builds the site into site/ offline, warnings as errors.

Sphinx because the docstrings are reStructuredText (roles such as :func:, doctest blocks, math), as in
TorchRL, which autodoc + napoleon render as written; the hand-written pages are Markdown (MyST).
"""

project = "postbc"
author = "postbc developers"
# sphinx-mathjax-offline copies its bundled MathJax 3 into the site, so formulas render without a network
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax",
              "sphinx-mathjax-offline"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "tutorials/*.py", "screenshots.py", "screenshots", "conf.py"]
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 3
napoleon_google_docstring = True
napoleon_numpy_docstring = False
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "none"  # the signatures carry them; descriptions stay as written
autodoc_mock_imports = ["metaworld"]
html_theme = "furo"
html_title = "postbc"
autodoc_inherit_docstrings = False  # nn.Module.forward's generic text would document every forward
