"""robomimic HDF5 demonstrations in and out of postbc demos (h5py; robomimic itself is not needed).

The layout is robomimic's documented dataset structure (robomimic docs, "Datasets > Dataset
Structure"), the one its ``dataset_states_to_obs.py`` writes for the Robomimic PH / MH / MG data::

    data                      attrs: total (transitions in the file), env_args (JSON: env_name, type, env_kwargs)
      demo_0                  attrs: num_samples (T)
        actions               [T, A]
        rewards               [T]
        dones                 [T]       1 where the episode ends
        states                [T, S]    MuJoCo states for playback (optional here; not read)
        obs/<key>             [T, ...]  one dataset per observation key (low-dim vectors or images)
        next_obs/<key>        [T, ...]
      demo_1 ...
    mask                      optional filter keys: each a dataset of demo names (bytes), e.g. train / valid,
      <filter_key>            and MH's better / okay / worse / better_operator_1 ...

Demos are read in robomimic's order (by the integer after ``demo_``). The observation is the
concatenation of the chosen ``obs`` keys (each flattened per step), in the order given; images
are not supported (postbc's policies read state vectors), and a request for one raises. Flags:
``terminated = dones``; ``truncated`` is the last step of a demo that does not end in a done
(robomimic has no time-limit flag); ``success`` is read only from a ``success`` dataset, which
:func:`write_robomimic` adds (robomimic's readers ignore datasets they do not ask for; pass
``success_from_rewards=True`` for robomimic's own files, whose sparse reward is 1 exactly when
the task is solved). Values become float32.

Example:
    >>> import tempfile, numpy as np
    >>> from postbc.data.formats._episodes import episodes_to_demos
    >>> ep = {"observation": np.random.rand(4, 3).astype("float32"), "action": np.zeros((4, 2), "float32"),
    ...       "next_observation": np.random.rand(4, 3).astype("float32"), "terminated": [0, 0, 0, 1]}
    >>> demos = episodes_to_demos([ep, ep])
    >>> path = write_robomimic(demos, f"{tempfile.mkdtemp()}/demos.hdf5", observation_keys={"eef": 1, "object": 2})
    >>> back = read_robomimic(path, observation_keys=["eef", "object"])
    >>> bool((back == demos).all())
    True
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDict, TensorDictBase

from postbc.data.demos import DemoFileError, check_destination, check_finite
from postbc.data.formats._episodes import demos_to_episodes, episodes_to_demos
from postbc.files import atomic_write

_EXTRAS = ("truncated", "success")  # datasets postbc adds to a demo group; robomimic ignores them


def _h5py():
    try:
        import h5py
    except ImportError as err:  # pragma: no cover - the formats extra installs it
        raise ImportError("robomimic HDF5 files need h5py: pip install 'postbc[formats]'") from err
    return h5py


def _open(path: Path):
    if not path.is_file():
        raise DemoFileError(f"{path}: no such file")
    try:
        return _h5py().File(path, "r")
    except OSError as err:  # truncated, not HDF5, locked
        raise DemoFileError(f"{path}: not a readable HDF5 file ({err})") from err


def _not_robomimic(path: Path) -> str | None:
    """Why ``path`` is not a robomimic file (an HDF5 file with a top-level ``data`` group), or None."""
    if not path.is_file():
        return "a folder" if path.is_dir() else "not a regular file"
    h5py = _h5py()
    if not h5py.is_hdf5(path):
        return "not an HDF5 file"
    try:
        with h5py.File(path, "r") as f:
            return None if isinstance(f.get("data"), h5py.Group) else "an HDF5 file without a 'data' group"
    except OSError as err:
        return f"an unreadable HDF5 file ({err})"


def _demo_names(path: Path, f, filter_key: str | None) -> list[str]:
    if "data" not in f:
        raise DemoFileError(f"{path}: no 'data' group (top-level groups: {sorted(f.keys())}); not a robomimic file")
    names = [n for n in f["data"].keys() if n.startswith("demo_")]
    if filter_key is not None:
        masks = f["mask"] if "mask" in f else {}
        if filter_key not in masks:
            raise DemoFileError(f"{path}: no filter key 'mask/{filter_key}' (filter keys: {sorted(masks.keys())})")
        wanted = [n.decode() if isinstance(n, bytes) else str(n) for n in masks[filter_key][()]]
        unknown = sorted(set(wanted) - set(names))
        if unknown:
            raise DemoFileError(f"{path}: 'mask/{filter_key}' names demos that 'data' lacks: {unknown[:5]}")
        twice = sorted({n for n in wanted if wanted.count(n) > 1})
        if twice:
            raise DemoFileError(f"{path}: 'mask/{filter_key}' lists {twice[0]!r} more than once (a filter key names "
                                "each demo at most once)")  # fmt: skip
        names = wanted
    try:
        names = sorted(names, key=lambda n: int(n[len("demo_"):]))
    except ValueError as err:
        raise DemoFileError(f"{path}: demo group names must be demo_<int> ({err})") from err
    if not names:
        where = f" in 'mask/{filter_key}'" if filter_key else ""
        raise DemoFileError(f"{path}: no demo_<i> groups under 'data'{where}")
    return names


def _is_image(dataset) -> bool:
    return dataset.ndim >= 4 or (dataset.ndim == 3 and dataset.dtype == np.uint8)


def robomimic_observation_keys(path: str | os.PathLike) -> dict[str, list[int]]:
    """The low-dimensional ``obs`` keys of the file's first demo and their per-step shapes (images left out).

    Example:
        >>> import tempfile, h5py
        >>> p = f"{tempfile.mkdtemp()}/d.hdf5"
        >>> with h5py.File(p, "w") as f:
        ...     _ = f.create_dataset("data/demo_0/obs/eef", data=np.zeros((5, 3)))
        ...     _ = f.create_dataset("data/demo_0/obs/cam_image", data=np.zeros((5, 8, 8, 3), np.uint8))
        >>> robomimic_observation_keys(p)
        {'eef': [3]}
    """
    path = Path(path)
    with _open(path) as f:
        first = f["data"][_demo_names(path, f, None)[0]]
        if "obs" not in first:
            raise DemoFileError(f"{path}: {first.name} has no 'obs' group")
        return {k: list(v.shape[1:]) for k, v in first["obs"].items() if not _is_image(v)}


def robomimic_env_args(path: str | os.PathLike) -> dict[str, Any]:
    """The file's ``data`` attribute ``env_args`` (the env to evaluate in), parsed; ``{}`` if absent."""
    path = Path(path)
    with _open(path) as f:
        if "data" not in f:
            raise DemoFileError(f"{path}: no 'data' group; not a robomimic file")
        raw = f["data"].attrs.get("env_args")
    if raw is None:
        return {}
    try:
        return json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    except json.JSONDecodeError as err:
        raise DemoFileError(f"{path}: data attrs 'env_args' is not JSON ({err})") from err


def _read(group, key: str, path: Path, steps: int | None) -> np.ndarray:
    if key not in group:
        raise DemoFileError(f"{path}: {group.name} has no {key!r} (has {sorted(group.keys())})")
    value = group[key]
    try:
        array = value[()]
    except (OSError, TypeError, ValueError) as err:  # a truncated chunk, a non-array node
        raise DemoFileError(f"{path}: could not read {value.name} ({err})") from err
    if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_):
        raise DemoFileError(f"{path}: {value.name} has dtype {array.dtype}, expected numbers")
    if steps is not None and (array.ndim == 0 or array.shape[0] != steps):
        raise DemoFileError(f"{path}: {value.name} has shape {array.shape}, expected {steps} rows (num_samples)")
    return array


def _observation(group, obs_keys: Sequence[str], path: Path, steps: int) -> np.ndarray:
    parts = []
    for key in obs_keys:
        if key in group and _is_image(group[key]):
            raise DemoFileError(
                f"{path}: {group[key].name} is an image {tuple(group[key].shape[1:])}; postbc reads low-dimensional "
                "observations only (choose keys from robomimic_observation_keys)"
            )
        parts.append(_read(group, key, path, steps).reshape(steps, -1))  # (T, width of key)
    return np.concatenate(parts, -1)  # (T, D)


def read_robomimic(
    path: str | os.PathLike,
    *,
    observation_keys: Sequence[str] | None = None,
    filter_key: str | None = None,
    success_from_rewards: bool = False,
) -> TensorDict:
    """Read a robomimic HDF5 file into postbc demos (one flat TensorDict, episodes in robomimic's order).

    Args:
        path: the ``.hdf5`` file.
        observation_keys: ``obs`` keys concatenated into ``"observation"``, in this order (default: every
            low-dimensional key of the first demo, sorted by name; see :func:`robomimic_observation_keys`).
        filter_key: read only the demos listed in ``mask/<filter_key>`` (e.g. ``"train"``, MH's ``"better"``).
        success_from_rewards: without a ``success`` dataset, set ``("next", "success")`` where ``rewards > 0``
            (robomimic's sparse task reward); otherwise success is left out.

    Returns:
        the demos (see :mod:`postbc.data.formats._episodes` for the keys).

    Raises:
        DemoFileError: a missing or unreadable file, group or key (named), a demo whose arrays disagree with
            its ``num_samples``, ``data`` attrs ``total`` that disagrees with the demos, an image key, NaN/inf.
    """
    path = Path(path)
    with _open(path) as f:
        names = _demo_names(path, f, filter_key)
        data = f["data"]
        if observation_keys is None:
            first = data[names[0]]
            if "obs" not in first:
                raise DemoFileError(f"{path}: {first.name} has no 'obs' group")
            observation_keys = sorted(k for k, v in first["obs"].items() if not _is_image(v))
            if not observation_keys:
                raise DemoFileError(f"{path}: {first.name}/obs holds only images; postbc reads low-dimensional keys")
        episodes, total = [], 0
        for name in names:
            demo = data[name]
            actions = _read(demo, "actions", path, None)
            steps = int(demo.attrs.get("num_samples", actions.shape[0]))
            if actions.shape[0] != steps:
                raise DemoFileError(f"{path}: {demo.name}/actions has {actions.shape[0]} rows, num_samples {steps}")
            total += steps
            for group in ("obs", "next_obs"):
                if group not in demo:
                    raise DemoFileError(f"{path}: {demo.name} has no {group!r} group (has {sorted(demo.keys())})")
            dones = _read(demo, "dones", path, steps).astype(bool).reshape(steps)
            episode = {
                "observation": _observation(demo["obs"], observation_keys, path, steps),
                "next_observation": _observation(demo["next_obs"], observation_keys, path, steps),
                "action": actions.reshape(steps, -1),
                "reward": _read(demo, "rewards", path, steps).reshape(steps),
                "terminated": dones,
            }
            if "truncated" in demo:
                episode["truncated"] = _read(demo, "truncated", path, steps).astype(bool).reshape(steps)
            else:
                episode["truncated"] = np.zeros(steps, dtype=bool)
                episode["truncated"][-1] = not dones[-1]
            if "success" in demo:
                episode["success"] = _read(demo, "success", path, steps).astype(bool).reshape(steps)
            elif success_from_rewards:
                episode["success"] = episode["reward"] > 0
            episodes.append(episode)
        declared = data.attrs.get("total")
        if filter_key is None and declared is not None and int(declared) != total:
            raise DemoFileError(f"{path}: data attrs total = {int(declared)}, but the demos hold {total} samples")
    return episodes_to_demos(episodes, source=str(path))


def write_robomimic(
    demos: TensorDictBase,
    path: str | os.PathLike,
    *,
    observation_keys: Mapping[str, int] | None = None,
    env_args: Mapping[str, Any] | None = None,
    filter_keys: Mapping[str, Sequence[int]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write postbc demos as a robomimic HDF5 file (atomically: a temporary sibling renamed into place).

    Args:
        demos: flat postbc demos with an ``"episode"`` column (rows of an episode contiguous).
        path: the ``.hdf5`` file to write.
        observation_keys: how the observation's columns split into ``obs`` keys, in order, as
            ``{name: width}`` (widths summing to the observation size); default ``{"observation": D}``.
        env_args: stored as ``data`` attrs ``env_args`` (JSON), e.g. ``{"env_name": "Lift", "type": 1,
            "env_kwargs": {...}}``; default ``{}``.
        filter_keys: ``{name: [episode indices]}`` written as ``mask/<name>`` (demo names), e.g. a train split.
        overwrite: replace an existing robomimic file (an HDF5 file with a ``data`` group), never anything else.

    Returns:
        ``path``.

    Raises:
        DestinationExistsError: (a ``FileExistsError``) ``path`` exists without ``overwrite``, or is not a
            robomimic file (a user's file, another HDF5 file, a folder, a symbolic link); it is left as it was.
        ValueError: NaN/inf in the demos, ``observation_keys`` widths that do not sum to the observation's,
            a filter key naming an episode the demos lack.

    Arrays keep their dtypes (float32 here, where robomimic's own files hold float64), so
    :func:`read_robomimic` returns the same demos bit for bit. Beside robomimic's datasets each demo
    gets ``truncated`` and, with ``("next", "success")``, ``success`` (robomimic ignores both).
    """
    path = Path(path)
    check_destination(path, overwrite, _not_robomimic, "a robomimic HDF5 file", folder=False)
    check_finite(demos, f"write_robomimic({path})")
    episodes = demos_to_episodes(demos)
    width = episodes[0]["observation"].shape[-1]
    observation_keys = dict(observation_keys or {"observation": width})
    if sum(observation_keys.values()) != width:
        raise ValueError(f"observation_keys widths {dict(observation_keys)} sum to {sum(observation_keys.values())}, "
                         f"the observation has {width} columns")  # fmt: skip
    bounds = np.cumsum([0, *observation_keys.values()])
    def write(file) -> None:
        with _h5py().File(file, "w") as f:
            data = f.create_group("data")
            data.attrs["total"] = sum(e["action"].shape[0] for e in episodes)
            data.attrs["env_args"] = json.dumps(dict(env_args or {}))
            for i, episode in enumerate(episodes):
                demo = data.create_group(f"demo_{i}")
                demo.attrs["num_samples"] = episode["action"].shape[0]
                demo.create_dataset("actions", data=episode["action"])
                demo.create_dataset("rewards", data=episode["reward"])
                demo.create_dataset("dones", data=episode["terminated"].astype(np.int64))
                for extra in _EXTRAS:
                    if extra in episode:
                        demo.create_dataset(extra, data=episode[extra])
                for group, column in (("obs", "observation"), ("next_obs", "next_observation")):
                    for name, lo, hi in zip(observation_keys, bounds[:-1], bounds[1:]):
                        demo.create_dataset(f"{group}/{name}", data=episode[column][:, lo:hi])  # (T, width)
            for name, indices in masks.items():
                f.create_dataset(f"mask/{name}", data=np.array([f"demo_{j}" for j in indices], dtype="S"))

    masks = {name: [int(j) for j in indices] for name, indices in (filter_keys or {}).items()}
    for name, indices in masks.items():
        bad = [j for j in indices if not 0 <= j < len(episodes)]
        if bad:
            raise ValueError(f"filter key {name!r} names episodes {bad}, the demos have {len(episodes)}")
        twice = sorted({j for j in indices if indices.count(j) > 1})
        if twice:
            raise ValueError(f"filter key {name!r} names episode {twice[0]} more than once")
    return atomic_write(path, write)
