"""BeT pretraining loss: focal loss on the nearest k-means bin + MSE on that bin's residual offset.

Math (normalized units, x = flatten_chunk(norm(target)) in R^{H*A}, v = unpadded-entry mask):

    k*     = argmin_k  sum_j v_j (x_j - c_kj)^2                         (nearest bin, padding ignored)
    focal  = mean_b  -(1 - p_{k*})^gamma log p_{k*},   p = softmax(logits)    (gamma = 2, BeT)
    offset = sum_{b,j} v_j (r_{k*, j} - (x_j - c_{k*, j}))^2 / sum_{b,j} v_j
    loss_bet = focal + offset_weight * offset

Offset weight: BeT uses x1000 on unnormalized actions. Here targets are normalized by the env box to
[-1, 1]; with 16-64 bins, within-bin residuals are typically 0.03-0.2 per entry (an offset MSE of about
1e-3 to 4e-2), so ``offset_weight = 100`` brings that term to the order of the focal term (~0.1-4)
without letting it swamp the bin classifier. This is a scale argument, not a tuned value: sweep it
(e.g. 10-1000) on a new benchmark. Only the target bin's offset is trained (BeT's masked
multi-task regression); padded target entries enter neither the bin choice nor the offset MSE.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from postbc.data.chunks import flatten_chunk, flatten_pad_mask
from postbc.losses.base import ChunkBCLoss
from postbc.modules.bet import BeTPolicy


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Per-row focal loss ``-(1 - p_t)^gamma log p_t``: logits ``[*B, K]``, target ``[*B]`` long -> ``[*B]``.

    >>> logits = torch.tensor([[4.0, 0.0], [0.0, 0.0]])
    >>> focal_loss(logits, torch.tensor([0, 0]), gamma=0.0)   # gamma = 0 is cross-entropy
    tensor([0.0181, 0.6931])
    """
    logp = torch.log_softmax(logits, -1).gather(-1, target.unsqueeze(-1)).squeeze(-1)  # (*B,)
    return -((1.0 - logp.exp()).pow(gamma)) * logp


class BeTLoss(ChunkBCLoss):
    """Focal + offset loss for a :class:`~postbc.modules.bet.BeTPolicy` (a TorchRL ``LossModule``).

    Built on :class:`~postbc.losses.base.ChunkBCLoss` (nested ``_AcceptedKeys``, ``set_keys``,
    normalized edge-padded targets, the policy kept as ``self.policy``).

    Args:
        policy: a BeTPolicy whose bins are already fitted (``fit_bins``).
        gamma: focal loss exponent (BeT: 2).
        offset_weight: weight of the offset MSE (normalized units; see the module docstring).

    Keys (``loss.set_keys(...)``): ``observation`` (``[*B, To, D]`` or ``[*B, D]``), ``action``
    (target chunk ``[*B, H, A]``, env units; PostBC sets ``action="action_target"``), ``action_is_pad``
    (``[*B, H]`` bool, optional: missing means no padding).

    Returns a TensorDict with ``loss_bet`` (differentiable) and detached diagnostics ``focal``,
    ``offset_mse``, ``bin_accuracy`` (argmax bin == target bin). The input tensordict is not modified.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules.bet import BeTPolicy
    >>> policy = BeTPolicy(3, 2, horizon=2, num_bins=4, width=16, depth=1, num_heads=2)
    >>> batch = TensorDict(observation=torch.randn(8, 3), action=torch.rand(8, 2, 2) * 2 - 1,
    ...                    action_is_pad=torch.zeros(8, 2, dtype=torch.bool), batch_size=[8])
    >>> _ = policy.fit_bins(batch["action"], batch["action_is_pad"])
    >>> out = BeTLoss(policy)(batch)
    >>> out["loss_bet"].backward()
    >>> sorted(out.keys())
    ['bin_accuracy', 'focal', 'loss_bet', 'offset_mse']
    """

    loss_name = "loss_bet"

    def __init__(self, policy: BeTPolicy, *, gamma: float = 2.0, offset_weight: float = 100.0) -> None:
        if not isinstance(policy, BeTPolicy):
            raise TypeError(f"BeTLoss needs a BeTPolicy, got {type(policy).__name__}")
        if gamma < 0 or offset_weight < 0:
            raise ValueError(f"BeTLoss: gamma and offset_weight must be >= 0, got {gamma}, {offset_weight}")
        super().__init__(policy)
        self.gamma, self.offset_weight = float(gamma), float(offset_weight)
        self.out_keys = [self.loss_name, "focal", "offset_mse", "bin_accuracy"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute ``loss_bet`` and diagnostics for a batch (see the class docstring)."""
        policy = self.policy
        obs_n, target_n, valid = self.read_batch(tensordict)  # (*B, [To,] D), (*B, H, A), (*B, H) | None
        x = flatten_chunk(target_n)  # (*B, H*A)
        valid_flat = None if valid is None else flatten_pad_mask(valid, policy.action_dim)  # (*B, H*A)
        bins = policy.nearest_bin(x, valid_flat)  # (*B,)
        logits, offsets = policy.bin_logits_and_offsets(obs_n)  # (*B, K), (*B, K, H*A)
        idx = bins[..., None, None].expand(*bins.shape, 1, policy.flat_dim)  # (*B, 1, H*A)
        offset = offsets.gather(-2, idx).squeeze(-2)  # (*B, H*A)
        residual = x - policy.bin_centers[bins]  # (*B, H*A)
        if valid_flat is None:
            valid_flat = torch.ones_like(x, dtype=torch.bool)  # (*B, H*A)
        row_valid = valid_flat.any(-1)  # (*B,)
        focal = focal_loss(logits, bins, self.gamma)[row_valid].mean()
        vf = valid_flat.to(offset.dtype)  # (*B, H*A)
        offset_mse = ((offset - residual).pow(2) * vf).sum() / vf.sum().clamp_min(1.0)
        loss = focal + self.offset_weight * offset_mse
        accuracy = (logits.argmax(-1) == bins)[row_valid].float().mean()
        return TensorDict(
            {
                self.loss_name: loss,
                "focal": focal.detach(),
                "offset_mse": offset_mse.detach(),
                "bin_accuracy": accuracy.detach(),
            },
            batch_size=[],
        )
