"""Names a module no longer holds or exports, still reachable from it with a ``DeprecationWarning``.

A package whose ``__all__`` keeps only its user-facing API, or a module whose code moved elsewhere (the
recipes' stages into :mod:`postbc.pipeline`), lists the names in a ``{name: module that holds it now}`` map and
sets ``__getattr__ = moved_names(__name__, that map)``: the old access (``postbc.losses.edge_pad``,
``from postbc.losses import edge_pad``, ``recipes.metaworld_recipe.demo_stage``) then warns, naming the module to
import it from, and returns the same object.

>>> import warnings
>>> getattr_ = moved_names("postbc.example", {"dumps": "json"})
>>> with warnings.catch_warnings(record=True) as caught:
...     warnings.simplefilter("always")
...     import json
...     getattr_("dumps") is json.dumps
True
>>> str(caught[0].message)
'postbc.example.dumps moved: import it from json (from json import dumps)'
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Mapping


def moved_names(package: str, moved: Mapping[str, str]) -> Callable[[str], object]:
    """A module-level ``__getattr__`` for ``package`` that resolves each name of ``moved`` from its module."""
    moved = dict(moved)

    def __getattr__(name: str) -> object:
        module = moved.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        warnings.warn(
            f"{package}.{name} moved: import it from {module} (from {module} import {name})",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(module), name)

    return __getattr__
