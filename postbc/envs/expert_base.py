"""The pieces every scripted expert shares: the noise and clip step, episode starts, two-route experts.

A scripted expert is a tensordict policy reading "observation" and writing "action" ``[*B, A]``; with
``noise_std > 0`` it adds Gaussian noise ``a <- clip(a + N(0, noise_std^2 I), -1, 1)`` from its own
generator. The experts of each benchmark subclass these (:mod:`postbc.envs.experts` builds them by name).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from postbc import keys

IS_INIT = "is_init"


class _NoisyExpert(TensorDictModuleBase):
    """Shared noise/clip step; subclasses implement ``clean_action(td) -> Tensor [*B, A]``."""

    def __init__(self, noise_std: float, seed: int):
        super().__init__()
        if not 0 <= noise_std < float("inf"):  # also rejects NaN
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.generator = torch.Generator().manual_seed(seed)

    def clean_action(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    def add_noise(self, action: torch.Tensor) -> torch.Tensor:
        """``clip(action + N(0, noise_std^2 I), -1, 1)``, the noise from the expert's generator."""
        if self.noise_std > 0:
            noise = torch.randn(action.shape, generator=self.generator, dtype=action.dtype)
            action = action + self.noise_std * noise
        return action.clamp(-1.0, 1.0)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return td.set(keys.ACTION, self.add_noise(self.clean_action(td)))


def episode_starts(td: TensorDictBase, batch: torch.Size) -> torch.Tensor:
    """Which rows of ``td`` start an episode, ``[*batch]`` bool: "is_init", else "step_count" == 0, else none.

    >>> from tensordict import TensorDict
    >>> episode_starts(TensorDict({"step_count": torch.tensor([[0], [3]])}, [2]), torch.Size([2])).tolist()
    [True, False]
    """
    if td.get(IS_INIT, None) is not None:
        return td.get(IS_INIT).reshape(batch)
    if td.get(keys.STEP_COUNT, None) is not None:
        return td.get(keys.STEP_COUNT).reshape(batch) == 0
    return torch.zeros(batch, dtype=torch.bool)


class TwoRouteExpert(_NoisyExpert):
    """An expert of a two-route task: one route per episode, +1 or -1 with probability 1/2.

    A new route is drawn (from the expert's generator) for every row that starts an episode
    (:func:`episode_starts`); if neither "is_init" nor "step_count" is present, routes are redrawn only
    when the batch shape changes. Set ``force_route`` (+1 or -1) to take that route in every episode.
    Subclasses give ``route_action(observation [*B, D], route [*B]) -> action [*B, A]``.

    Args:
        noise_std: std of the Gaussian action noise (before clipping to ``[-1, 1]``).
        seed: seed of the route and noise generator.
    """

    def __init__(self, *, noise_std: float = 0.0, seed: int = 0):
        super().__init__(noise_std, seed)
        self.in_keys = [keys.OBSERVATION, IS_INIT]
        self.out_keys = [keys.ACTION]
        self.route: torch.Tensor | None = None  # (*B,) in {-1, +1}
        self.force_route: int | None = None

    def route_action(self, obs: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _draw(self, shape: torch.Size) -> torch.Tensor:
        drawn = torch.randint(0, 2, shape, generator=self.generator) * 2 - 1
        return drawn if self.force_route is None else torch.full(shape, int(self.force_route))

    def clean_action(self, td: TensorDictBase) -> torch.Tensor:
        obs = td.get(keys.OBSERVATION)
        batch = obs.shape[:-1]
        start = episode_starts(td, batch)
        if self.route is None or self.route.shape != batch:
            self.route = self._draw(batch)
            start = torch.zeros(batch, dtype=torch.bool)
        if start.any():
            self.route = torch.where(start, self._draw(batch), self.route)
        return self.route_action(obs.float(), self.route)
