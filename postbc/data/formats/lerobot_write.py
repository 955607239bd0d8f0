"""Writing postbc demos as a LeRobot dataset directory (v2.1 or v3.0), atomically: :func:`write_lerobot`.

The frame columns, the metadata and the round trip with :func:`~postbc.data.formats.lerobot.read_lerobot`
are described in :mod:`postbc.data.formats.lerobot`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDictBase

from postbc.data.demos import check_destination
from postbc.data.formats._episodes import demos_to_episodes
from postbc.data.formats.lerobot_layout import (
    _BOOKKEEPING,
    _EPISODES_V30,
    _TERMINATED,
    _TRUNCATED,
    CHUNKS_SIZE,
    DATA_PATHS,
    VERSIONS,
    _not_a_lerobot_dataset,
)
from postbc.files import disk_full, disk_full_error, kept_mode, remove_stale_temporaries, replace_folder, temp_prefix


def write_lerobot(
    demos: TensorDictBase,
    root: str | os.PathLike,
    *,
    fps: int = 10,
    codebase_version: str = "v2.1",
    robot_type: str | None = None,
    task: str = "",
    overwrite: bool = False,
    observation_key_name: str = "observation.state",
) -> Path:
    """Write flat postbc demos as a LeRobot dataset directory (v2.1 or v3.0 layout), atomically.

    One frame per transition, with the columns ``<observation_key_name>`` and ``action``
    (``fixed_size_list<float32>``), ``next.<observation_key_name>``, ``next.reward`` (float32),
    ``next.done``, ``next.terminated``, ``next.truncated`` and, if the demos have it, ``next.success``
    (bool), and LeRobot's ``timestamp`` (``frame_index / fps``, float32), ``frame_index``,
    ``episode_index``, ``index``, ``task_index`` (int64). The metadata is the version's: ``info.json``,
    the episodes (``episodes.jsonl`` / ``meta/episodes/`` parquet), the task (``tasks.jsonl`` /
    ``tasks.parquet``) and min/max/mean/std/count stats (per episode in ``episodes_stats.jsonl``; per
    episode in the episodes parquet and over the dataset in ``stats.json`` for v3.0). The directory is
    assembled next to ``root`` and renamed into place. See the module docstring for the round trip.

    Args:
        demos: a flat demo TensorDict ``[N]`` (``observation`` ``[N, D]``, ``action`` ``[N, A]``,
            ``("next", "observation")``, ``episode``; rows of an episode contiguous and in time order).
        root: the dataset directory to create.
        fps: frames per second recorded in ``info.json`` and used for ``timestamp``.
        codebase_version: ``"v2.1"`` or ``"v3.0"``.
        robot_type: recorded in ``info.json``.
        task: the task description of every frame (LeRobot's ``tasks`` table has this one task).
        overwrite: replace an existing LeRobot dataset at ``root`` (an empty directory is always filled).
        observation_key_name: the feature name of the observation column.

    Returns:
        ``root`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: an unknown ``codebase_version``, a non-positive ``fps``, a bad
            ``observation_key_name``, or demos that are not flat, lack a key or have an observation or
            action that is not ``[N, width]``.
        DestinationExistsError: (a ``FileExistsError``) ``root`` exists (and is not an empty folder) without
            ``overwrite``, or is not a LeRobot dataset (no ``meta/info.json`` with a ``codebase_version``).
        OSError: (errno ENOSPC) the disk filled up; the message names ENOSPC and ``root``, the staging folder
            is removed and an existing dataset at ``root`` is kept.

    Example:
        >>> import tempfile
        >>> from postbc.data.formats._episodes import episodes_to_demos
        >>> ep = {"observation": np.zeros((3, 2)), "next_observation": np.ones((3, 2)), "action": np.zeros((3, 1))}
        >>> root = write_lerobot(episodes_to_demos([ep, ep]), f"{tempfile.mkdtemp()}/pick", task="pick the cube")
        >>> sorted(str(p.relative_to(root)) for p in root.rglob("*.*"))  # doctest: +NORMALIZE_WHITESPACE
        ['data/chunk-000/episode_000000.parquet', 'data/chunk-000/episode_000001.parquet',
         'meta/episodes.jsonl', 'meta/episodes_stats.jsonl', 'meta/info.json', 'meta/tasks.jsonl']
        >>> info = json.loads((root / "meta/info.json").read_text())
        >>> info["codebase_version"], info["total_frames"], info["features"]["observation.state"]["shape"]
        ('v2.1', 6, [2])
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    if codebase_version not in VERSIONS:
        raise ValueError(
            f"write_lerobot: codebase_version {codebase_version!r} is not supported; use one of {VERSIONS}"
        )
    if isinstance(fps, bool) or not isinstance(fps, int) or fps <= 0:
        raise ValueError(f"write_lerobot: fps must be a positive int (LeRobot's info.json), got {fps!r}")
    obs_key, next_key = observation_key_name, f"next.{observation_key_name}"
    reserved = {*_BOOKKEEPING, "action", "next.reward", "next.done", "next.success", _TERMINATED, _TRUNCATED}
    if not isinstance(obs_key, str) or not obs_key or "/" in obs_key or obs_key in reserved:
        raise ValueError(
            f"write_lerobot: observation_key_name {obs_key!r} must be a non-empty feature name without '/' "
            f"other than {sorted(reserved)}"
        )
    if not isinstance(task, str):
        raise ValueError(f"write_lerobot: task must be a string, got {type(task).__name__}")
    episodes = demos_to_episodes(demos)
    for key in ("observation", "next_observation", "action"):
        if episodes[0][key].ndim != 2:
            raise ValueError(
                f"write_lerobot: demos {key!r} has shape {tuple(episodes[0][key].shape)} per episode; "
                "LeRobot's low-dimensional features are [N, width] vectors"
            )
    _check_destination(root, overwrite)

    lengths = [len(e["observation"]) for e in episodes]
    has_success = "success" in episodes[0]
    frame_index = [np.arange(t, dtype=np.int64) for t in lengths]
    offsets = np.cumsum([0, *lengths])
    per_episode: list[dict[str, np.ndarray]] = []
    for i, (e, frames) in enumerate(zip(episodes, frame_index)):
        cols = {
            obs_key: e["observation"].astype(np.float32),
            "action": e["action"].astype(np.float32),
            next_key: e["next_observation"].astype(np.float32),
            "next.reward": e["reward"].astype(np.float32),
            "next.done": e["terminated"] | e["truncated"],
            _TERMINATED: e["terminated"].astype(bool),
            _TRUNCATED: e["truncated"].astype(bool),
        }
        if has_success:
            cols["next.success"] = e["success"].astype(bool)
        cols.update(
            timestamp=(frames / fps).astype(np.float32),
            frame_index=frames,
            episode_index=np.full(len(frames), i, dtype=np.int64),
            index=np.arange(offsets[i], offsets[i + 1], dtype=np.int64),
            task_index=np.zeros(len(frames), dtype=np.int64),
        )
        per_episode.append(cols)
    features = {name: _feature_of(name, value) for name, value in per_episode[0].items()}

    def table(cols: Mapping[str, np.ndarray]):
        arrays = []
        for value in cols.values():
            flat = pa.array(value.reshape(-1))
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, value.shape[1]) if value.ndim == 2 else flat)
        return pa.Table.from_arrays(arrays, names=list(cols))

    num_episodes, num_frames = len(episodes), int(offsets[-1])
    info: dict[str, Any] = {
        "codebase_version": codebase_version,
        "robot_type": robot_type,
        "total_episodes": num_episodes,
        "total_frames": num_frames,
        "total_tasks": 1,
    }
    if codebase_version == "v2.1":
        info.update(total_videos=0, total_chunks=math.ceil(num_episodes / CHUNKS_SIZE), chunks_size=CHUNKS_SIZE)
    else:
        info.update(chunks_size=CHUNKS_SIZE, data_files_size_in_mb=100, video_files_size_in_mb=200)
    info.update(
        fps=fps,
        splits={"train": f"0:{num_episodes}"},
        data_path=DATA_PATHS[codebase_version],
        video_path=None,
        features=features,
    )
    stats = [{name: _stats(value) for name, value in cols.items()} for cols in per_episode]

    remove_stale_temporaries(root.parent)
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=temp_prefix(root.name), dir=root.parent))
    try:
        os.chmod(staging, kept_mode(root, folder=True))  # mkdtemp's 0o700 is not the folder's mode
        meta = staging / "meta"
        meta.mkdir()
        if codebase_version == "v2.1":
            for i, cols in enumerate(per_episode):
                path = staging / DATA_PATHS["v2.1"].format(episode_chunk=i // CHUNKS_SIZE, episode_index=i)
                path.parent.mkdir(parents=True, exist_ok=True)
                pq.write_table(table(cols), path, compression="snappy")
            _write_jsonl(
                meta / "episodes.jsonl",
                [{"episode_index": i, "tasks": [task], "length": t} for i, t in enumerate(lengths)],
            )
            _write_jsonl(meta / "episodes_stats.jsonl", [{"episode_index": i, "stats": s} for i, s in enumerate(stats)])
            _write_jsonl(meta / "tasks.jsonl", [{"task_index": 0, "task": task}])
        else:
            path = staging / DATA_PATHS["v3.0"].format(chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True)
            whole = {name: np.concatenate([cols[name] for cols in per_episode]) for name in features}
            pq.write_table(table(whole), path, compression="snappy")
            rows: dict[str, list] = {
                "episode_index": list(range(num_episodes)),
                "tasks": [[task]] * num_episodes,
                "length": lengths,
                "data/chunk_index": [0] * num_episodes,
                "data/file_index": [0] * num_episodes,
                "dataset_from_index": offsets[:-1].tolist(),
                "dataset_to_index": offsets[1:].tolist(),
                "meta/episodes/chunk_index": [0] * num_episodes,
                "meta/episodes/file_index": [0] * num_episodes,
            }
            for name in features:
                for stat in ("min", "max", "mean", "std", "count"):
                    rows[f"stats/{name}/{stat}"] = [s[name][stat] for s in stats]
            path = staging / _EPISODES_V30 / "chunk-000" / "file-000.parquet"
            path.parent.mkdir(parents=True)
            pq.write_table(pa.Table.from_pydict(rows), path, compression="snappy")
            pq.write_table(_tasks_table([task]), meta / "tasks.parquet")
            _write_json(meta / "stats.json", {name: _stats(value) for name, value in whole.items()})
        _write_json(meta / "info.json", info)
        replace_folder(staging, root)
    except BaseException as err:
        shutil.rmtree(staging, ignore_errors=True)
        full = disk_full(err)
        if full is not None:  # pyarrow's "Error writing bytes to file" names neither ENOSPC nor the dataset
            raise disk_full_error(full, root, f"the LeRobot dataset ({len(lengths)} episodes)") from err
        raise
    return root


def _feature_of(name: str, value: np.ndarray) -> dict[str, Any]:
    dtype = "bool" if value.dtype == np.bool_ else str(value.dtype)
    if value.ndim == 2:
        width = value.shape[1]
        return {"dtype": dtype, "shape": [width], "names": [f"{name.rsplit('.', 1)[-1]}_{i}" for i in range(width)]}
    return {"dtype": dtype, "shape": [1], "names": None}


def _stats(value: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature stats over frames: min/max/mean/std per dimension and the frame count."""
    x = value.astype(np.float64).reshape(len(value), -1)
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [len(value)],
    }


def _tasks_table(tasks: Sequence[str]):
    """``meta/tasks.parquet`` as LeRobot v3.0 writes it with pandas: ``task_index`` indexed by ``task``."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }  # fmt: skip
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _write_json(path: Path, data: Any) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=4, ensure_ascii=False)


def _write_jsonl(path: Path, rows: Sequence[Any]) -> None:
    with open(path, "w") as f:
        f.writelines(json.dumps(row, ensure_ascii=False) + "\n" for row in rows)


def _check_destination(root: Path, overwrite: bool) -> None:
    check_destination(root, overwrite, _not_a_lerobot_dataset, "a LeRobot dataset")
