"""The off-policy loops' replay data: :func:`make_replay_buffer`, a uniform ``TensorDictReplayBuffer`` with its own
seeded generator (DSRL's, and Best-of-N's when the caller passes none), and :func:`discounted_returns`, the Monte
Carlo returns of collected chunk transitions (what :meth:`~postbc.train.finetune_dsrl.DSRLFinetuner._mc_prefit`
regresses the action critics on)."""

from __future__ import annotations

import torch
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer


def make_replay_buffer(
    size: int, batch_size: int, *, seed: int | None = 0, device: torch.device | str | None = None
) -> TensorDictReplayBuffer:
    """Uniform ``TensorDictReplayBuffer`` of ``size`` transitions with its own seeded generator.

    ``seed=None``: no generator of its own (the sampler draws from torch's global one; what
    ``TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch_size)`` does).
    ``device``: where the storage lives (``LazyTensorStorage(device=...)``; what is extended is moved there,
    samples come from there); ``None``: the CPU. The sampler's generator draws the indices on the CPU either way.

    >>> rb = make_replay_buffer(10, 4, device="cpu")
    >>> rb.storage.device, rb.batch_size
    (device(type='cpu'), 4)
    """
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(int(size)) if device is None else LazyTensorStorage(int(size), device=device),
        sampler=RandomSampler(),
        batch_size=int(batch_size),
        generator=None if seed is None else torch.Generator().manual_seed(int(seed)),
    )


def discounted_returns(
    reward: torch.Tensor, steps: torch.Tensor, done: torch.Tensor, gamma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Monte Carlo returns of consecutive chunk transitions of one env: ``G_t = r_t + gamma^{h_t} (1 - d_t) G_{t+1}``.

    ``reward``, ``steps`` (executed base steps ``h_t``) and ``done`` are ``[T]`` in the order collected.
    Returns ``(G, complete)`` ``[T]``: ``complete`` marks the rows whose episode ended inside the data
    (the rows after the last ``done`` have no full return). A cut that bootstraps (truncation without
    termination) ends the sum too, so its return misses the tail beyond the cut.

    Example:
        >>> r, h, d = torch.tensor([-1.0, -1.0, 0.0, -1.0]), torch.ones(4), torch.tensor([0, 0, 1, 0]).bool()
        >>> discounted_returns(r, h, d, 0.5)
        (tensor([-1.5000, -1.0000,  0.0000, -1.0000]), tensor([ True,  True,  True, False]))
    """
    returns = torch.zeros_like(reward)
    complete = torch.zeros_like(done, dtype=torch.bool)
    running, ended = torch.zeros((), dtype=reward.dtype, device=reward.device), False
    for t in range(reward.shape[0] - 1, -1, -1):
        if bool(done[t]):
            running, ended = torch.zeros((), dtype=reward.dtype, device=reward.device), True
        running = reward[t] + gamma ** float(steps[t]) * running
        returns[t], complete[t] = running, ended
    return returns, complete
