"""Temporal ensembling (ACT): query a chunk policy every step and average its overlapping predictions.

A chunk policy queried at every step has, at step ``t``, up to ``H`` predictions of the action to take
now: the chunk sampled ``j`` steps ago predicts it at index ``j`` (``j = 0 .. min(t, H - 1)``).
Action Chunking with Transformers (Zhao et al. 2023, section 3.3) executes their weighted mean with
exponential weights ``w_i = exp(-m i)``, ``i = 0`` the oldest prediction: ``m > 0`` trusts older
chunks (smoother), ``m = 0`` is the plain mean, ``m < 0`` trusts the newest one. Normalised over the
predictions that exist, this is ``w_j ~ exp(m j)`` with ``j`` the prediction's age, which is what
:class:`TemporalEnsembleActor` computes.

The actor keeps its state in the tensordict (as TorchRL's ``MultiStepActorWrapper`` does), so rollouts
and collectors carry it from step to step and an episode start (``is_init`` from an
:class:`~torchrl.envs.InitTracker`) clears it; it runs on unbatched and batched envs alike. It needs
nothing from the policy but its ``"action"`` chunk ``[*B, H, A]``, so it serves every GBC family.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from postbc import keys


class TemporalEnsembleActor(TensorDictModuleBase):
    """Wrap a chunk policy: one action per env step, the age-weighted mean of the last ``H`` chunks' predictions.

    Args:
        policy: a TensorDictModule writing ``"action"`` ``[*B, H, A]`` (any postbc policy).
        horizon: the policy's chunk length ``H`` (how many past chunks overlap the present step).
        m: ACT's weight exponent (``w_i = exp(-m i)``, ``i = 0`` the oldest prediction; ACT uses 0.01).
        action_key: the policy's (and the env's) action key.
        history_key: where the past chunks ``[*B, H, H, A]`` (newest first) are kept between steps.
        age_key: where the number of steps since the episode started (int64 ``[*B, 1]``) is kept.

    The env needs an :class:`~torchrl.envs.InitTracker` (``"is_init"``) so that a new episode drops the
    previous one's chunks; without it, the first call starts the history and it is never cleared.

    Example:
        >>> from torchrl.envs import GymEnv, InitTracker, TransformedEnv
        >>> from postbc.modules import DiffusionPolicy
        >>> policy = DiffusionPolicy(3, 1, horizon=4, width=16, num_blocks=1, num_inference_steps=2)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
        >>> actor = TemporalEnsembleActor(policy, horizon=4, m=0.01)
        >>> rollout = env.rollout(6, actor)
        >>> rollout["action"].shape, rollout["te_age"][-1].item()   # one action per step; 6 chunks seen
        (torch.Size([6, 1]), 6)
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        horizon: int,
        m: float = 0.01,
        *,
        action_key: NestedKey = keys.ACTION,
        history_key: NestedKey = "te_history",
        age_key: NestedKey = "te_age",
    ) -> None:
        super().__init__()
        if horizon < 1:
            raise ValueError(f"TemporalEnsembleActor: horizon must be >= 1, got {horizon}")
        if not math.isfinite(m):
            raise ValueError(f"TemporalEnsembleActor: m must be finite, got {m}")
        self.policy, self.horizon, self.m = policy, int(horizon), float(m)
        self.action_key, self.history_key, self.age_key = action_key, history_key, age_key
        self.in_keys = [*policy.in_keys, "is_init", history_key, age_key]
        self.out_keys = [action_key, history_key, age_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not tensordict.batch_dims:  # an unbatched env: run as a batch of one
            return tensordict.update(self.forward(tensordict.unsqueeze(0)).squeeze(0))
        chunk = self.policy(tensordict.copy()).get(self.action_key)  # (*B, H, A)
        if chunk.shape[-2] != self.horizon:
            raise ValueError(
                f"TemporalEnsembleActor: {self.action_key!r} has shape {tuple(chunk.shape)}, expected a chunk "
                f"[*B, {self.horizon}, A] (horizon={self.horizon})"
            )
        batch, h = tensordict.batch_size, self.horizon
        history = tensordict.get(self.history_key, None)
        age = tensordict.get(self.age_key, None)
        if history is None or age is None:
            history = chunk.new_zeros((*batch, h, *chunk.shape[-2:]))  # (*B, H, H, A)
            age = torch.zeros((*batch, 1), dtype=torch.int64, device=chunk.device)
        start = tensordict.get("is_init", None)
        if start is not None:  # a new episode: age 0, so the last one's chunks are masked out below
            age = age * ~start.reshape(*batch, 1)  # (*B, 1)
        history = torch.cat([chunk.unsqueeze(-3), history[..., :-1, :, :]], dim=-3)  # (*B, H, H, A), newest first
        age = age + 1
        lag = torch.arange(h, device=chunk.device)  # j: the chunk sampled j steps ago
        predictions = history[..., lag, lag, :]  # (*B, H, A): chunk j's action for the present step
        exists = lag < age  # (*B, H): chunks sampled in this episode
        logits = (self.m * lag.to(chunk.dtype)).expand(exists.shape).masked_fill(~exists, -torch.inf)  # (*B, H)
        weights = torch.softmax(logits, dim=-1)  # w_j ~ exp(m j) over the chunks that exist, stable for any m
        action = (weights.unsqueeze(-1) * predictions).sum(-2)  # (*B, A)
        tensordict.set(self.action_key, action)
        tensordict.set(self.history_key, history)
        return tensordict.set(self.age_key, age)
