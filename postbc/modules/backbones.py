"""Plain ``nn.Module`` backbones: a residual MLP and a time-conditioned denoiser built on it.

These are wrapped by the policies in :mod:`postbc.modules`; they know nothing about tensordicts,
normalization or chunks (inputs are flat ``[*B, F]`` tensors).

The residual MLP follows the state-based networks of DPPO / DSRL (Ren et al. 2025; Wagenmaker et
al. 2025): ``h = W_in x``, then ``num_blocks`` times ``h = h + W_2 mish(W_1 LN(h))``, then
``y = W_out mish(LN(h))``.

Example:
    >>> import torch
    >>> net = ResidualMLP(5, 3, width=16, num_blocks=2)
    >>> net(torch.randn(4, 5)).shape
    torch.Size([4, 3])
    >>> den = DenoisingMLP(action_size=6, cond_dim=5, width=16, num_blocks=2)
    >>> den(torch.randn(4, 6), torch.randint(0, 100, (4,)), torch.randn(4, 5)).shape
    torch.Size([4, 6])
"""

from __future__ import annotations

import math

import torch
from torch import nn


class ResidualBlock(nn.Module):
    """Pre-norm residual block ``h + W_2 act(W_1 LN(h))`` (optional dropout)."""

    def __init__(self, width: int, *, activation: type[nn.Module] = nn.Mish, dropout: float = 0.0) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(width),
            nn.Linear(width, width),
            activation(),
            nn.Dropout(dropout) if dropout > 0 else nn.Identity(),
            nn.Linear(width, width),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.net(h)


class ResidualMLP(nn.Module):
    """Residual MLP ``[*B, in_dim] -> [*B, out_dim]``.

    Args:
        in_dim, out_dim: input and output sizes.
        width: hidden width (default 256, sized for a CPU; the PostBC paper uses 512-1024).
        num_blocks: residual blocks (default 3).
        activation: activation class (default ``nn.Mish``).
        dropout: dropout inside the blocks (default 0).

    >>> ResidualMLP(3, 2, width=8, num_blocks=1)(torch.zeros(2, 3)).shape
    torch.Size([2, 2])
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        width: int = 256,
        num_blocks: int = 3,
        activation: type[nn.Module] = nn.Mish,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if min(in_dim, out_dim, width) < 1 or num_blocks < 0:
            raise ValueError(
                f"ResidualMLP: bad sizes in_dim={in_dim}, out_dim={out_dim}, width={width}, num_blocks={num_blocks}"
            )
        self.in_dim, self.out_dim = in_dim, out_dim
        self.inp = nn.Linear(in_dim, width)
        self.blocks = nn.Sequential(
            *[ResidualBlock(width, activation=activation, dropout=dropout) for _ in range(num_blocks)]
        )
        self.out = nn.Sequential(nn.LayerNorm(width), activation(), nn.Linear(width, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.blocks(self.inp(x)))


class SinusoidalTimeEmbedding(nn.Module):
    """Transformer-style embedding of a scalar time: ``[sin(s t w_k), cos(s t w_k)]``, ``w_k = P^(-k/(d/2))``.

    Args:
        dim: embedding size (even).
        scale: multiplies ``t`` first (1 for integer diffusion steps; ~1000 for flow times in [0, 1]).
        max_period: ``P`` (default 10000).

    >>> SinusoidalTimeEmbedding(8)(torch.tensor([0., 5.])).shape
    torch.Size([2, 8])
    """

    def __init__(self, dim: int, *, scale: float = 1.0, max_period: float = 10000.0) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"SinusoidalTimeEmbedding: dim must be even, got {dim}")
        self.dim, self.scale = dim, float(scale)
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        args = (t.float() * self.scale).unsqueeze(-1) * self.freqs  # (*B, dim/2)
        return torch.cat([args.sin(), args.cos()], dim=-1)  # (*B, dim)


class DenoisingMLP(nn.Module):
    """Time- and observation-conditioned residual MLP: ``(x [*B, F], t [*B], cond [*B, C]) -> [*B, F]``.

    As in DPPO's ``DiffusionMLP``: the time goes through a sinusoidal embedding and a small MLP,
    is concatenated with the condition and the noisy input, and the result feeds a
    :class:`ResidualMLP`.

    Args:
        action_size: F, the flattened chunk size ``H * A``.
        cond_dim: C, the (normalized, flattened) observation size.
        width, num_blocks, activation: of the residual MLP.
        time_dim: size of the time embedding (default 32).
        time_scale: see :class:`SinusoidalTimeEmbedding` (1 for diffusion steps, 1000 for flow times).

    >>> DenoisingMLP(4, 3, width=8, num_blocks=1)(torch.zeros(2, 4), torch.zeros(2), torch.zeros(2, 3)).shape
    torch.Size([2, 4])
    """

    def __init__(
        self,
        action_size: int,
        cond_dim: int,
        *,
        width: int = 256,
        num_blocks: int = 3,
        time_dim: int = 32,
        time_scale: float = 1.0,
        activation: type[nn.Module] = nn.Mish,
    ) -> None:
        super().__init__()
        self.action_size, self.cond_dim = action_size, cond_dim
        self.time_embedding = nn.Sequential(
            SinusoidalTimeEmbedding(time_dim, scale=time_scale),
            nn.Linear(time_dim, 2 * time_dim),
            activation(),
            nn.Linear(2 * time_dim, time_dim),
        )
        self.net = ResidualMLP(
            action_size + time_dim + cond_dim, action_size, width=width, num_blocks=num_blocks, activation=activation
        )

    def embed_time(self, t: torch.Tensor) -> torch.Tensor:
        """``[*T] -> [*T, time_dim]``: precompute the time features of a sampler's fixed timesteps once."""
        return self.time_embedding(t)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, *, time_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``t``: ``[*B]`` or a scalar shared by the batch (embedded once, then broadcast).

        ``time_features`` (``[time_dim]`` or ``[*B, time_dim]``, from :meth:`embed_time`) skips the embedding.
        """
        if time_features is not None:
            temb = time_features.expand(*x.shape[:-1], time_features.shape[-1])  # (*B, time_dim)
        elif t.ndim == 0:
            temb = self.time_embedding(t.reshape(1))[0]  # (time_dim,)
            temb = temb.expand(*x.shape[:-1], temb.shape[-1])  # (*B, time_dim)
        else:
            temb = self.time_embedding(t.expand(x.shape[:-1]))  # (*B, time_dim)
        return self.net(torch.cat([x, temb, cond], dim=-1))  # input (*B, F + time_dim + C)
