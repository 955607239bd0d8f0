"""The conditional flow-matching loss of a :class:`~postbc.modules.flow.FlowPolicy`.

With the normalized target chunk ``x_1`` ``[*B, H, A]``, ``x_0 ~ N(0, I)`` and ``t ~ U[0, 1]`` per sample,

.. math::

    \\mathcal{L} = \\mathbb{E}\\, \\big\\| v_\\theta((1 - t) x_0 + t x_1, t, s) - (x_1 - x_0) \\big\\|^2

averaged over the non-pad entries (see :mod:`postbc.losses.base`).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules import FlowPolicy
    >>> loss = FlowMatchingLoss(FlowPolicy(3, 2, horizon=4, width=32, num_blocks=1))
    >>> batch = TensorDict(observation=torch.randn(8, 3), action=torch.rand(8, 4, 2) * 2 - 1, batch_size=[8])
    >>> loss(batch)["loss_flow"].backward()
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from postbc import keys
from postbc.losses.base import ChunkBCLoss, masked_mean


class FlowMatchingLoss(ChunkBCLoss):
    """Velocity regression on the linear noise-to-data path (rectified flow / CFM).

    Args:
        policy: a :class:`~postbc.modules.flow.FlowPolicy` (anything with ``predict_velocity``).

    Keys read: ``observation``, ``action`` (target chunk), ``action_is_pad`` (optional).
    Output: "loss_flow" (differentiable) and "pad_fraction" (detached).
    """

    loss_name = "loss_flow"

    @staticmethod
    def _draw(shape: torch.Size, device) -> tuple[torch.Tensor, torch.Tensor]:
        """The source ``x0`` ``[*B, H, A]`` and the times ``t`` ``[*B]`` for targets of ``shape``, in this order."""
        x0 = torch.randn(shape, device=device)
        return x0, torch.rand(shape[:-2], device=device)

    def draw_noise(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Draw the source ``x0`` ``[*B, H, A]`` and the times ``t`` ``[*B]`` into "loss_noise" / "loss_time"."""
        target = self._get(tensordict, self.tensor_keys.action)
        x0, t = self._draw(target.shape, target.device)
        return tensordict.update({keys.LOSS_NOISE: x0, keys.LOSS_TIME: t})

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        obs_n, x1, valid = self.read_batch(tensordict)
        x0, t = tensordict.get(keys.LOSS_NOISE, None), tensordict.get(keys.LOSS_TIME, None)
        if x0 is None or t is None:
            x0, t = self._draw(x1.shape, x1.device)
        tb = t.reshape(*t.shape, 1, 1)  # (*B, 1, 1)
        x_t = (1 - tb) * x0 + tb * x1
        err = (self.policy.predict_velocity(x_t, t, obs_n) - (x1 - x0)).pow(2)  # (*B, H, A)
        loss = masked_mean(err, valid)
        pad_fraction = torch.zeros((), device=loss.device) if valid is None else 1 - valid.float().mean()
        return TensorDict({self.loss_name: loss, "pad_fraction": pad_fraction.detach()}, batch_size=[])
