"""Pretraining and finetuning losses, all TorchRL :class:`~torchrl.objectives.LossModule` subclasses with ``set_keys``.

PostBC is a key remap on any pretraining loss: ``loss.set_keys(action="action_target")`` on a buffer
whose transform is :class:`postbc.transforms.PosteriorNoise`.
"""

from postbc._moved import moved_names
from postbc.losses.base import ChunkBCLoss
from postbc.losses.best_of_n import best_of_n_loss, make_best_of_n
from postbc.losses.bet import BeTLoss
from postbc.losses.diffusion import DiffusionLoss
from postbc.losses.dppo import DPPOLoss, clip_epsilon_schedule, make_dppo
from postbc.losses.dsrl import make_chunk_sac, make_dsrl_na, make_dsrl_sac, make_noise_actor
from postbc.losses.dsrl_na import DSRLNALoss
from postbc.losses.flow import FlowMatchingLoss
from postbc.losses.regression import GaussianNLLLoss, RegressionLoss
from postbc.losses.tokens import TokenLoss

__all__ = [
    "BeTLoss",
    "ChunkBCLoss",
    "DPPOLoss",
    "DSRLNALoss",
    "DiffusionLoss",
    "FlowMatchingLoss",
    "GaussianNLLLoss",
    "RegressionLoss",
    "TokenLoss",
    "best_of_n_loss",
    "clip_epsilon_schedule",
    "make_best_of_n",
    "make_dppo",
    "make_dsrl_na",
    "make_dsrl_sac",
    "make_chunk_sac",
    "make_noise_actor",
]

# helpers this package exported before; still importable from here, with a DeprecationWarning
__getattr__ = moved_names(
    __name__,
    {
        "edge_pad": "postbc.losses.base",
        "masked_mean": "postbc.losses.base",
        "focal_loss": "postbc.losses.bet",
    },
)
