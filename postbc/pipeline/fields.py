"""The building blocks of :mod:`postbc.pipeline.schema`: fields with a doc, and the checks of ``__post_init__``.

Each check reads a group's field by name and raises a ``ValueError`` naming the full key (the group's ``KEY``
prefix and the field), e.g. ``finetune.best_of_n.expectile: need a value in (0.0, 1.0), got 1.5``.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Demo:
    ...     KEY = "demo."
    ...     rate: float = doc(0.5, "a share")
    ...     def __post_init__(self):
    ...         inside(self, "rate", 0.0, 1.0)
    >>> Demo(2.0)
    Traceback (most recent call last):
    ...
    ValueError: demo.rate: need a value in [0.0, 1.0), got 2.0
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import fields
from typing import Any, Literal, get_args, get_origin, get_type_hints


def doc(default: Any, text: str) -> Any:
    """A dataclass field with its default (a list is copied per instance) and its one-line doc."""
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata={"doc": text})
    return dataclasses.field(default=default, metadata={"doc": text})


def group(cls: type, text: str) -> Any:
    """A dataclass field holding a group (a nested dataclass), with its doc."""
    return dataclasses.field(default_factory=cls, metadata={"doc": text})


# ---- the range checks of the groups' __post_init__, each message naming the full key -------------------------


def _value(cfg, name: str) -> tuple[str, Any]:
    return cfg.KEY + name, getattr(cfg, name)


def at_least(cfg, low: int, *names: str) -> None:
    for name in names:
        key, value = _value(cfg, name)
        if not value >= low:
            raise ValueError(f"{key}: need an integer >= {low}, got {value!r}")


def finite(cfg, *names: str, positive: bool = False) -> None:
    """Finite and >= 0 (``positive``: > 0); NaN fails too."""
    for name in names:
        key, value = _value(cfg, name)
        if not ((value > 0) if positive else (value >= 0)) or not value < math.inf:
            raise ValueError(f"{key}: need a finite number {'>' if positive else '>='} 0, got {value!r}")


def inside(cfg, name: str, low: float, high: float = math.inf, *, low_ok: bool = True, high_ok: bool = False) -> None:
    """``low <= value < high`` by default; ``low_ok`` / ``high_ok`` say which ends belong to the interval."""
    key, value = _value(cfg, name)
    if not ((value >= low if low_ok else value > low) and (value <= high if high_ok else value < high)):
        interval = f"{'[' if low_ok else '('}{low}, {high}{']' if high_ok else ')'}"
        raise ValueError(f"{key}: need a value in {interval}, got {value!r}")


def switches(cfg) -> None:
    """Every ``Literal`` field of a group holds one of its words (or a list of them)."""
    for f in fields(cfg):
        options = _literal(cfg.__class__, f.name)
        if options is None:
            continue
        value = getattr(cfg, f.name)
        for v in value if isinstance(value, list | tuple) else [value]:
            if v not in options:
                raise ValueError(f"{cfg.KEY}{f.name}: {v!r} is not one of {options}")


def _literal(cls: type, name: str) -> tuple | None:
    """The words of a field annotated ``Literal[...]`` (also inside ``Union`` / ``list``), else None."""
    hint = _hints(cls)[name]
    stack, words = [hint], []
    while stack:
        t = stack.pop()
        if get_origin(t) is Literal:
            words += [w for w in get_args(t) if w not in words]
        else:
            stack += [a for a in get_args(t) if a is not type(None)]
    return tuple(words) or None


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)  # the names of the class's own module
