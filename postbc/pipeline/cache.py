"""The stage cache: a stage's output (demos, ensemble annotations, checkpoints) on disk, keyed by a hash of the
inputs that determine it, so a stage is recomputed only when those inputs change.

Example:
    >>> import tempfile
    >>> cache = StageCache(tempfile.mkdtemp())
    >>> build = lambda: {"x": 1}
    >>> save = lambda obj, d: atomic_write_json(d / "out.json", obj)
    >>> load = lambda d: json.loads((d / "out.json").read_text())
    >>> cache.get("demo", {"n": 3}, build, save, load), cache.get("demo", {"n": 3}, build, save, load)
    (({'x': 1}, False), ({'x': 1}, True))
    >>> cache.dir("demo", {"n": 3}).name == stable_hash({"n": 3})
    True
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from postbc.files import _json_default, atomic_write_json, atomic_write_text


def stable_hash(inputs: Mapping[str, Any], length: int = 12) -> str:
    """A short sha256 of the canonical JSON of ``inputs`` (sorted keys)."""
    blob = json.dumps(inputs, sort_keys=True, default=_json_default).encode()
    return hashlib.sha256(blob).hexdigest()[:length]


class StageCache:
    """Stage outputs on disk under ``root/<stage>/<hash of inputs>/``, reused when the inputs match.

    ``get(stage, inputs, build, save, load)``: if ``<dir>/DONE`` exists, return ``load(dir)``; else
    ``obj = build()``, ``save(obj, dir)``, write ``inputs.json`` and then ``DONE`` (the marker is written
    last, so a stage killed half-way is rebuilt, never half-loaded). A stage marked ``DONE`` whose files
    ``load`` cannot read (truncated or damaged: an ``OSError``, ``EOFError``, ``ValueError``, ``KeyError`` or
    ``RuntimeError``, e.g. torch's zip reader) is rebuilt, with a warning naming the folder and the error; a
    file that asks to run code (:class:`~postbc.train.checkpoint.UnsafeCheckpointError`) is refused instead.

    Two processes never build the same stage twice: the builder holds an exclusive ``flock`` on
    ``<dir>/CLAIM`` (which records its pid, host and start time), and a second process blocks on it,
    then finds ``DONE`` and loads. The kernel releases the lock when its owner dies, ``kill -9``
    included, so a dead builder never blocks a later resume (an ``O_EXCL`` claim file would need
    a liveness check with a race between two processes breaking the same stale claim).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def dir(self, stage: str, inputs: Mapping[str, Any]) -> Path:
        return self.root / stage / stable_hash(inputs)

    def has(self, stage: str, inputs: Mapping[str, Any]) -> bool:
        return (self.dir(stage, inputs) / "DONE").exists()

    def get(
        self,
        stage: str,
        inputs: Mapping[str, Any],
        build: Callable[[], Any],
        save: Callable[[Any, Path], None],
        load: Callable[[Path], Any],
    ) -> tuple[Any, bool]:
        """Returns ``(obj, hit)``; ``hit`` is True when the stage was loaded from disk."""
        d = self.dir(stage, inputs)
        warned = False
        if (d / "DONE").exists():
            loaded = _load_or_damaged(d, load, warn=True)
            if loaded is not _DAMAGED:
                return loaded, True
            warned = True
        d.mkdir(parents=True, exist_ok=True)
        with open(d / "CLAIM", "a+") as claim:
            fcntl.flock(claim, fcntl.LOCK_EX)  # blocks while another process builds this stage
            try:
                if (d / "DONE").exists():  # built by the process we waited for (or damaged: rebuilt below)
                    loaded = _load_or_damaged(d, load, warn=not warned)
                    if loaded is not _DAMAGED:
                        return loaded, True
                    (d / "DONE").unlink()
                claim.seek(0)
                claim.truncate()
                json.dump({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}, claim)
                claim.flush()
                obj = build()
                save(obj, d)
                atomic_write_json(d / "inputs.json", dict(inputs))
                atomic_write_text(d / "DONE", "")
                return obj, False
            finally:
                fcntl.flock(claim, fcntl.LOCK_UN)


_DAMAGED = object()


def _load_or_damaged(d: Path, load: Callable[[Path], Any], *, warn: bool) -> Any:
    """``load(d)``, or ``_DAMAGED`` (with a warning naming ``d`` if ``warn``) when its files cannot be read."""
    from postbc.train.checkpoint import UnsafeCheckpointError  # here: importing postbc.train loads every finetuner

    try:
        return load(d)
    except UnsafeCheckpointError:
        raise
    except (OSError, EOFError, ValueError, KeyError, RuntimeError) as err:
        if warn:
            warnings.warn(f"stage cache: {d} is marked DONE but cannot be loaded ({type(err).__name__}: "
                          f"{str(err)[:300]}); rebuilding it", stacklevel=3)  # fmt: skip
        return _DAMAGED
