"""Sphinx configuration: `make docs` builds the site into site/ offline, warnings as errors.

Sphinx because the docstrings are reStructuredText (roles such as :func:, doctest blocks, math), as in
TorchRL, which autodoc + napoleon render as written; the hand-written pages are Markdown (MyST).
"""

from pathlib import Path

project = "postbc"
author = "postbc developers"
# sphinx-mathjax-offline copies its bundled MathJax 3 into the site, so formulas render without a network
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax",
              "sphinx-mathjax-offline", "sphinx.ext.intersphinx"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "tutorials/*.py", "screenshots.py", "screenshots", "conf.py", "make_inventories.py",
                    "_inventories"]
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 3
napoleon_google_docstring = True
napoleon_numpy_docstring = False
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "none"  # the signatures carry them; descriptions stay as written
autodoc_mock_imports = ["metaworld"]
html_theme = "furo"
html_title = "postbc"
html_static_path = ["_static"]
html_css_files = ["wrap_code.css"]  # code blocks wrap at the column's width (furo scrolls them sideways)
autodoc_inherit_docstrings = False  # nn.Module.forward's generic text would document every forward

# Links to TorchRL, tensordict and torch, offline: the inventories are built from the installed packages by
# docs/make_inventories.py and committed (intersphinx never downloads an objects.inv here)
_INVENTORIES = Path(__file__).resolve().parent / "_inventories"
intersphinx_mapping = {
    "torchrl": ("https://docs.pytorch.org/rl/stable/", str(_INVENTORIES / "torchrl.inv")),
    "tensordict": ("https://docs.pytorch.org/tensordict/stable/", str(_INVENTORIES / "tensordict.inv")),
    "torch": ("https://docs.pytorch.org/docs/stable/", str(_INVENTORIES / "torch.inv")),
}
intersphinx_timeout = 1
