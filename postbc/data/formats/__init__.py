"""Demonstrations in the formats users keep them in: robomimic HDF5, LeRobot datasets, Minari, postbc's own.

Every reader returns postbc demos (the flat TensorDict of :func:`postbc.data.collect_demos`: observation,
action, ``"episode"``, ``"step_count"``, ``("next", ...)`` observation, reward, done / terminated /
truncated, and success where the format records it), and every writer takes them, so a round trip is
exact for those keys. :func:`read_demos` picks the reader from what ``source`` is:

====================================================  ==========  ==========================================
source                                                format      reader
====================================================  ==========  ==========================================
a ``.hdf5`` / ``.h5`` file                            robomimic   :func:`~postbc.data.formats.robomimic.read_robomimic`
a folder with ``meta/info.json``                      lerobot     :func:`~postbc.data.formats.lerobot.read_lerobot`
a folder with ``data/metadata.json``                  minari      :func:`~postbc.data.formats.minari.read_minari`
a folder with ``header.json``                         postbc      :func:`~postbc.data.load_demos`
====================================================  ==========  ==========================================

The format libraries (h5py, pyarrow, minari) are imported only when their format is used
(``pip install 'postbc[formats]'``).

Example:
    >>> import tempfile, numpy as np
    >>> from postbc.data.formats import episodes_to_demos, read_demos, write_robomimic
    >>> ep = {"observation": np.zeros((3, 2), "float32"), "next_observation": np.ones((3, 2), "float32"),
    ...       "action": np.zeros((3, 1), "float32")}
    >>> path = write_robomimic(episodes_to_demos([ep]), f"{tempfile.mkdtemp()}/demos.hdf5")
    >>> detect_format(path), read_demos(path).shape
    ('robomimic', torch.Size([3]))
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tensordict import TensorDict

from postbc.data.demos import DemoFileError, load_demos
from postbc.data.formats._episodes import demos_to_episodes, episodes_to_demos
from postbc.data.formats.lerobot import read_lerobot, write_lerobot
from postbc.data.formats.minari import read_minari, write_minari
from postbc.data.formats.robomimic import (
    read_robomimic,
    robomimic_env_args,
    robomimic_observation_keys,
    write_robomimic,
)

FORMATS = ("robomimic", "lerobot", "minari", "postbc")


def detect_format(source: str | os.PathLike) -> str:
    """Which of :data:`FORMATS` ``source`` is in (see the table above); a DemoFileError if none.

    >>> detect_format("/nonexistent/demos.hdf5")
    Traceback (most recent call last):
    ...
    postbc.data.demos.DemoFileError: /nonexistent/demos.hdf5: no such file or folder
    """
    path = Path(source)
    if not path.exists():
        raise DemoFileError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() in (".hdf5", ".h5"):
            return "robomimic"
        raise DemoFileError(f"{path}: a file, but not .hdf5 / .h5 (robomimic); the other formats are folders")
    for marker, name in (("meta/info.json", "lerobot"), ("data/metadata.json", "minari"), ("header.json", "postbc")):
        if (path / marker).is_file():
            return name
    raise DemoFileError(
        f"{path}: not a demo folder postbc knows (no meta/info.json (LeRobot), data/metadata.json (Minari) or "
        f"header.json (postbc)); contents: {sorted(p.name for p in path.iterdir())[:10]}"
    )


def _minari_location(path: Path) -> tuple[str, Path]:
    """(dataset id, datasets root) of a Minari dataset folder ``<root>/<dataset id>``."""
    metadata = path / "data" / "metadata.json"
    try:
        dataset_id = json.loads(metadata.read_text())["dataset_id"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise DemoFileError(f"{metadata}: no readable 'dataset_id' ({err!r})") from err
    depth = len(Path(dataset_id).parts)
    if path.resolve().parts[-depth:] != Path(dataset_id).parts:
        raise DemoFileError(f"{path}: holds dataset {dataset_id!r}, but its folder is not <root>/{dataset_id}")
    return dataset_id, path.resolve().parents[depth - 1]


def read_demos(source: str | os.PathLike, *, format: str = "auto", **options) -> TensorDict:
    """Read demos from a file or folder in any supported format (``format="auto"``: :func:`detect_format`).

    ``options`` go to the format's reader (e.g. ``observation_keys=[...]``, robomimic's ``filter_key``).

    Raises:
        DemoFileError: the source is missing, in no known format, or its reader rejects it.
        ValueError: an unknown ``format``.
    """
    if format == "auto":
        format = detect_format(source)
    if format not in FORMATS:
        raise ValueError(f"format must be 'auto' or one of {FORMATS}, got {format!r}")
    if format == "robomimic":
        return read_robomimic(source, **options)
    if format == "postbc":
        if options:
            raise ValueError(f"postbc demo folders take no reader options, got {sorted(options)}")
        return load_demos(source)
    if format == "lerobot":
        return read_lerobot(source, **options)
    dataset_id, root = _minari_location(Path(source))
    return read_minari(dataset_id, root=root, **options)


__all__ = [
    "FORMATS",
    "demos_to_episodes",
    "detect_format",
    "episodes_to_demos",
    "read_demos",
    "read_lerobot",
    "read_minari",
    "read_robomimic",
    "robomimic_env_args",
    "robomimic_observation_keys",
    "write_lerobot",
    "write_minari",
    "write_robomimic",
]
