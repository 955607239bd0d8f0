"""LeRobot datasets (``codebase_version`` "v2.1" and "v3.0") in and out of postbc demos, with pyarrow only.

A LeRobot dataset is a directory of parquet tables (one row per *frame*) and metadata::

    v2.1                                              v3.0
    meta/info.json                                    meta/info.json
    meta/episodes.jsonl      one line per episode     meta/episodes/chunk-000/file-000.parquet  one row per episode
    meta/episodes_stats.jsonl                         meta/stats.json
    meta/tasks.jsonl                                  meta/tasks.parquet
    data/chunk-000/episode_000000.parquet  (one       data/chunk-000/file-000.parquet  (many episodes a file,
    file per episode, ``chunks_size`` a chunk)        placed by ``data/chunk_index``, ``data/file_index``)

``meta/info.json`` names the version, ``fps``, the counts (``total_episodes``, ``total_frames``), the
``data_path`` template, ``chunks_size`` and the ``features`` (name -> ``dtype``, ``shape``). Frame columns
are the features (``observation.state``, ``action``, ``next.reward``, ...; a vector is a
``fixed_size_list``, a shape-``[1]`` feature a scalar column) and ``timestamp``, ``frame_index``,
``episode_index``, ``index`` (global), ``task_index``. Videos (``dtype: "video"``) live in MP4 files
outside the parquet tables; images (``dtype: "image"``) are PNG bytes inside them.

Conventions (frames -> transitions), as :func:`read_lerobot` applies them:

* Every frame ``t`` is one transition: ``observation`` is the concatenation of ``observation_keys`` at
  frame ``t``, ``action`` the action taken there, ``("next", "reward")`` its ``next.reward``.
* ``("next", "observation")`` is the observation of frame ``t + 1`` of the same episode; LeRobot keeps
  no observation after the last action, so at the last frame of an episode it **repeats the last
  observation** (the convention of LeRobot's own RL buffer, ``lerobot/rl/buffer.py``). Where the
  dataset has a ``next.<key>`` column (e.g. ``next.observation.state``, which :func:`write_lerobot`
  writes), that column is used instead, so nothing is guessed.
* ``terminated`` is ``next.done`` as stored (LeRobot sets it on the last frame of an episode that
  ended by the task); ``truncated`` is set on the last frame where ``next.done`` is absent or False.
  Where the dataset has ``next.terminated`` and ``next.truncated`` columns (written by
  :func:`write_lerobot`), they are used as they are. ``success`` is ``next.success`` where present.
* Episodes are ordered by ``episode_index`` (numbered 0..E-1 in that order), frames by ``frame_index``.

:func:`write_lerobot` writes exactly that, plus the three extra frame columns ``next.<observation key>``,
``next.terminated`` and ``next.truncated`` (float32 vector and bools, declared in ``info.json`` like any
feature, so LeRobot's loader reads them as ordinary features and its policies ignore them: they do
not start with ``observation``/``action``). ``next.done`` holds ``terminated | truncated`` (TorchRL's
``done``). With them, ``read_lerobot(write_lerobot(demos))`` equals ``demos`` bit for bit on
observation, ``("next", "observation")``, action, reward, terminated, truncated, done, success,
episode and step_count, for any demos with float32 values, episode ids 0..E-1 and step counts from 0
(what :func:`~postbc.data.formats._episodes.episodes_to_demos` and ``collect_demos`` produce), also
where an episode ends neither terminated nor truncated and where ``next_observation[t]`` is not
``observation[t + 1]``. Other demo keys (``config_id``, ...) are not written.

Why not TorchRL's reader: ``torchrl.data.datasets.LeRobotExperienceReplay`` (TorchRL 0.14.1) gets its
frames from ``_LeRobotSnapshot(repo_id)``, whose ``__init__`` calls
``huggingface_hub.snapshot_download(repo_id, repo_type="dataset")`` (a Hub repo id only: the
``root=`` argument of ``LeRobotExperienceReplay`` is the folder of its own memmap cache, not a LeRobot
dataset directory, and ``download=False`` without that cache raises ``RuntimeError``), and whose
``_load_frames`` reads the parquet files with ``datasets.load_dataset("parquet", ...)``;
``_download_and_preproc`` raises ``ImportError`` unless both ``huggingface_hub`` and ``datasets`` are
installed, and postbc installs neither. It also yields TorchRL's VLA layout
(``("observation", "state")``, ``language_instruction``) with no next observation and no
terminated/truncated split. Its ``lerobot_columns_to_tensordict`` imports without those packages, but
it maps columns to that same nested VLA layout without splitting episodes or building transitions, so
the reader does not go through it (the tests check that the columns written here map onto TorchRL's
keys with it).

Not supported: image and video features (only low-dimensional numeric vectors are read), features of
more than one dimension, codebase versions other than v2.1 and v3.0 (v1.x, v2.0), language/tasks
(the writer records one ``task`` string for every frame; the reader ignores tasks), the per-feature
quantiles (``q01``..``q99``) newer LeRobot writes into its stats, splitting v3.0 data into several
files by size (the writer puts all frames in ``data/chunk-000/file-000.parquet``), and the Hub.

This module reads; :mod:`postbc.data.formats.lerobot_write` writes and :mod:`postbc.data.formats.lerobot_layout`
holds the layout and metadata helpers both use (:func:`write_lerobot` and the layout constants import from
here too).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDict

from postbc.data.demos import DemoFileError
from postbc.data.formats._episodes import episodes_to_demos
from postbc.data.formats.lerobot_layout import (
    _DEFAULTS,
    _TERMINATED,
    _TRUNCATED,
    CHUNKS_SIZE,
    DATA_PATHS,
    INFO_PATH,
    VERSIONS,
    _episode_metadata,
    _is_vector,
    _optional_feature,
    _read_columns,
    _read_info,
    _vector_feature,
)
from postbc.data.formats.lerobot_write import write_lerobot


def read_lerobot(
    root: str | os.PathLike,
    *,
    observation_keys: Sequence[str] = ("observation.state",),
    action_key: str = "action",
    reward_key: str | None = "next.reward",
    success_key: str | None = "next.success",
    done_key: str | None = "next.done",
) -> TensorDict:
    """Read a local LeRobot dataset directory (v2.1 or v3.0) into a flat postbc demo TensorDict.

    Frames become transitions as the module docstring says (the last frame's next observation repeats
    its observation unless a ``next.<key>`` column holds it; ``next.done`` marks terminated, its absence
    at the last frame truncated). Counts are checked against ``meta/info.json`` and the episode
    metadata before the demos are built with
    :func:`~postbc.data.formats._episodes.episodes_to_demos` (float32 values, bool flags).

    Args:
        root: the dataset directory (the one holding ``meta/`` and ``data/``).
        observation_keys: low-dimensional features concatenated, in this order, into ``"observation"``.
        action_key: the action feature.
        reward_key: the reward feature (``None`` or absent: rewards are 0).
        success_key: the success flag (``None`` or absent: no ``("next", "success")``).
        done_key: the done flag used for terminated/truncated when the dataset has no
            ``next.terminated``/``next.truncated`` columns (``None`` or absent: every episode ends truncated).
            Of these three, only the default name may be absent; another name that is missing raises.

    Returns:
        ``TensorDict[N]`` with one row per frame, in the layout of ``postbc.data.collect_demos``.

    Raises:
        DemoFileError: ``meta/info.json`` is missing, unreadable or of another ``codebase_version``; a
            requested key is missing (the message lists the low-dimensional features), an image/video or
            multi-dimensional feature; the episode metadata or a data parquet file is missing, truncated
            or unreadable, lacks a column, or disagrees with ``info.json`` (``total_episodes``,
            ``total_frames``) or the episode lengths. Each names the file and the key.
        ValueError: ``observation_keys`` is empty.

    Example:
        >>> import tempfile
        >>> from postbc.data.formats._episodes import episodes_to_demos
        >>> rng = np.random.default_rng(0)
        >>> ep = {"observation": rng.random((3, 2)), "next_observation": rng.random((3, 2)),
        ...       "action": rng.random((3, 1)), "terminated": [False, False, True]}
        >>> root = write_lerobot(episodes_to_demos([ep, ep]), f"{tempfile.mkdtemp()}/pick", codebase_version="v3.0")
        >>> demos = read_lerobot(root)
        >>> demos.shape, demos["next", "terminated"][:3, 0].tolist(), demos["episode"].tolist()
        (torch.Size([6]), [False, False, True], [0, 0, 0, 1, 1, 1])
        >>> read_lerobot(root, observation_keys=("observation.wrist",))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        postbc.data.demos.DemoFileError: .../meta/info.json: no feature 'observation.wrist' (observation); ...
    """
    root = Path(root)
    info_file = root / INFO_PATH
    info = _read_info(root)
    features = info["features"]
    observation_keys = [observation_keys] if isinstance(observation_keys, str) else list(observation_keys)
    if not observation_keys:
        raise ValueError("read_lerobot: observation_keys is empty; name at least one feature")
    widths = {k: _vector_feature(features, k, info_file, "observation") for k in observation_keys}
    _vector_feature(features, action_key, info_file, "action")
    optional = {
        name: _optional_feature(features, key, _DEFAULTS[name], info_file, name)
        for name, key in (("reward_key", reward_key), ("success_key", success_key), ("done_key", done_key))
    }
    next_columns = {k: f"next.{k}" for k in observation_keys if _is_vector(features.get(f"next.{k}"), widths[k])}
    explicit_flags = all(_is_vector(features.get(k), 1) for k in (_TERMINATED, _TRUNCATED))
    wanted = [*observation_keys, *next_columns.values(), action_key, *(k for k in optional.values() if k)]
    if explicit_flags:
        wanted += [_TERMINATED, _TRUNCATED]
    wanted = list(dict.fromkeys(wanted))
    widths.update({k: _vector_feature(features, k, info_file, "column") for k in wanted if k not in widths})

    episodes, source = _episode_metadata(root, info)
    if len(episodes) != info["total_episodes"]:
        raise DemoFileError(
            f"{info_file}: total_episodes is {info['total_episodes']} but {source} lists {len(episodes)} episodes"
        )
    frames = sum(e["length"] for e in episodes)
    if frames != info["total_frames"]:
        raise DemoFileError(
            f"{info_file}: total_frames is {info['total_frames']} but the episodes in {source} have {frames} frames"
        )
    columns = _read_frames(episodes, wanted, widths, source)

    out = []
    for meta in episodes:
        cols = columns[meta["episode_index"]]
        steps = meta["length"]
        obs = [cols[k] for k in observation_keys]
        nxt = [cols[next_columns[k]] if k in next_columns else _shift(cols[k]) for k in observation_keys]
        episode: dict[str, Any] = {
            "observation": np.concatenate(obs, axis=1),
            "next_observation": np.concatenate(nxt, axis=1),
            "action": cols[action_key],
        }
        if optional["reward_key"]:
            episode["reward"] = cols[optional["reward_key"]].reshape(steps)
        if optional["success_key"]:
            episode["success"] = cols[optional["success_key"]].reshape(steps) != 0
        if explicit_flags:
            episode["terminated"] = cols[_TERMINATED].reshape(steps) != 0
            episode["truncated"] = cols[_TRUNCATED].reshape(steps) != 0
        else:
            done = cols[optional["done_key"]].reshape(steps) != 0 if optional["done_key"] else np.zeros(steps, bool)
            truncated = np.zeros(steps, dtype=bool)
            truncated[-1] = not done[-1]
            episode["terminated"], episode["truncated"] = done, truncated
        out.append(episode)
    return episodes_to_demos(out, source=str(root))


def _read_frames(
    episodes: Sequence[Mapping[str, Any]], wanted: Sequence[str], widths: Mapping[str, int], source: Path
) -> dict[int, dict[str, np.ndarray]]:
    """Each episode's columns (rows ordered by frame_index), from the data files the metadata names."""
    by_file: dict[Path, list[Mapping[str, Any]]] = {}
    for meta in episodes:
        by_file.setdefault(meta["file"], []).append(meta)
    out: dict[int, dict[str, np.ndarray]] = {}
    for file, metas in by_file.items():
        ids = [m["episode_index"] for m in metas]
        what = f"data of episode {ids[0]}" if len(ids) == 1 else f"data of {len(ids)} episodes, {ids[0]}..{ids[-1]}"
        raw = _read_columns(file, ["episode_index", "frame_index", *wanted], what)
        episode_ids, frame_ids = (_to_numpy(raw[c], c, 1, file).reshape(-1) for c in ("episode_index", "frame_index"))
        expected = {m["episode_index"] for m in metas}
        extra = sorted(set(np.unique(episode_ids).tolist()) - expected)
        if extra:
            raise DemoFileError(f"{file}: holds rows of episode {extra[0]}, which {source} does not place in this file")
        order = np.lexsort((frame_ids, episode_ids))
        episode_ids, frame_ids = episode_ids[order], frame_ids[order]
        values = {c: _to_numpy(raw[c], c, widths[c], file)[order] for c in wanted}
        for meta in metas:
            ep, length = meta["episode_index"], meta["length"]
            lo, hi = np.searchsorted(episode_ids, ep, "left"), np.searchsorted(episode_ids, ep, "right")
            if hi - lo != length:
                raise DemoFileError(f"{file}: episode {ep} has {hi - lo} rows, {source} says its length is {length}")
            if not np.array_equal(frame_ids[lo:hi], np.arange(length)):
                raise DemoFileError(f"{file}: episode {ep}'s frame_index is not 0..{length - 1} (a frame is missing)")
            out[ep] = {c: v[lo:hi] for c, v in values.items()}
    return out


def _to_numpy(column: Any, key: str, width: int, file: Path) -> np.ndarray:
    """A pyarrow column as ``[rows, width]`` (``[rows]`` for a width-1 scalar column) numbers or booleans."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if column.null_count:
        raise DemoFileError(f"{file}: column {key!r} has {column.null_count} missing (null) values")
    kind = column.type
    rows = len(column)
    if pa.types.is_fixed_size_list(kind) or pa.types.is_list(kind) or pa.types.is_large_list(kind):
        if not pa.types.is_fixed_size_list(kind) and rows:
            lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
            if (lengths != width).any():
                raise DemoFileError(
                    f"{file}: column {key!r} has a row of {int(lengths[lengths != width][0])} values; "
                    f"info.json says shape [{width}]"
                )
        elif pa.types.is_fixed_size_list(kind) and kind.list_size != width:
            raise DemoFileError(f"{file}: column {key!r} holds {kind.list_size} values a row; info.json says [{width}]")
        values = column.flatten()
        if values.null_count:
            raise DemoFileError(f"{file}: column {key!r} has missing (null) values")
        kind = values.type
        column = values
        shape: tuple[int, ...] = (rows, width)
    else:
        shape = (rows, 1) if width == 1 else (rows, -1)
        if width != 1:
            raise DemoFileError(f"{file}: column {key!r} is a scalar column; info.json says shape [{width}]")
    if not (pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_boolean(kind)):
        raise DemoFileError(f"{file}: column {key!r} has type {column.type}, expected numbers or booleans")
    return column.to_numpy(zero_copy_only=False).reshape(shape)


def _shift(values: np.ndarray) -> np.ndarray:
    """Row t+1 of each row t, the last row repeated (the next observation of the last frame is unknown)."""
    return np.concatenate([values[1:], values[-1:]], axis=0)


__all__ = ["CHUNKS_SIZE", "DATA_PATHS", "INFO_PATH", "VERSIONS", "read_lerobot", "write_lerobot"]
