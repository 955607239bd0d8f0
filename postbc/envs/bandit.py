"""A contextual bandit with a rare rewarding action: the cheapest place to see RL finetuning work.

Each episode draws a context angle ``theta`` and shows ``observation = (cos theta, sin theta)``. The
rewarding region is a disc of radius ``radius`` around ``target(theta) = r0 (cos(theta + phi),
sin(theta + phi))`` in the action box ``[-1, 1]^A`` (``A = 2``). A step whose action lands in the
disc succeeds and terminates the episode; otherwise the episode goes on until ``max_steps``.
Reward: ``0`` on success and ``-1`` otherwise (``sparse``, as in the paper's finetuning setups), or
``1`` / ``0`` with ``reward="success"``.

The context of config id ``i`` is ``theta = 2 pi u_i`` with ``u_i`` drawn from a generator seeded
by ``i``, so demo, finetuning and evaluation contexts come from disjoint id ranges like every
other postbc env.

Example:
    >>> import torch
    >>> env = ContextualBandit(seed=0)
    >>> td = env.reset()
    >>> td["action"] = env.target(td["observation"])
    >>> env.step(td)["next", "success"].item()
    True
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase


class ContextualBandit(EnvBase):
    """Context -> one rewarding disc in action space; see the module docstring.

    Args:
        radius: radius of the rewarding disc.
        target_radius: ``r0``, distance of the disc's centre from the origin.
        phase: ``phi``, angle between the context and the target direction.
        max_steps: steps per episode (tries) before truncation.
        reward: ``"sparse"`` (-1/0) or ``"success"`` (0/1).
        configs: config ids to cycle through (None: a fresh id per episode from ``seed``).
        seed: seeds the order of configurations.
    """

    def __init__(
        self,
        *,
        radius: float = 0.15,
        target_radius: float = 0.7,
        phase: float = math.pi / 2,
        max_steps: int = 1,
        reward: str = "sparse",
        configs=None,
        seed: int = 0,
    ) -> None:
        super().__init__(batch_size=torch.Size([]))
        if reward not in ("sparse", "success"):
            raise ValueError(f"reward must be 'sparse' or 'success', got {reward!r}")
        self.radius, self.target_radius, self.phase = float(radius), float(target_radius), float(phase)
        self.max_steps, self.reward_type = int(max_steps), reward
        self.configs = None if configs is None else [int(c) for c in configs]
        self.observation_spec = Composite(
            observation=Bounded(-1.0, 1.0, shape=(2,)),
            success=Unbounded(shape=(1,), dtype=torch.bool),
            config_id=Unbounded(shape=(1,), dtype=torch.int64),
            step_count=Unbounded(shape=(1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(
            done=Unbounded(shape=(1,), dtype=torch.bool),
            terminated=Unbounded(shape=(1,), dtype=torch.bool),
            truncated=Unbounded(shape=(1,), dtype=torch.bool),
        )
        self._obs = torch.zeros(2)
        self._config = 0
        self._t = 0
        self._set_seed(seed)

    @staticmethod
    def context_of(config_id: int) -> float:
        """The context angle of a configuration id."""
        return 2 * math.pi * torch.rand((), generator=torch.Generator().manual_seed(int(config_id))).item()

    def target(self, observation: torch.Tensor) -> torch.Tensor:
        """Centre of the rewarding disc for observations ``[*B, 2]``."""
        theta = torch.atan2(observation[..., 1], observation[..., 0]) + self.phase
        return self.target_radius * torch.stack([theta.cos(), theta.sin()], -1)  # (*B, 2)

    def is_success(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (action - self.target(observation)).norm(dim=-1, keepdim=True) <= self.radius

    def weak_demos(self, n: int, *, good_fraction: float = 0.15, noise: float = 0.05,
                   generator: torch.Generator | None = None) -> TensorDict:  # fmt: skip
        """``n`` one-step demos of a weak demonstrator, the finetuning tutorials' and ladders' starting point.

        Contexts are uniform on the circle. With probability ``good_fraction`` the demonstrator aims at the
        rewarding disc's centre, otherwise at its mirror image ``-target`` (a wrong mode); Gaussian noise of
        std ``noise`` is added and actions are clipped to the box. A policy cloned from these succeeds rarely
        but keeps the right mode in its support, which is what a finetuner needs. Draws from ``generator``
        (torch's global generator if None).

        Returns ``observation`` [n, 2], ``action`` [n, 2], ``success`` bool [n, 1] (the action lands in the
        disc) and ``episode`` [n] (one episode per demo).

        Example:
            >>> bandit = ContextualBandit(radius=0.15)
            >>> demos = bandit.weak_demos(1000, generator=torch.Generator().manual_seed(0))
            >>> demos["action"].shape, 0.1 < demos["success"].float().mean().item() < 0.2
            (torch.Size([1000, 2]), True)
            >>> wrong = ~demos["success"].squeeze(-1)  # the rest sits at the mirrored point, not anywhere
            >>> (demos["action"][wrong] + bandit.target(demos["observation"][wrong])).norm(dim=-1).median() < 0.1
            tensor(True)
        """
        theta = torch.rand(n, generator=generator) * 2 * math.pi
        obs = torch.stack([theta.cos(), theta.sin()], -1)  # (n, 2)
        target = self.target(obs)  # (n, 2)
        good = (torch.rand(n, generator=generator) < good_fraction).unsqueeze(-1)  # (n, 1)
        centre = torch.where(good, target, -target)  # (n, 2)
        action = (centre + noise * torch.randn(n, 2, generator=generator)).clamp(-1, 1)  # (n, 2)
        return TensorDict(observation=obs, action=action, success=self.is_success(obs, action),
                          episode=torch.arange(n), batch_size=[n])  # fmt: skip

    def _next_config(self) -> int:
        if self.configs is None:
            return int(torch.randint(2**31 - 1, (), generator=self._rng).item())
        return self.configs[int(torch.randint(len(self.configs), (), generator=self._rng).item())]

    def _reset(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        self._config = self._next_config()
        theta = self.context_of(self._config)
        self._obs = torch.tensor([math.cos(theta), math.sin(theta)])
        self._t = 0
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict(
            observation=self._obs.clone(),
            success=false.clone(),
            config_id=torch.tensor([self._config]),
            step_count=torch.zeros(1, dtype=torch.int64),
            done=false.clone(),
            terminated=false.clone(),
            truncated=false.clone(),
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._t += 1
        success = self.is_success(self._obs, tensordict.get("action").clamp(-1, 1))
        truncated = torch.tensor([self._t >= self.max_steps]) & ~success
        reward = success.float() if self.reward_type == "success" else success.float() - 1.0
        return TensorDict(
            observation=self._obs.clone(),
            success=success,
            config_id=torch.tensor([self._config]),
            step_count=torch.tensor([self._t]),
            reward=reward,
            done=success | truncated,
            terminated=success.clone(),
            truncated=truncated,
        )

    def _set_seed(self, seed: int | None) -> int | None:
        self._rng = torch.Generator().manual_seed(0 if seed is None else int(seed))
        return seed
