"""Moved: the recipe's config schema is :mod:`postbc.pipeline.schema` (``MetaWorldConfig`` is ``RecipeConfig``).

This module forwards its old names there, with a ``DeprecationWarning``.
"""

from __future__ import annotations

import warnings

from postbc.pipeline import schema as _schema


def __getattr__(name: str):
    if name.startswith("__") or not hasattr(_schema, name):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(f"recipes.metaworld_schema.{name} moved: import it from postbc.pipeline.schema", DeprecationWarning,
                  stacklevel=2)  # fmt: skip
    return getattr(_schema, name)
