"""Token pretraining loss: maximum likelihood of the quantized action chunk (teacher forcing).

Math (normalized units, q = quantize(flatten_chunk(norm(target))) in {0..M-1}^{H*A}, v = unpadded mask):

    loss_tokens = sum_{b,j} v_j * (-log p(q_j | o, q_{<j})) / sum_{b,j} v_j

Padded tokens are neither scored nor seen: they only ever sit *after* the valid ones in a chunk
(padding is at the end of an episode), and the causal trunk lets token j see tokens < j only, so a
padded target changes no valid term.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from postbc.data.chunks import flatten_chunk, flatten_pad_mask
from postbc.losses.base import ChunkBCLoss
from postbc.modules.tokens import TokenPolicy


class TokenLoss(ChunkBCLoss):
    """Cross-entropy over the H*A action tokens of a :class:`~postbc.modules.tokens.TokenPolicy`.

    Built on :class:`~postbc.losses.base.ChunkBCLoss` (nested ``_AcceptedKeys``, ``set_keys``,
    normalized edge-padded targets, the policy kept as ``self.policy``).

    Args:
        policy: the TokenPolicy to train.

    Keys (``loss.set_keys(...)``): ``observation`` (``[*B, D]``), ``action`` (target chunk
    ``[*B, H, A]``, env units; PostBC sets ``action="action_target"``), ``action_is_pad``
    (``[*B, H]`` bool, optional: missing means no padding).

    Returns a TensorDict with ``loss_tokens`` (differentiable, mean NLL per valid token, in nats) and
    the detached diagnostic ``token_accuracy`` (teacher-forced argmax == target token). The input
    tensordict is not modified.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules.tokens import TokenPolicy
    >>> policy = TokenPolicy(3, 2, horizon=2, num_bins=8, width=16, depth=1, num_heads=2)
    >>> batch = TensorDict(observation=torch.randn(8, 3), action=torch.rand(8, 2, 2) * 2 - 1,
    ...                    action_is_pad=torch.zeros(8, 2, dtype=torch.bool), batch_size=[8])
    >>> out = TokenLoss(policy)(batch)
    >>> out["loss_tokens"].backward()
    >>> sorted(out.keys())
    ['loss_tokens', 'token_accuracy']
    """

    loss_name = "loss_tokens"

    def __init__(self, policy: TokenPolicy) -> None:
        if not isinstance(policy, TokenPolicy):
            raise TypeError(f"TokenLoss needs a TokenPolicy, got {type(policy).__name__}")
        super().__init__(policy)
        self.out_keys = [self.loss_name, "token_accuracy"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute ``loss_tokens`` and ``token_accuracy`` for a batch (see the class docstring)."""
        policy = self.policy
        obs_n, target_n, valid = self.read_batch(tensordict)  # (*B, D), (*B, H, A), (*B, H) | None
        tokens = policy.quantize(flatten_chunk(target_n))  # (*B, L)
        logits = policy.token_logits(obs_n, tokens)  # (*B, L, M)
        nll = torch.nn.functional.cross_entropy(logits.flatten(0, -2), tokens.flatten(), reduction="none")  # (B*L,)
        if valid is None:
            vf = torch.ones_like(nll)  # (B*L,)
        else:
            vf = flatten_pad_mask(valid, policy.action_dim).flatten().to(nll.dtype)  # (B*L,)
        denom = vf.sum().clamp_min(1.0)
        loss = (nll * vf).sum() / denom
        correct = (logits.argmax(-1) == tokens).flatten().to(nll.dtype)  # (B*L,)
        accuracy = (correct * vf).sum() / denom
        return TensorDict({self.loss_name: loss, "token_accuracy": accuracy.detach()}, batch_size=[])
