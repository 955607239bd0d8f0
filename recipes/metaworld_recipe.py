"""BC vs sigma-BC vs PostBC on a Meta-World v3 task: demos -> ensemble -> pretrain -> finetune -> evaluate.

Reads top to bottom: every stage is a function that takes the config and built objects and calls
the library (postbc.data, postbc.posterior, postbc.train, postbc.evaluate). Hyperparameters are
documented in ``recipes/configs/metaworld.yaml``.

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

(from the repository root: the recipes are modules of the ``recipes`` package, run with ``-m``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import CatTensors, Compose, ObservationNorm, RewardScaling, StepCounter, UnaryTransform
from torchrl.modules import MLP, ValueOperator
from torchrl.record.loggers import get_logger

from postbc import keys
from postbc.data import (
    Normalizer,
    chunk_transitions,
    collect_demos,
    demo_buffer,
    episode_successes,
    load_demos,
    offline_to_online_buffer,
    save_demos,
    select_episodes,
)
from postbc.data.formats import read_demos
from postbc.envs import make_env, make_expert
from postbc.evaluate import evaluate
from postbc.files import atomic_save, atomic_write_json
from postbc.losses.diffusion import DiffusionLoss
from postbc.losses.flow import FlowMatchingLoss
from postbc.metrics import curve_auc, iqm, stratified_bootstrap_ci
from postbc.modules.diffusion import DiffusionPolicy
from postbc.modules.flow import FlowPolicy
from postbc.pipeline import StageCache, make_run_dir, stream_seed
from postbc.plots import markdown_table, plot_curves
from postbc.posterior import FIT_FORMAT_VERSION, PosteriorEnsemble
from postbc.train import finetune_best_of_n, finetune_filtered_bc, make_best_of_n, pretrain
from postbc.transforms import IsotropicNoise, ObservationNoise, PosteriorNoise, SparseSuccessReward, chunk_env
from recipes.metaworld_schema import typed_config

log = logging.getLogger("recipes.metaworld_recipe")
PRETRAIN_METHODS = ("bc", "sigma_bc", "postbc", "scratch")  # scratch: no pretraining (only with finetune.method=sac)
FINETUNE_METHODS = ("dsrl", "dsrl_na", "dppo", "best_of_n", "filtered_bc", "sac", "none")  # sac: from scratch
FAMILIES = ("diffusion", "flow")
MW_EPISODE_LIMIT = 500
# part of every pretraining stage's cache key: 2 since the policies' activations and linear layers run faster
# kernels (float rounding differs) and the ensemble's fitting rule gained out-of-bag stopping
PRETRAIN_FORMAT = 2


def task_name(cfg) -> str:
    """The env of ``env.task``: a Meta-World task name ("push-v3") or any full env name ("robosuite/lift")."""
    return cfg.env.task if "/" in cfg.env.task else f"metaworld/{cfg.env.task}"


def as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) or OmegaConf.is_list(x) else [x]


def check_config(cfg) -> DictConfig:
    """The config typed and validated up front, every message naming its key; returns the typed config.

    Types and key names come from the schema (:func:`recipes.metaworld_schema.typed_config`), then the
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
        if limit == "terminal" and cfg.env.max_episode_steps >= MW_EPISODE_LIMIT:
            raise ValueError(f"finetune.{name}.time_limit=terminal needs the recipe's step counter, i.e. "
                             f"env.max_episode_steps < {MW_EPISODE_LIMIT}, got {cfg.env.max_episode_steps}")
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


# ------------------------------------------------------------------------------ envs


def make_base_env(cfg, split: str, seed: int, *, reward: bool = True):
    """The task on one config pool, cut at ``env.max_episode_steps``, with the finetuning reward."""
    env = make_env(task_name(cfg), seed=seed, configs=split)
    if cfg.env.max_episode_steps < MW_EPISODE_LIMIT:
        env.append_transform(StepCounter(max_steps=int(cfg.env.max_episode_steps), step_count_key="episode_steps"))
    if reward and cfg.env.reward == "sparse":
        env.append_transform(SparseSuccessReward())
    return env


def make_chunk_env(cfg, split: str, seed: int):
    """The chunk-level MDP of the finetuning methods: one step executes ``policy.action_steps`` actions."""
    return chunk_env(make_base_env(cfg, split, seed), int(cfg.policy.action_steps), float(cfg.env.gamma))


# ------------------------------------------------------------------------------ stage 1: demos


def demo_inputs(cfg, seed: int) -> dict:
    """What the seed's demos are made of, the key of the demo stage and part of every later stage's key: the
    file draw's inputs (its fingerprint, filter key, observation keys, draw) with ``demos.source``, else the
    scripted expert's."""
    return file_demo_inputs(cfg, seed) if cfg.demos.source is not None else expert_demo_inputs(cfg, seed)


def expert_demo_inputs(cfg, seed: int) -> dict:
    d = cfg.demos
    return {"task": cfg.env.task, "num": int(d.num), "noise_std": float(d.noise_std),
            "only_success": bool(d.only_success), "max_episode_steps": int(cfg.env.max_episode_steps),
            "seed": int(seed)}  # fmt: skip


def demo_stage(cfg, seed: int, cache: StageCache):
    """Successful noisy-expert demos on the "demo" pool; ``seed`` shuffles which configurations are drawn.

    With ``demos.source`` the demos come from that file instead (:func:`file_demo_stage`).
    """
    if cfg.demos.source is not None:
        return file_demo_stage(cfg, seed, cache)

    def build():
        env = make_base_env(cfg, "demo", seed, reward=False)
        expert = make_expert(task_name(cfg), noise_std=float(cfg.demos.noise_std), seed=seed)
        return collect_demos(env, expert, int(cfg.demos.num), seed=seed, only_success=bool(cfg.demos.only_success),
                             progress=bool(cfg.progress))  # fmt: skip

    def save(demos, d: Path):
        save_demos(demos, d / "demos", metadata=expert_demo_inputs(cfg, seed), overwrite=True)

    demos, _ = cache.get("demos", expert_demo_inputs(cfg, seed), build, save, lambda d: load_demos(d / "demos"))
    return demos


def file_demo_inputs(cfg, seed: int) -> dict:
    d = cfg.demos
    return {"source": str(Path(d.source).resolve()), "fingerprint": source_fingerprint(d.source),
            "format": d.format, "observation_keys": None if d.observation_keys is None else list(d.observation_keys),
            "filter_key": d.filter_key, "num": int(d.num), "only_success": bool(d.only_success),
            "task": cfg.env.task, "seed": int(seed)}  # fmt: skip


def file_demo_stage(cfg, seed: int, cache: StageCache):
    """``demos.num`` episodes of the user's file ``demos.source``, drawn without replacement by ``seed``.

    With ``demos.only_success`` and a success record in the file, only successful episodes are drawn.
    The file's observation and action sizes must match ``env.task``'s, which finetunes and evaluates.
    """
    d = cfg.demos
    inputs = file_demo_inputs(cfg, seed)

    def build():
        options = {} if d.filter_key is None else {"filter_key": d.filter_key}
        if d.observation_keys is not None:
            options["observation_keys"] = list(d.observation_keys)
        demos = read_demos(d.source, format=d.format, **options)
        check_demo_sizes(cfg, demos, d.source)
        episodes = torch.unique(demos[keys.EPISODE])
        if d.only_success and (keys.NEXT, keys.SUCCESS) in demos.keys(True):
            episodes = episode_successes(demos).nonzero().reshape(-1)
        if len(episodes) < int(d.num):
            raise ValueError(f"demos.source {d.source}: {len(episodes)} {'successful ' if d.only_success else ''}"
                             f"episodes, demos.num={int(d.num)} asked")  # fmt: skip
        order = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(int(seed)))[: int(d.num)]
        return select_episodes(demos, episodes[order].tolist())

    def save(demos, path: Path):
        save_demos(demos, path / "demos", metadata=inputs, overwrite=True)

    demos, _ = cache.get("demos", inputs, build, save, lambda p: load_demos(p / "demos"))
    return demos


def source_fingerprint(source) -> str:
    """A hash of a demo file's (or every file of a demo folder's) bytes, so that an edited file is read again.

    Every stage's key holds it, so it is computed once per process for each state of the files (their paths,
    sizes and modification times): a large file is read once, not once per stage and method.
    """
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"demos.source: {path} does not exist")
    files = sorted(p for p in ([path] if path.is_file() else path.rglob("*")) if p.is_file())
    state = tuple((str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns) for f in files)
    return _fingerprint(str(path.resolve()), state)


@functools.lru_cache(maxsize=64)
def _fingerprint(root: str, state: tuple) -> str:
    """The hash of the files in ``state`` (``(path, size, mtime_ns)`` each) under ``root``, a file or a folder."""
    base = Path(root) if Path(root).is_dir() else Path(root).parent
    digest = hashlib.blake2b(digest_size=16)
    for file, _, _ in state:
        digest.update(str(Path(file).relative_to(base)).encode())
        digest.update(Path(file).read_bytes())
    return digest.hexdigest()


def check_demo_sizes(cfg, demos, source) -> None:
    """The demos' observation and action sizes against ``env.task``'s (the env that evaluates)."""
    env = make_env(task_name(cfg), seed=0, configs="demo")
    want = {"observation": int(env.observation_spec[keys.OBSERVATION].shape[-1]),
            "action": int(env.action_spec.shape[-1])}  # fmt: skip
    have = {"observation": int(demos[keys.OBSERVATION].shape[-1]), "action": int(demos[keys.ACTION].shape[-1])}
    if want != have:
        raise ValueError(f"demos.source {source}: sizes {have}, but env.task {task_name(cfg)} has {want}; "
                         "pick demos.observation_keys so that the observation matches the env's")  # fmt: skip


@functools.cache
def action_spec(name: str):
    """The task's action spec (building a Meta-World env costs ~1 s, so once per task and process)."""
    return make_env(name, seed=0, configs="demo").action_spec


def fit_normalizer(cfg, demos) -> Normalizer:
    """One normalizer on the clean demos (action range from the env spec), shared by every method."""
    return Normalizer.fit(demos, action_spec=action_spec(task_name(cfg)))


# ------------------------------------------------------------------------------ stage 2: posterior


def ensemble_inputs(cfg, seed: int) -> dict:
    p = cfg.posterior
    return {"demos": demo_inputs(cfg, seed), "horizon": int(cfg.policy.horizon),
            "num_members": int(p.num_members), "hidden_sizes": list(p.hidden_sizes), "covariance": p.covariance,
            "bootstrap": p.bootstrap, "steps": int(p.steps), "batch_size": int(p.batch_size),
            "lr": float(p.lr), "stopping": p.stopping, "format": FIT_FORMAT_VERSION}  # fmt: skip


def ensemble_stage(cfg, seed: int, demos, normalizer, cache: StageCache):
    """Fit the bootstrapped ensemble on the demos and annotate every demo row with its noise factor."""
    p, horizon = cfg.posterior, int(cfg.policy.horizon)
    obs_dim, act_dim = demos[keys.OBSERVATION].shape[-1], demos[keys.ACTION].shape[-1]

    def build():
        ens = PosteriorEnsemble(
            obs_dim,
            horizon * act_dim,
            num_members=int(p.num_members),
            hidden_sizes=tuple(p.hidden_sizes),
            covariance=p.covariance,
            normalizer=normalizer,
        )
        ens.fit(demos, horizon=horizon, bootstrap=p.bootstrap, steps=int(p.steps), batch_size=int(p.batch_size),
                lr=float(p.lr), seed=seed, progress=bool(cfg.progress), stopping=p.stopping)  # fmt: skip
        return ens.annotate(demos, horizon), ens.fit_report

    def save(built, d: Path):
        annotated, report = built
        atomic_save(annotated.to_dict(), d / "annotated.pt")
        atomic_write_json(d / "fit_report.json", dataclasses.asdict(report))  # the calibration diagnostics

    def load(d: Path):  # the report stays on disk (ensemble_report reads it)
        annotated = TensorDict.from_dict(torch.load(d / "annotated.pt", weights_only=True), batch_size=demos.batch_size)
        return annotated, None

    (annotated, _), _ = cache.get("ensemble", ensemble_inputs(cfg, seed), build, save, load)
    return annotated


def ensemble_report(cfg, seed: int, cache: StageCache) -> dict | None:
    """The seed's ensemble fit report (:class:`~postbc.posterior.ensemble.FitReport`, a dict) if its stage kept one."""
    path = cache.dir("ensemble", ensemble_inputs(cfg, seed)) / "fit_report.json"
    return json.loads(path.read_text()) if path.exists() else None


# ------------------------------------------------------------------------------ stage 3: pretraining


def make_policy(cfg, obs_dim: int, act_dim: int, normalizer: Normalizer):
    p = cfg.policy
    if p.family == "diffusion":
        return DiffusionPolicy(obs_dim, act_dim, horizon=int(p.horizon), normalizer=normalizer,
                               width=int(p.width), num_blocks=int(p.num_blocks),
                               num_inference_steps=int(p.num_inference_steps))  # fmt: skip
    return FlowPolicy(obs_dim, act_dim, horizon=int(p.horizon), normalizer=normalizer, width=int(p.width),
                      num_blocks=int(p.num_blocks), num_steps=int(p.num_inference_steps))  # fmt: skip


def pretrain_inputs(cfg, method: str, seed: int) -> dict:
    t = cfg.pretrain
    inputs = {"demos": demo_inputs(cfg, seed), "method": method, "policy": OmegaConf.to_container(cfg.policy),
              "steps": int(t.steps), "batch_size": int(t.batch_size), "lr": float(t.lr), "seed": int(seed),
              "format": PRETRAIN_FORMAT}  # fmt: skip
    inputs["policy"].pop("action_steps", None)  # execution only, not a pretraining input
    if method == "sigma_bc":
        inputs["sigma"] = float(t.sigma)
    if method == "postbc":
        inputs["posterior"] = ensemble_inputs(cfg, seed)
        inputs["alpha"] = float(cfg.posterior.alpha)
        inputs["beta"] = float(cfg.posterior.beta)
    std = obs_noise_std(cfg)
    if std is not None:  # only when set, so the caches of runs without it stay valid
        inputs["obs_noise_std"] = list(std) if isinstance(std, tuple) else std
    return inputs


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


def pretrain_stage(cfg, method: str, seed: int, demos, normalizer, cache: StageCache, annotated=None):
    """Pretrain one method on the seed's demos; the only difference between methods is the buffer transform."""
    obs_dim, act_dim = demos[keys.OBSERVATION].shape[-1], demos[keys.ACTION].shape[-1]
    torch.manual_seed(seed)
    policy = make_policy(cfg, obs_dim, act_dim, normalizer)
    inputs = pretrain_inputs(cfg, method, seed)

    def build():
        data, transform = demos, None
        if method == "sigma_bc":
            transform = IsotropicNoise(float(cfg.pretrain.sigma), normalizer=normalizer, seed=seed)
        elif method == "postbc":
            data = annotated if annotated is not None else ensemble_stage(cfg, seed, demos, normalizer, cache)
            transform = PosteriorNoise(float(cfg.posterior.alpha), normalizer=normalizer, seed=seed,
                                       beta=float(cfg.posterior.beta))  # fmt: skip
        noised_targets = transform is not None
        smoothing_std = obs_noise_std(cfg)
        if smoothing_std is not None:  # Gaussian smoothing: the conditioning observation, noised per sample
            smoothing = ObservationNoise(smoothing_std, seed=stream_seed("obs_noise", seed))
            transform = smoothing if transform is None else Compose(transform, smoothing)
        buffer = demo_buffer(data, batch_size=int(cfg.pretrain.batch_size), horizon=int(cfg.policy.horizon),
                             transform=transform, seed=seed)  # fmt: skip
        loss = DiffusionLoss(policy) if cfg.policy.family == "diffusion" else FlowMatchingLoss(policy)
        if noised_targets:
            loss.set_keys(action=keys.ACTION_TARGET)
        stats = pretrain(loss, buffer, steps=int(cfg.pretrain.steps), lr=float(cfg.pretrain.lr),
                         checkpoint=cache.dir("pretrain", inputs) / "pretrain_ckpt.pt",
                         checkpoint_every=int(cfg.pretrain.checkpoint_every), progress=bool(cfg.progress))  # fmt: skip
        return {"policy": policy.state_dict(), "stats": stats}

    def save(obj, d: Path):
        atomic_save(obj, d / "policy.pt")
        (d / "pretrain_ckpt.pt").unlink(missing_ok=True)  # the final weights are in policy.pt

    obj, _ = cache.get("pretrain", inputs, build, save, lambda d: torch.load(d / "policy.pt", weights_only=True))
    policy.load_state_dict(obj["policy"])
    policy.eval()
    return policy


# ------------------------------------------------------------------------------ stage 4: finetuning


def make_logger(cfg, run_dir: Path, name: str):
    """TorchRL's logger factory for ``logger.backend`` under ``run_dir/logs`` (wandb offline); None for "none"."""
    backend = "" if cfg.logger.backend == "none" else str(cfg.logger.backend)
    wandb = {"offline": True, "project": str(cfg.logger.project)}
    return get_logger(backend, logger_name=str(run_dir / "logs"), experiment_name=name, wandb_kwargs=wandb)


def eval_point(cfg, policy, seed: int, env_steps: int = 0, episode_info=None) -> dict:
    """The pretrained policy on the held-out "eval" pool (the curve's first point).

    ``episode_info`` (a function of one episode's chunk-level rollout) adds its values, one per episode,
    under ``"episode_info"`` (see :func:`postbc.evaluate.evaluate`).
    """
    eval_seed = stream_seed("eval", seed)
    torch.manual_seed(eval_seed)
    env = make_base_env(cfg, cfg.eval.split, eval_seed)
    res = evaluate(policy, env, int(cfg.eval.episodes), seed=eval_seed, action_steps=int(cfg.policy.action_steps),
                   progress=False, episode_info=episode_info)  # fmt: skip
    point = {"env_steps": env_steps, "success_rate": res["success_rate"], "success_ci": list(res["success_ci"])}
    return point if episode_info is None else {**point, "episode_info": res["episode_info"]}


NORMALIZED_OBSERVATION = "observation_normalized"


def normalized_observation(normalizer: Normalizer) -> ObservationNorm:
    """Env transform writing the observation in the demos' [-1, 1] units (the policy's normalizer) under its own key.

    Meta-World observations are positions in metres; the configurations of one task differ by a few
    centimetres, which the finetuning critics resolve far better after this affine map.
    """
    loc, scale = normalizer.obs_center.clone(), normalizer.obs_scale.clone()
    return ObservationNorm(loc=loc, scale=scale, in_keys=[keys.OBSERVATION], out_keys=[NORMALIZED_OBSERVATION],
                           standard_normal=True)  # fmt: skip


TIMED_OBSERVATION = "observation_timed"


def with_time_feature(env, observation_key, max_steps: int):
    """Append the elapsed share of the episode (``episode_steps / max_steps``) to ``observation_key``.

    Writes ``observation_timed`` (``[obs_dim + 1]``), the input of the finetuning actor and critics when a
    time-limit cut is terminal in their TD target: with the time in the state that target is Markov
    (two identical observations at steps 10 and 140 have different values).
    """
    env.append_transform(UnaryTransform(in_keys=["episode_steps"], out_keys=["time_fraction"],
                                        fn=lambda t: t.to(torch.float32) / max_steps))  # fmt: skip
    env.append_transform(CatTensors(in_keys=[observation_key, "time_fraction"], out_key=TIMED_OBSERVATION,
                                    del_keys=False))  # fmt: skip
    return env


def with_time_feature_rows(rows: TensorDict, observation_key, max_steps: int) -> TensorDict:
    """:func:`with_time_feature` on stored transitions (e.g. the demos): ``observation_timed`` at both ends."""
    for td in (rows, rows.get(keys.NEXT)):
        fraction = td.get("episode_steps").to(torch.float32) / max_steps  # (N, 1)
        td.set(TIMED_OBSERVATION, torch.cat([td.get(observation_key), fraction], -1))
    return rows


def append_finetune_tail(cfg, env, observation_key):
    """The off-policy finetuning env's last transforms; returns the key its actor and critics read.

    With ``finetune.dsrl.time_limit=terminal`` the time feature (key ``observation_timed``), then the
    reward scale (``finetune.dsrl.reward_scale``). Shared by DSRL-SAC, DSRL-NA and SAC from scratch.
    """
    d = cfg.finetune.dsrl
    if d.time_limit == "terminal":
        with_time_feature(env, observation_key, int(cfg.env.max_episode_steps))
        observation_key = TIMED_OBSERVATION
    append_reward_scale(env, float(d.reward_scale))
    return observation_key


def append_reward_scale(env, scale: float) -> None:
    """Multiply the (chunk) reward by ``scale`` with TorchRL's ``RewardScaling`` (nothing when it is 1)."""
    if scale != 1.0:
        env.append_transform(RewardScaling(loc=0.0, scale=scale))


def critics(cfg, obs_dim: int, chunk_dim: int, width: int, observation_key=keys.OBSERVATION):
    q = ValueOperator(MLP(in_features=obs_dim + chunk_dim, out_features=1, num_cells=[width, width]),
                      in_keys=[observation_key, keys.ACTION])  # fmt: skip
    v = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[width, width]), in_keys=[observation_key])
    return q, v


def sac_loop(cfg, env, eval_env, actor, loss, seed: int, ckpt: Path, logger, demos=None, env_fn=None) -> dict:
    """The off-policy loop shared by DSRL-SAC, DSRL-NA and SAC from scratch (``finetune.dsrl``'s settings).

    ``demos`` (DSRL-NA's demo transitions) take ``finetune.dsrl.na_demo_fraction`` of every batch.
    ``env_fn`` (a picklable callable building ``env``) is what remote collectors build their envs from
    (``finetune.dsrl.collector_backend=ray``).
    """
    from postbc.losses.dsrl import DSRLNALoss
    from postbc.train.finetune_dsrl import finetune_dsrl

    f, d = cfg.finetune, cfg.finetune.dsrl
    budget, every = int(f.env_steps), max(1, int(f.env_steps) // int(cfg.eval.points))
    remote = d.collector_backend == "ray"
    if remote and env_fn is None:
        raise ValueError("finetune.dsrl.collector_backend=ray is supported by DSRL-SAC and DSRL-NA, not by this method")
    return finetune_dsrl(
        env_fn if remote else env, eval_env, actor, loss, total_steps=budget, warmup_steps=int(d.warmup_steps),
        utd_ratio=float(d.utd_ratio), batch_size=int(cfg.replay_buffer.batch_size),
        buffer_size=int(cfg.replay_buffer.size), frames_per_batch=int(d.frames_per_batch), lr=float(cfg.optim.lr),
        alpha_lr=float(d.alpha_lr), tau=float(d.tau), eval_every=every, eval_episodes=int(cfg.eval.episodes),
        eval_seed=stream_seed("eval", seed), logger=logger, checkpoint=ckpt, checkpoint_every=every, resume=True,
        progress=bool(cfg.progress), seed=seed, demos=demos, demo_fraction=float(d.na_demo_fraction),
        mc_prefit_updates=int(d.mc_prefit_updates) if isinstance(loss, DSRLNALoss) else 0,
        collector_backend=str(d.collector_backend), num_collectors=int(d.num_collectors),
        other_actor_episodes=int(cfg.eval.other_actor_episodes),
    )  # fmt: skip


def sac_from_scratch(cfg, seed: int, ckpt: Path, logger) -> dict:
    """The baseline without demos: stock SAC on the chunk env (same critics, UTD and budget as DSRL-SAC)."""
    from postbc.losses.dsrl import make_chunk_sac

    d = cfg.finetune.dsrl
    env = make_chunk_env(cfg, "finetune", stream_seed("finetune_env", seed))
    eval_env = make_chunk_env(cfg, cfg.eval.split, stream_seed("eval", seed))
    obs_key = append_finetune_tail(cfg, env, keys.OBSERVATION)  # the same time-limit semantics as DSRL-SAC
    append_finetune_tail(cfg, eval_env, keys.OBSERVATION)
    actor, _, loss = make_chunk_sac(env, hidden=int(d.hidden), num_layers=int(d.num_layers), gamma=float(cfg.env.gamma),
                                    alpha_init=float(d.alpha_init), max_alpha=float(d.max_alpha),
                                    bootstrap_truncated=d.time_limit != "terminal",
                                    observation_key=obs_key)  # fmt: skip
    return sac_loop(cfg, env, eval_env, actor, loss, seed, ckpt, logger)


def demo_chunk_rows(cfg, demos, normalizer: Normalizer) -> TensorDict:
    """The demos as chunk transitions of the finetuning MDP, observations normalized like the envs'.

    The sparse reward ``success - 1`` per step (what the finetuning env pays), chunks of
    ``policy.action_steps`` with the env's discount inside, ``observation_normalized`` at both ends.
    """
    steps = demos.exclude(keys.NEXT).clone(recurse=False)
    nxt = demos.get(keys.NEXT).clone(recurse=False)
    if cfg.env.reward == "sparse":
        nxt.set(keys.REWARD, nxt.get(keys.SUCCESS).to(torch.float32).reshape(nxt.get(keys.REWARD).shape) - 1.0)
    steps.set(keys.NEXT, nxt)
    rows = chunk_transitions(steps, int(cfg.policy.action_steps), gamma=float(cfg.env.gamma))
    norm = normalized_observation(normalizer)
    rows = norm(rows)
    rows.set(keys.NEXT, norm(rows.get(keys.NEXT)))
    return rows


def demo_critic_transitions(cfg, demos, normalizer: Normalizer) -> TensorDict:
    """The demos in the Best-of-N critic's keys (see :func:`demo_chunk_rows`; with ``finetune.best_of_n.time_limit
    =terminal`` the time feature too)."""
    rows = demo_chunk_rows(cfg, demos, normalizer)
    key = best_of_n_critic_key(cfg)
    if key == TIMED_OBSERVATION:
        with_time_feature_rows(rows, NORMALIZED_OBSERVATION, int(cfg.env.max_episode_steps))
    return rows.select(key, keys.ACTION, (keys.NEXT, key), *BEST_OF_N_NEXT_KEYS)


def demo_noise_env_transitions(cfg, demos, policy, loss) -> TensorDict:
    """The demos in the layout of the DSRL-NA noise env, reduced to the keys ``loss`` reads.

    Each executed demo chunk becomes ``("next", "executed_chunk")`` (what ``Q^A`` learns from); the
    noise entry is a zero placeholder (``DSRLNALoss`` never reads a stored noise); the time feature and
    the reward scale are those of :func:`append_finetune_tail`.
    """
    d = cfg.finetune.dsrl
    rows = demo_chunk_rows(cfg, demos, policy.normalizer)
    if d.time_limit == "terminal":
        with_time_feature_rows(rows, NORMALIZED_OBSERVATION, int(cfg.env.max_episode_steps))
    rows.set((keys.NEXT, keys.REWARD), rows.get((keys.NEXT, keys.REWARD)) * float(d.reward_scale))
    rows.set((keys.NEXT, keys.EXECUTED_CHUNK), rows.get(keys.ACTION))
    noise_dim = int(policy.horizon) * int(policy.action_dim)
    rows.set(keys.ACTION, torch.zeros(rows.shape[0], noise_dim))
    return rows.select(*loss.in_keys)


BEST_OF_N_NEXT_KEYS = [(keys.NEXT, keys.REWARD), (keys.NEXT, keys.DONE), (keys.NEXT, keys.TERMINATED),
                       (keys.NEXT, keys.EXECUTED_STEPS)]  # fmt: skip


def best_of_n_critic_key(cfg) -> str:
    """The observation key of the Best-of-N critic: normalized, plus the time with terminal time-limit cuts."""
    return TIMED_OBSERVATION if cfg.finetune.best_of_n.time_limit == "terminal" else NORMALIZED_OBSERVATION


def best_of_n_stage(cfg, policy, seed: int, ckpt: Path, logger, demos=None) -> dict:
    """Q-ranked Best-of-N: K pessimistic IQL heads on normalized observations, demos in the critic's buffer.

    The critic learns from the demos (as chunk transitions, ``best_of_n.demo_fraction`` of every batch)
    and the base policy's first round, is pre-fit (``best_of_n.prefit_updates``) before the first
    Best-of-N decision, and ranks the N candidates by the minimum over its heads (``LossQEnsemble``).
    """
    f, b, h = cfg.finetune, cfg.finetune.best_of_n, int(cfg.policy.action_steps)
    budget, eval_seed = int(f.env_steps), stream_seed("eval", seed)
    key, timed = best_of_n_critic_key(cfg), b.time_limit == "terminal"

    def env_for(split, s, base: bool = False):
        env = make_base_env(cfg, split, s) if base else make_chunk_env(cfg, split, s)
        env.append_transform(normalized_observation(policy.normalizer))
        return with_time_feature(env, NORMALIZED_OBSERVATION, int(cfg.env.max_episode_steps)) if timed else env

    q, v = critics(cfg, policy.obs_dim + int(timed), h * policy.action_dim, int(b.width), observation_key=key)
    actor, loss = make_best_of_n(policy, q, v, int(b.num_samples), num_qvalue_nets=int(b.num_qvalue_nets),
                                 expectile=float(b.expectile), aggregate=str(b.aggregate), action_steps=h,
                                 critic_observation_key=key, bootstrap_truncated=not timed)  # fmt: skip
    collector = Collector(env_for("finetune", stream_seed("finetune_env", seed)), actor,
                          frames_per_batch=int(f.frames_per_batch),
                          total_frames=-1, auto_register_policy_transforms=False)  # fmt: skip
    size, batch = int(cfg.replay_buffer.size), int(cfg.replay_buffer.batch_size)
    if demos is not None and float(b.demo_fraction) > 0:
        rb = offline_to_online_buffer(demo_critic_transitions(cfg, demos, policy.normalizer), online_capacity=size,
                                      batch_size=batch, offline_fraction=float(b.demo_fraction))  # fmt: skip
    else:
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch)
    return finetune_best_of_n(
        actor, loss, collector, rb, total_steps=budget, eval_every=max(1, budget // int(cfg.eval.points)),
        utd_ratio=float(b.utd_ratio), base_rounds=int(b.base_rounds), prefit_updates=int(b.prefit_updates),
        lr=float(cfg.optim.lr), tau=float(cfg.loss.tau_target), gamma=float(cfg.env.gamma),
        eval_env=env_for(cfg.eval.split, eval_seed, base=True), eval_episodes=int(cfg.eval.episodes),
        eval_seed=eval_seed, logger=logger, checkpoint=ckpt, resume=True, progress=bool(cfg.progress),
    )  # fmt: skip


def filtered_bc_stage(cfg, policy, seed: int, ckpt: Path, logger, demos=None) -> dict:
    """Success-filtered BC: the policy's own successful episodes on the finetuning pool join its demos.

    The policy continues with its family's plain BC loss (clean targets, whatever its pretraining
    method), on the demos (if given) and every episode it has solved so far.
    """
    f, b = cfg.finetune, cfg.finetune.filtered_bc
    budget, eval_seed = int(f.env_steps), stream_seed("eval", seed)
    loss = DiffusionLoss(policy) if cfg.policy.family == "diffusion" else FlowMatchingLoss(policy)
    return finetune_filtered_bc(
        loss, make_base_env(cfg, "finetune", stream_seed("finetune_env", seed)), demos, total_steps=budget,
        episodes_per_round=int(b.episodes_per_round), updates_per_round=int(b.updates_per_round),
        batch_size=int(cfg.pretrain.batch_size), lr=float(b.lr), action_steps=int(cfg.policy.action_steps),
        exploration_std=float(b.exploration_std), seed=seed, eval_env=make_base_env(cfg, cfg.eval.split, eval_seed),
        eval_every=max(1, budget // int(cfg.eval.points)), eval_episodes=int(cfg.eval.episodes), eval_seed=eval_seed,
        logger=logger, checkpoint=ckpt, resume=True, progress=bool(cfg.progress),
    )  # fmt: skip


def finetune_stage(cfg, policy, seed: int, ckpt: Path, logger, demos=None) -> dict:
    """Run ``finetune.method`` for ``finetune.env_steps`` base-env steps; returns the loop's output with "curve".

    ``demos`` (the policy's demonstrations) feed the critic of the methods that learn from them (Best-of-N).
    """
    f, h = cfg.finetune, int(cfg.policy.action_steps)
    method, budget = f.method, int(f.env_steps)
    eval_seed = stream_seed("eval", seed)
    if method == "none" or budget <= 0:
        return {"curve": [eval_point(cfg, policy, seed)]}
    torch.manual_seed(seed)
    if method == "sac":
        return sac_from_scratch(cfg, seed, ckpt, logger)
    if method == "best_of_n":
        return best_of_n_stage(cfg, policy, seed, ckpt, logger, demos)
    if method == "filtered_bc":
        return filtered_bc_stage(cfg, policy, seed, ckpt, logger, demos)
    if method in ("dsrl", "dsrl_na"):
        from postbc.losses.dsrl import make_dsrl_na, make_dsrl_sac
        from postbc.transforms.noise_to_action import NoiseToAction

        d = f.dsrl

        # a cut at the time limit ends the TD target (DSRL); the actor and critics then see the time
        bootstrap = d.time_limit != "terminal"

        def noise_env(split, s):
            """(env, the key the actor and critics read)."""
            env = make_chunk_env(cfg, split, s)
            env.append_transform(NoiseToAction(policy, noise_bound=float(d.noise_bound), action_steps=h,
                                               unit_box=method == "dsrl" and bool(d.unit_box)))  # fmt: skip
            if d.normalize_obs:
                env.append_transform(normalized_observation(policy.normalizer))
            return env, append_finetune_tail(cfg, env, NORMALIZED_OBSERVATION if d.normalize_obs else keys.OBSERVATION)

        (env, obs_key) = noise_env("finetune", stream_seed("finetune_env", seed))
        (eval_env, _) = noise_env(cfg.eval.split, eval_seed)
        target = None if d.target_entropy is None else float(d.target_entropy)
        if method == "dsrl":
            actor, _, loss = make_dsrl_sac(env, hidden=int(d.hidden), num_layers=int(d.num_layers),
                                           gamma=float(cfg.env.gamma), alpha_init=float(d.alpha_init),
                                           max_alpha=float(d.max_alpha), target_entropy=target,
                                           bootstrap_truncated=bootstrap, observation_key=obs_key)  # fmt: skip
        else:
            actor, _, _, loss = make_dsrl_na(env, hidden=int(d.hidden), num_layers=int(d.num_layers),
                                             gamma=float(cfg.env.gamma), alpha_init=float(d.alpha_init),
                                             target_entropy=target, bootstrap_truncated=bootstrap,
                                             observation_key=obs_key, distill_cache=bool(d.distill_cache))  # fmt: skip
        na_demos = None
        if method == "dsrl_na" and demos is not None and float(d.na_demo_fraction) > 0:
            na_demos = demo_noise_env_transitions(cfg, demos, policy, loss)
        finetune_seed = stream_seed("finetune_env", seed)
        return sac_loop(cfg, env, eval_env, actor, loss, seed, ckpt, logger, demos=na_demos,
                        env_fn=lambda: noise_env("finetune", finetune_seed)[0])  # fmt: skip
    # dppo
    from postbc.losses.dppo import make_dppo
    from postbc.train.finetune_dppo import finetune_dppo

    p = f.dppo
    actor, _, loss = make_dppo(policy, finetune_steps=int(p.finetune_steps), action_steps=h,
                               critic_width=int(p.critic_width))  # fmt: skip
    env = make_chunk_env(cfg, "finetune", stream_seed("finetune_env", seed))
    append_reward_scale(env, float(p.reward_scale))
    collector = Collector(env, actor, frames_per_batch=int(f.frames_per_batch), total_frames=-1,
                          auto_register_policy_transforms=False)  # fmt: skip
    return finetune_dppo(
        loss, collector, total_steps=budget,
        num_epochs=int(p.num_epochs), minibatch_size=int(p.minibatch_size),
        critic_warmup_batches=int(p.critic_warmup_batches), actor_lr=float(p.actor_lr),
        critic_lr=float(p.critic_lr), gamma=float(cfg.env.gamma),
        eval_env=make_base_env(cfg, cfg.eval.split, eval_seed),
        eval_every=max(1, budget // int(cfg.eval.points)), eval_episodes=int(cfg.eval.episodes), eval_seed=eval_seed,
        logger=logger, checkpoint=ckpt, resume=True, progress=bool(cfg.progress),
    )  # fmt: skip


# ------------------------------------------------------------------------------ the run


def run_one(cfg, method: str, seed: int, cache: StageCache, run_dir: Path) -> dict:
    """Demos -> (ensemble) -> pretrain -> finetune for one (method, seed); returns its result row."""
    if method == "scratch":  # SAC from scratch: no demos, no policy
        demos, policy = None, None
    else:
        demos = demo_stage(cfg, seed, cache)
        normalizer = fit_normalizer(cfg, demos)
        policy = pretrain_stage(cfg, method, seed, demos, normalizer, cache)
    ckpt = run_dir / "checkpoints" / f"{method}_seed{seed}.pt"
    out = finetune_stage(cfg, policy, seed, ckpt, make_logger(cfg, run_dir, f"{method}_seed{seed}"), demos=demos)
    curve = [{"env_steps": int(p["env_steps"]), "success_rate": float(p["success_rate"])} for p in out["curve"]]
    budget = max(int(cfg.finetune.env_steps), curve[-1]["env_steps"])
    num_demos = 0 if demos is None else int(demos[keys.EPISODE].max()) + 1
    return {"method": method, "seed": seed, "num_demos": num_demos,
            "demo_transitions": 0 if demos is None else int(demos.shape[0]),
            "pretrained_success": curve[0]["success_rate"],
            "final_success": curve[-1]["success_rate"], "auc": curve_auc(curve, budget) if len(curve) > 1 else None,
            "curve": curve}  # fmt: skip


def summarize(results: dict[str, Any]) -> tuple[str, list[dict]]:
    """One row per pretraining method: seeds, pretrained / final success (mean), AUC IQM [95% stratified CI]."""
    rows = []
    for method, runs in results["runs"].items():
        done = list(runs.values())
        if not done:
            continue
        row = {"method": method, "seeds": len(done),
               "pretrained": float(np.mean([r["pretrained_success"] for r in done])),
               "final": float(np.mean([r["final_success"] for r in done]))}  # fmt: skip
        aucs = [r["auc"] for r in done if r["auc"] is not None]
        if aucs:
            point, lo, hi = stratified_bootstrap_ci({"cell": aucs}, iqm)
            row["AUC IQM [95% CI]"] = f"{point:.3f} [{lo:.3f}, {hi:.3f}]"
        rows.append(row)
    return markdown_table(rows, ["method", "seeds", "pretrained", "final", "AUC IQM [95% CI]"]), rows


def run(cfg: DictConfig) -> dict[str, Any]:
    """The whole recipe for an already composed config; returns (and writes) ``results.json``."""
    cfg = check_config(cfg)
    torch.set_num_threads(int(cfg.threads))
    methods, seeds = as_list(cfg.pretrain.method), [int(s) for s in as_list(cfg.seeds)]
    run_dir = make_run_dir(cfg.run_dir, config_yaml=OmegaConf.to_yaml(cfg, resolve=True), seeds=seeds,
                           resume=bool(cfg.resume), extra={"methods": methods},
                           force=bool(cfg.resume_force))  # fmt: skip
    cache = StageCache(cfg.cache_dir)
    results_path = run_dir / "results.json"
    results = {
        "task": task_name(cfg),
        "finetune": cfg.finetune.method,
        "budget": int(cfg.finetune.env_steps),
        "runs": {m: {} for m in methods},
    }
    if cfg.resume and results_path.exists():
        import json

        old = json.loads(results_path.read_text())
        for m in methods:
            results["runs"][m].update(old.get("runs", {}).get(m, {}))
    for seed in seeds:  # paired: every method of a seed sees the same demos
        for method in methods:
            if str(seed) in results["runs"][method]:
                continue  # done before a resume
            log.info("seed %d, %s: pretrain + %s", seed, method, cfg.finetune.method)
            results["runs"][method][str(seed)] = run_one(cfg, method, seed, cache, run_dir)
            atomic_write_json(results_path, results)
    curves = {m: [r["curve"] for r in runs.values()] for m, runs in results["runs"].items()}
    plot_curves(curves, run_dir / "curves.png",
                title=f"{task_name(cfg)}, {cfg.demos.num} demos (noise {cfg.demos.noise_std}), "
                      f"{cfg.finetune.method}, {len(seeds)} seeds")  # fmt: skip
    table, rows = summarize(results)
    results["summary"] = rows
    atomic_write_json(results_path, results)
    print(table)
    print(f"results: {results_path}; curves: {run_dir / 'curves.png'}")
    return results


@hydra.main(config_path="configs", config_name="metaworld", version_base=None)
def main(cfg: DictConfig) -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    run(cfg)


if __name__ == "__main__":
    main()
