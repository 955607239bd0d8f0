"""Collect demonstrations from a policy, and save/load them as memory-mapped directories.

A demo set is one flat TensorDict ``[N]`` of transitions in the TorchRL layout (root entries at
time t, ``("next", ...)`` entries at t+1) with two extra columns: ``"episode"`` (0..E-1, rows of an
episode contiguous and in time order) and ``"step_count"`` (0-based step within the episode).

On disk a demo set is a directory::

    demos/
      header.json      format marker, version, counts, keys with shapes/dtypes, user metadata
      data/            the TensorDict, memory-mapped (tensordict's memmap layout)

:func:`load_demos` checks the directory against its header before touching the data, so a missing,
truncated, corrupted (per-file checksums) or foreign file fails with an error that names it. Neither
function lets a non-finite value through, and :func:`save_demos` replaces only a postbc demo set,
by renames that a concurrent reader survives (it retries) and a concurrent writer too (last one wins).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
import uuid
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from postbc import keys
from postbc.files import disk_full, disk_full_error, kept_mode, remove_stale_temporaries, temp_prefix

FORMAT = "postbc-demos"
VERSION = 1
_HEADER = "header.json"
_DATA = "data"


class DemoFileError(ValueError):
    """A demo directory is missing, truncated, corrupted, or not a postbc demo set."""


class DestinationExistsError(DemoFileError, FileExistsError):
    """A demo writer's destination exists and is kept: ``overwrite`` is False, or it is not the writer's own format."""


def check_destination(
    path: Path,
    overwrite: bool,
    not_own: Callable[[Path], str | None],
    what: str,
    *,
    folder: bool = True,
    label: str | None = None,
) -> None:
    """The rule every demo writer (:func:`save_demos`, :mod:`postbc.data.formats`) applies before writing ``path``.

    Nothing at ``path`` (for a folder format, also an empty folder): write. Something of the writer's
    own format (``not_own(path)`` is None): replace it with ``overwrite`` only. Anything else (a user's
    file or folder, a symbolic link, another format): never replaced; ``not_own`` says why.

    Args:
        path: the destination.
        overwrite: whether the writer may replace its own format.
        not_own: why ``path`` is not the writer's own format, or None when it is.
        what: the format, for the message (``"a postbc demo set"``).
        folder: the format is a folder (an empty one counts as nothing there).
        label: names the destination in the "already exists" message (default: ``path``).

    Raises:
        DestinationExistsError: naming ``path`` (both a :class:`DemoFileError` and a ``FileExistsError``).

    Example:
        >>> import tempfile
        >>> mine = Path(tempfile.mkdtemp()) / "notes.txt"
        >>> _ = mine.write_text("x")
        >>> check_destination(mine, True, lambda p: "a file", "a demo set")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        postbc.data.demos.DestinationExistsError: .../notes.txt is not a demo set (a file); refusing to replace it
    """
    if not (path.exists() or path.is_symlink()):
        return
    try:
        if folder and path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
            return
    except FileNotFoundError:  # moved aside between the two looks by a concurrent writer: nothing there now
        return
    if not overwrite:
        exists = f"{path} already exists" if label is None else f"{label} already exists at {path}"
        raise DestinationExistsError(f"{exists}; pass overwrite=True to replace it")
    reason = "a symbolic link" if path.is_symlink() else not_own(path)
    if reason is not None:
        raise DestinationExistsError(f"{path} is not {what} ({reason}); refusing to replace it")


def check_finite(data: TensorDictBase, where: str) -> None:
    """Raise ``ValueError`` naming the first key (and row) of ``data`` that holds a NaN or an infinity.

    >>> bad = TensorDict(action=torch.tensor([[0.0], [float("nan")]]), batch_size=[2])
    >>> check_finite(bad, "demos")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: demos: 'action' holds non-finite values (first at row 1); ...
    """
    for key, value in data.items(include_nested=True, leaves_only=True):
        if torch.is_tensor(value) and value.is_floating_point():
            bad = ~torch.isfinite(value)
            if bad.any():
                row = int(bad.reshape(bad.shape[0], -1).any(-1).nonzero()[0, 0]) if bad.ndim else 0
                raise ValueError(
                    f"{where}: {key!r} holds non-finite values (first at row {row}); "
                    "NaN/inf actions or observations cannot be learned from"
                )


def collect_demos(
    env: EnvBase,
    policy,
    num_episodes: int,
    *,
    seed: int = 0,
    only_success: bool = False,
    max_steps: int = 100_000,
    max_attempts: int | None = None,
    progress: bool = True,
) -> TensorDict:
    """Roll out ``policy`` in ``env`` and return the transitions as one flat TensorDict.

    Args:
        env: a TorchRL env with batch size ``[]`` (one episode at a time); its own step limit
            (StepCounter) ends an episode.
        policy: a TensorDictModule writing ``"action"``.
        num_episodes: episodes to return (with ``only_success``, successful ones).
        seed: passed to ``env.set_seed`` before the first episode.
        only_success: keep only episodes with ``("next", "success")`` at some step.
        max_steps: guard on an episode's length, for envs without a step limit.
        max_attempts: with ``only_success``, give up after this many episodes (default 10x).
        progress: show a tqdm bar.

    Returns:
        ``TensorDict[N]`` with the rollout entries plus ``"episode"`` ``[N]`` and ``"step_count"`` ``[N, 1]``.

    Example:
        >>> from torchrl.envs import GymEnv, StepCounter, TransformedEnv
        >>> from torchrl.envs.utils import RandomPolicy
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=5))
        >>> demos = collect_demos(env, RandomPolicy(env.action_spec), 3, progress=False)
        >>> demos.shape, demos["episode"].unique().tolist(), demos["step_count"][:5, 0].tolist()
        (torch.Size([15]), [0, 1, 2], [0, 1, 2, 3, 4])
    """
    if env.batch_size != torch.Size([]):
        raise ValueError(f"collect_demos needs an unbatched env (batch_size []), got {tuple(env.batch_size)}")
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    max_attempts = max_attempts or (10 * num_episodes if only_success else num_episodes)
    env.set_seed(seed)
    episodes: list[TensorDict] = []
    attempts = 0
    bar = tqdm(total=num_episodes, desc="collecting demos", disable=not progress, leave=False)
    with torch.no_grad():
        while len(episodes) < num_episodes:
            if attempts >= max_attempts:
                raise RuntimeError(
                    f"collect_demos: only {len(episodes)} successful episodes out of {attempts} attempts "
                    f"(wanted {num_episodes}); raise max_attempts or lower the expert noise"
                )
            attempts += 1
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
            check_finite(rollout, f"collect_demos, episode attempt {attempts}")
            if only_success and not _episode_success(rollout):
                continue
            n = rollout.shape[0]
            rollout.set(keys.EPISODE, torch.full((n,), len(episodes), dtype=torch.int64))
            if keys.STEP_COUNT not in rollout.keys():
                rollout.set(keys.STEP_COUNT, torch.arange(n, dtype=torch.int64).unsqueeze(-1))
            episodes.append(rollout)
            bar.update(1)
    bar.close()
    return torch.cat(episodes, 0)


def select_episodes(demos: TensorDictBase, episodes) -> TensorDict:
    """The rows of the given episodes, in the order given, renumbered ``0..k-1`` (a demo subset for one seed).

    >>> demos = TensorDict(episode=torch.tensor([0, 0, 1, 2, 2, 2]), batch_size=[6])
    >>> select_episodes(demos, [2, 0])["episode"].tolist()
    [0, 0, 0, 1, 1]
    >>> select_episodes(demos, [3])
    Traceback (most recent call last):
    ...
    ValueError: select_episodes: episode 3 is not in the demos (episodes 0..2)
    """
    episode = demos.get(keys.EPISODE).reshape(-1)
    known = torch.unique(episode)
    parts = []
    for new, old in enumerate(int(e) for e in episodes):
        rows = (episode == old).nonzero().reshape(-1)
        if rows.numel() == 0:
            raise ValueError(f"select_episodes: episode {old} is not in the demos (episodes "
                             f"{int(known.min())}..{int(known.max())})")  # fmt: skip
        part = demos[rows].clone()
        part.set(keys.EPISODE, torch.full_like(part.get(keys.EPISODE), new))
        parts.append(part)
    if not parts:
        raise ValueError("select_episodes: no episodes selected")
    return torch.cat(parts, 0)


def _episode_success(rollout: TensorDictBase) -> bool:
    key = (keys.NEXT, keys.SUCCESS)
    return key in rollout.keys(include_nested=True) and bool(rollout.get(key).any())


def episode_successes(demos: TensorDictBase) -> torch.Tensor:
    """``[E]`` bool: whether episode ``e`` (``"episode"`` ids ``0..E-1``) has ``("next", "success")`` at some step.

    >>> demos = TensorDict({"episode": torch.tensor([0, 0, 1]), ("next", "success"): torch.tensor([[0], [1], [0]])},
    ...                    batch_size=[3])
    >>> episode_successes(demos).tolist()
    [True, False]
    """
    episode = demos.get(keys.EPISODE).reshape(-1)
    success = demos.get((keys.NEXT, keys.SUCCESS)).reshape(demos.shape[0], -1).any(-1)
    return torch.zeros(int(episode.max()) + 1, dtype=torch.bool).index_put_((episode,), success, accumulate=True)


def demo_summary(demos: TensorDictBase) -> dict[str, Any]:
    """Counts a header records: transitions, episodes, successes, configurations used.

    >>> demos = TensorDict(episode=torch.tensor([0, 0, 1]), batch_size=[3])
    >>> demo_summary(demos)["num_episodes"]
    2
    """
    episode = demos.get(keys.EPISODE).reshape(-1)
    summary: dict[str, Any] = {
        "num_transitions": int(demos.shape[0]),
        "num_episodes": int(torch.unique(episode).numel()),
    }
    if (keys.NEXT, keys.SUCCESS) in demos.keys(include_nested=True):
        summary["num_successful_episodes"] = int(episode_successes(demos).sum())
    if keys.CONFIG_ID in demos.keys():
        summary["config_ids"] = sorted({int(c) for c in demos.get(keys.CONFIG_ID).reshape(-1).tolist()})
    return summary


def _schema(demos: TensorDictBase) -> dict[str, dict[str, Any]]:
    return {
        "/".join((k,) if isinstance(k, str) else k): {
            "shape": list(v.shape),
            "dtype": str(v.dtype).replace("torch.", ""),
        }
        for k, v in demos.items(include_nested=True, leaves_only=True)
    }


def save_demos(
    demos: TensorDictBase,
    path: str | os.PathLike,
    *,
    metadata: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``demos`` to the directory ``path`` (memory-mapped data + ``header.json``), atomically.

    The directory is assembled next to its destination and renamed into place, so a crash never
    leaves a half-written demo set under ``path``.

    Args:
        demos: a flat demo TensorDict with an ``"episode"`` column.
        path: destination directory.
        metadata: JSON-serialisable facts to keep (env name, expert, noise, seeds, ...).
        overwrite: replace an existing demo set at ``path`` (never anything else: :func:`check_destination`).

    Example:
        >>> import tempfile
        >>> demos = TensorDict(observation=torch.randn(4, 3), action=torch.randn(4, 2),
        ...                    episode=torch.tensor([0, 0, 1, 1]), batch_size=[4])
        >>> root = tempfile.mkdtemp()
        >>> _ = save_demos(demos, f"{root}/demos", metadata={"env": "toy/fork"})
        >>> loaded = load_demos(f"{root}/demos")
        >>> bool((loaded == demos).all()), read_header(f"{root}/demos")["metadata"]["env"]
        (True, 'toy/fork')
    """
    path = Path(path)
    if demos.batch_dims != 1 or keys.EPISODE not in demos.keys():
        raise ValueError("save_demos expects one flat TensorDict [N] with an 'episode' column")
    if demos.shape[0] == 0:
        raise ValueError(f"save_demos: the demos to write to {path} have no rows")
    check_finite(demos, f"save_demos({path})")
    check_destination(path, overwrite, _not_a_demo_set, "a postbc demo set")
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {
        "format": FORMAT,
        "version": VERSION,
        **demo_summary(demos),
        "keys": _schema(demos),
        "metadata": metadata or {},
        "write_id": uuid.uuid4().hex,  # a reader that sees another id after loading was raced by a writer
    }
    json.dumps(header)  # fail before writing anything if the metadata is not serialisable
    remove_stale_temporaries(path.parent)
    staging = Path(tempfile.mkdtemp(prefix=temp_prefix(path.name), dir=path.parent))
    try:
        os.chmod(staging, kept_mode(path, folder=True))  # mkdtemp's 0o700 is not the folder's mode
        _write_data(demos, staging / _DATA)
        header["checksums"] = {name: _checksum(staging / _DATA / f"{name}.memmap") for name in header["keys"]}
        with open(staging / _HEADER, "w") as f:
            json.dump(header, f, indent=1)
        _swap_into_place(staging, path)
    except BaseException as err:
        shutil.rmtree(staging, ignore_errors=True)
        full = disk_full(err)
        if full is not None:
            raise disk_full_error(full, path, f"the demo set ({demos.shape[0]} rows)") from err
        raise
    return path


def _write_data(demos: TensorDictBase, data_dir: Path) -> None:
    """tensordict's memmap layout, written through file handles: a full disk raises ENOSPC, where the
    stores of a memory-mapped write (``demos.memmap``) would kill the process with SIGBUS."""
    demos.memmap_like(data_dir)  # the layout (meta.json files, sparse .memmap files), no page touched
    for key, value in demos.items(include_nested=True, leaves_only=True):
        name = "/".join((key,) if isinstance(key, str) else key)
        raw = value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()
        with open(data_dir / f"{name}.memmap", "r+b") as f:
            f.write(raw)


def _not_a_demo_set(path: Path, attempts: int = 10) -> str | None:
    """Why ``path`` is not a postbc demo set, or None (a concurrent writer may be mid-swap: retry)."""
    for _ in range(attempts):
        try:
            read_header(path)
            return None
        except DemoFileError as err:
            if not path.exists():
                return None  # moved aside by a concurrent writer: nothing of the user's is at path
            last = err
            time.sleep(0.01)
    return str(last)


def _checksum(file: Path) -> str:
    return hashlib.blake2b(file.read_bytes(), digest_size=16).hexdigest()


def _swap_into_place(staging: Path, path: Path, attempts: int = 20) -> None:
    """Rename ``staging`` to ``path``, moving a previous set aside first (each writer its own aside name).

    A reader may find ``path`` missing for the instant between the two renames (``load_demos``
    retries); a concurrent writer's rename may land in between, in which case this one moves it aside
    too and tries again: the last writer wins and nobody crashes.
    """
    asides = []
    try:
        for _ in range(attempts):
            if path.exists():
                aside = path.with_name(f"{temp_prefix(path.name)}old-{uuid.uuid4().hex[:8]}")
                try:
                    os.replace(path, aside)
                    asides.append(aside)
                except FileNotFoundError:  # another writer moved it first
                    pass
            try:
                os.rename(staging, path)
                return
            except OSError:  # another writer's set landed at path in between
                continue
        raise OSError(f"save_demos: could not move the new demo set into {path} after {attempts} attempts")
    finally:
        for aside in asides:
            shutil.rmtree(aside, ignore_errors=True)


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed ``header.json`` of a demo directory, validated (format marker and version)."""
    path = Path(path)
    if not path.is_dir():
        raise DemoFileError(f"{path}: no such demo directory")
    header_file = path / _HEADER
    if not header_file.is_file():
        raise DemoFileError(f"{header_file}: missing header; {path} is not a postbc demo set")
    try:
        header = json.loads(header_file.read_text())
    except FileNotFoundError as err:
        raise DemoFileError(f"{header_file}: missing header; {path} is not a postbc demo set") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DemoFileError(f"{header_file}: not valid JSON ({err})") from err
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise DemoFileError(
            f"{header_file}: format is {header.get('format') if isinstance(header, dict) else None!r}, "
            f"expected {FORMAT!r}"
        )
    schema = header.get("keys")
    if not isinstance(schema, dict) or not schema:
        raise DemoFileError(f"{header_file}: no 'keys' schema (a dict of key -> shape and dtype)")
    for name, info in schema.items():
        dtype = info.get("dtype") if isinstance(info, dict) else None
        if not isinstance(getattr(torch, str(dtype), None), torch.dtype) or not isinstance(info.get("shape"), list):
            raise DemoFileError(f"{header_file}: key {name!r} has no valid shape/dtype ({info!r})")
    if header.get("version") != VERSION:
        raise DemoFileError(
            f"{header_file}: version {header.get('version')!r}, this postbc reads version {VERSION}"
        )
    return header


def load_demos(path: str | os.PathLike, *, retries: int = 3) -> TensorDict:
    """Load a demo directory written by :func:`save_demos`, memory-mapped copy-on-write: the files never change.

    Every data file is checked against the header first: a missing file, a file whose size does not
    match its declared shape and dtype (truncated), a checksum mismatch (corrupted), a header without
    checksums that records a ``write_id`` (edited; a set of a postbc before both loads with a warning)
    or a non-finite value raises :class:`DemoFileError` naming the file. ``retries`` re-reads (20 ms apart)
    ride out a concurrent :func:`save_demos` replacing the set.

    Each entry is a private (copy-on-write) mapping of its file, built from the header's shapes and
    dtypes alone (no pickle, nothing else of the folder is read): reading copies nothing, and an
    in-place write such as ``demos["action"].clamp_(-0.5, 0.5)`` changes this process's pages only,
    never the file, so the set loads again as it was saved. (Not a read-only mapping, whose writes
    would crash the process instead of raising.) Nested entries (``("next", ...)``) come back under
    the set's batch size ``[N]``.

    Example:
        >>> import tempfile
        >>> demos = TensorDict(action=torch.ones(4, 2), episode=torch.tensor([0, 0, 1, 1]), batch_size=[4])
        >>> path = save_demos(demos, f"{tempfile.mkdtemp()}/demos")
        >>> load_demos(path)["action"].clamp_(0, 0.5).max().item(), load_demos(path)["action"].max().item()
        (0.5, 1.0)
    """
    for _ in range(retries):
        try:
            return _load_once(Path(path))
        except DemoFileError:
            time.sleep(0.02)
    return _load_once(Path(path))


def _check_data_file(file: Path, name: str, info: dict, checksum: str | None) -> None:
    dtype = getattr(torch, info["dtype"])
    expected = int(np.prod(info["shape"])) * torch.empty((), dtype=dtype).element_size()
    actual = file.stat().st_size
    if actual != expected:
        raise DemoFileError(
            f"{file}: {actual} bytes, expected {expected} for shape {info['shape']} {info['dtype']} (truncated?)"
        )
    if checksum is not None and _checksum(file) != checksum:
        raise DemoFileError(f"{file}: checksum mismatch for key {name!r} (the file was modified or corrupted)")


def _map_copy_on_write(data_dir: Path, schema: dict[str, dict]) -> TensorDict:
    """The entries of ``schema`` as private (copy-on-write) mappings of their ``.memmap`` files, in one ``[N]``."""
    shapes = {tuple(info["shape"][:1]) for info in schema.values()}
    if len(shapes) != 1 or not next(iter(shapes)):
        raise DemoFileError(f"{data_dir}: the header's keys do not share one leading (row) dimension: {sorted(shapes)}")
    demos = TensorDict({}, batch_size=list(shapes.pop()))
    for name, info in schema.items():
        file = data_dir / f"{name}.memmap"
        numel = int(np.prod(info["shape"]))
        try:
            flat = torch.from_file(str(file), shared=False, size=numel, dtype=getattr(torch, info["dtype"]))
        except (OSError, RuntimeError) as err:  # moved away by a concurrent writer, or unreadable
            raise DemoFileError(f"{file}: could not map the data of key {name!r} ({err})") from err
        demos.set(tuple(name.split("/")), flat.view(info["shape"]))
    return demos


def _checksums(path: Path, header: dict) -> dict[str, str | None]:
    """The header's checksum of each key. Every set this postbc writes records them (and a ``write_id``, added
    with them): a header with a ``write_id`` but without (all) checksums was edited and is refused; one with
    neither, from a postbc before both, loads with a warning that corruption cannot be detected."""
    recorded = header.get("checksums")
    if recorded is None and header.get("write_id") is None:
        warnings.warn(f"{path / _HEADER}: records no checksums (a demo set of an older postbc): a corrupted data "
                      "file cannot be detected; save the set again to add them", stacklevel=4)  # fmt: skip
        return dict.fromkeys(header["keys"])
    missing = [name for name in header["keys"] if not isinstance(recorded, dict) or name not in recorded]
    if missing:
        raise DemoFileError(f"{path / _HEADER}: no checksum for key {missing[0]!r}, though the set was written by a "
                            "postbc that records them (it has a write_id): the header was edited; its data "
                            "cannot be checked")  # fmt: skip
    return recorded


def _load_once(path: Path) -> TensorDict:
    header = read_header(path)
    data_dir = path / _DATA
    checksums = _checksums(path, header)
    for name, info in header["keys"].items():
        file = data_dir / f"{name}.memmap"
        try:
            _check_data_file(file, name, info, checksums[name])
        except FileNotFoundError as err:  # also when a concurrent writer moves the set away mid-check
            raise DemoFileError(f"{file}: missing data file for key {name!r}") from err
    demos = _map_copy_on_write(data_dir, header["keys"])
    try:
        check_finite(demos, str(data_dir))
    except ValueError as err:
        raise DemoFileError(str(err)) from err
    if header.get("write_id") is not None and read_header(path).get("write_id") != header["write_id"]:
        raise DemoFileError(f"{path}: replaced by another writer while being read")
    return demos
