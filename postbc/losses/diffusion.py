"""The denoising (epsilon-prediction) loss of a :class:`~postbc.modules.diffusion.DiffusionPolicy`.

For a normalized target chunk ``x_0`` ``[*B, H, A]``, ``t ~ U{0, ..., T-1}`` per sample and
``eps ~ N(0, I)``:

.. math::

    \\mathcal{L} = \\mathbb{E}\\, \\big\\| \\epsilon_\\theta(x_t, t, s) - \\epsilon \\big\\|^2,
    \\quad x_t = \\sqrt{\\bar\\alpha_t} x_0 + \\sqrt{1 - \\bar\\alpha_t} \\epsilon

averaged over the non-pad entries (see :mod:`postbc.losses.base`). PostBC is the same loss on
posterior-noised targets: ``loss.set_keys(action="action_target")``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules import DiffusionPolicy
    >>> policy = DiffusionPolicy(3, 2, horizon=4, width=32, num_blocks=1)
    >>> loss = DiffusionLoss(policy)
    >>> batch = TensorDict(observation=torch.randn(8, 3), action_target=torch.rand(8, 4, 2) * 2 - 1,
    ...                    action_is_pad=torch.zeros(8, 4, dtype=torch.bool), batch_size=[8])
    >>> loss.set_keys(action="action_target")
    >>> out = loss(batch)
    >>> out["loss_diffusion"].backward()
    >>> sorted(out.keys())
    ['loss_diffusion', 'pad_fraction', 'target_abs_max']
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from postbc import keys
from postbc.losses.base import ChunkBCLoss, masked_mean


class DiffusionLoss(ChunkBCLoss):
    """Epsilon-prediction MSE over uniformly drawn diffusion steps (Ho et al.; Chi et al.).

    Args:
        policy: a :class:`~postbc.modules.diffusion.DiffusionPolicy` (anything exposing ``schedule``,
            ``predict_epsilon``, ``normalize_obs``/``normalize_action``, ``horizon``, ``action_dim``).

    Keys read: ``observation``, ``action`` (target chunk), ``action_is_pad`` (optional).
    Output: "loss_diffusion" (differentiable), "pad_fraction" and "target_abs_max" (the largest
    absolute normalized target, a cheap check of the normalization; detached).
    """

    loss_name = "loss_diffusion"

    def _draw(self, shape: torch.Size, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Diffusion steps ``t`` ``[*B]`` and noise ``eps`` ``[*B, H, A]`` for targets of ``shape``, in this order."""
        t = torch.randint(0, self.policy.schedule.num_train_steps, shape[:-2], device=device)  # (*B,)
        return t, torch.randn(shape, device=device)

    def draw_noise(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Draw the diffusion steps ``t`` ``[*B]`` and noise ``eps`` ``[*B, H, A]`` into "loss_time" / "loss_noise"."""
        target = self._get(tensordict, self.tensor_keys.action)
        t, eps = self._draw(target.shape, target.device)
        return tensordict.update({keys.LOSS_TIME: t, keys.LOSS_NOISE: eps})

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        obs_n, x0, valid = self.read_batch(tensordict)
        policy = self.policy
        t, eps = tensordict.get(keys.LOSS_TIME, None), tensordict.get(keys.LOSS_NOISE, None)
        if t is None or eps is None:
            t, eps = self._draw(x0.shape, x0.device)
        x_t = policy.schedule.add_noise(x0, eps, t)
        err = (policy.predict_epsilon(x_t, t, obs_n) - eps).pow(2)  # (*B, H, A)
        loss = masked_mean(err, valid)
        pad_fraction = torch.zeros((), device=loss.device) if valid is None else 1 - valid.float().mean()
        return TensorDict(
            {
                self.loss_name: loss,
                "pad_fraction": pad_fraction.detach(),
                "target_abs_max": x0.detach().abs().max(),
            },
            batch_size=[],
        )
