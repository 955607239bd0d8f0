"""Scale-out: studies as Ray tasks, collection on Ray, data-parallel pretraining and sharded ensembles.

- :func:`run_study` / :class:`Run`: a grid of independent runs in this process or as Ray tasks, resumable
  run by run, a lost worker's run resubmitted (:mod:`postbc.distributed.study`).
- :func:`make_collector`: a TorchRL ``Collector`` here or TorchRL's ``RayCollector`` with remote
  collectors whose policy weights TorchRL syncs (:mod:`postbc.distributed.collectors`); DSRL takes it
  as ``finetune_dsrl(..., collector_backend="ray", num_collectors=2)``.
- :func:`init_from_env`, :func:`fit_ensemble_sharded` and ``pretrain(..., data_parallel=True)``: one
  process per rank under ``torchrun`` (:mod:`postbc.distributed.ddp`).
- A grid cell to try it with: :func:`postbc.examples.bandit_run`, a complete PostBC run of a few seconds.
"""

from postbc._moved import moved_names
from postbc.distributed.collectors import make_collector
from postbc.distributed.ddp import fit_ensemble_sharded, init_from_env
from postbc.distributed.study import Run, run_study

__all__ = ["Run", "fit_ensemble_sharded", "init_from_env", "make_collector", "run_study"]

# helpers this package exported before; still importable from here, with a DeprecationWarning
__getattr__ = moved_names(__name__, {"member_range": "postbc.distributed.ddp"})
