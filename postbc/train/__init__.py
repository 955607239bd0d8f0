"""Small, reusable training loops that take built objects (no config)."""

from postbc._moved import moved_names
from postbc.losses.best_of_n import best_of_n_loss, make_best_of_n  # noqa: F401  (documented in postbc.losses, their home)
from postbc.train.checkpoint import load_checkpoint, save_checkpoint
from postbc.train.driver import CollectorFinetuner, Finetuner, run_finetuning
from postbc.train.dsrl_policies import GaussianNoisePolicy
from postbc.train.dsrl_updater import DSRLUpdater
from postbc.train.finetune_best_of_n import BestOfNFinetuner, finetune_best_of_n
from postbc.train.finetune_dppo import DPPOFinetuner, finetune_dppo
from postbc.train.finetune_dsrl import DSRLFinetuner, finetune_dsrl
from postbc.train.finetune_filtered_bc import FilteredBCFinetuner, finetune_filtered_bc
from postbc.train.pretrain import pretrain
from postbc.train.schedule import FinetuneSchedule

__all__ = [
    "BestOfNFinetuner",
    "CollectorFinetuner",
    "DPPOFinetuner",
    "DSRLFinetuner",
    "DSRLUpdater",
    "FilteredBCFinetuner",
    "FinetuneSchedule",
    "Finetuner",
    "GaussianNoisePolicy",
    "finetune_best_of_n",
    "finetune_dppo",
    "finetune_dsrl",
    "finetune_filtered_bc",
    "load_checkpoint",
    "pretrain",
    "run_finetuning",
    "save_checkpoint",
]

# helpers this package exported before; still importable from here, with a DeprecationWarning
__getattr__ = moved_names(
    __name__,
    {
        "ema_decay": "postbc.train.pretrain",
        "rng_state": "postbc.train.checkpoint",
        "set_rng_state": "postbc.train.checkpoint",
        "warmup_cosine": "postbc.train.pretrain",
    },
)
