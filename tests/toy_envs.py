"""Tiny hand-built envs for unit tests: every reward, success and done is known in advance."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from postbc.envs.bandit import ContextualBandit


class CountingEnv(EnvBase):
    """obs = t; reward = the action's first entry; success at t == success_at; terminated at t == terminate_at."""

    def __init__(self, *, success_at: int = 1000, terminate_at: int = 1000, action_dim: int = 1):
        super().__init__(batch_size=torch.Size([]))
        self.success_at, self.terminate_at = success_at, terminate_at
        self.observation_spec = Composite(
            observation=Unbounded(shape=(1,)), success=Unbounded(shape=(1,), dtype=torch.bool)
        )
        self.action_spec = Bounded(-10.0, 10.0, shape=(action_dim,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0

    def _reset(self, tensordict=None):
        self.t = 0
        return TensorDict(
            observation=torch.zeros(1),
            success=torch.zeros(1, dtype=torch.bool),
            done=torch.zeros(1, dtype=torch.bool),
            terminated=torch.zeros(1, dtype=torch.bool),
        )

    def _step(self, tensordict):
        self.t += 1
        term = torch.tensor([self.t >= self.terminate_at])
        return TensorDict(
            observation=torch.tensor([float(self.t)]),
            reward=tensordict["action"][:1].clone(),
            success=torch.tensor([self.t == self.success_at]),
            done=term.clone(),
            terminated=term,
        )

    def _set_seed(self, seed):
        return seed


class CoinEnv(CountingEnv):
    """Episodes of ``length`` steps; success (and termination) when the action's first entry is > 0."""

    def __init__(self, length: int = 3):
        super().__init__(terminate_at=length)

    def _step(self, tensordict):
        out = super()._step(tensordict)
        win = tensordict["action"][:1] > 0
        out["success"] = win
        out["terminated"] = out["terminated"] | win
        out["done"] = out["terminated"].clone()
        return out


class LateDiscBandit(ContextualBandit):
    """The contextual bandit whose disc pays only from the episode's second step on.

    With chunks of 4 actions and ``max_steps=4``, a chunk that hits the disc ends the episode at its
    second sub-step (the chunk is cut inside), and a chunk that misses runs whole and is cut by the time
    limit: the finetuning signal lives entirely in transitions that end inside a chunk.
    """

    def _step(self, tensordict):
        out = super()._step(tensordict)
        if self._t < 2:  # the first step never pays: a miss whatever the action
            miss = torch.zeros(1, dtype=torch.bool)
            out.update({"success": miss, "terminated": miss.clone(), "done": out["truncated"].clone()})
            out["reward"] = -torch.ones(1) if self.reward_type == "sparse" else torch.zeros(1)
        return out
