"""Minari datasets (the successor of D4RL) <-> postbc demos.

A Minari dataset lives in ``<root>/<dataset_id>/data/`` (``metadata.json`` plus ``main_data.hdf5``, or one Arrow
/ Parquet folder per episode), where ``root`` is ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``. An episode
holds ``T + 1`` observations (the reset one first) and ``T`` actions, rewards, terminations and truncations, plus
``infos`` (per key ``T + 1`` entries when recorded by :class:`minari.DataCollector`: the reset info, then one per
step). :func:`read_minari` maps step ``t`` to ``observation = obs[t]``, ``next_observation = obs[t + 1]`` and
``success = infos[success_key][t + 1]`` (the info returned with that step), and builds the demos through
:func:`postbc.data.formats._episodes.episodes_to_demos`; :func:`write_minari` goes the other way through
:func:`~postbc.data.formats._episodes.demos_to_episodes` and minari's own ``create_dataset_from_buffers``, so a
round trip is bit-exact for float32 demos. Only local datasets are read: nothing is downloaded.

Why not TorchRL's ``MinariExperienceReplay``: measured with torchrl 0.14.1, tensordict 0.14.3 and minari 0.5.4 on a
local 3-episode, 10-step HDF5 dataset written by ``minari.create_dataset_from_buffers``,
``MinariExperienceReplay(id, batch_size=4, root=tmp, load_from_local_minari=True, download=False)[:]`` has the right
shapes but every value is zero: observations, actions, ``"episode"`` (all 0, so no episode boundaries) and the
terminated / truncated flags (none set). It fills a TensorDict and then keeps ``td_data.memmap_like(...)``, which
in tensordict is a *contentless* copy of the same shapes. It also reads only ``main_data.hdf5`` under
``$MINARI_DATASETS_PATH`` (or ``~/.minari/datasets``), whatever ``root`` says (an Arrow dataset raises
``FileNotFoundError``), and writes its own copy of the whole dataset to ``<root>/<dataset_id>``, which is the
dataset's own folder when ``root`` is the Minari root. So this module reads with
``minari.load_dataset(dataset_id).iterate_episodes()``.

Example:
    >>> import tempfile
    >>> rng = np.random.default_rng(0)
    >>> obs = rng.standard_normal((6, 3)).astype(np.float32)
    >>> ep = {"observation": obs[:5], "next_observation": obs[1:], "action": rng.standard_normal((5, 2)),
    ...       "terminated": [False] * 4 + [True], "success": [False] * 4 + [True]}
    >>> demos = episodes_to_demos([ep, ep])
    >>> root = tempfile.mkdtemp()
    >>> path = write_minari(demos, "toy/fork-v0", root=root)
    >>> back = read_minari("toy/fork-v0", root=root)
    >>> bool((back == demos).all()), path.relative_to(root).as_posix()
    (True, 'toy/fork-v0')
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDict, TensorDictBase

from postbc.data.demos import DemoFileError, check_destination, check_finite
from postbc.data.formats._episodes import demos_to_episodes, episodes_to_demos
from postbc.files import disk_full, disk_full_error, remove_stale_temporaries, replace_folder, temp_prefix

__all__ = ["read_minari", "write_minari"]

ENV_VAR = "MINARI_DATASETS_PATH"
LOW_DIM_ONLY = "only low-dimensional observations are supported"
# Keyword arguments of minari.create_dataset_from_buffers that write_minari passes on (**metadata).
METADATA_KEYS = (
    "eval_env",
    "algorithm_name",
    "author",
    "author_email",
    "code_permalink",
    "ref_min_score",
    "ref_max_score",
    "expert_policy",
    "num_episodes_average_score",
    "description",
    "requirements",
    "data_format",
)


def _default_root() -> Path:
    return Path(os.environ.get(ENV_VAR) or Path.home() / ".minari" / "datasets")


@contextmanager
def _datasets_path(root: Path | None) -> Iterator[None]:
    """Point minari at ``root`` for the duration (as torchrl does); ``None`` leaves the environment alone.

    Not thread-safe: the variable is process-wide.
    """
    if root is None:
        yield
        return
    previous = os.environ.get(ENV_VAR)
    os.environ[ENV_VAR] = str(root)
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(ENV_VAR, None)
        else:
            os.environ[ENV_VAR] = previous


def _check_id(dataset_id: str) -> None:
    parts = Path(dataset_id).parts if isinstance(dataset_id, str) else ()
    if not parts or Path(dataset_id).is_absolute() or any(p in ("..", ".") for p in parts):
        raise ValueError(f"{dataset_id!r} is not a Minari dataset id (e.g. 'namespace/name-v0')")


def _local_ids(root: Path) -> list[str]:
    """The ids of the Minari datasets under ``root`` (folders with ``data/metadata.json``; hidden ones skipped)."""
    found = []
    for folder, subdirs, _ in os.walk(root):
        here = Path(folder)
        if (here / "data" / "metadata.json").is_file():
            found.append(here.relative_to(root).as_posix())
            subdirs.clear()
            continue
        subdirs[:] = sorted(d for d in subdirs if not d.startswith("."))
    return sorted(found)


def _files(folder: Path, shown: int = 8) -> str:
    """The files under ``folder`` (relative), the first ``shown`` of them, for error messages."""
    files = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    more = f" ... ({len(files)} files)" if len(files) > shown else ""
    return f"{files[:shown]}{more}"


def _is_image(space: Any) -> bool:
    import gymnasium as gym
    from minari.dataset.minari_storage import is_image_space

    return isinstance(space, gym.spaces.Box) and (
        (space.dtype == np.uint8 and len(space.shape) == 3) or is_image_space(space)
    )


def _check_numeric(space: Any, what: str, source: str) -> None:
    """Accept a flat numeric space (Box, Discrete, MultiDiscrete, MultiBinary) that is not an image."""
    import gymnasium as gym

    if _is_image(space):
        raise DemoFileError(f"{source}: {what} is an image ({space}); {LOW_DIM_ONLY}")
    if not isinstance(space, (gym.spaces.Box, gym.spaces.Discrete, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)):
        raise DemoFileError(
            f"{source}: {what} has space {space}, which postbc cannot flatten; "
            "Box, Discrete, MultiDiscrete and MultiBinary spaces (and Dicts of them) are supported"
        )


def _observation_picker(space: Any, observation_keys: Sequence[str] | None, source: str):
    """A function turning an episode's observations into one float array ``[T + 1, D]``."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        available = list(space.spaces)
        if observation_keys is None:
            raise ValueError(
                f"{source}: the observations are a Dict with keys {available}; pass observation_keys "
                "(the flat entries to concatenate, in order)"
            )
        if isinstance(observation_keys, str) or len(observation_keys) == 0:
            raise ValueError(f"observation_keys must be a non-empty sequence of keys, got {observation_keys!r}")
        for key in observation_keys:
            if key not in space.spaces:
                raise ValueError(f"{source}: observation key {key!r} is not in the Dict observations {available}")
            _check_numeric(space[key], f"observation entry {key!r}", source)
        picked = list(observation_keys)

        def pick(observations: Mapping[str, Any]) -> np.ndarray:
            parts = [np.asarray(observations[k]) for k in picked]
            return np.concatenate([p.reshape(p.shape[0], -1) for p in parts], axis=1)

        return pick
    if observation_keys is not None:
        raise ValueError(
            f"{source}: observation_keys={list(observation_keys)!r} given, but the observations are {space}"
        )
    _check_numeric(space, "the observation", source)

    def flat(observations: Any) -> np.ndarray:
        array = np.asarray(observations)
        return array.reshape(array.shape[0], -1)

    return flat


def _episode(raw: Any, pick, success_key: str | None, source: str) -> dict[str, np.ndarray]:
    where = f"{source}, episode {raw.id}"
    steps = len(raw.rewards)
    observations = pick(raw.observations)
    if observations.shape[0] != steps + 1:
        raise DemoFileError(f"{where}: {observations.shape[0]} observations for {steps} steps, expected {steps + 1}")
    actions = np.asarray(raw.actions)
    if actions.shape[0] != steps:
        raise DemoFileError(f"{where}: {actions.shape[0]} actions for {steps} steps")
    episode = {
        "observation": observations[:-1],
        "next_observation": observations[1:],
        "action": actions.reshape(steps, -1),
        "reward": np.asarray(raw.rewards),
        "terminated": np.asarray(raw.terminations),
        "truncated": np.asarray(raw.truncations),
    }
    infos = raw.infos or {}
    if success_key is not None and success_key in infos:
        success = infos[success_key]
        if isinstance(success, Mapping):
            raise DemoFileError(f"{where}: infos[{success_key!r}] is a nested dict, expected one flag per step")
        success = np.asarray(success)
        if success.dtype == object or success.ndim == 0 or success.size != success.shape[0]:
            raise DemoFileError(f"{where}: infos[{success_key!r}] has shape {success.shape} and dtype {success.dtype}, "
                                "expected one number or flag per step")  # fmt: skip
        if success.shape[0] == steps + 1:  # the reset info first, as minari's DataCollector records them
            success = success[1:]
        elif success.shape[0] != steps:
            raise DemoFileError(f"{where}: infos[{success_key!r}] has {success.shape[0]} entries for {steps} steps")
        episode["success"] = success.reshape(steps).astype(bool)
    return episode


def read_minari(
    dataset_id: str,
    *,
    root: str | os.PathLike | None = None,
    observation_keys: Sequence[str] | None = None,
    success_key: str | None = "success",
) -> TensorDict:
    """Read a local Minari dataset as one flat postbc demo TensorDict (nothing is downloaded).

    Observations, actions and rewards become float32 (a float64 dataset loses the digits float32 cannot hold);
    discrete actions become one float column. ``"episode"`` numbers the episodes 0..E-1 in the dataset's order.

    Args:
        dataset_id: the Minari id, e.g. ``"D4RL/door/human-v2"``.
        root: the Minari datasets folder; ``MINARI_DATASETS_PATH`` points there for the duration of the call
            (and is restored after). Default: ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``.
        observation_keys: for Dict observations, the flat entries to concatenate, in this order (required then).
        success_key: the ``infos`` entry holding per-step success; where the episodes have it, the demos get
            ``("next", "success")``. ``None`` ignores it.

    Returns:
        ``TensorDict[N]`` in :func:`~postbc.data.formats._episodes.episodes_to_demos`'s layout.

    Raises:
        DemoFileError: no folder ``root``; no dataset ``dataset_id`` in it (the message lists those there);
            a file of the dataset that cannot be read (named with the dataset's folder); image observations
            (only low-dimensional observations are supported); a space postbc cannot flatten; inconsistent
            episode lengths or a NaN/inf.
        ValueError: Dict observations without ``observation_keys`` (the message lists the keys), a key not in
            the Dict, ``observation_keys`` for non-Dict observations, or a malformed id.

    Example:
        >>> import tempfile
        >>> obs = np.arange(8.0).reshape(4, 2)
        >>> ep = {"observation": obs[:3], "next_observation": obs[1:], "action": np.zeros((3, 1)),
        ...       "truncated": [False, False, True]}
        >>> root = tempfile.mkdtemp()
        >>> _ = write_minari(episodes_to_demos([ep]), "point-v0", root=root)
        >>> demos = read_minari("point-v0", root=root)
        >>> demos.shape, demos["next", "truncated"][:, 0].tolist()
        (torch.Size([3]), [False, False, True])
        >>> read_minari("pointe-v0", root=root)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        postbc.data.demos.DemoFileError: no Minari dataset 'pointe-v0' in ...; it holds ['point-v0']
    """
    _check_id(dataset_id)
    root_path = Path(root) if root is not None else _default_root()
    if not root_path.is_dir():
        raise DemoFileError(f"Minari datasets folder {root_path} does not exist (reading {dataset_id!r})")
    folder = root_path / dataset_id
    source = f"Minari dataset {dataset_id!r} ({folder})"
    if (folder / "data").is_dir() and not (folder / "data" / "metadata.json").is_file():
        raise DemoFileError(f"{source}: data/metadata.json is missing; files: {_files(folder)}")
    if not (folder / "data" / "metadata.json").is_file():
        held = _local_ids(root_path)
        listed = f"{held[:20]}{f' ... ({len(held)} datasets)' if len(held) > 20 else ''}" if held else "no datasets"
        raise DemoFileError(f"no Minari dataset {dataset_id!r} in {root_path}; it holds {listed}")

    try:
        data_format = json.loads((folder / "data" / "metadata.json").read_text()).get("data_format", "hdf5")
    except (OSError, ValueError, AttributeError) as err:
        raise DemoFileError(f"{source}: data/metadata.json is not a readable JSON object ({err})") from err
    data_files = "data/main_data.hdf5" if data_format == "hdf5" else f"its {data_format} files"
    if data_format == "hdf5" and not (folder / "data" / "main_data.hdf5").is_file():
        raise DemoFileError(f"{source}: data/main_data.hdf5 is missing; files: {_files(folder)}")

    import minari

    with _datasets_path(root_path if root is not None else None):
        try:
            dataset = minari.load_dataset(dataset_id)
        except Exception as err:
            raise DemoFileError(
                f"{source}: cannot be opened ({type(err).__name__}: {err}); files: {_files(folder)}"
            ) from err
        pick = _observation_picker(dataset.observation_space, observation_keys, source)
        _check_numeric(dataset.action_space, "the action", source)
        try:
            episodes = [_episode(raw, pick, success_key, source) for raw in dataset.iterate_episodes()]
        except DemoFileError:
            raise
        except Exception as err:
            raise DemoFileError(
                f"{source}: {data_files} cannot be read ({type(err).__name__}: {err}); files: {_files(folder)}"
            ) from err
        steps = sum(len(e["action"]) for e in episodes)
        for field, actual in (("total_episodes", len(episodes)), ("total_steps", steps)):
            recorded = getattr(dataset, field)
            if recorded != actual:
                raise DemoFileError(f"{source}: data/metadata.json records {field} = {recorded}, but the episodes "
                                    f"in {data_files} hold {actual}; the metadata and the data disagree")  # fmt: skip
    return episodes_to_demos(episodes, source=source)


def _space_for(space: Any, values: np.ndarray, what: str):
    """The space to declare for ``values`` ``[T, width]``: ``space`` checked, or an unbounded Box of their dtype."""
    import gymnasium as gym

    width = values.shape[1]
    if space is None:
        dtype = values.dtype if values.dtype in (np.float32, np.float64) else np.float32
        return gym.spaces.Box(-np.inf, np.inf, (width,), dtype)
    if _is_image(space):
        raise ValueError(f"{what} space {space} is an image; {LOW_DIM_ONLY}")
    if isinstance(space, gym.spaces.Discrete):
        size = 1
    elif isinstance(space, (gym.spaces.Box, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)):
        size = int(np.prod(space.shape))
    else:
        raise ValueError(f"{what} space {space} is not supported (a Box, Discrete, MultiDiscrete or MultiBinary)")
    if size != width:
        raise ValueError(f"{what} space {space} holds {size} numbers per step, the demos {width}")
    return space


def _encode(values: np.ndarray, space: Any, what: str) -> np.ndarray:
    """``values`` ``[T, width]`` in the space's dtype and shape; refuses a cast that changes a value."""
    import gymnasium as gym

    shape = () if isinstance(space, gym.spaces.Discrete) else tuple(space.shape)
    cast = values.astype(space.dtype)
    if not np.array_equal(cast.astype(values.dtype), values):
        raise ValueError(f"{what}: the values do not fit the space's dtype {space.dtype} exactly ({space})")
    return cast.reshape(values.shape[0], *shape)


def _minari_episode(index: int, episode: Mapping[str, np.ndarray], observation_space, action_space):
    from minari.data_collector import EpisodeBuffer

    observations, following = episode["observation"], episode["next_observation"]
    steps = observations.shape[0]
    if steps > 1:
        # Minari keeps one observation sequence: each next observation must be the following step's observation.
        left = np.ascontiguousarray(observations[1:]).view(np.uint8).reshape(steps - 1, -1)
        right = np.ascontiguousarray(following[:-1]).view(np.uint8).reshape(steps - 1, -1)
        differ = (left != right).any(1).nonzero()[0]
        if differ.size:
            t = int(differ[0])
            raise ValueError(
                f"demos, episode {index}: ('next', 'observation') at step {t} differs from 'observation' at step "
                f"{t + 1}; a Minari episode stores one observation sequence, so these demos cannot be written"
            )
    sequence = np.concatenate([observations, following[-1:]], axis=0)
    infos = None
    if "success" in episode:  # as DataCollector(record_infos=True) records it: the reset info, then one per step
        infos = {"success": [False, *(bool(s) for s in episode["success"])]}  # a list: Arrow cannot read 1-D arrays
    return EpisodeBuffer(
        id=index,
        observations=_encode(sequence, observation_space, f"demos, episode {index}, observation"),
        actions=_encode(episode["action"], action_space, f"demos, episode {index}, action"),
        rewards=np.asarray(episode["reward"]),
        terminations=np.asarray(episode["terminated"], dtype=bool),
        truncations=np.asarray(episode["truncated"], dtype=bool),
        infos=infos,
    )


def _is_minari_dataset(folder: Path) -> bool:
    return (folder / "data" / "metadata.json").is_file()


def _check_room(episodes: list[dict[str, np.ndarray]], final: Path, dataset_id: str) -> None:
    """Refuse (ENOSPC) a write that cannot fit, before HDF5 starts: after HDF5 fails a write for want of space,
    minari's storage leaves its dataset handles open and the interpreter can crash at exit closing them."""
    needed = sum(v.nbytes for ep in episodes for v in ep.values() if isinstance(v, np.ndarray))
    free = shutil.disk_usage(final.parent).free
    if needed > free:
        full = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        what = f"Minari dataset {dataset_id!r} (~{needed / 2**20:.1f} MiB of arrays, {free / 2**20:.1f} MiB free)"
        raise disk_full_error(full, final, what)


def write_minari(
    demos: TensorDictBase,
    dataset_id: str,
    *,
    root: str | os.PathLike | None = None,
    env_spec_or_id: Any = None,
    observation_space: Any = None,
    action_space: Any = None,
    overwrite: bool = False,
    **metadata: Any,
) -> Path:
    """Write postbc demos as a Minari dataset, with minari's own ``create_dataset_from_buffers``.

    Each episode is stored as Minari keeps one: ``T + 1`` observations (the demos' observations and the last
    next observation), ``T`` actions, rewards, terminations and truncations, and, when the demos have
    ``("next", "success")``, ``infos["success"]`` with ``T + 1`` entries as ``DataCollector(record_infos=True)``
    records them (``False`` for the reset, then the step's flag). The dataset is assembled in a hidden folder
    next to its destination and renamed into place, so a crash never leaves half a dataset under its id.

    Spaces: a given space is used as it is (its dtype must hold the values exactly; Box, or for actions also
    Discrete / MultiDiscrete / MultiBinary, of the demos' width). A missing one comes from ``env_spec_or_id``
    when given, else it is an unbounded ``Box`` of the demos' width and dtype (float32 for postbc demos): bounds
    computed from the demos' min/max would not be the env's, so pass the env's ``action_space`` (or the env) to
    keep them.

    Args:
        demos: a flat demo TensorDict (``"episode"`` rows contiguous); float32 values are stored bit for bit.
        dataset_id: the Minari id, ``(namespace/)name(-vN)``; a namespace is created in ``root`` if missing.
        root: the Minari datasets folder (created if missing). Default: ``$MINARI_DATASETS_PATH``, else
            ``~/.minari/datasets``.
        env_spec_or_id: the gymnasium env (id, ``EnvSpec`` or env) the demos come from, recorded in the dataset
            so ``recover_environment`` works; an id or spec is made once (``gym.make``).
        observation_space: the space to declare for observations.
        action_space: the space to declare for actions.
        overwrite: replace an existing Minari dataset of that id (never anything else).
        **metadata: passed to ``minari.create_dataset_from_buffers``: any of ``METADATA_KEYS`` (``author``,
            ``description``, ``algorithm_name``, ``code_permalink``, ``data_format`` = ``"hdf5"`` (default),
            ``"arrow"`` or ``"parquet"``, ...).

    Returns:
        The dataset's folder, ``<root>/<dataset_id>``.

    Raises:
        DestinationExistsError: (a :class:`DemoFileError`) the dataset exists (and is not an empty folder) and
            ``overwrite`` is False, or what is there is not a Minari dataset.
        ValueError: a malformed id, an unknown metadata key, demos that are not a flat demo set (or hold NaN/inf),
            next observations that are not the following observations, a space of the wrong width or dtype.
        OSError: (errno ENOSPC) the disk filled up; the message names ENOSPC and the dataset's folder, the
            staging folder is removed and an existing dataset of that id is kept.

    Example:
        >>> import tempfile, gymnasium as gym
        >>> ep = {"observation": np.zeros((2, 3)), "next_observation": np.zeros((2, 3)), "action": np.ones((2, 1))}
        >>> root = tempfile.mkdtemp()
        >>> path = write_minari(episodes_to_demos([ep]), "pendulum/zeros-v0", root=root,
        ...                     action_space=gym.spaces.Box(-2.0, 2.0, (1,)), author="me")
        >>> import minari
        >>> dataset = minari.MinariDataset(path / "data")
        >>> dataset.total_steps, dataset.action_space.high.tolist(), dataset.storage.metadata["author"]
        (2, [2.0], {'me'})
        >>> write_minari(episodes_to_demos([ep]), "pendulum/zeros-v0", root=root)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        postbc.data.demos.DestinationExistsError: Minari dataset 'pendulum/zeros-v0' already exists at ...
    """
    import gymnasium as gym
    import minari
    from gymnasium.envs.registration import EnvSpec
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import create_namespace, list_local_namespaces

    _check_id(dataset_id)
    try:
        namespace = parse_dataset_id(dataset_id)[0]
    except ValueError as err:
        raise ValueError(f"{dataset_id!r} is not a Minari dataset id: {err}") from err
    unknown = sorted(set(metadata) - set(METADATA_KEYS))
    if unknown:
        raise ValueError(f"write_minari({dataset_id!r}): unknown metadata {unknown}; known: {list(METADATA_KEYS)}")
    if not isinstance(demos, TensorDictBase):
        raise ValueError(f"write_minari({dataset_id!r}) expects a demo TensorDict, got {type(demos).__name__}")
    if demos.batch_dims == 1 and demos.shape[0] == 0:
        raise ValueError(f"write_minari({dataset_id!r}): the demos have no rows")
    check_finite(demos, f"write_minari({dataset_id!r})")
    episodes = demos_to_episodes(demos)

    root_path = Path(root) if root is not None else _default_root()
    final = root_path / dataset_id
    check_destination(final, overwrite, lambda p: None if _is_minari_dataset(p) else "no data/metadata.json",
                      "a Minari dataset", label=f"Minari dataset {dataset_id!r}")  # fmt: skip

    env = made = None
    if env_spec_or_id is not None:
        if isinstance(env_spec_or_id, gym.Env):
            env = env_spec_or_id
        elif isinstance(env_spec_or_id, (str, EnvSpec)):
            try:
                env = made = gym.make(env_spec_or_id)
            except gym.error.Error as err:
                raise ValueError(f"write_minari({dataset_id!r}): cannot make env {env_spec_or_id!r}: {err}") from err
        else:
            raise ValueError(f"env_spec_or_id must be an env id, an EnvSpec or a gymnasium Env, got {env_spec_or_id!r}")
    try:
        first = episodes[0]
        obs_space = _space_for(
            observation_space if observation_space is not None or env is None else env.observation_space,
            first["observation"], "observation",
        )  # fmt: skip
        act_space = _space_for(
            action_space if action_space is not None or env is None else env.action_space,
            first["action"], "action",
        )  # fmt: skip
        buffers = [_minari_episode(i, ep, obs_space, act_space) for i, ep in enumerate(episodes)]

        root_path.mkdir(parents=True, exist_ok=True)
        if namespace is not None:
            with _datasets_path(root_path):
                if namespace not in list_local_namespaces():
                    create_namespace(namespace)
        final.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(final.parent)
        _check_room(episodes, final, dataset_id)
        staging = Path(tempfile.mkdtemp(prefix=temp_prefix(final.name), dir=final.parent))
        try:
            with _datasets_path(staging), warnings.catch_warnings():
                # minari warns for each metadata field left unset; a converter leaves most of them unset.
                warnings.filterwarnings("ignore", message=r"`\w+` is set to None", category=UserWarning)
                warnings.filterwarnings("ignore", message=r"env_spec is None", category=UserWarning)
                minari.create_dataset_from_buffers(
                    dataset_id, buffers, env=env, observation_space=obs_space, action_space=act_space, **metadata
                )
            replace_folder(staging / dataset_id, final)
        except Exception as err:
            full = disk_full(err)
            if full is not None:  # h5py's ValueError "Unable to synchronously create dataset (... errno = 28 ...)"
                raise disk_full_error(full, final, f"Minari dataset {dataset_id!r}") from err
            raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        if made is not None:
            made.close()
    return final
