"""BC vs sigma-BC vs PostBC on a benchmark task: demos -> ensemble -> pretrain -> finetune -> evaluate.

The Hydra entry point of the recipe; its stages are library code in :mod:`postbc.pipeline` (one module per
stage, :func:`postbc.pipeline.run` the whole run). Hyperparameters are documented in
``recipes/configs/metaworld.yaml``; the other files of ``recipes/configs/`` are presets of other benchmarks
(robosuite, Push-T, PointMaze, Fetch: ``env.task`` takes any full env name, e.g. ``robosuite/lift``).

For each seed (a new demo subset per seed, shared by every pretraining method):

1. demos: ``demos.num`` successful episodes of the noisy scripted expert on the "demo" config pool;
2. (postbc) a bootstrapped :class:`~postbc.posterior.PosteriorEnsemble` and its per-state noise factors;
3. pretrain each method in ``pretrain.method`` (bc: clean targets; sigma_bc: IsotropicNoise;
   postbc: PosteriorNoise) with the identical normalizer, policy and optimizer;
4. finetune with ``finetune.method`` on the "finetune" config pool, evaluating on the disjoint "eval"
   pool (``eval.episodes`` per point); the pretrained policy is the curve's first point.

Stages 1-3 are cached under ``cache_dir`` keyed by a hash of their inputs; finetuning loops checkpoint
into ``run_dir``. ``resume=true`` continues a killed run. Outputs in ``run_dir``: ``config.yaml``,
``commit.txt``, ``seeds.json``, ``results.json`` (written after every (method, seed)), ``curves.png``,
``logs/`` (CSV or offline wandb) and the printed summary table.

Run::

    .venv/bin/python -m recipes.metaworld_recipe                          # defaults (push-v3, 5 demos)
    .venv/bin/python -m recipes.metaworld_recipe demos.num=3 pretrain.method=[bc,postbc] finetune.method=none
    .venv/bin/python -m recipes.metaworld_recipe resume=true              # continue a killed run
    .venv/bin/python -m recipes.metaworld_recipe --config-name robosuite_lift finetune.method=dsrl_na

(from the repository root: the recipes are modules of the ``recipes`` package, run with ``-m``).

The names this module held before its stages moved (``recipes.metaworld_recipe.demo_stage``, ...) still
resolve, to their homes in :mod:`postbc.pipeline`, with a ``DeprecationWarning``.
"""

from __future__ import annotations

import logging
import os

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from postbc._moved import moved_names
from postbc.pipeline import run

# the names this module defined before the move -> the postbc.pipeline module that holds them now
MOVED = {
    "schema": ("typed_config", "RecipeConfig", "MetaWorldConfig"),
    "config_checks": ("PRETRAIN_METHODS", "FINETUNE_METHODS", "FAMILIES", "EPISODE_LIMIT", "MW_EPISODE_LIMIT",
                      "task_name", "as_list", "check_config", "obs_noise_std"),
    "envs": ("make_base_env", "make_chunk_env", "action_spec", "NORMALIZED_OBSERVATION", "normalized_observation",
             "TIMED_OBSERVATION", "with_time_feature", "with_time_feature_rows", "append_finetune_tail",
             "append_reward_scale"),
    "demos": ("demo_inputs", "expert_demo_inputs", "demo_stage", "file_demo_inputs", "file_demo_stage",
              "source_fingerprint", "_fingerprint", "check_demo_sizes", "fit_normalizer"),
    "ensemble": ("ensemble_inputs", "ensemble_stage", "ensemble_report"),
    "pretraining": ("PRETRAIN_FORMAT", "make_policy", "pretrain_inputs", "pretrain_stage"),
    "evaluation": ("make_logger", "eval_point"),
    "finetune_data": ("BEST_OF_N_NEXT_KEYS", "best_of_n_critic_key", "demo_chunk_rows", "demo_critic_transitions",
                      "demo_noise_env_transitions"),
    "finetuning": ("critics", "sac_loop", "sac_from_scratch", "best_of_n_stage", "filtered_bc_stage",
                   "finetune_stage", "finetune_best_of_n", "finetune_filtered_bc", "make_best_of_n"),
    "runner": ("run_one", "summarize"),
}  # fmt: skip
__getattr__ = moved_names(__name__, {name: f"postbc.pipeline.{module}" for module, names in MOVED.items()
                                     for name in names})  # fmt: skip


def run_recipe(cfg: DictConfig) -> None:
    """What every recipe entry point runs on the config Hydra composed (``recipes.robosuite_recipe`` too)."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    run(cfg, hydra_output=HydraConfig.get().runtime.output_dir)  # a config that fails its checks leaves no folder


@hydra.main(config_path="configs", config_name="metaworld", version_base=None)
def main(cfg: DictConfig) -> None:
    run_recipe(cfg)


if __name__ == "__main__":
    main()
