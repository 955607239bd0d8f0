"""A small causal transformer trunk shared by the categorical GBC policies, and a categorical sampler.

:class:`CausalTransformer` is the minGPT-style decoder used by :class:`~postbc.modules.bet.BeTPolicy`
(over an observation history) and :class:`~postbc.modules.tokens.TokenPolicy` (over action tokens):
learned position embeddings, pre-LayerNorm blocks built from ``torch.nn.TransformerEncoderLayer``
with a causal mask, a final LayerNorm. :func:`sample_categorical` draws bins/tokens with a temperature.

>>> import torch
>>> trunk = CausalTransformer(width=32, depth=1, num_heads=4, max_len=5, dropout=0.0)
>>> trunk(torch.randn(2, 3, 5, 32)).shape        # any leading batch dims
torch.Size([2, 3, 5, 32])
"""

from __future__ import annotations

import torch
from torch import nn

from postbc.modules.base import acting_deterministically


class CausalTransformer(nn.Module):
    """minGPT-style causal transformer over a sequence of embeddings ``[*B, T, W] -> [*B, T, W]``.

    Math: ``h_0 = drop(x + P[:T])``, ``h_l = Block_l(h_{l-1})`` with pre-LayerNorm self-attention
    masked so that position ``t`` attends to positions ``<= t`` only, output ``LayerNorm(h_L)``.
    Output ``t`` is therefore a function of inputs ``0..t`` only.

    Args:
        width: embedding width W (divisible by ``num_heads``).
        depth: number of transformer blocks.
        num_heads: attention heads per block.
        max_len: longest sequence T (size of the learned position table P).
        dropout: dropout on embeddings, attention and MLP (minGPT uses 0.1).
        ff_mult: MLP hidden width is ``ff_mult * width``.

    >>> trunk = CausalTransformer(width=16, depth=1, num_heads=2, max_len=4, dropout=0.0)
    >>> x = torch.randn(1, 4, 16)
    >>> y = trunk(x)
    >>> x2 = x.clone(); x2[:, -1] += 1.0                 # change the last input only
    >>> torch.allclose(trunk(x2)[:, :-1], y[:, :-1])     # earlier outputs do not see it
    True
    """

    def __init__(
        self,
        width: int = 64,
        depth: int = 2,
        num_heads: int = 4,
        max_len: int = 16,
        dropout: float = 0.1,
        ff_mult: int = 4,
    ) -> None:
        super().__init__()
        if width % num_heads:
            raise ValueError(f"CausalTransformer: width={width} is not divisible by num_heads={num_heads}")
        if depth < 1 or max_len < 1:
            raise ValueError(f"CausalTransformer: need depth >= 1 and max_len >= 1, got {depth}, {max_len}")
        self.width, self.max_len = int(width), int(max_len)
        self.pos = nn.Parameter(torch.randn(max_len, width) * 0.02)
        self.drop = nn.Dropout(dropout)
        layer = nn.TransformerEncoderLayer(
            width,
            num_heads,
            dim_feedforward=ff_mult * width,
            dropout=dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.ln_f = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim < 2 or x.shape[-1] != self.width:
            raise ValueError(f"CausalTransformer: expected [*B, T, {self.width}], got shape {tuple(x.shape)}")
        T = x.shape[-2]
        if T > self.max_len:
            raise ValueError(f"CausalTransformer: sequence length {T} exceeds max_len={self.max_len}")
        lead = x.shape[:-2]
        h = x.reshape(-1, T, self.width)  # (B', T, W)
        h = self.drop(h + self.pos[:T])
        mask = nn.Transformer.generate_square_subsequent_mask(T, device=h.device, dtype=h.dtype)  # (T, T)
        h = self.ln_f(self.blocks(h, mask=mask, is_causal=True))
        return h.reshape(*lead, T, self.width)  # (*B, T, W)


def gpt_init_(module: nn.Module, std: float = 0.02) -> nn.Module:
    """minGPT initialisation, in place: Linear / Embedding weights ~ N(0, std^2), biases 0, LayerNorm (1, 0).

    Small output weights make a fresh BeT head start near zero offsets (actions at the bin centres)
    and a fresh token head near uniform logits. Returns ``module``.

    >>> layer = gpt_init_(nn.Linear(64, 64))
    >>> bool(layer.bias.abs().max() == 0), bool(layer.weight.std() < 0.03)
    (True, True)
    """
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, mean=0.0, std=std)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    return module


def sample_categorical(logits: torch.Tensor, temperature: float, num_samples: int | None = None) -> torch.Tensor:
    """Draw indices from ``softmax(logits / temperature)`` over the last dim; argmax when ``temperature == 0``
    or under a deterministic exploration type (``set_exploration_type(DETERMINISTIC)``).

    Args:
        logits: ``[*B, K]``.
        temperature: ``>= 0``.
        num_samples: ``None`` gives ``[*B]``; an int N gives ``[N, *B]`` (one batched draw).

    >>> sample_categorical(torch.tensor([[0.0, 5.0, 1.0]]), temperature=0.0)
    tensor([1])
    >>> sample_categorical(torch.zeros(2, 4), temperature=1.0, num_samples=3).shape
    torch.Size([3, 2])
    """
    if temperature < 0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    if temperature == 0 or acting_deterministically():
        idx = logits.argmax(-1)  # (*B,)
        return idx if num_samples is None else idx.expand(num_samples, *idx.shape)  # (N, *B)
    dist = torch.distributions.Categorical(logits=logits / temperature)
    return dist.sample() if num_samples is None else dist.sample((num_samples,))  # (N, *B)
