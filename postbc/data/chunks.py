"""The one place that owns the layout of an action chunk.

A chunk is ``[*B, H, A]``: H consecutive actions of A dimensions. Ensembles and noise transforms
work on the flattened chunk ``[*B, H * A]`` in row-major (time-major) order: the first A entries
are the first action. Everything that flattens or unflattens a chunk goes through these helpers.

>>> import torch
>>> chunk = torch.arange(6.).reshape(1, 3, 2)   # (B=1, H=3, A=2)
>>> flatten_chunk(chunk)
tensor([[0., 1., 2., 3., 4., 5.]])
>>> unflatten_chunk(flatten_chunk(chunk), action_dim=2).shape
torch.Size([1, 3, 2])
"""

from __future__ import annotations

import torch


def flatten_chunk(chunk: torch.Tensor) -> torch.Tensor:
    """``[*B, H, A] -> [*B, H * A]`` in time-major order."""
    if chunk.ndim < 2:
        raise ValueError(f"an action chunk needs at least 2 dims [..., H, A], got shape {tuple(chunk.shape)}")
    return chunk.flatten(-2)  # (*B, H*A)


def unflatten_chunk(flat: torch.Tensor, action_dim: int) -> torch.Tensor:
    """``[*B, H * A] -> [*B, H, A]``, the inverse of :func:`flatten_chunk`."""
    if flat.shape[-1] % action_dim:
        raise ValueError(
            f"last dim {flat.shape[-1]} of a flat chunk is not a multiple of action_dim={action_dim}"
        )
    return flat.unflatten(-1, (flat.shape[-1] // action_dim, action_dim))  # (*B, H, A)


def flatten_pad_mask(is_pad: torch.Tensor, action_dim: int) -> torch.Tensor:
    """Pad mask ``[*B, H]`` -> per-entry mask ``[*B, H * A]`` aligned with :func:`flatten_chunk`."""
    return is_pad.unsqueeze(-1).expand(*is_pad.shape, action_dim).flatten(-2)  # (*B, H*A)
