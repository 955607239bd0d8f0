"""Regression BC losses: MSE for :class:`~postbc.modules.regression.RegressionPolicy`, Gaussian NLL
for :class:`~postbc.modules.regression.GaussianRegressionPolicy`, both over normalized chunks.

.. math::

    \\mathcal{L}_{\\text{MSE}} = \\mathbb{E} \\| f_\\theta(s) - a \\|^2, \\qquad
    \\mathcal{L}_{\\text{NLL}} = -\\mathbb{E} \\log \\mathcal{N}(a; \\mu_\\theta(s), \\sigma_\\theta(s)^2)

both averaged over the non-pad entries (see :mod:`postbc.losses.base`).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from postbc.modules import GaussianRegressionPolicy, RegressionPolicy
    >>> batch = TensorDict(observation=torch.randn(8, 3), action=torch.rand(8, 4, 2) * 2 - 1, batch_size=[8])
    >>> RegressionLoss(RegressionPolicy(3, 2, horizon=4, width=16, num_blocks=1))(batch)["loss_regression"].shape
    torch.Size([])
    >>> GaussianNLLLoss(GaussianRegressionPolicy(3, 2, horizon=4, width=16, num_blocks=1))(batch)["loss_nll"].shape
    torch.Size([])
"""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase

from postbc.losses.base import ChunkBCLoss, masked_mean


class RegressionLoss(ChunkBCLoss):
    """MSE between ``policy.predict(s)`` and the normalized target chunk.

    Keys read: ``observation``, ``action``, ``action_is_pad`` (optional). Output: "loss_regression".
    """

    loss_name = "loss_regression"

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        obs_n, target, valid = self.read_batch(tensordict)
        err = (self.policy.predict(obs_n) - target).pow(2)  # (*B, H, A)
        return TensorDict({self.loss_name: masked_mean(err, valid)}, batch_size=[])


class GaussianNLLLoss(ChunkBCLoss):
    """Negative log-likelihood of the normalized target under ``policy.distribution(s)``.

    Keys read: ``observation``, ``action``, ``action_is_pad`` (optional).
    Output: "loss_nll" and "std_mean" (mean predicted sigma over valid entries, detached).
    """

    loss_name = "loss_nll"

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        obs_n, target, valid = self.read_batch(tensordict)
        dist = self.policy.distribution(obs_n)
        nll = -dist.log_prob(target)  # (*B, H, A)
        return TensorDict(
            {self.loss_name: masked_mean(nll, valid), "std_mean": masked_mean(dist.stddev.detach(), valid)},
            batch_size=[],
        )
