"""Generative predictive control: an action-conditioned world model that ranks (RANK) or refines (OPT) chunks.

GPC (Qi et al. 2025, "Strengthening Generative Robot Policies through Predictive World Modeling") keeps
the GBC policy as a proposal generator and adds a world model trained on the demos *plus
random-exploration rollouts*. At a decision it either samples N chunks and executes the one whose
predicted future scores best (GPC-RANK), or refines a warm-start chunk by gradient steps through the
deterministic world model (GPC-OPT); the paper reports that a world model trained without the
exploration data ranks much worse (its dynamics only cover the expert's states).

Here, for low-dimensional states:

* :class:`ChunkWorldModel`: one-step dynamics ``s' = s + f(s, a)`` with a reward head and a *failure* head
  (the probability that the step ends the episode without success, e.g. a collision), rolled over the
  executed part of a chunk (:meth:`ChunkWorldModel.rollout`); trained by :func:`fit_world_model` on
  transitions (:func:`exploration_transitions` collects the exploration part).
* :class:`WorldModelScore`: ``Q(s, a_{:h})`` = the predicted discounted reward of the chunk, minus
  ``failure_cost`` times the predicted probability of failing within it; a TensorDict module with the
  critic interface of :class:`~postbc.modules.best_of_n.BestOfNActor`, so **GPC-RANK is
  ``BestOfNActor(policy, WorldModelScore(model, action_dim=A), N)``**.
* :class:`WorldModelOptActor`: GPC-OPT, ``steps`` Adam steps of gradient ascent on the score w.r.t. the
  executed actions of the proposal, kept inside the action box; ``steps = 0`` is the proposal itself, bit
  for bit. Its proposal can be the policy (OPT) or a RANK actor's chosen chunk (RANK + OPT).

Anything with the same ``rollout(observation [*B, D], actions [*B, h, A]) -> (states, rewards, failure)``
can stand in for the learned model (e.g. the true simulator, :class:`postbc.envs.fork.ChunkModel`).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules import DiffusionPolicy
    >>> from postbc.modules.best_of_n import BestOfNActor
    >>> model = ChunkWorldModel(3, 2, hidden=16, num_layers=1)
    >>> data = TensorDict({"observation": torch.randn(64, 3), "action": torch.rand(64, 2) * 2 - 1,
    ...     "next": {"observation": torch.randn(64, 3), "reward": torch.zeros(64, 1),
    ...              "terminated": torch.zeros(64, 1, dtype=torch.bool)}}, batch_size=[64])
    >>> stats = fit_world_model(model, data, steps=5, batch_size=16, progress=False)
    >>> policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1)
    >>> rank = BestOfNActor(policy, WorldModelScore(model, action_dim=2), num_samples=8, action_steps=2)
    >>> opt = WorldModelOptActor(rank.chunk_policy(), WorldModelScore(model, action_dim=2), steps=3,
    ...                          action_steps=2, low=-1.0, high=1.0)
    >>> opt(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["action"].shape
    torch.Size([5, 4, 2])
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as nnf
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, AdditiveGaussianModule
from tqdm.auto import tqdm

from postbc import keys


class ChunkWorldModel(nn.Module):
    """Deterministic one-step dynamics with reward and failure heads, rolled over an action chunk.

    ``(s, a) -> (s + delta_scale * f_s, r, sigmoid(f_fail))`` from one MLP on the normalized state and
    action (normalization statistics set by :func:`fit_world_model` from its data).

    Args:
        obs_dim: the state size.
        action_dim: the action size.
        hidden: the MLP's width (SiLU activations).
        num_layers: the MLP's depth.

    Example:
        >>> model = ChunkWorldModel(3, 2, hidden=16, num_layers=1)
        >>> states, rewards, failure = model.rollout(torch.zeros(5, 3), torch.zeros(5, 4, 2))
        >>> states.shape, rewards.shape, failure.shape
        (torch.Size([5, 4, 3]), torch.Size([5, 4]), torch.Size([5, 4]))
    """

    def __init__(self, obs_dim: int, action_dim: int, *, hidden: int = 256, num_layers: int = 3) -> None:
        super().__init__()
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.net = MLP(in_features=obs_dim + action_dim, out_features=obs_dim + 2, num_cells=[hidden] * num_layers,
                       activation_class=nn.SiLU)  # fmt: skip
        for name, size in (("obs_loc", obs_dim), ("action_loc", action_dim)):
            self.register_buffer(name, torch.zeros(size))
        for name, size in (("obs_scale", obs_dim), ("action_scale", action_dim), ("delta_scale", obs_dim)):
            self.register_buffer(name, torch.ones(size))

    @torch.no_grad()
    def set_normalization(self, observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor):
        """Per-dimension location / scale of states, actions and one-step state changes ``[N, *]``."""
        delta = next_observation - observation  # (N, D)
        self.obs_loc.copy_(observation.mean(0))
        self.obs_scale.copy_(observation.std(0).clamp_min(1e-3))
        self.action_loc.copy_(action.mean(0))
        self.action_scale.copy_(action.std(0).clamp_min(1e-3))
        self.delta_scale.copy_(delta.std(0).clamp_min(1e-4))

    def heads(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Raw outputs ``(normalized delta [*B, D], reward [*B], failure logit [*B])`` of one step."""
        x = torch.cat([(observation - self.obs_loc) / self.obs_scale, (action - self.action_loc) / self.action_scale],
                      -1)  # (*B, D + A) fmt: skip
        out = self.net(x)  # (*B, D + 2)
        return out[..., : self.obs_dim], out[..., self.obs_dim], out[..., self.obs_dim + 1]

    def step(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(next state [*B, D], reward [*B], failure probability [*B])`` of one step."""
        delta, reward, fail_logit = self.heads(observation, action)
        return observation + delta * self.delta_scale, reward, torch.sigmoid(fail_logit)

    def rollout(
        self, observation: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The chunk ``actions`` ``[*B, h, A]`` from ``observation`` ``[*B, D]``.

        Returns the predicted states after each action ``[*B, h, D]``, rewards ``[*B, h]`` and failure
        probabilities ``[*B, h]``. Differentiable in ``actions`` (GPC-OPT steps through it).
        """
        states, rewards, failures = [], [], []
        s = observation
        for k in range(actions.shape[-2]):
            s, r, f = self.step(s, actions[..., k, :])
            states.append(s)
            rewards.append(r)
            failures.append(f)
        return torch.stack(states, -2), torch.stack(rewards, -1), torch.stack(failures, -1)


def _failure_labels(data: TensorDictBase) -> torch.Tensor:
    """1 where a step ends the episode without success (terminated and not ``("next", "success")``) ``[N]``."""
    nxt = data.get(keys.NEXT)
    terminated = nxt.get(keys.TERMINATED).reshape(-1).bool()
    success = nxt.get(keys.SUCCESS, None)
    success = torch.zeros_like(terminated) if success is None else success.reshape(-1).bool()
    return (terminated & ~success).float()


def fit_world_model(
    model: ChunkWorldModel,
    data: TensorDictBase,
    *,
    steps: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, float]:
    """Fit ``model`` on one-step transitions: MSE of the normalized state change and the reward, BCE of failure.

    ``data`` ``[N]``: "observation", "action" (one base action ``[A]``), ``("next", "observation")``,
    ``("next", "reward")``, ``("next", "terminated")`` and, if present, ``("next", "success")`` (a
    terminated step without success is a failure). Batches come from a TorchRL replay buffer with its own
    seeded generator. Returns the last batch's losses.
    """
    for key in (keys.OBSERVATION, keys.ACTION, (keys.NEXT, keys.OBSERVATION), (keys.NEXT, keys.REWARD),
                (keys.NEXT, keys.TERMINATED)):  # fmt: skip
        if key not in data.keys(include_nested=True):
            raise KeyError(f"fit_world_model: the transitions have no {key!r} entry (keys: {list(data.keys(True))})")
    obs, action = data.get(keys.OBSERVATION), data.get(keys.ACTION)
    next_obs = data.get((keys.NEXT, keys.OBSERVATION))
    if obs.shape[-1] != model.obs_dim or action.shape[-1] != model.action_dim:
        raise ValueError(
            f"fit_world_model: observation {tuple(obs.shape)} / action {tuple(action.shape)} do not match the "
            f"model's obs_dim={model.obs_dim}, action_dim={model.action_dim}"
        )
    model.set_normalization(obs, action, next_obs)
    rows = TensorDict(
        {"obs": obs, "action": action, "next_obs": next_obs, "reward": data.get((keys.NEXT, keys.REWARD)).reshape(-1),
         "failure": _failure_labels(data)}, batch_size=[obs.shape[0]],
    )  # fmt: skip
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(rows.shape[0]), sampler=RandomSampler(),
                                    batch_size=batch_size, generator=torch.Generator().manual_seed(seed))  # fmt: skip
    buffer.extend(rows)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    stats: dict[str, float] = {}
    model.train()
    for _ in tqdm(range(int(steps)), desc="world model", disable=not progress, leave=False):
        batch = buffer.sample()
        delta, reward, fail_logit = model.heads(batch["obs"], batch["action"])
        target = (batch["next_obs"] - batch["obs"]) / model.delta_scale  # (B, D) normalized change
        losses = {
            "loss_dynamics": nnf.mse_loss(delta, target),
            "loss_reward": nnf.mse_loss(reward, batch["reward"]),
            "loss_failure": nnf.binary_cross_entropy_with_logits(fail_logit, batch["failure"]),
        }
        optimizer.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        optimizer.step()
        stats = {k: float(v.detach()) for k, v in losses.items()}
    model.eval()
    return stats


def exploration_transitions(env, actor, num_episodes: int, *, noise_std: float, seed: int = 0,
                            max_steps: int = 10_000) -> TensorDictBase:  # fmt: skip
    """One-step transitions ``[N]`` of ``num_episodes`` rollouts of ``actor`` with Gaussian action noise.

    GPC's "random exploration" data: the actor (a one-action-per-step policy, e.g. a
    :class:`~postbc.modules.ChunkQueueActor` over the pretrained policy) perturbed by TorchRL's
    ``AdditiveGaussianModule`` (std ``noise_std``, clipped to ``env.action_spec``), so the rollouts visit
    the states around the policy's own, failures included.
    """
    noisy = TensorDictSequential(actor, AdditiveGaussianModule(env.action_spec, sigma_init=noise_std,
                                                               sigma_end=noise_std, safe=True))  # fmt: skip
    env.set_seed(seed)
    episodes = []
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for _ in range(int(num_episodes)):
            episodes.append(env.rollout(max_steps, noisy, break_when_any_done=True))
    keep = [keys.OBSERVATION, keys.ACTION, (keys.NEXT, keys.OBSERVATION), (keys.NEXT, keys.REWARD),
            (keys.NEXT, keys.TERMINATED), (keys.NEXT, keys.SUCCESS)]  # fmt: skip
    return torch.cat([ep.select(*keep, strict=False) for ep in episodes], 0)  # (N,)


class WorldModelScore(TensorDictModuleBase):
    """``Q(s, a_{:h})`` of a world model: predicted discounted reward minus ``failure_cost`` x P(failure).

    ``score = sum_k gamma^k alive_k r_k - failure_cost (1 - alive_h)`` with ``alive_0 = 1`` and
    ``alive_{k+1} = alive_k (1 - p_k)``, ``p_k`` the predicted failure probability of step ``k``.

    Args:
        model: a :class:`ChunkWorldModel` or anything with its ``rollout``.
        action_dim: ``A`` (the flat action ``[*S, h*A]`` is unflattened to ``[*S, h, A]``).
        gamma: per-step discount of the predicted rewards.
        failure_cost: weight of the predicted failure probability.
        observation_key: the observation read (default "observation"; :class:`BestOfNActor`'s critic
            interface).
        action_key: the flat candidate chunk read (default "action").
        qvalue_key: where the score is written (default "state_action_value").

    Keys read: ``observation_key`` ``[*S, D]``, ``action_key`` ``[*S, h*A]``. Keys written: ``qvalue_key`` ``[*S, 1]``.
    """

    def __init__(self, model, *, action_dim: int, gamma: float = 1.0, failure_cost: float = 1.0,
                 observation_key: NestedKey = keys.OBSERVATION, action_key: NestedKey = keys.ACTION,
                 qvalue_key: NestedKey = "state_action_value") -> None:  # fmt: skip
        super().__init__()
        self.model, self.action_dim = model, int(action_dim)
        self.gamma, self.failure_cost = float(gamma), float(failure_cost)
        self.observation_key, self.action_key, self.qvalue_key = observation_key, action_key, qvalue_key
        self.in_keys, self.out_keys = [observation_key, action_key], [qvalue_key]

    def score(self, observation: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The score ``[*S]`` of chunks ``actions`` ``[*S, h, A]`` from ``observation`` ``[*S, D]``."""
        _, rewards, failure = self.model.rollout(observation, actions)  # (*S, h) each
        alive = torch.cumprod(torch.cat([torch.ones_like(failure[..., :1]), 1 - failure], -1), -1)  # (*S, h + 1)
        discount = self.gamma ** torch.arange(rewards.shape[-1], dtype=rewards.dtype, device=rewards.device)
        return (discount * alive[..., :-1] * rewards).sum(-1) - self.failure_cost * (1 - alive[..., -1])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat = tensordict.get(self.action_key)
        actions = flat.unflatten(-1, (-1, self.action_dim))  # (*S, h, A)
        return tensordict.set(self.qvalue_key, self.score(tensordict.get(self.observation_key), actions).unsqueeze(-1))


class WorldModelOptActor(TensorDictModuleBase):
    """GPC-OPT: refine the proposal's executed actions by gradient ascent on a world-model score.

    The proposal (``proposal(td)`` writes a chunk ``[*B, H, A]`` under ``action_key``: a GBC policy, or
    :meth:`BestOfNActor.chunk_policy` for RANK + OPT) is the warm start; its first ``action_steps`` actions
    take ``steps`` Adam steps (learning rate ``lr``) on ``-score``, each followed by a clamp to
    ``[low, high]``; the rest of the chunk is kept. ``steps = 0`` returns the proposal unchanged.

    Args:
        proposal: module writing the chunk ``[*B, H, A]`` (env units).
        score: a :class:`WorldModelScore` (its ``score(observation, actions)``).
        steps: gradient steps.
        lr: the Adam learning rate.
        action_steps: ``h``, the refined (executed) actions.
        low: the action box's lower end (a float or an ``[A]`` tensor; default -1).
        high: the action box's upper end (a float or an ``[A]`` tensor; default 1).
        observation_key: the observation read (default "observation").
        action_key: where the refined chunk is written (default "action").

    Keys written: ``action_key`` (the refined chunk) and ``"gpc_score"`` ``[*B, 1]`` (its score).
    """

    def __init__(self, proposal, score: WorldModelScore, *, steps: int, lr: float = 0.05, action_steps: int,
                 low: Any = -1.0, high: Any = 1.0, observation_key: NestedKey = keys.OBSERVATION,
                 action_key: NestedKey = keys.ACTION) -> None:  # fmt: skip
        super().__init__()
        if steps < 0 or action_steps < 1:
            raise ValueError(f"WorldModelOptActor: need steps >= 0 and action_steps >= 1, got {steps}, {action_steps}")
        self.proposal, self.scorer = proposal, score
        self.steps, self.lr, self.action_steps = int(steps), float(lr), int(action_steps)
        self.low, self.high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys = list(dict.fromkeys([observation_key, *getattr(proposal, "in_keys", [])]))
        self.out_keys = [action_key, "gpc_score"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            out = self.proposal(tensordict)
        if self.steps == 0:
            return out
        chunk = out.get(self.action_key)  # (*B, H, A)
        obs = out.get(self.observation_key)
        low, high = self.low.to(chunk), self.high.to(chunk)
        head = chunk[..., : self.action_steps, :].detach().clone().requires_grad_(True)  # (*B, h, A)
        optimizer = torch.optim.Adam([head], lr=self.lr)
        for _ in range(self.steps):
            with torch.enable_grad():  # the gradient w.r.t. the actions only: the model's parameters get none
                (grad,) = torch.autograd.grad(-self.scorer.score(obs, head).sum(), [head])
            head.grad = grad
            optimizer.step()
            with torch.no_grad():
                head.clamp_(low, high)
        with torch.no_grad():
            refined = torch.cat([head.detach(), chunk[..., self.action_steps :, :]], -2)  # (*B, H, A)
            out.set("gpc_score", self.scorer.score(obs, refined[..., : self.action_steps, :]).unsqueeze(-1))
        return out.set(self.action_key, refined)

    def extra_repr(self) -> str:
        return f"steps={self.steps}, lr={self.lr}, action_steps={self.action_steps}"


__all__ = ["ChunkWorldModel", "WorldModelOptActor", "WorldModelScore", "exploration_transitions", "fit_world_model"]
