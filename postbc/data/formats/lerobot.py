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
from tensordict import TensorDict, TensorDictBase

from postbc.data.demos import DemoFileError, check_destination
from postbc.data.formats._episodes import demos_to_episodes, episodes_to_demos
from postbc.files import kept_mode, remove_stale_temporaries, replace_folder, temp_prefix

VERSIONS = ("v2.1", "v3.0")
INFO_PATH = "meta/info.json"
CHUNKS_SIZE = 1000
DATA_PATHS = {
    "v2.1": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
    "v3.0": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
}
_EPISODES_V21 = "meta/episodes.jsonl"
_EPISODES_V30 = "meta/episodes"
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")  # LeRobot's DEFAULT_FEATURES
_VISUAL = ("video", "image")
_NUMERIC = {"bool", "float16", "float32", "float64"} | {f"{s}int{b}" for s in ("", "u") for b in (8, 16, 32, 64)}
_DEFAULTS = {"reward_key": "next.reward", "success_key": "next.success", "done_key": "next.done"}
_TERMINATED, _TRUNCATED = "next.terminated", "next.truncated"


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
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return root


# --- reading -------------------------------------------------------------------------------------


def _read_info(root: Path) -> dict[str, Any]:
    info_file = root / INFO_PATH
    if not root.is_dir():
        raise DemoFileError(f"{root}: no such LeRobot dataset directory")
    if not info_file.is_file():
        raise DemoFileError(f"{info_file}: missing; {root} is not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(info_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DemoFileError(f"{info_file}: not readable JSON ({err})") from err
    if not isinstance(info, dict):
        raise DemoFileError(f"{info_file}: expected a JSON object, got {type(info).__name__}")
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise DemoFileError(
            f"{info_file}: codebase_version {version!r} is not supported (read_lerobot reads {', '.join(VERSIONS)})"
        )
    features = info.get("features")
    if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
        raise DemoFileError(f"{info_file}: 'features' must map each feature name to its dtype and shape")
    for key in ("total_episodes", "total_frames"):
        if isinstance(info.get(key), bool) or not isinstance(info.get(key), int):
            raise DemoFileError(f"{info_file}: {key!r} is {info.get(key)!r}, expected an integer count")
    info.setdefault("data_path", DATA_PATHS[version])
    info.setdefault("chunks_size", CHUNKS_SIZE)
    if not isinstance(info["data_path"], str):
        raise DemoFileError(f"{info_file}: 'data_path' is {info['data_path']!r}, expected a path template")
    if isinstance(info["chunks_size"], bool) or not isinstance(info["chunks_size"], int) or info["chunks_size"] < 1:
        raise DemoFileError(f"{info_file}: 'chunks_size' is {info['chunks_size']!r}, expected a positive integer")
    return info


def _low_dim(features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    return sorted(k for k, f in features.items() if k not in _BOOKKEEPING and _is_vector(f))


def _is_vector(feature: Mapping[str, Any] | None, width: int | None = None) -> bool:
    if not isinstance(feature, Mapping) or feature.get("dtype") not in _NUMERIC:
        return False
    shape = feature.get("shape")
    if not isinstance(shape, (list, tuple)) or len(shape) != 1 or not isinstance(shape[0], int) or shape[0] < 1:
        return False
    return width is None or shape[0] == width


def _vector_feature(features: Mapping[str, Any], key: str, info_file: Path, role: str) -> int:
    """The width of the low-dimensional feature ``key``, or a DemoFileError saying why it cannot be read."""
    if key not in features:
        raise DemoFileError(f"{info_file}: no feature {key!r} ({role}); low-dimensional features: {_low_dim(features)}")
    feature = features[key]
    dtype = feature.get("dtype")
    if dtype in _VISUAL:
        raise DemoFileError(
            f"{info_file}: feature {key!r} ({role}) is a {dtype} feature; only low-dimensional features "
            f"(numeric vectors) are supported: {_low_dim(features)}"
        )
    if not _is_vector(feature):
        raise DemoFileError(
            f"{info_file}: feature {key!r} ({role}) has dtype {dtype!r} and shape {feature.get('shape')!r}; "
            f"only numeric features of one dimension are supported: {_low_dim(features)}"
        )
    return int(feature["shape"][0])


def _optional_feature(features: Mapping[str, Any], key: str | None, default: str, info_file: Path, name: str):
    """``key`` if the dataset has it (a scalar), ``None`` if it is None or the default and absent."""
    if key is None or (key == default and key not in features):
        return None
    if _vector_feature(features, key, info_file, name) != 1:
        raise DemoFileError(f"{info_file}: feature {key!r} ({name}) has shape {features[key]['shape']}, expected [1]")
    return key


def _open_parquet(path: Path, what: str):
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DemoFileError(f"{path}: missing ({what})")
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as err:
        raise DemoFileError(f"{path}: unreadable parquet file, truncated or corrupted? ({what}: {err})") from err


def _read_columns(path: Path, columns: Sequence[str], what: str, optional: Sequence[str] = ()) -> dict[str, Any]:
    """The named columns of a parquet file (and those of ``optional`` it has), each as one pyarrow array."""
    import pyarrow as pa

    parquet = _open_parquet(path, what)
    names = parquet.schema_arrow.names
    missing = [c for c in columns if c not in names]
    if missing:
        raise DemoFileError(f"{path}: no column {missing[0]!r} ({what}); columns: {names}")
    columns = [*columns, *(c for c in optional if c in names)]
    try:
        table = parquet.read(columns=list(columns))
    except (pa.ArrowException, OSError) as err:
        raise DemoFileError(f"{path}: unreadable parquet file, truncated or corrupted? ({what}: {err})") from err
    return {c: table.column(c).combine_chunks() for c in columns}


def _episode_metadata(root: Path, info: Mapping[str, Any]) -> tuple[list[dict[str, Any]], Path]:
    """One dict per episode (episode_index, length, data file), sorted by episode_index, and its source."""
    info_file = root / INFO_PATH
    template = info["data_path"]
    rows: list[dict[str, Any]] = []
    if info["codebase_version"] == "v2.1":
        source = root / _EPISODES_V21
        if not source.is_file():
            raise DemoFileError(f"{source}: missing (the episode metadata of a v2.1 dataset)")
        try:
            lines = source.read_text().splitlines()
        except (OSError, UnicodeDecodeError) as err:
            raise DemoFileError(f"{source}: unreadable ({err})") from err
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise DemoFileError(f"{source}, line {number}: not valid JSON ({err})") from err
            rows.append(_episode_row(row, ("episode_index", "length"), f"{source}, line {number}"))
        for row in rows:
            chunk, index = row["episode_index"] // info["chunks_size"], row["episode_index"]
            row["file"] = _data_file(root, template, info_file, episode_chunk=chunk, episode_index=index)
    else:
        source = root / _EPISODES_V30
        files = sorted(source.glob("*/*.parquet"))
        if not files:
            raise DemoFileError(f"{source}: no episode metadata (expected chunk-XXX/file-XXX.parquet files)")
        need = ("episode_index", "length", "data/chunk_index", "data/file_index")
        bounds = ("dataset_from_index", "dataset_to_index")
        for file in files:
            table = _read_columns(file, need, "episode metadata", optional=bounds)
            values = {c: table[c].to_pylist() for c in table}
            for i in range(len(values["episode_index"])):
                row = _episode_row({c: v[i] for c, v in values.items()}, tuple(values), f"{file}, row {i}")
                span = [row.get(c) for c in bounds]
                if None not in span and span[1] - span[0] != row["length"]:
                    raise DemoFileError(
                        f"{file}, row {i}: episode {row['episode_index']} has length {row['length']} but "
                        f"dataset_from_index..dataset_to_index is {span[0]}..{span[1]}"
                    )
                row["file"] = _data_file(
                    root, template, info_file, chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
                )
                rows.append(row)
        source = source / "*" / "*.parquet"
    rows.sort(key=lambda r: r["episode_index"])
    for before, after in zip(rows[:-1], rows[1:]):
        if before["episode_index"] == after["episode_index"]:
            raise DemoFileError(f"{source}: episode_index {after['episode_index']} is listed more than once")
    return rows, source


def _episode_row(row: Any, need: Sequence[str], where: str) -> dict[str, Any]:
    if not isinstance(row, dict):
        raise DemoFileError(f"{where}: expected a JSON object per episode, got {type(row).__name__}")
    for key in need:
        value, least = row.get(key), 1 if key == "length" else 0
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise DemoFileError(f"{where}: {key!r} is {value!r}, expected an integer >= {least}")
    return {k: row[k] for k in need}


def _data_file(root: Path, template: str, info_file: Path, **fields: int) -> Path:
    """The data file ``template`` names, which must lie inside ``root`` (checked on the path as written, so a
    dataset whose files are symbolic links elsewhere, as in a Hugging Face cache, still reads)."""
    try:
        relative = template.format(**fields)
    except (KeyError, IndexError, ValueError) as err:
        raise DemoFileError(f"{info_file}: data_path {template!r} cannot be filled with {fields} ({err!r})") from err
    if os.path.isabs(relative) or os.path.normpath(relative).split(os.sep)[0] == os.pardir:
        raise DemoFileError(f"{info_file}: data_path {template!r} leads to {relative!r}, outside the dataset folder "
                            f"{root}; refusing to read it")  # fmt: skip
    return root / relative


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


# --- writing -------------------------------------------------------------------------------------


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


def _not_a_lerobot_dataset(root: Path) -> str | None:
    """Why ``root`` is not a LeRobot dataset (a folder whose ``meta/info.json`` records a ``codebase_version``)."""
    info = root / INFO_PATH
    if not info.is_file():
        return f"no {INFO_PATH}"
    try:
        version = json.loads(info.read_text()).get("codebase_version")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
        return f"{INFO_PATH} is not a JSON object ({type(err).__name__})"
    return None if isinstance(version, str) else f"{INFO_PATH} records no codebase_version"
