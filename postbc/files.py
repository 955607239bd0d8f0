"""Atomic writes, through temporary files that name their writer (so what a killed process left can be removed).

Every atomic write in postbc (checkpoints, demo sets, run files, plots; :func:`atomic_write`) first writes a
temporary sibling named ``.<name>.pid<PID>.<random>`` and renames it into place (a name too long to leave room
for that is shortened in the temporary's name: ``<its first 64 characters>~<a hash of it>``). A ``kill -9``
between the two leaves that sibling behind; :func:`remove_stale_temporaries`, called by the next write into the same
folder, deletes the ones whose writer process is gone (never a live writer's). Liveness is checked
on this host: folders that processes on several hosts write at once are not supported.

:func:`atomic_write_text`, :func:`atomic_write_json` and :func:`atomic_save` (a checkpoint through
:func:`postbc.train.checkpoint.save_checkpoint`) are its shortcuts for text, JSON (numpy values, tensors and
paths included) and ``torch.save``.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> temp_prefix("ckpt.pt").startswith(".ckpt.pt.pid")
    True
    >>> _ = (d / ".ckpt.pt.pid999999999.x").write_text("left by a dead writer")
    >>> remove_stale_temporaries(d), sorted(p.name for p in d.iterdir())
    (1, [])
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import stat
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

_TEMP = re.compile(r"^\..+\.pid(\d+)\.")
_LONGEST = 128  # the longest name kept whole in a temporary's name (file names end at 255 bytes)


def temp_prefix(name: str) -> str:
    """The prefix of this process's temporary siblings of ``name`` (a long name shortened: it ends at 255 bytes).

    >>> len(temp_prefix("a" * 245)) < 200, temp_prefix("a" * 245).startswith(".aaaa")
    (True, True)
    """
    if len(name.encode()) > _LONGEST:
        name = f"{name[:64]}~{hashlib.sha256(name.encode()).hexdigest()[:12]}"
    return f".{name}.pid{os.getpid()}."


def disk_full(err: BaseException) -> OSError | None:
    """The ENOSPC (or EDQUOT) ``OSError`` behind ``err`` (itself, or its cause or context, as torch's zip writer
    wraps it in "unexpected pos"), or None. HDF5 (through h5py) reports a full disk as a ``ValueError`` or
    ``RuntimeError`` whose message carries ``errno = 28``; that counts too (an ``OSError`` ENOSPC is returned)."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            return err
        if f"errno = {errno.ENOSPC}," in str(err):  # HDF5's "file write failed: ..., errno = 28, ..."
            return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        err = err.__cause__ or err.__context__
    return None


def disk_full_error(err: OSError, path: str | os.PathLike, what: str = "") -> OSError:
    """An ``OSError`` (errno ENOSPC) whose message names ENOSPC and ``path``; raise it ``from`` the original."""
    name = errno.errorcode.get(err.errno, "ENOSPC")
    return OSError(err.errno, f"{name}: no space left on the device while writing {what or path} ({path}); "
                              "nothing was replaced and the temporary files were removed", str(path))  # fmt: skip


def kept_mode(path: str | os.PathLike, *, folder: bool = False) -> int:
    """The permission bits a rewrite of ``path`` gives it: its own if it exists, else the umask's default
    (``0o666 & ~umask``, ``0o777`` for a folder), as a plain ``open`` or ``mkdir`` would."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        pass
    mask = None
    try:  # Linux: read the umask without changing it
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                mask = int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    if mask is None:
        mask = os.umask(0o022)
        os.umask(mask)
    return (0o777 if folder else 0o666) & ~mask


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(directory: str | os.PathLike) -> int:
    """Delete the temporaries (files or folders) in ``directory`` whose writer is dead; returns how many."""
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    removed = 0
    for entry in directory.iterdir():
        match = _TEMP.match(entry.name)
        if match is None or int(match.group(1)) == os.getpid() or _alive(int(match.group(1))):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed += 1
        except FileNotFoundError:  # another process removed it first
            pass
    return removed


def atomic_write(path: str | os.PathLike, write: Callable[[IO], object], *, binary: bool = True) -> Path:
    """Write a file atomically: ``write(f)`` into a temporary sibling, fsync, then ``os.replace`` it into place.

    A crash at any point leaves either the old file or the new one, never a half-written one; the
    temporary of a killed writer is removed by the next write into the folder. Creates the folder.
    A file that exists keeps its permission bits; a new one gets the umask's default (``0o666 & ~umask``).
    A symbolic link at ``path`` is written through: its target gets the new content, the link stays.
    A full disk raises ``OSError`` (errno ENOSPC) naming ENOSPC and ``path``; the old file is kept and the
    temporary removed.

    Example:
        >>> import json, tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> atomic_write(d / "run.json", lambda f: json.dump({"a": 1}, f), binary=False).read_text()
        '{"a": 1}'
    """
    given = path = Path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))  # the link's target (os.replace would replace the link itself)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent)
    mode = kept_mode(path)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temp_prefix(path.name), suffix=".tmp")  # 0600 until written
        with os.fdopen(fd, "wb" if binary else "w") as f:
            os.fchmod(f.fileno(), mode)
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        full = disk_full(err)
        if full is not None:
            raise disk_full_error(full, given) from err
        raise
    return given


def replace_folder(new: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Rename the finished folder ``new`` to ``final``; a folder already at ``final`` is moved aside first and
    deleted after, or put back if the rename fails, so ``final`` never holds a half-written folder.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> (d / "old").mkdir(); (d / "new").mkdir(); _ = (d / "new" / "f").write_text("x")
        >>> replace_folder(d / "new", d / "old").name, sorted(p.name for p in (d / "old").iterdir())
        ('old', ['f'])
    """
    new, final = Path(new), Path(final)
    aside = None
    if final.exists():
        aside = final.with_name(f"{temp_prefix(final.name)}old-{uuid.uuid4().hex[:8]}")
        os.replace(final, aside)
    try:
        os.rename(new, final)
    except BaseException:
        if aside is not None and not final.exists():
            os.replace(aside, final)  # put the previous folder back
            aside = None
        raise
    finally:
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
    return final


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`postbc.files.atomic_write`)."""
    return atomic_write(path, lambda f: f.write(text), binary=False)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as JSON (indent 1) atomically; numpy scalars and arrays, tensors and paths become plain values.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> json.loads(atomic_write_json(d / "r.json", {"n": np.int64(3), "x": torch.tensor([0.5])}).read_text())
        {'n': 3, 'x': [0.5]}
    """
    return atomic_write_text(path, json.dumps(obj, indent=1, default=_json_default))


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` atomically (:func:`postbc.train.checkpoint.save_checkpoint`)."""
    from postbc.train.checkpoint import save_checkpoint  # here, not at the top: postbc.train imports this module

    save_checkpoint(obj, path)
    return Path(path)


def _json_default(x):
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if torch.is_tensor(x):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serializable: {type(x).__name__}")
