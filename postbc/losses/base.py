"""Shared base of the chunk BC losses: keys, target normalization, the pad mask and the masked mean.

Every pretraining loss reads an observation ``[*B, D]``, a target chunk ``[*B, H, A]`` (env units)
and an optional pad mask ``[*B, H]`` (True = past the end of the episode). Padded entries are
excluded from the loss by a masked mean over the non-pad entries,

.. math::

    \\mathcal{L} = \\frac{\\sum_{b,h,a} m_{bh} \\ell_{bha}}{A \\sum_{b,h} m_{bh}}, \\quad m = \\lnot \\text{pad},

and, before any noising, padded target entries are replaced by the last non-pad action of the same
chunk (edge padding), so the value stored at a padded position never reaches the network either.

The loss keeps the policy as a plain submodule (its parameters are the loss's parameters) and talks
to it through public methods only.

Example:
    >>> import torch
    >>> err = torch.ones(2, 3, 1)
    >>> valid = torch.tensor([[True, True, False], [True, False, False]])
    >>> masked_mean(err, valid)
    tensor(1.)
    >>> edge_pad(torch.arange(3.).reshape(1, 3, 1), valid[:1]).flatten().tolist()
    [0.0, 1.0, 1.0]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from postbc import keys


def masked_mean(err: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``err`` ``[*B, H, A]`` over entries whose ``valid`` ``[*B, H]`` is True (0 if none is)."""
    if valid is None:
        return err.mean()
    mask = valid.unsqueeze(-1).to(err.dtype).expand_as(err)  # (*B, H, A)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def edge_pad(chunk: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Replace invalid steps of ``chunk`` ``[*B, H, A]`` by the last valid step before them (or the first valid one)."""
    if valid is None:
        return chunk
    H = chunk.shape[-2]
    idx = torch.arange(H, device=chunk.device).expand_as(valid)  # (*B, H)
    last = torch.where(valid, idx, torch.full_like(idx, -1)).cummax(-1).values  # last valid index at or before h
    first = torch.where(valid, idx, torch.full_like(idx, H)).min(-1, keepdim=True).values.clamp_max(H - 1)
    src = torch.where(last < 0, first.expand_as(last), last)  # (*B, H)
    return chunk.gather(-2, src.unsqueeze(-1).expand_as(chunk))  # (*B, H, A)


class ChunkBCLoss(LossModule):
    """Base class: keys, reading and checking a batch, normalized edge-padded targets.

    Args:
        policy: a :class:`~postbc.modules.base.GBCPolicy` (kept as ``self.policy``).

    Subclasses implement ``forward``. Keys (``set_keys`` to change them): ``observation``,
    ``action`` (the target chunk; ``"action_target"`` for PostBC), ``action_is_pad`` (optional in the data).

    A loss that draws random numbers per row (diffusion steps and noise, flow times and sources) also
    implements :meth:`draw_noise`, which writes those draws into the batch (``"loss_time"`` ``[*B]``,
    ``"loss_noise"`` ``[*B, H, A]``) from the global RNG in the order ``forward`` would draw them;
    ``forward`` uses them when present. Data-parallel pretraining draws them for the whole batch on
    every rank and then shards it, so 2 ranks x B/2 rows see exactly the draws of 1 process x B.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation: the conditioning observation ``[*B, D]``. Defaults to "observation".
            action: the target chunk ``[*B, H, A]`` in env units. Defaults to "action";
                ``set_keys(action="action_target")`` trains on a PosteriorNoise buffer.
            action_is_pad: bool ``[*B, H]``, True past the end of an episode; if absent from the
                data nothing is masked. Defaults to "action_is_pad".
        """

        observation: NestedKey = keys.OBSERVATION
        action: NestedKey = keys.ACTION
        action_is_pad: NestedKey = keys.ACTION_IS_PAD

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    loss_name: str = "loss"

    def __init__(self, policy) -> None:
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.policy = policy

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def set_keys(self, **kwargs: NestedKey) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None  # invalidate the cached in_keys

    @property
    def in_keys(self):
        if self._in_keys is None:
            tk = self.tensor_keys
            self._in_keys = [tk.observation, tk.action, tk.action_is_pad]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys = value

    @property
    def out_keys(self):
        if self._out_keys is None:
            self._out_keys = [self.loss_name]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, value):
        self._out_keys = value

    def draw_noise(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write this loss's per-row random draws into ``tensordict`` (in place; a deterministic loss draws none)."""
        return tensordict

    def _get(self, tensordict: TensorDictBase, key: NestedKey, *, required: bool = True):
        value = tensordict.get(key, None)
        if value is None and required:
            raise KeyError(
                f"{type(self).__name__}: the batch has no {key!r} entry (keys: {list(tensordict.keys(True, True))}); "
                "use loss.set_keys(...) to read another key"
            )
        return value

    def read_batch(self, tensordict: TensorDictBase):
        """``(obs_normalized [*B, D], target_normalized [*B, H, A] (edge-padded), valid [*B, H] or None)``."""
        tk = self.tensor_keys
        obs = self._get(tensordict, tk.observation)
        target = self._get(tensordict, tk.action)
        # the default pad key is optional (unchunked data has none); a key the user set must be there
        pad = self._get(tensordict, tk.action_is_pad, required=tk.action_is_pad != keys.ACTION_IS_PAD)
        H, A = self.policy.horizon, self.policy.action_dim
        if target.shape[-2:] != (H, A):
            raise ValueError(
                f"{type(self).__name__}: {tk.action!r} has shape {tuple(target.shape)}, expected [*B, {H}, {A}] "
                "(a chunk of the policy's horizon)"
            )
        valid = None
        if pad is not None:
            if pad.shape != target.shape[:-1]:
                raise ValueError(
                    f"{type(self).__name__}: {tk.action_is_pad!r} has shape {tuple(pad.shape)}, "
                    f"expected {tuple(target.shape[:-1])}"
                )
            valid = ~pad.bool()
        obs_n = self.policy.normalize_obs(obs)
        target_n = edge_pad(self.policy.normalize_action(target), valid)
        return obs_n, target_n, valid
