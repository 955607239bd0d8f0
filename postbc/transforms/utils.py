"""Helpers over transformed envs."""

from __future__ import annotations

__all__ = ["find_transform"]


def find_transform(env, cls):
    """The first transform of type ``cls`` on a transformed env, or None.

    >>> from postbc.envs.bandit import ContextualBandit
    >>> from postbc.transforms import NoiseToAction
    >>> find_transform(ContextualBandit(), NoiseToAction) is None
    True
    """
    transform = getattr(env, "transform", None)
    candidates = list(transform) if hasattr(transform, "__iter__") else [transform]
    return next((t for t in candidates if isinstance(t, cls)), None)
