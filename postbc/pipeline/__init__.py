"""The recipe's building blocks: seeded streams, the stage cache, run directories.

Recipes (and the benchmarks built on them) own configs; these helpers take plain Python values, so they are
importable without Hydra.

* :func:`stream_seed`: the seed of one named random stream of a run (training envs, evaluation, ...).
* :class:`StageCache` keys a stage's output (demos, ensemble annotations, checkpoints) by a hash of the
  inputs that determine it (:func:`stable_hash`); a stage is recomputed only when those inputs change.
* :func:`make_run_dir` writes the resolved config, the git commit and the seeds of a run, and refuses a
  resume whose config differs (:func:`config_diff`).

The atomic writes they use are in :mod:`postbc.files`, the statistics in :mod:`postbc.metrics` and the
learning-curve plots in :mod:`postbc.plots`.

Example:
    >>> from postbc.pipeline import stream_seed
    >>> stream_seed("eval", 0)
    10000
"""

from postbc.pipeline.cache import StageCache, stable_hash
from postbc.pipeline.run_dir import RESUME_IGNORED, config_diff, git_commit, make_run_dir
from postbc.pipeline.seeds import SEED_STREAMS, stream_seed

__all__ = [
    "RESUME_IGNORED", "SEED_STREAMS", "StageCache", "config_diff", "git_commit", "make_run_dir", "stable_hash",
    "stream_seed",
]
