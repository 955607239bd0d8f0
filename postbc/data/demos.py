"""Collect demonstrations from a policy, and save/load them as memory-mapped directories.

A demo set is one flat TensorDict ``[N]`` of transitions in the TorchRL layout (root entries at
time t, ``("next", ...)`` entries at t+1) with two extra columns: ``"episode"`` (0..E-1, rows of an
episode contiguous and in time order) and ``"step_count"`` (0-based step within the episode).

On disk a demo set is a directory::

    demos/
      header.json      format marker, version, counts, keys with shapes/dtypes, user metadata
      data/            the TensorDict, memory-mapped (tensordict's memmap layout)

:func:`load_demos` checks the directory against its header before touching the data, so a missing,
truncated or foreign file fails with an error that names it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from postbc import keys

FORMAT = "postbc-demos"
VERSION = 1
_HEADER = "header.json"
_DATA = "data"


class DemoFileError(ValueError):
    """A demo directory is missing, truncated, or not a postbc demo set."""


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


def _episode_success(rollout: TensorDictBase) -> bool:
    key = (keys.NEXT, keys.SUCCESS)
    return key in rollout.keys(include_nested=True) and bool(rollout.get(key).any())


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
        success = demos.get((keys.NEXT, keys.SUCCESS)).reshape(demos.shape[0], -1).any(-1)
        per_episode = torch.zeros(int(episode.max()) + 1, dtype=torch.bool).index_put_(
            (episode,), success, accumulate=True
        )
        summary["num_successful_episodes"] = int(per_episode.sum())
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
        overwrite: replace an existing demo set at ``path``.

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
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {
        "format": FORMAT,
        "version": VERSION,
        **demo_summary(demos),
        "keys": _schema(demos),
        "metadata": metadata or {},
    }
    json.dumps(header)  # fail before writing anything if the metadata is not serialisable
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        demos.memmap(staging / _DATA)
        with open(staging / _HEADER, "w") as f:
            json.dump(header, f, indent=1)
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(staging, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path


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
    except json.JSONDecodeError as err:
        raise DemoFileError(f"{header_file}: not valid JSON ({err})") from err
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise DemoFileError(
            f"{header_file}: format is {header.get('format') if isinstance(header, dict) else None!r}, "
            f"expected {FORMAT!r}"
        )
    if header.get("version") != VERSION:
        raise DemoFileError(
            f"{header_file}: version {header.get('version')!r}, this postbc reads version {VERSION}"
        )
    return header


def load_demos(path: str | os.PathLike) -> TensorDict:
    """Load a demo directory written by :func:`save_demos`, memory-mapped (nothing is copied).

    Every data file is checked against the header first: a missing file, a file whose size does not
    match its declared shape and dtype (truncated), or a schema change raises :class:`DemoFileError`
    naming the file.
    """
    path = Path(path)
    header = read_header(path)
    data_dir = path / _DATA
    for name, info in header["keys"].items():
        file = data_dir / f"{name}.memmap"
        if not file.is_file():
            raise DemoFileError(f"{file}: missing data file for key {name!r}")
        dtype = getattr(torch, info["dtype"])
        expected = int(np.prod(info["shape"])) * torch.empty((), dtype=dtype).element_size()
        actual = file.stat().st_size
        if actual != expected:
            raise DemoFileError(
                f"{file}: {actual} bytes, expected {expected} for shape {info['shape']} {info['dtype']} (truncated?)"
            )
    try:
        demos = TensorDict.load_memmap(data_dir)
    except Exception as err:  # tensordict raises several types on a damaged layout
        raise DemoFileError(f"{data_dir}: could not load the memory-mapped demos ({err})") from err
    schema = _schema(demos)
    if schema != header["keys"]:
        differ = sorted(
            k for k in set(schema) | set(header["keys"]) if schema.get(k) != header["keys"].get(k)
        )
        raise DemoFileError(f"{data_dir}: keys/shapes differ from {path / _HEADER} for {differ}")
    return demos
