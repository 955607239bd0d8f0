"""Chunked demonstration buffers: every transition is a chunk start, sampled uniformly.

The chunks are built once, when the buffer is made, with TorchRL's own windowing transforms
(:class:`~torchrl.envs.transforms.ActionChunkTransform` for the action chunk and its pad mask,
:class:`~torchrl.envs.transforms.CatFrames` for the observation history), applied to the whole
demo set laid out as one time axis with episode boundaries marked as ``done``. Rows are then
sampled uniformly with replacement, so a transition near the end of a long episode is as likely a
chunk start as any other, including the last ``H - 1`` steps (their chunks are padded and masked).
This is why a :class:`~torchrl.data.SliceSampler` is not used here: it samples episodes uniformly
(short episodes dominate) and drops the last ``H - 1`` starts of each episode.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import (
    LazyTensorStorage,
    OfflineToOnlineReplayBuffer,
    RandomSampler,
    ReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.envs.transforms import ActionChunkTransform, CatFrames, Transform

from postbc import keys


def episode_ends(episode: torch.Tensor) -> torch.Tensor:
    """Boolean ``[N]``: True on the last row of each episode (rows of an episode are contiguous).

    >>> episode_ends(torch.tensor([0, 0, 1, 1, 1, 2]))
    tensor([False,  True, False, False,  True,  True])
    """
    ends = torch.ones_like(episode, dtype=torch.bool)
    ends[:-1] = episode[1:] != episode[:-1]
    return ends


TRAJ_IDS = ("collector", "traj_ids")


def episode_ids(data: TensorDictBase) -> torch.Tensor:
    """One episode index per row ``[N]`` of flat step data: ``"episode"`` if present, else a TorchRL
    collector's ``("collector", "traj_ids")``, else counted from ``("next", "done")`` (a new episode starts
    after every done row), so data from a stock collector or replay buffer needs no extra column.

    >>> from tensordict import TensorDict
    >>> done = torch.tensor([[False], [True], [False], [False], [True]])
    >>> episode_ids(TensorDict({("next", "done"): done}, batch_size=[5])).tolist()
    [0, 0, 1, 1, 1]
    """
    if data.batch_dims != 1:
        raise ValueError(f"demos must be one flat TensorDict of transitions, got batch_size {tuple(data.batch_size)}")
    present = data.keys(include_nested=True)
    if keys.EPISODE in present:
        return data.get(keys.EPISODE).reshape(-1)
    if TRAJ_IDS in present:
        return data.get(TRAJ_IDS).reshape(-1)
    if (keys.NEXT, keys.DONE) in present:
        done = data.get((keys.NEXT, keys.DONE)).reshape(-1).long()  # (N,)
        return torch.cat([done.new_zeros(1), done[:-1].cumsum(0)])  # (N,) episodes counted from the done flags
    raise KeyError(f"demos need an {keys.EPISODE!r} column, {TRAJ_IDS!r} or ('next', 'done') to tell episodes "
                   f"apart; keys are {list(data.keys())}")  # fmt: skip


def _check_episodes(demos: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """(episode index per row, True on each episode's last row) of flat step data, rows contiguous per episode."""
    episode = episode_ids(demos)
    ends = episode_ends(episode)
    if torch.unique(episode).numel() != int(ends.sum()):
        raise ValueError("demos: the rows of each episode must be contiguous (an 'episode' index reappears later)")
    return episode, ends


def chunk_demos(
    demos: TensorDictBase,
    horizon: int = 1,
    *,
    obs_history: int = 1,
    action_key: NestedKey = keys.ACTION,
    obs_key: NestedKey = keys.OBSERVATION,
) -> TensorDict:
    """One training row per transition: observation (history), the action chunk and its pad mask.

    Returns a flat TensorDict ``[N]`` with ``"observation"`` ``[N, D]`` (``[N, To, D]`` when
    ``obs_history = To > 1``, oldest first, padded by repeating the episode's first observation),
    ``"action"`` ``[N, H, A]`` (actions t..t+H-1 of the same episode, padded by repeating the
    episode's last action) and ``"action_is_pad"`` ``[N, H]``, plus every other root column of
    ``demos`` (``"episode"``, ``"step_count"``, posterior annotations, ...). The ``"next"`` entries
    are dropped: behaviour cloning does not use them.

    Example:
        >>> demos = TensorDict(observation=torch.arange(5.).unsqueeze(-1), action=torch.arange(5.).unsqueeze(-1),
        ...                    episode=torch.tensor([0, 0, 0, 1, 1]), batch_size=[5])
        >>> rows = chunk_demos(demos, horizon=2, obs_history=2)
        >>> rows["action"][..., 0]
        tensor([[0., 1.],
                [1., 2.],
                [2., 2.],
                [3., 4.],
                [4., 4.]])
        >>> rows["action_is_pad"][:, 1]
        tensor([False, False,  True, False,  True])
        >>> rows["observation"][..., 0]
        tensor([[0., 0.],
                [0., 1.],
                [1., 2.],
                [3., 3.],
                [3., 4.]])
    """
    if horizon < 1 or obs_history < 1:
        raise ValueError(f"horizon and obs_history must be >= 1, got {horizon} and {obs_history}")
    episode, ends = _check_episodes(demos)
    if keys.EPISODE not in demos.keys():  # derived (traj_ids / done flags): kept as a column of the chunks
        demos = demos.copy().set(keys.EPISODE, episode)
    for key in (obs_key, action_key):
        if key not in demos.keys(include_nested=True):
            raise KeyError(f"demos have no {key!r}; keys are {list(demos.keys())}")
    n = demos.shape[0]
    action = demos.get(action_key)
    obs = demos.get(obs_key)
    if action.ndim != 2 or obs.ndim != 2:
        raise ValueError(
            f"demos must hold one step per row: {action_key!r} {tuple(action.shape)} and {obs_key!r} "
            f"{tuple(obs.shape)} should be [N, A] and [N, D]"
        )
    # One time axis holding every episode, boundaries marked as done: [1, N, ...]
    window = TensorDict(
        {
            "action": action.unsqueeze(0),
            "observation": obs.unsqueeze(0),
            ("next", "done"): ends.view(1, n, 1),
        },
        batch_size=[1, n],
    )
    chunker = ActionChunkTransform(horizon, chunk_key="_chunk", pad_key="_is_pad")
    window = chunker(window)
    out = demos.exclude("next").clone(recurse=False)
    out.set(action_key, window.get("_chunk")[0])  # (N, H, A)
    out.set(keys.ACTION_IS_PAD, window.get("_is_pad")[0])  # (N, H)
    if obs_history > 1:
        history = CatFrames(
            N=obs_history,
            dim=-1,
            in_keys=["observation"],
            out_keys=["_history"],
            padding="same",
            done_key="done",
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # the time-dim naming hint
            stacked = history(window.refine_names(None, "time")).get("_history")[0]  # (N, To*D)
        out.set(obs_key, stacked.unflatten(-1, (obs_history, obs.shape[-1])))  # (N, To, D)
    return out


def demo_buffer(
    demos: TensorDictBase,
    *,
    batch_size: int,
    horizon: int = 1,
    obs_history: int = 1,
    transform: Transform | None = None,
    seed: int | None = None,
) -> TensorDictReplayBuffer:
    """A TorchRL replay buffer over chunked demos, rows sampled uniformly with replacement.

    Args:
        demos: flat demonstrations (see :func:`postbc.data.collect_demos`), with an ``"episode"`` column.
        batch_size: rows per ``sample()``.
        horizon: action chunk length H.
        obs_history: observation history length To (``1``: a single observation ``[B, D]``).
        transform: a replay-buffer transform applied at every ``sample()``, e.g.
            :class:`postbc.transforms.PosteriorNoise` (PostBC) or ``IsotropicNoise`` (sigma-BC).
        seed: seeds the buffer's own ``torch.Generator`` (sampling is then reproducible and its state
            is part of ``buffer.state_dict()``).

    Samples hold ``"observation"`` ``[B, D]`` or ``[B, To, D]``, ``"action"`` ``[B, H, A]``,
    ``"action_is_pad"`` ``[B, H]``, ``"index"`` and the demos' other root columns. A float64
    ``"observation"`` or ``"action"`` is cast to float32 (the policies' dtype), with a warning naming it;
    demos without rows raise ``ValueError``.

    Example:
        >>> demos = TensorDict(observation=torch.randn(10, 3), action=torch.randn(10, 2),
        ...                    episode=torch.arange(10) // 4, batch_size=[10])
        >>> rb = demo_buffer(demos, batch_size=6, horizon=4, seed=0)
        >>> batch = rb.sample()
        >>> batch["action"].shape, batch["action_is_pad"].shape
        (torch.Size([6, 4, 2]), torch.Size([6, 4]))
    """
    if batch_size < 1:
        raise ValueError(f"demo_buffer: batch_size must be >= 1, got {batch_size}")
    from postbc.data.demos import check_finite

    if demos.batch_size.numel() == 0:
        raise ValueError(f"demo_buffer: the demos have no rows (batch size {tuple(demos.batch_size)})")
    wide = [k for k in (keys.OBSERVATION, keys.ACTION) if k in demos.keys() and demos.get(k).dtype == torch.float64]
    if wide:
        warnings.warn(f"demo_buffer: {', '.join(repr(k) for k in wide)} of dtype float64 cast to float32, the dtype "
                      "of postbc's policies", stacklevel=2)  # fmt: skip
        demos = demos.clone(recurse=False)
        for k in wide:
            demos.set(k, demos.get(k).float())
    check_finite(demos.select(keys.OBSERVATION, keys.ACTION, strict=False), "demo_buffer")
    rows = chunk_demos(demos, horizon, obs_history=obs_history)
    generator = None if seed is None else torch.Generator().manual_seed(seed)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(rows.shape[0]),
        sampler=RandomSampler(),
        batch_size=batch_size,
        generator=generator,
    )
    buffer.extend(rows)
    if transform is not None:
        buffer.append_transform(transform)
    return buffer


def chunk_transitions(
    trajectories: TensorDictBase, action_steps: int, *, gamma: float = 1.0, keys: Sequence[NestedKey] | None = None
) -> TensorDict:
    """Step-level episodes as chunk-level transitions, one per start step, in ExecuteChunk's layout.

    Row ``t`` executes actions ``t .. t+h'-1`` with ``h' = min(h, steps left in its episode)``: it
    holds the root entries of step ``t`` (observation, ...), the flat chunk ``"action"`` ``[h * A]``
    (padded with the episode's last action past its end), and the ``"next"`` entries of step
    ``t+h'-1`` (next observation, done, terminated, truncated, ...) with ``("next", "reward")`` the
    discounted sum ``sum_{k < h'} gamma^k r_{t+k}``, ``("next", "success")`` OR-ed over those steps
    and ``("next", "executed_steps")`` ``h'``: what :class:`~postbc.transforms.ExecuteChunk` reports
    for the same actions, so demonstrations can join online chunk data in one critic buffer (an
    offline dataset of :class:`~torchrl.data.OfflineToOnlineReplayBuffer`). Every step starts a
    chunk, not only every ``h``-th: each is a transition of the chunk-level MDP.

    Args:
        trajectories: flat step-level data ``[N]`` with an ``"episode"`` column (rows of an episode
            contiguous), ``"action"`` ``[N, A]``, ``("next", "reward")`` ``[N, 1]`` and the
            ``"next"`` entries the critic reads.
        action_steps: ``h``, actions executed per chunk.
        gamma: per-step discount inside a chunk (the ExecuteChunk env's).
        keys: the entries to keep, root (``"observation"``) or ``("next", ...)`` ones; ``"action"``,
            ``("next", "reward")`` and ``("next", "executed_steps")``, which this computes, are always kept.
            ``None`` keeps every entry (a replay buffer's ``"index"`` too: to mix the rows with collected
            batches in :func:`offline_to_online_buffer`, name the critic's keys, which those batches hold).

    Example:
        >>> steps = TensorDict({"observation": torch.arange(5.).unsqueeze(-1), "action": torch.arange(5.).unsqueeze(-1),
        ...                     "episode": torch.tensor([0, 0, 0, 1, 1]),
        ...                     ("next", "observation"): torch.arange(1., 6.).unsqueeze(-1),
        ...                     ("next", "reward"): -torch.ones(5, 1),
        ...                     ("next", "done"): torch.tensor([[False], [False], [True], [False], [True]])},
        ...                    batch_size=[5])
        >>> rows = chunk_transitions(steps, 2, gamma=0.5)
        >>> rows["action"].tolist()
        [[0.0, 1.0], [1.0, 2.0], [2.0, 2.0], [3.0, 4.0], [4.0, 4.0]]
        >>> rows["next", "reward"].flatten().tolist(), rows["next", "executed_steps"].flatten().tolist()
        ([-1.5, -1.5, -1.0, -1.5, -1.0], [2, 2, 1, 2, 1])
        >>> rows["next", "observation"].flatten().tolist(), rows["next", "done"].flatten().tolist()
        ([2.0, 3.0, 3.0, 5.0, 5.0], [False, True, True, True, True])
        >>> kept = chunk_transitions(steps, 2, keys=["observation", ("next", "done")])  # no "episode"
        >>> sorted(str(k) for k in kept.keys(True, True))
        ["('next', 'done')", "('next', 'executed_steps')", "('next', 'reward')", 'action', 'observation']
    """
    wanted = keys
    from postbc import keys  # the module of key names (the argument shadows it in here)

    if action_steps < 1:
        raise ValueError(f"chunk_transitions: action_steps must be >= 1, got {action_steps}")
    if wanted is not None:
        wanted = [k if isinstance(k, str) else (tuple(k) if len(k) > 1 else k[0]) for k in wanted]
        present = set(trajectories.keys(True)) | {(keys.NEXT, keys.EXECUTED_STEPS)}
        missing = [k for k in wanted if k not in present]
        if missing:
            raise KeyError(f"chunk_transitions: keys {missing} are not in the trajectories; they hold "
                           f"{sorted(map(str, trajectories.keys(True, True)))}")  # fmt: skip
    _, ends = _check_episodes(trajectories)
    reward_key = (keys.NEXT, keys.REWARD)
    for key in (keys.ACTION, reward_key):
        if key not in trajectories.keys(include_nested=True):
            raise KeyError(f"chunk_transitions: trajectories have no {key!r}; keys are {list(trajectories.keys(True))}")
    n = trajectories.shape[0]
    rows = torch.arange(n)
    group = torch.zeros(n, dtype=torch.int64)
    group[1:] = ends[:-1].cumsum(0)  # (N,) episode ordinal of each row
    last = torch.nonzero(ends).squeeze(-1)[group]  # (N,) last row of the row's episode
    executed = torch.clamp(last - rows + 1, max=action_steps)  # (N,) h'
    offsets = torch.arange(action_steps)
    window = torch.minimum(rows.unsqueeze(-1) + offsets, last.unsqueeze(-1))  # (N, h) rows of each chunk
    valid = offsets < executed.unsqueeze(-1)  # (N, h)
    action = trajectories.get(keys.ACTION)
    chunk = action[window]  # (N, h, A)
    reward = trajectories.get(reward_key)
    per_step = reward.reshape(n)[window] * (gamma**offsets) * valid  # (N, h)
    final = rows + executed - 1  # (N,) the chunk's last executed step
    out = trajectories.exclude(keys.NEXT).clone(recurse=False)
    out.set(keys.ACTION, chunk.flatten(-2))  # (N, h*A), time-major like flatten_chunk
    nxt = trajectories.get(keys.NEXT)[final].clone(recurse=False)
    nxt.set(keys.REWARD, per_step.sum(-1, keepdim=True).to(reward.dtype).reshape(reward.shape))
    success_key = (keys.NEXT, keys.SUCCESS)
    if success_key in trajectories.keys(include_nested=True):
        success = trajectories.get(success_key).reshape(n)[window] & valid  # (N, h)
        nxt.set(keys.SUCCESS, success.any(-1, keepdim=True))
    nxt.set(keys.EXECUTED_STEPS, executed.unsqueeze(-1))  # (N, 1) int64
    out.set(keys.NEXT, nxt)
    if wanted is None:
        return out
    computed = [keys.ACTION, reward_key, (keys.NEXT, keys.EXECUTED_STEPS)]
    return out.select(*dict.fromkeys([*wanted, *computed]))


class DemoMixReplayBuffer(OfflineToOnlineReplayBuffer):
    """TorchRL's offline-plus-online replay buffer whose online part stores the offline data's keys only.

    ``extend`` reduces each collected batch to the keys of the offline transitions (so every sample
    concatenates), raising a ``KeyError`` that names the missing keys if a batch lacks one.
    """

    def __init__(self, offline: TensorDictBase, **kwargs) -> None:
        if offline.batch_dims != 1 or offline.shape[0] == 0:
            raise ValueError(f"DemoMixReplayBuffer: offline must be a non-empty flat TensorDict, got {offline.shape}")
        dataset = ReplayBuffer(storage=LazyTensorStorage(offline.shape[0]))  # no "index" entry, unlike TD buffers
        dataset.extend(offline)
        super().__init__(dataset, **kwargs)
        self.offline_keys = list(offline.keys(include_nested=True, leaves_only=True))

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        missing = [k for k in self.offline_keys if k not in data.keys(include_nested=True, leaves_only=True)]
        if missing:
            raise KeyError(f"DemoMixReplayBuffer: the collected batch lacks the offline keys {missing}")
        return super().extend(data.select(*self.offline_keys))


def offline_to_online_buffer(
    offline: TensorDictBase, *, online_capacity: int, batch_size: int, offline_fraction: float = 0.25
) -> DemoMixReplayBuffer:
    """Fixed transitions (e.g. demos as chunk transitions) mixed into every batch of a growing online buffer.

    Every ``sample()`` draws ``round(offline_fraction * batch_size)`` rows from ``offline`` and the rest
    from the online part once it holds data (:class:`~torchrl.data.OfflineToOnlineReplayBuffer`);
    ``extend`` keeps only ``offline``'s keys of the online data (:class:`DemoMixReplayBuffer`).

    Example:
        >>> rows = TensorDict(observation=torch.randn(10, 3), action=torch.randn(10, 2), batch_size=[10])
        >>> rb = offline_to_online_buffer(rows, online_capacity=100, batch_size=8, offline_fraction=0.25)
        >>> _ = rb.extend(TensorDict(observation=torch.ones(4, 3), action=torch.ones(4, 2), extra=torch.ones(4),
        ...                          batch_size=[4]))
        >>> int((rb.sample()["observation"] == 1).all(-1).sum())  # 6 online rows, 2 offline
        6
    """
    return DemoMixReplayBuffer(offline, online_capacity=online_capacity, offline_fraction=offline_fraction,
                               batch_size=batch_size)  # fmt: skip
