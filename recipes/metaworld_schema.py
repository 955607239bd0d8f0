"""Moved: the recipe's config schema is :mod:`postbc.pipeline.schema` (``MetaWorldConfig`` is ``RecipeConfig``).

This module forwards its old names there, with a ``DeprecationWarning``.
"""

from __future__ import annotations

from postbc._moved import moved_names
from postbc.pipeline import schema as _schema

__getattr__ = moved_names(__name__, dict.fromkeys((n for n in vars(_schema) if not n.startswith("_")),
                                                  "postbc.pipeline.schema"))  # fmt: skip
