"""Unimodal regression policies: the BC baselines a generative policy is compared against.

- :class:`RegressionPolicy`: ``a = f_theta(s)``, trained with MSE; deterministic (it regresses to
  the conditional mean, so it averages distinct modes).
- :class:`GaussianRegressionPolicy`: ``a ~ N(mu_theta(s), diag sigma_theta(s)^2)`` in normalized
  units, trained by negative log-likelihood; ``forward`` samples, ``mean`` gives ``mu``.

Neither takes "noise" (``supports_noise = False``).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict(observation=torch.randn(5, 3), batch_size=[5])
    >>> RegressionPolicy(3, 2, horizon=4, width=16, num_blocks=1)(td)["action"].shape
    torch.Size([5, 4, 2])
    >>> GaussianRegressionPolicy(3, 2, horizon=4, width=16, num_blocks=1).sample(td, 6).shape
    torch.Size([6, 5, 4, 2])
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torch import nn

from postbc.data.normalizer import Normalizer
from postbc.modules.backbones import ResidualMLP
from postbc.modules.base import GBCPolicy, acting_deterministically


class RegressionPolicy(GBCPolicy):
    """Deterministic chunk regressor ``f_theta(s) -> [H, A]`` (normalized units).

    Args:
        obs_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        action_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        horizon: see :class:`~postbc.modules.base.GBCPolicy`.
        normalizer: see :class:`~postbc.modules.base.GBCPolicy`.
        backbone: a built network ``[*B, D] -> [*B, H*A]``; default
            :class:`~postbc.modules.backbones.ResidualMLP` ``width`` x ``num_blocks`` (256 x 3).

    ``sample(td, N)`` returns N identical copies.
    """

    supports_noise = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        horizon: int = 1,
        normalizer: Normalizer | None = None,
        backbone: nn.Module | None = None,
        width: int = 256,
        num_blocks: int = 3,
        **keys: NestedKey,
    ) -> None:
        super().__init__(obs_dim, action_dim, horizon=horizon, normalizer=normalizer, **keys)
        self.backbone = (
            backbone
            if backbone is not None
            else ResidualMLP(obs_dim, horizon * action_dim, width=width, num_blocks=num_blocks)
        )

    def predict(self, obs_normalized: torch.Tensor) -> torch.Tensor:
        """Normalized prediction ``[*B, H, A]`` (unclipped; the MSE target space)."""
        return self.backbone(obs_normalized).unflatten(-1, self.chunk_shape)  # (*B, H, A)

    def act_normalized(self, obs_normalized: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        return self.predict(obs_normalized)

    def sample(self, tensordict, num_samples: int) -> torch.Tensor:
        """``[N, *B, H, A]``: N copies of the (deterministic) action, from one network pass."""
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        action = self(tensordict.select(self.observation_key).clone(False)).get(self.action_key)  # (*B, H, A)
        return action.expand(num_samples, *action.shape)  # (N, *B, H, A)


class GaussianRegressionPolicy(GBCPolicy):
    """Diagonal-Gaussian chunk policy ``N(mu_theta(s), sigma_theta(s)^2)`` in normalized units.

    The head outputs ``[mu, log sigma]`` ``[*B, 2*H*A]``; ``log sigma`` is clamped to
    ``[log_std_min, log_std_max]``.

    Args:
        obs_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        action_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        horizon: see :class:`~postbc.modules.base.GBCPolicy`.
        normalizer: see :class:`~postbc.modules.base.GBCPolicy`.
        backbone: a built network ``[*B, D] -> [*B, 2*H*A]``; default ResidualMLP 256 x 3.
        log_std_min: the lower clamp of ``log sigma`` (default -5).
        log_std_max: the upper clamp of ``log sigma`` (default 1).
    """

    supports_noise = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        horizon: int = 1,
        normalizer: Normalizer | None = None,
        backbone: nn.Module | None = None,
        width: int = 256,
        num_blocks: int = 3,
        log_std_min: float = -5.0,
        log_std_max: float = 1.0,
        **keys: NestedKey,
    ) -> None:
        super().__init__(obs_dim, action_dim, horizon=horizon, normalizer=normalizer, **keys)
        self.backbone = (
            backbone
            if backbone is not None
            else ResidualMLP(obs_dim, 2 * horizon * action_dim, width=width, num_blocks=num_blocks)
        )
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)

    def distribution(self, obs_normalized: torch.Tensor) -> torch.distributions.Normal:
        """Per-entry ``Normal(mu, sigma)`` with ``batch_shape [*B, H, A]`` (normalized units)."""
        out = self.backbone(obs_normalized).unflatten(-1, (2, *self.chunk_shape))  # (*B, 2, H, A)
        mu, log_std = out.unbind(-3)
        log_std = log_std.clamp(self.log_std_min, self.log_std_max)
        return torch.distributions.Normal(mu, log_std.exp())

    def mean(self, obs_normalized: torch.Tensor) -> torch.Tensor:
        """``mu_theta(s)`` ``[*B, H, A]``, normalized."""
        return self.distribution(obs_normalized).mean

    def act_normalized(self, obs_normalized: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        dist = self.distribution(obs_normalized)
        return dist.mean if acting_deterministically() else dist.sample()  # the mean under DETERMINISTIC
