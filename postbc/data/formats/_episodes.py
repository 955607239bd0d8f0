"""Episodes <-> postbc demos: the one conversion every file format goes through.

A format reader turns its file into a list of episodes, each a mapping of arrays with one row per
step ``t = 0..T-1``:

==================  ===========  ==========================================================
key                 shape        meaning
==================  ===========  ==========================================================
observation         [T, D]       the state at ``t``
next_observation    [T, D]       the state at ``t + 1``
action              [T, A]       the action taken at ``t``
reward              [T]          the reward of that step (optional, default 0)
terminated          [T]          the step ended the episode by the task (optional, default
                                 False)
truncated           [T]          the step ended it by a time limit (optional, default False)
success             [T]          the task was solved after the step (optional; only where
                                 the format records it)
==================  ===========  ==========================================================

:func:`episodes_to_demos` stacks them into the flat demo TensorDict that the rest of postbc reads
(:func:`postbc.data.collect_demos`'s layout), and :func:`demos_to_episodes` splits one back, so a
writer and a reader meet in the middle and a round trip is exact for every key above.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from postbc import keys
from postbc.data.demos import DemoFileError, check_finite

DEMO_KEYS = (  # the demo keys every reader returns and every writer keeps (success: where the format has it)
    "observation", ("next", "observation"), "action", ("next", "reward"), ("next", "terminated"),
    ("next", "truncated"), ("next", "done"), ("next", "success"), "episode", "step_count",
)  # fmt: skip
STEP_KEYS = ("observation", "next_observation", "action", "reward", "terminated", "truncated", "success")
REQUIRED = ("observation", "next_observation", "action")
_FLAGS = ("terminated", "truncated", "success")


def _as_array(value: Any, key: str, where: str) -> np.ndarray:
    array = value.numpy() if torch.is_tensor(value) else np.asarray(value)
    if array.dtype == object or not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_):
        raise DemoFileError(f"{where}: {key!r} has dtype {array.dtype}, expected numbers or booleans")
    return array


def episodes_to_demos(episodes: Sequence[Mapping[str, Any]], *, source: str = "episodes") -> TensorDict:
    """Stack episodes (see the module docstring) into one flat postbc demo TensorDict ``[N]``.

    Observations, actions and rewards become float32 (a float64 file loses the digits float32 cannot
    hold); flags become bool. ``("next", "done")`` is ``terminated | truncated``; the root flags are
    False (each row is a step inside its episode, as in a TorchRL rollout). ``"episode"`` numbers the
    episodes 0..E-1 in the order given and ``"step_count"`` counts steps from 0.

    Args:
        episodes: one mapping per episode.
        source: names the file (or dataset) in error messages.

    Raises:
        DemoFileError: no episodes, an empty episode, a missing required key, a non-numeric array,
            a length or width that differs from the rest (named: episode, key, shape), or a NaN/inf.

    Example:
        >>> ep = {"observation": np.zeros((3, 2)), "next_observation": np.ones((3, 2)),
        ...       "action": np.zeros((3, 1)), "terminated": [False, False, True]}
        >>> demos = episodes_to_demos([ep, ep])
        >>> demos.shape, demos["episode"].tolist(), demos["step_count"][:3, 0].tolist()
        (torch.Size([6]), [0, 0, 0, 1, 1, 1], [0, 1, 2])
        >>> demos["next", "done"][:3, 0].tolist()
        [False, False, True]
        >>> episodes_to_demos([ep, {**ep, "action": np.zeros((2, 1))}], source="demo.hdf5")
        Traceback (most recent call last):
        ...
        postbc.data.demos.DemoFileError: demo.hdf5, episode 1: 'action' has 2 rows, 'observation' has 3
    """
    if len(episodes) == 0:
        raise DemoFileError(f"{source}: no episodes")
    widths: dict[str, tuple[int, ...]] = {}
    parts: dict[str, list[np.ndarray]] = {k: [] for k in STEP_KEYS}
    present = {k for k in STEP_KEYS if k in episodes[0]}
    for i, episode in enumerate(episodes):
        where = f"{source}, episode {i}"
        missing = [k for k in REQUIRED if k not in episode]
        if missing:
            raise DemoFileError(f"{where}: missing {missing} (has {sorted(episode)})")
        if {k for k in STEP_KEYS if k in episode} != present:
            raise DemoFileError(
                f"{where}: has keys {sorted(k for k in STEP_KEYS if k in episode)}, episode 0 has {sorted(present)}"
            )
        steps = _as_array(episode["observation"], "observation", where).shape[0]
        if steps == 0:
            raise DemoFileError(f"{where}: no steps")
        for key in STEP_KEYS:
            if key not in episode:
                continue
            array = _as_array(episode[key], key, where)
            if array.shape[0] != steps:
                raise DemoFileError(f"{where}: {key!r} has {array.shape[0]} rows, 'observation' has {steps}")
            if key in ("reward", *_FLAGS):
                array = array.reshape(steps)  # (T,) from (T,) or (T, 1)
            elif array.ndim != 2:
                raise DemoFileError(f"{where}: {key!r} has shape {tuple(array.shape)}, expected [T, width]")
            width = tuple(array.shape[1:])
            if widths.setdefault(key, width) != width:
                raise DemoFileError(f"{where}: {key!r} has width {width}, earlier episodes {widths[key]}")
            parts[key].append(array)
    if widths["observation"] != widths["next_observation"]:
        raise DemoFileError(
            f"{source}: 'observation' has width {widths['observation']}, "
            f"'next_observation' {widths['next_observation']}"
        )
    lengths = [p.shape[0] for p in parts["observation"]]
    n = sum(lengths)

    def cat(key: str, dtype: torch.dtype) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(np.concatenate(parts[key], 0))).to(dtype)

    def flag(key: str) -> torch.Tensor:
        return cat(key, torch.bool).unsqueeze(-1) if key in present else torch.zeros(n, 1, dtype=torch.bool)

    terminated, truncated = flag("terminated"), flag("truncated")
    reward = cat("reward", torch.float32).unsqueeze(-1) if "reward" in present else torch.zeros(n, 1)
    false = torch.zeros(n, 1, dtype=torch.bool)
    nxt = {keys.OBSERVATION: cat("next_observation", torch.float32), keys.REWARD: reward,
           keys.TERMINATED: terminated, keys.TRUNCATED: truncated, keys.DONE: terminated | truncated}  # fmt: skip
    if "success" in present:
        nxt[keys.SUCCESS] = flag("success")
    demos = TensorDict(
        {
            keys.OBSERVATION: cat("observation", torch.float32),
            keys.ACTION: cat("action", torch.float32),
            keys.DONE: false,
            keys.TERMINATED: false.clone(),
            keys.TRUNCATED: false.clone(),
            keys.EPISODE: torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths)),
            keys.STEP_COUNT: torch.cat([torch.arange(t) for t in lengths]).unsqueeze(-1),
            keys.NEXT: nxt,
        },
        batch_size=[n],
    )
    try:
        check_finite(demos, source)
    except ValueError as err:
        raise DemoFileError(str(err)) from err
    return demos


def demos_to_episodes(demos: TensorDictBase) -> list[dict[str, np.ndarray]]:
    """Split a flat demo TensorDict into episodes (the inverse of :func:`episodes_to_demos`).

    Each episode holds ``observation``, ``next_observation``, ``action``, ``reward`` ``[T]``,
    ``terminated``, ``truncated`` ``[T]`` and, if the demos have ``("next", "success")``, ``success``.

    Raises:
        ValueError: the demos are not flat, lack a key, or an episode's rows are not contiguous.

    Example:
        >>> ep = {"observation": np.zeros((2, 3)), "next_observation": np.ones((2, 3)), "action": np.zeros((2, 1))}
        >>> back = demos_to_episodes(episodes_to_demos([ep, ep]))
        >>> len(back), back[1]["next_observation"].shape, back[0]["terminated"].tolist()
        (2, (2, 3), [False, False])
    """
    if demos.batch_dims != 1:
        raise ValueError(f"demos must be one flat TensorDict [N], got batch size {tuple(demos.batch_size)}")
    need = [keys.OBSERVATION, keys.ACTION, keys.EPISODE, (keys.NEXT, keys.OBSERVATION)]
    missing = [k for k in need if k not in demos.keys(include_nested=True)]
    if missing:
        raise ValueError(f"demos lack {missing}")
    if demos.shape[0] == 0:
        raise ValueError("demos have no rows")
    episode = demos.get(keys.EPISODE).reshape(-1)
    starts = torch.cat([torch.tensor([True]), episode[1:] != episode[:-1]]).nonzero().reshape(-1)
    if torch.unique(episode).numel() != starts.numel():
        raise ValueError("demos: the rows of an episode are not contiguous (sort them by episode first)")
    bounds = [*starts.tolist(), demos.shape[0]]

    def column(key, default=None) -> np.ndarray | None:
        if key not in demos.keys(include_nested=True):
            return default
        return demos.get(key).detach().cpu().numpy()

    n = demos.shape[0]
    zeros_flag = np.zeros((n, 1), dtype=bool)
    cols = {
        "observation": column(keys.OBSERVATION),
        "next_observation": column((keys.NEXT, keys.OBSERVATION)),
        "action": column(keys.ACTION),
        "reward": column((keys.NEXT, keys.REWARD), np.zeros((n, 1), dtype=np.float32)).reshape(n),
        "terminated": column((keys.NEXT, keys.TERMINATED), zeros_flag).reshape(n),
        "truncated": column((keys.NEXT, keys.TRUNCATED), zeros_flag).reshape(n),
    }
    success = column((keys.NEXT, keys.SUCCESS))
    if success is not None:
        cols["success"] = success.reshape(n, -1).any(-1)
    return [{k: v[a:b] for k, v in cols.items()} for a, b in zip(bounds[:-1], bounds[1:])]
