"""Conditional flow-matching policy over action chunks (Lipman et al. 2023; rectified flow).

The linear path from noise ``x_0 ~ N(0, I)`` to a normalized action chunk ``x_1`` is
``x_t = (1 - t) x_0 + t x_1``, ``t in [0, 1]``, with velocity ``x_1 - x_0``. A network
``v_theta(x_t, t, s)`` regresses that velocity; sampling integrates ``dx/dt = v_theta`` from the
"noise" ``x_0`` (``[*B, H, A]``, normalized units) with ``num_steps`` explicit Euler steps,
so the same noise always gives the same action.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> policy = FlowPolicy(obs_dim=3, action_dim=2, horizon=4, width=32, num_blocks=1)
    >>> td = TensorDict(observation=torch.randn(5, 3), noise=torch.randn(5, 4, 2), batch_size=[5])
    >>> policy(td)["action"].shape
    torch.Size([5, 4, 2])
    >>> torch.equal(policy.decode(td["observation"], td["noise"]), td["action"])
    True
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torch import nn

from postbc.data.normalizer import Normalizer
from postbc.modules.backbones import DenoisingMLP
from postbc.modules.base import GBCPolicy, self_guided


class FlowPolicy(GBCPolicy):
    """Flow-matching policy integrated with Euler steps from the "noise" ``x_0``.

    Args:
        obs_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        action_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        horizon: see :class:`~postbc.modules.base.GBCPolicy`.
        normalizer: see :class:`~postbc.modules.base.GBCPolicy`.
        backbone: a built network ``(x [*B, H*A], t [*B] in [0, 1], obs [*B, D]) -> [*B, H*A]``;
            default :class:`~postbc.modules.backbones.DenoisingMLP` (time scaled by 1000).
        num_steps: Euler steps at sampling time (default 10).
        width: the default backbone's width (256).
        num_blocks: the default backbone's number of residual blocks (3).
        **keys: ``observation_key``, ``action_key``, ``noise_key``.

    Keys read: "observation" ``[*B, D]``, optional "noise" ``[*B, H, A]``. Keys written: "action" ``[*B, H, A]``.
    """

    supports_noise = True

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        horizon: int = 1,
        normalizer: Normalizer | None = None,
        backbone: nn.Module | None = None,
        num_steps: int = 10,
        width: int = 256,
        num_blocks: int = 3,
        **keys: NestedKey,
    ) -> None:
        super().__init__(obs_dim, action_dim, horizon=horizon, normalizer=normalizer, **keys)
        if num_steps < 1:
            raise ValueError(f"FlowPolicy: num_steps must be >= 1, got {num_steps}")
        self.num_steps = int(num_steps)
        if backbone is None:
            backbone = DenoisingMLP(
                horizon * action_dim, obs_dim, width=width, num_blocks=num_blocks, time_scale=1000.0
            )
        self.backbone = backbone

    def predict_velocity(self, x_t: torch.Tensor, t, obs_normalized: torch.Tensor) -> torch.Tensor:
        """``v_theta(x_t, t, s)``: ``x_t`` ``[*B, H, A]``, ``t`` float or ``[*B]`` in [0, 1], obs ``[*B, D]``."""
        batch = x_t.shape[:-2]
        t = torch.as_tensor(t, device=x_t.device, dtype=x_t.dtype)  # () shared by the batch, or (*B,)
        v = self.backbone(x_t.flatten(-2), t, obs_normalized.expand(*batch, obs_normalized.shape[-1]))
        return v.unflatten(-1, self.chunk_shape)  # (*B, H, A)

    def integrate(
        self,
        obs_normalized: torch.Tensor,
        noise: torch.Tensor,
        *,
        num_steps: int | None = None,
        guidance: float = 0.0,
        stale_obs: torch.Tensor | None = None,
    ):
        """Euler: ``x_{k+1} = x_k + v_theta(x_k, k/K, s) / K`` from ``x_0 = noise``; returns ``x_1`` ``[*B, H, A]``.

        ``guidance`` ``w`` with ``stale_obs`` ``[*B, D]`` (normalized): self-guidance, each step along
        ``(1 + w) v(x_k, k/K, o_t) - w v(x_k, k/K, o_stale)`` (one batched network call); ``w = 0`` is the plain
        integration.
        """
        K = self.num_steps if num_steps is None else int(num_steps)
        x = noise
        guided = guidance != 0 and stale_obs is not None
        for k in range(K):
            if guided:
                v = self_guided(lambda x_, o_, s=k / K: self.predict_velocity(x_, s, o_), x, obs_normalized,
                                stale_obs, guidance)  # fmt: skip
            else:
                v = self.predict_velocity(x, k / K, obs_normalized)
            x = x + v / K
        return x

    def act_normalized(self, obs_normalized: torch.Tensor, noise: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        """Euler integration from ``noise`` (default: a fresh ``N(0, I)`` draw); ``kwargs`` go to :meth:`integrate`."""
        if noise is None:
            noise = torch.randn(*obs_normalized.shape[:-1], *self.chunk_shape, device=obs_normalized.device)
        return self.integrate(obs_normalized, noise, **kwargs)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, num_steps={self.num_steps}"
