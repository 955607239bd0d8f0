"""The -1 / 0 success reward of DSRL and PostBC: TorchRL's ``SuccessReward`` shifted by -1."""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.data import TensorSpec, Unbounded
from torchrl.envs.transforms import SuccessReward

from postbc import keys


class SparseSuccessReward(SuccessReward):
    """The -1 / 0 success reward of DSRL and PostBC per base-env step: TorchRL's ``SuccessReward`` minus 1.

    TorchRL's transform writes ``1`` at success and ``0`` otherwise; this one writes ``success - 1``. Its
    reward spec stays ``Unbounded``: TorchRL 0.14's ``RewardScaling`` (the recipes' reward scale, and the
    obvious way to shift ``SuccessReward`` by -1) cannot transform the ``Bounded`` spec that
    ``SuccessReward`` declares. Append it before :class:`~postbc.transforms.ExecuteChunk` so that it sees
    every sub-step.
    Keys read: ("next", ``success_key``); written: ("next", ``reward_key``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"success": torch.tensor([[True], [False]])}, batch_size=[2])
        >>> SparseSuccessReward()(td)["reward"].squeeze(-1).tolist()
        [0.0, -1.0]
    """

    def __init__(self, success_key: NestedKey = keys.SUCCESS, reward_key: NestedKey = keys.REWARD) -> None:
        super().__init__(success_key, reward_key, scale=1.0)

    def _apply_transform(self, success: torch.Tensor) -> torch.Tensor:
        return super()._apply_transform(success) - 1.0

    def transform_reward_spec(self, reward_spec: TensorSpec) -> TensorSpec:
        reward_spec = super().transform_reward_spec(reward_spec)  # shape and dtype of the success entry
        key = self.out_keys[0]
        leaf = reward_spec[key]
        reward_spec[key] = Unbounded(shape=leaf.shape, device=leaf.device, dtype=leaf.dtype)
        return reward_spec
