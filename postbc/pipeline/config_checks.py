"""The recipe config's checks: the allowed words of its switches, its ranges, and the readers they share.

:func:`check_config` types a composed config with the schema (:func:`postbc.pipeline.schema.typed_config`),
then checks its switches, lists and ranges up front, every message naming its key; every stage takes the
config it returns.

Example:
    >>> from omegaconf import OmegaConf
    >>> task_name(OmegaConf.create({"env": {"task": "push-v3"}})), as_list("bc")
    ('metaworld/push-v3', ['bc'])
"""

from __future__ import annotations

from omegaconf import DictConfig, ListConfig, OmegaConf

from postbc.pipeline.schema import typed_config

PRETRAIN_METHODS = ("bc", "sigma_bc", "postbc", "scratch")  # scratch: no pretraining (only with finetune.method=sac)
FINETUNE_METHODS = ("dsrl", "dsrl_na", "dppo", "best_of_n", "filtered_bc", "sac", "none")  # sac: from scratch
FAMILIES = ("diffusion", "flow")
# the episode length the benchmarks' envs end on themselves (Meta-World's 500 steps): below it the recipe cuts
# the episode with its own step counter (``episode_steps``)
EPISODE_LIMIT = 500
MW_EPISODE_LIMIT = EPISODE_LIMIT  # deprecated name (it serves every benchmark, not only Meta-World)


def task_name(cfg) -> str:
    """The env of ``env.task``: a Meta-World task name ("push-v3") or any full env name ("robosuite/lift")."""
    return cfg.env.task if "/" in cfg.env.task else f"metaworld/{cfg.env.task}"


def as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) or OmegaConf.is_list(x) else [x]


def check_config(cfg) -> DictConfig:
    """The config typed and validated up front, every message naming its key; returns the typed config.

    Types and key names come from the schema (:func:`postbc.pipeline.schema.typed_config`), then the
    switches, lists and ranges are checked here.
    """
    cfg = typed_config(cfg)
    _check_numbers(cfg)
    obs_noise_std(cfg)  # a float or a list, every entry >= 0
    methods = as_list(cfg.pretrain.method)
    if not methods:
        raise ValueError("pretrain.method: empty list; give at least one of " + str(PRETRAIN_METHODS))
    for m in methods:
        if m not in PRETRAIN_METHODS:
            raise ValueError(f"pretrain.method: {m!r} is not one of {PRETRAIN_METHODS}")
    if cfg.finetune.method not in FINETUNE_METHODS:
        raise ValueError(f"finetune.method: {cfg.finetune.method!r} is not one of {FINETUNE_METHODS}")
    if (cfg.finetune.method == "sac") != (methods == ["scratch"]):
        raise ValueError(f"finetune.method=sac (SAC from scratch) goes with pretrain.method=scratch and only with it; "
                         f"got finetune.method={cfg.finetune.method!r}, pretrain.method={methods}")  # fmt: skip
    if cfg.policy.family not in FAMILIES:
        raise ValueError(f"policy.family: {cfg.policy.family!r} is not one of {FAMILIES}")
    if cfg.finetune.method == "dppo" and cfg.policy.family != "diffusion":
        raise ValueError("finetune.method=dppo needs policy.family=diffusion (a denoising chain)")
    if cfg.posterior.stopping not in ("steps", "oob"):
        raise ValueError(f"posterior.stopping: {cfg.posterior.stopping!r} is not one of ('steps', 'oob')")
    if not 0.0 <= float(cfg.posterior.beta) <= 1.0:
        raise ValueError(f"posterior.beta: need a share in [0, 1], got {cfg.posterior.beta!r}")
    if cfg.env.reward not in ("sparse", "dense"):
        raise ValueError(f"env.reward: {cfg.env.reward!r} is not one of ('sparse', 'dense')")
    if cfg.logger.backend not in ("csv", "wandb", "none"):
        raise ValueError(f"logger.backend: {cfg.logger.backend!r} is not one of ('csv', 'wandb', 'none')")
    d = cfg.finetune.dsrl
    if d.collector_backend not in ("local", "ray"):
        raise ValueError(f"finetune.dsrl.collector_backend: {d.collector_backend!r} is not one of ('local', 'ray')")
    if d.num_collectors < 1 or (d.collector_backend == "local" and d.num_collectors != 1):
        raise ValueError(f"finetune.dsrl.num_collectors={d.num_collectors}: >= 1, and 1 with collector_backend=local")
    for name in ("dsrl", "best_of_n"):
        limit = cfg.finetune[name].time_limit
        if limit not in ("terminal", "bootstrap"):
            raise ValueError(f"finetune.{name}.time_limit: {limit!r} is not one of ('terminal', 'bootstrap')")
        if limit == "terminal" and cfg.env.max_episode_steps >= EPISODE_LIMIT:
            raise ValueError(f"finetune.{name}.time_limit=terminal needs the recipe's step counter, i.e. "
                             f"env.max_episode_steps < {EPISODE_LIMIT}, got {cfg.env.max_episode_steps}")
    return cfg


def _check_numbers(cfg) -> None:
    """Ranges of the numeric settings (typed by the schema) and the seed list, before any stage runs."""
    seeds = cfg.seeds
    if len(seeds) == 0:
        raise ValueError(f"seeds: need a non-empty list of integers, got {seeds!r}")
    for s in seeds:
        if s < 0:
            raise ValueError(f"seeds: every seed must be an integer >= 0, got {s!r}")
    # the schema has typed every value already: what is left are the ranges
    positive = ["demos.num", "eval.episodes", "eval.points", "posterior.steps", "posterior.num_members",
                "pretrain.steps", "policy.horizon", "policy.action_steps", "replay_buffer.batch_size",
                "replay_buffer.size", "env.max_episode_steps", "finetune.frames_per_batch"]  # fmt: skip
    at_least = {**dict.fromkeys(positive, 1), "finetune.env_steps": 0, "finetune.dsrl.mc_prefit_updates": 0,
                "eval.other_actor_episodes": 0}
    for key, low in at_least.items():
        value = OmegaConf.select(cfg, key)
        if value < low:
            raise ValueError(f"{key}: need an integer >= {low}, got {value!r}")
    for key in ("posterior.alpha", "pretrain.sigma", "demos.noise_std"):
        value = OmegaConf.select(cfg, key)
        if not 0 <= value < float("inf"):  # NaN fails too
            raise ValueError(f"{key}: need a finite number >= 0, got {value!r}")
    for key in ("optim.lr", "finetune.dppo.actor_lr", "finetune.dppo.critic_lr", "finetune.dppo.reward_scale"):
        value = OmegaConf.select(cfg, key)
        if not 0 < value < float("inf"):
            raise ValueError(f"{key}: need a finite number > 0, got {value!r}")
    ranges = {  # key: (low, high, whether low is allowed, whether high is allowed)
        "threads": (1, float("inf"), True, False), "env.gamma": (0.0, 1.0, False, True),
        "loss.tau_target": (0.0, 1.0, False, True), "finetune.dsrl.tau": (0.0, 1.0, False, True),
        "finetune.best_of_n.expectile": (0.0, 1.0, False, False),
        "finetune.best_of_n.num_qvalue_nets": (1, float("inf"), True, False),
        "finetune.best_of_n.num_samples": (1, float("inf"), True, False),
        "finetune.best_of_n.base_rounds": (0, float("inf"), True, False),
        "finetune.best_of_n.prefit_updates": (0, float("inf"), True, False),
        "finetune.best_of_n.utd_ratio": (0.0, float("inf"), False, False),
        "finetune.best_of_n.demo_fraction": (0.0, 1.0, True, False),
        "finetune.dsrl.utd_ratio": (0.0, float("inf"), False, False),
        "finetune.dsrl.warmup_steps": (0, float("inf"), True, False),
        "finetune.dsrl.alpha_init": (0.0, float("inf"), False, False),
        "finetune.dsrl.alpha_lr": (0.0, float("inf"), False, False),
        "finetune.dsrl.noise_bound": (0.0, float("inf"), False, False),
        "finetune.dsrl.reward_scale": (0.0, float("inf"), False, False),
        "finetune.dsrl.na_demo_fraction": (0.0, 1.0, True, False),
        "finetune.dsrl.hidden": (1, float("inf"), True, False),
        "finetune.dsrl.num_layers": (1, float("inf"), True, False),
    }  # fmt: skip
    for key, (low, high, low_ok, high_ok) in ranges.items():
        value = OmegaConf.select(cfg, key)
        inside = (value >= low if low_ok else value > low) and (value <= high if high_ok else value < high)
        if not inside:  # NaN is never inside
            interval = f"{'[' if low_ok else '('}{low}, {high}{']' if high_ok else ')'}"
            raise ValueError(f"{key}: need a value in {interval}, got {value!r}")
    if cfg.finetune.dsrl.max_alpha is not None and not cfg.finetune.dsrl.max_alpha > 0:
        raise ValueError(f"finetune.dsrl.max_alpha: need a number > 0 or null, got {cfg.finetune.dsrl.max_alpha!r}")
    if cfg.eval.split not in ("eval", "finetune") and not (cfg.eval.split == "demo" and cfg.eval.diagnostic_demo_split):
        raise ValueError(f"eval.split: {cfg.eval.split!r} is not one of ('eval', 'finetune'); the demo pool "
                         "measures memorization: eval.diagnostic_demo_split=true means it")  # fmt: skip
    if cfg.policy.action_steps > cfg.policy.horizon:
        raise ValueError(f"policy.action_steps ({cfg.policy.action_steps}) must be <= policy.horizon "
                         f"({cfg.policy.horizon}): a chunk cannot execute more actions than it holds")  # fmt: skip



def obs_noise_std(cfg) -> float | tuple[float, ...] | None:
    """``pretrain.obs_noise_std`` as ObservationNoise takes it (a float or one per observation entry); None if all 0."""
    value = cfg.pretrain.obs_noise_std
    per_entry = isinstance(value, ListConfig | list | tuple)
    values = tuple(float(v) for v in value) if per_entry else (float(value),)
    if not all(v >= 0 for v in values):  # NaN fails too
        raise ValueError(f"pretrain.obs_noise_std: every std must be >= 0, got {value}")
    if not any(v > 0 for v in values):
        return None
    return values if per_entry else values[0]

