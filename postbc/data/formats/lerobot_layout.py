"""The LeRobot dataset layout (v2.1 and v3.0) that reading and writing share: paths, features, episode metadata.

The constants name where a version keeps its files (:data:`INFO_PATH`, :data:`DATA_PATHS`, the episode
metadata) and which features are LeRobot's own bookkeeping; the helpers read and check ``meta/info.json``
and its features, the parquet tables, and each episode's metadata and data file, with a
:class:`~postbc.data.demos.DemoFileError` naming the file and what is wrong. The layout itself is
described in :mod:`postbc.data.formats.lerobot`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from postbc.data.demos import DemoFileError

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
