"""Atomic checkpoint files and RNG-state capture, so that a killed run resumes exactly.

A checkpoint is written to a temporary file in the destination's directory, flushed and fsynced,
then moved over the destination with ``os.replace`` (atomic on POSIX): a crash mid-write leaves
the previous checkpoint intact, never a truncated one. The temporary file's name carries its
writer's pid; the next save into the same directory removes those of writers that are gone (a
``kill -9`` mid-write leaves no file behind for long).

Example:
    >>> import os, tempfile, torch
    >>> path = os.path.join(tempfile.mkdtemp(), "ckpt.pt")
    >>> save_checkpoint({"step": 3, "w": torch.ones(2)}, path)
    >>> load_checkpoint(path)["step"]
    3
    >>> state = rng_state(); a = torch.rand(2); set_rng_state(state); torch.equal(a, torch.rand(2))
    True
"""

from __future__ import annotations

import os
import random
from typing import Any

import numpy as np
import torch

from postbc.files import atomic_write


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> None:
    """``torch.save(state)`` to ``path`` atomically (:func:`postbc.files.atomic_write`)."""
    atomic_write(path, lambda f: torch.save(state, f))


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    It holds RNG states and replay-buffer state (not only tensors), so it is loaded with
    ``weights_only=False``: only load checkpoints you wrote yourself.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path!r}")
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # torch raises several types on a damaged file
        raise RuntimeError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from err


def rng_state() -> dict[str, Any]:
    """The global RNG states of torch (CPU and CUDA), numpy and python ``random``."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
