"""Quantized autoregressive GBC: an action chunk as H*A uniform-bin tokens predicted one by one.

Math. In normalized space each entry ``x_j in [-1, 1]`` of the flattened chunk
``x = flatten_chunk(norm(a_{t:t+H}))`` (time-major, L = H*A entries) is quantized to one of M bins,

    q(x_j) = clamp(floor((x_j + 1) / 2 * M), 0, M - 1),   centre(i) = -1 + (2 i + 1) / M,

and a causal transformer models ``p(q_1..q_L | o) = prod_j p(q_j | o, q_{<j})``: the input sequence is
``[e(o), E q_1, ..., E q_{L-1}]`` (observation prefix token, then token embeddings; learned position
embeddings in the trunk), output ``j`` gives the logits of ``q_j``. Training maximises this likelihood
(:class:`~postbc.losses.tokens.TokenLoss`). Sampling draws ``q_j ~ softmax(logits_j / T)`` for
``j = 1..L`` (argmax at T = 0) and de-quantizes to the bin centres, optionally dithered uniformly
within the bin (``dither=True``), so the quantization error is at most ``1 / M`` per entry.

>>> import torch
>>> from tensordict import TensorDict
>>> policy = TokenPolicy(3, 2, horizon=2, num_bins=8, width=16, depth=1, num_heads=2)
>>> td = TensorDict(observation=torch.randn(5, 3), batch_size=[5])
>>> policy(td)["action"].shape
torch.Size([5, 2, 2])
>>> policy.sample(td, num_samples=4).shape
torch.Size([4, 5, 2, 2])
>>> policy.quantize(torch.tensor([-1.0, -0.01, 0.0, 1.0]))
tensor([0, 3, 4, 7])
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torch import nn

from postbc import keys
from postbc.data.chunks import unflatten_chunk
from postbc.data.normalizer import Normalizer
from postbc.modules.base import GBCPolicy, acting_deterministically
from postbc.modules.transformer import CausalTransformer, gpt_init_, sample_categorical


class TokenPolicy(GBCPolicy):
    """Autoregressive token policy over a uniformly quantized action chunk.

    Args:
        obs_dim: D. action_dim: A. horizon: chunk length H (the sequence has L = H*A tokens).
        normalizer: :class:`~postbc.data.normalizer.Normalizer` (``None`` = identity).
        num_bins: M uniform bins per entry over [-1, 1] (normalized units).
        width: the :class:`CausalTransformer` trunk's embedding width (default 64).
        depth: the trunk's number of blocks (default 2).
        num_heads: the trunk's attention heads per block (default 4).
        dropout: the trunk's dropout (default 0.1).
        temperature: sampling temperature per token (0 = greedy argmax).
        dither: de-quantize to a uniform draw inside the bin instead of its centre.
        observation_key: the observation read (default "observation").
        action_key: where the chunk is written (default "action").

    Keys: reads ``"observation"`` ``[*B, D]``; writes ``"action"`` ``[*B, H, A]`` (env units, in the box).
    Sampling runs L forward passes of the batch (no KV cache; L is small here); ``sample`` (from
    :class:`~postbc.modules.base.GBCPolicy`) expands the batch to ``N * B`` and runs them once.
    """

    supports_noise = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        horizon: int = 1,
        normalizer: Normalizer | None = None,
        num_bins: int = 32,
        width: int = 64,
        depth: int = 2,
        num_heads: int = 4,
        dropout: float = 0.1,
        temperature: float = 1.0,
        dither: bool = False,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
    ) -> None:
        super().__init__(
            obs_dim,
            action_dim,
            horizon=horizon,
            normalizer=normalizer,
            observation_key=observation_key,
            action_key=action_key,
        )
        if num_bins < 2:
            raise ValueError(f"TokenPolicy: num_bins must be >= 2, got {num_bins}")
        if temperature < 0:
            raise ValueError(f"TokenPolicy: temperature must be >= 0, got {temperature}")
        self.num_bins, self.temperature, self.dither = int(num_bins), float(temperature), bool(dither)
        self.num_tokens = self.horizon * self.action_dim
        self.obs_embed = nn.Linear(self.obs_dim, width)
        self.token_embed = nn.Embedding(self.num_bins, width)
        self.trunk = CausalTransformer(width, depth, num_heads, max_len=self.num_tokens, dropout=dropout)
        self.head = nn.Linear(width, self.num_bins)
        gpt_init_(self)  # minGPT init (the trunk's position table keeps its own N(0, 0.02))

    # -- quantizer ----------------------------------------------------------------------------------
    def quantize(self, action_normalized: torch.Tensor) -> torch.Tensor:
        """Normalized values in [-1, 1] (any shape) -> bin indices (long, same shape); values outside clamp."""
        idx = torch.floor((action_normalized + 1.0) * (self.num_bins / 2.0))
        return idx.clamp(0, self.num_bins - 1).long()

    def dequantize(self, tokens: torch.Tensor, dither: bool | None = None) -> torch.Tensor:
        """Bin indices -> normalized values: the bin centre, or a uniform draw in the bin if ``dither``."""
        dither = (self.dither and not acting_deterministically()) if dither is None else dither
        width = 2.0 / self.num_bins
        offset = torch.rand(tokens.shape, device=tokens.device) if dither else 0.5
        return -1.0 + (tokens.float() + offset) * width

    # -- network ------------------------------------------------------------------------------------
    def token_logits(self, obs_normalized: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Teacher-forced logits ``[*B, L, M]``: entry j scores token j given the observation and tokens < j.

        Args:
            obs_normalized: normalized observation (``policy.normalize_obs(obs)``) ``[*B, D]``.
            tokens: ``[*B, L]`` long, L = H*A (e.g. ``quantize(flatten_chunk(normalize_action(chunk)))``).
        """
        self._check_obs(obs_normalized)
        if tokens.shape[-1] != self.num_tokens or tokens.dtype != torch.long:
            raise ValueError(
                f"TokenPolicy.token_logits: tokens must be long [*B, L={self.num_tokens}], "
                f"got {tokens.dtype} {tuple(tokens.shape)}"
            )
        if tuple(tokens.shape[:-1]) != tuple(obs_normalized.shape[:-1]):
            raise ValueError(
                f"TokenPolicy.token_logits: tokens batch {tuple(tokens.shape[:-1])} != observation batch "
                f"{tuple(obs_normalized.shape[:-1])}"
            )
        prefix = self.obs_embed(obs_normalized).unsqueeze(-2)  # (*B, 1, W)
        seq = torch.cat([prefix, self.token_embed(tokens[..., :-1])], dim=-2)  # (*B, L, W)
        return self.head(self.trunk(seq))  # (*B, L, M)

    @torch.no_grad()
    def sample_tokens(self, obs_normalized: torch.Tensor) -> torch.Tensor:
        """Autoregressive draw of the L tokens, ``[*B, D] -> [*B, L]`` (long), at ``self.temperature``."""
        self._check_obs(obs_normalized)
        lead = obs_normalized.shape[:-1]
        prefix = self.obs_embed(obs_normalized.reshape(-1, self.obs_dim))  # (B', W)
        seq = prefix.unsqueeze(1)  # (B', 1, W)
        tokens = []
        for j in range(self.num_tokens):
            logits = self.head(self.trunk(seq)[:, -1])  # (B', M)
            tok = sample_categorical(logits, self.temperature)  # (B',)
            tokens.append(tok)
            if j + 1 < self.num_tokens:
                seq = torch.cat([seq, self.token_embed(tok).unsqueeze(1)], dim=1)  # (B', j+2, W)
        return torch.stack(tokens, -1).reshape(*lead, self.num_tokens)  # (*B, L)

    def act_normalized(self, obs_normalized: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized observation ``[*B, D]`` -> sampled, de-quantized chunk ``[*B, H, A]`` (``noise`` unused)."""
        tokens = self.sample_tokens(obs_normalized)  # (*B, L)
        return unflatten_chunk(self.dequantize(tokens), self.action_dim)  # (*B, H, A)

    def extra_repr(self) -> str:
        return (
            f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, horizon={self.horizon}, "
            f"num_bins={self.num_bins}, temperature={self.temperature}, dither={self.dither}"
        )


__all__ = ["TokenPolicy"]
