"""The recipe's config schema: every key of ``recipes/configs/metaworld.yaml`` (and its presets) with its type.

The YAML holds the values and, in its comments, where each comes from; this module holds the types, as
OmegaConf structured configs (dataclasses). :func:`typed_config` merges a composed config onto the schema,
so a value of the wrong type (``demos.num=abc``), a key the recipe does not know (``demos.nmu=3``) or a key
missing from a user's own YAML fails before any work, with the key named; ranges and the allowed words of
the string switches are checked by :func:`postbc.pipeline.config_checks.check_config` after it.

Example:
    >>> from omegaconf import OmegaConf
    >>> cfg = OmegaConf.load("recipes/configs/metaworld.yaml")
    >>> cfg.pop("hydra")
    {'run': {'dir': '${run_dir}/hydra'}}
    >>> typed_config(cfg).policy.horizon
    4
    >>> cfg.demos.num = "abc"
    >>> typed_config(cfg)
    Traceback (most recent call last):
    ...
    ValueError: demos.num: Value 'abc' of type 'str' could not be converted to Integer
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException


@dataclass
class EnvConfig:
    task: str = MISSING
    max_episode_steps: int = MISSING
    reward: str = MISSING
    gamma: float = MISSING


@dataclass
class DemosConfig:
    num: int = MISSING
    noise_std: float = MISSING
    only_success: bool = MISSING
    source: Optional[str] = None  # noqa: UP045 (OmegaConf reads typing.Optional, not `X | None`)
    format: str = "auto"
    observation_keys: Optional[list[str]] = None  # noqa: UP045
    filter_key: Optional[str] = None  # noqa: UP045


@dataclass
class PolicyConfig:
    family: str = MISSING
    horizon: int = MISSING
    action_steps: int = MISSING
    width: int = MISSING
    num_blocks: int = MISSING
    num_inference_steps: int = MISSING


@dataclass
class PosteriorConfig:
    num_members: int = MISSING
    hidden_sizes: list[int] = MISSING
    covariance: str = MISSING
    bootstrap: str = MISSING
    stopping: str = MISSING
    steps: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    alpha: float = MISSING
    beta: float = MISSING


@dataclass
class PretrainConfig:
    method: Any = MISSING  # one name or a list of names
    sigma: float = MISSING
    steps: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    checkpoint_every: int = MISSING
    obs_noise_std: Any = MISSING  # a float, or one per observation entry (checked by the recipe)


@dataclass
class BestOfNConfig:
    num_samples: int = MISSING
    expectile: float = MISSING
    width: int = MISSING
    utd_ratio: float = MISSING
    num_qvalue_nets: int = MISSING
    aggregate: str = MISSING
    demo_fraction: float = MISSING
    base_rounds: int = MISSING
    prefit_updates: int = MISSING
    time_limit: str = MISSING


@dataclass
class DSRLConfig:
    hidden: int = MISSING
    num_layers: int = MISSING
    warmup_steps: int = MISSING
    utd_ratio: float = MISSING
    frames_per_batch: int = MISSING
    reward_scale: float = MISSING
    alpha_init: float = MISSING
    alpha_lr: float = MISSING
    max_alpha: float = MISSING
    tau: float = MISSING
    target_entropy: float | None = MISSING  # None: DSRL's 0 on the unit box
    normalize_obs: bool = MISSING
    noise_bound: float = MISSING
    unit_box: bool = MISSING
    na_demo_fraction: float = MISSING
    distill_cache: bool = MISSING
    mc_prefit_updates: int = MISSING
    time_limit: str = MISSING
    collector_backend: str = MISSING
    num_collectors: int = MISSING


@dataclass
class DPPOConfig:
    finetune_steps: int = MISSING
    num_epochs: int = MISSING
    minibatch_size: int = MISSING
    critic_warmup_batches: int = MISSING
    critic_width: int = MISSING
    actor_lr: float = MISSING
    critic_lr: float = MISSING
    reward_scale: float = MISSING


@dataclass
class FilteredBCConfig:
    episodes_per_round: int = MISSING
    updates_per_round: int = MISSING
    lr: float = MISSING
    exploration_std: float = MISSING


@dataclass
class FinetuneConfig:
    method: str = MISSING
    env_steps: int = MISSING
    frames_per_batch: int = MISSING
    best_of_n: BestOfNConfig = field(default_factory=BestOfNConfig)
    dsrl: DSRLConfig = field(default_factory=DSRLConfig)
    dppo: DPPOConfig = field(default_factory=DPPOConfig)
    filtered_bc: FilteredBCConfig = field(default_factory=FilteredBCConfig)


@dataclass
class ReplayBufferConfig:
    size: int = MISSING
    batch_size: int = MISSING


@dataclass
class OptimConfig:
    lr: float = MISSING


@dataclass
class LossConfig:
    tau_target: float = MISSING


@dataclass
class CollectorConfig:
    num_envs: int = MISSING


@dataclass
class EvalConfig:
    episodes: int = MISSING
    split: str = MISSING
    points: int = MISSING
    other_actor_episodes: int = MISSING
    diagnostic_demo_split: bool = MISSING


@dataclass
class LoggerConfig:
    backend: str = MISSING
    project: str = MISSING


@dataclass
class RecipeConfig:
    """The whole config of the recipe (every benchmark: Meta-World, robosuite, Push-T, PointMaze, Fetch)."""

    run_dir: str = MISSING
    cache_dir: str = MISSING
    resume: bool = MISSING
    resume_force: bool = MISSING
    seeds: list[int] = MISSING
    threads: int = MISSING
    progress: bool = MISSING
    env: EnvConfig = field(default_factory=EnvConfig)
    demos: DemosConfig = field(default_factory=DemosConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    posterior: PosteriorConfig = field(default_factory=PosteriorConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    replay_buffer: ReplayBufferConfig = field(default_factory=ReplayBufferConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)


MetaWorldConfig = RecipeConfig  # deprecated name (the schema serves every benchmark, not only Meta-World)


def typed_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` merged onto :class:`RecipeConfig`: every value converted to its key's type, or a ``ValueError``.

    The error names the key (``seeds[1]: Value 'abc' ...``, ``demos.nmu: Key 'nmu' not in 'DemosConfig'``,
    ``missing keys: env.gamma``). The result is in struct mode like Hydra's config, and its interpolations
    (``run_dir``) are kept.
    """
    try:
        typed = OmegaConf.merge(OmegaConf.structured(RecipeConfig), cfg)
    except OmegaConfBaseException as e:
        raise ValueError(f"{e.full_key}: {str(e).splitlines()[0]}") from e
    missing = sorted(OmegaConf.missing_keys(typed))
    if missing:
        raise ValueError(f"missing keys: {', '.join(missing)} (the recipe's config sets every key of RecipeConfig)")
    return typed
