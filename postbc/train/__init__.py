"""Small, reusable training loops that take built objects (no config)."""

from postbc.losses.best_of_n import best_of_n_loss, make_best_of_n  # noqa: F401  (documented in postbc.losses, their home)
from postbc.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.driver import CollectorFinetuner, Finetuner, run_finetuning
from postbc.train.finetune_best_of_n import BestOfNFinetuner, finetune_best_of_n
from postbc.train.finetune_dppo import DPPOFinetuner, finetune_dppo
from postbc.train.finetune_dsrl import DSRLFinetuner, DSRLUpdater, GaussianNoisePolicy, finetune_dsrl
from postbc.train.finetune_filtered_bc import FilteredBCFinetuner, finetune_filtered_bc
from postbc.train.pretrain import ema_decay, pretrain, warmup_cosine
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
    "ema_decay",
    "finetune_best_of_n",
    "finetune_dppo",
    "finetune_dsrl",
    "finetune_filtered_bc",
    "load_checkpoint",
    "pretrain",
    "rng_state",
    "run_finetuning",
    "save_checkpoint",
    "set_rng_state",
    "warmup_cosine",
]
