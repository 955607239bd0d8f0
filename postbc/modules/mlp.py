"""The LayerNorm + Tanh MLP of DSRL's actors and critics (:mod:`postbc.losses.dsrl`), with fast CPU kernels."""

from __future__ import annotations

import torch
from torch import nn

from postbc.modules.backbones import Linear, Tanh

__all__ = ["MLP"]


class MLP(nn.Module):
    """``num_layers`` x (Linear -> LayerNorm -> Tanh) then a Linear head (DSRL's critic architecture).

    Several inputs are concatenated on the last dim first (so a ``ValueOperator`` can pass ``(s, a)``).
    The Tanh is :class:`~postbc.modules.backbones.Tanh` (``torch.tanh`` within 2.5e-7, ~4x faster on a
    CPU) and the Linear :class:`~postbc.modules.backbones.Linear` (its matmul in oneDNN, ~2x MKL's rate
    here); ``activation=nn.Tanh, linear=nn.Linear`` gives PyTorch's own modules (the same parameters).

    >>> MLP(3, 1, hidden=8, num_layers=2)(torch.zeros(5, 1), torch.zeros(5, 2)).shape
    torch.Size([5, 1])
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        hidden: int = 256,
        num_layers: int = 3,
        layer_norm: bool = True,
        activation: type[nn.Module] = Tanh,
        linear: type[nn.Linear] = Linear,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        dim = in_dim
        for _ in range(num_layers):
            layers += [linear(dim, hidden), nn.LayerNorm(hidden) if layer_norm else nn.Identity(), activation()]
            dim = hidden
        layers.append(linear(dim, out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)  # (*B, sum of input dims)
        return self.net(x)
