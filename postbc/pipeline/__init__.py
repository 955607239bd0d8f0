"""The recipe as library code: its config, its stages, the stage cache, seeded streams and run directories.

A recipe (``recipes/metaworld_recipe.py`` and its presets under ``recipes/configs/``) is a thin Hydra entry
point over :func:`run`; studies and benchmarks import the stages from here. Every stage takes the typed,
checked config (:func:`check_config`) and plain built objects:

==================================  ====================================================================
``postbc.pipeline.schema``          :class:`RecipeConfig` (every key: type, default, doc, checks), :func:`typed_config`
``postbc.pipeline.config_checks``   :func:`check_config` (the entry check, deprecated keys), :func:`task_name`
``postbc.pipeline.envs``            :func:`make_base_env`, :func:`make_chunk_env`, the finetuning transforms
``postbc.pipeline.demos``           stage 1: :func:`demo_stage` (scripted expert or a file), :func:`fit_normalizer`
``postbc.pipeline.ensemble``        stage 2: :func:`ensemble_stage` (posterior ensemble, annotated demos)
``postbc.pipeline.pretraining``     stage 3: :func:`pretrain_stage` (BC, sigma-BC, PostBC)
``postbc.pipeline.finetune_data``   the demos as chunk transitions for the finetuning critics
``postbc.pipeline.finetuning``      stage 4: :func:`finetune_stage` (DSRL, DSRL-NA, DPPO, Best-of-N, ...)
``postbc.pipeline.evaluation``      :func:`eval_point`, :func:`coverage_point`, :func:`make_logger`
``postbc.pipeline.runner``          :func:`run` (the whole recipe), :func:`run_one`, :func:`summarize`
==================================  ====================================================================

The building blocks take plain Python values, so they are importable without Hydra:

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

from postbc._moved import moved_names
from postbc.pipeline.cache import StageCache, stable_hash
from postbc.pipeline.config_checks import (
    EPISODE_LIMIT,
    FAMILIES,
    FINETUNE_METHODS,
    PRETRAIN_METHODS,
    check_config,
    task_name,
)
from postbc.pipeline.demos import demo_inputs, demo_stage, fit_normalizer
from postbc.pipeline.ensemble import ensemble_inputs, ensemble_report, ensemble_stage
from postbc.pipeline.envs import (
    NORMALIZED_OBSERVATION,
    TIMED_OBSERVATION,
    append_finetune_tail,
    configuration_envs,
    make_base_env,
    make_chunk_env,
    normalized_observation,
)
from postbc.pipeline.evaluation import coverage_point, eval_point, make_logger
from postbc.pipeline.finetuning import finetune_stage
from postbc.pipeline.pretraining import make_policy, pretrain_inputs, pretrain_stage
from postbc.pipeline.run_dir import config_diff, git_commit, make_run_dir
from postbc.pipeline.runner import run, run_one, summarize
from postbc.pipeline.schema import RecipeConfig, typed_config
from postbc.pipeline.seeds import SEED_STREAMS, stream_seed

__all__ = [
    "EPISODE_LIMIT", "FAMILIES", "FINETUNE_METHODS", "NORMALIZED_OBSERVATION", "PRETRAIN_METHODS", "SEED_STREAMS",
    "TIMED_OBSERVATION", "RecipeConfig", "StageCache", "append_finetune_tail", "check_config", "config_diff",
    "configuration_envs", "coverage_point",
    "demo_inputs", "demo_stage", "ensemble_inputs", "ensemble_report", "ensemble_stage", "eval_point",
    "finetune_stage", "fit_normalizer", "git_commit", "make_base_env", "make_chunk_env", "make_logger", "make_policy",
    "make_run_dir", "normalized_observation", "pretrain_inputs", "pretrain_stage", "run", "run_one", "stable_hash",
    "stream_seed", "summarize", "task_name", "typed_config",
]  # fmt: skip

# the stages' helpers the package exported before its __all__ kept the user-facing names -> their modules
_HELPERS = {
    "config_checks": ("as_list", "obs_noise_std"),
    "demos": ("check_demo_sizes", "expert_demo_inputs", "file_demo_inputs", "file_demo_stage", "source_fingerprint"),
    "envs": ("action_spec", "append_reward_scale", "with_time_feature", "with_time_feature_rows"),
    "finetune_data": ("BEST_OF_N_NEXT_KEYS", "best_of_n_critic_key", "demo_chunk_rows", "demo_critic_transitions",
                      "demo_noise_env_transitions"),
    "finetuning": ("best_of_n_stage", "critics", "filtered_bc_stage", "sac_from_scratch", "sac_loop"),
    "pretraining": ("PRETRAIN_FORMAT",),
    "run_dir": ("RESUME_IGNORED",),
}  # fmt: skip
__getattr__ = moved_names(__name__, {name: f"postbc.pipeline.{module}" for module, names in _HELPERS.items()
                                     for name in names})  # fmt: skip
