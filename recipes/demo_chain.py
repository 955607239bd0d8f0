"""The real chain of ``make demo``: BC and PostBC on Fetch PickAndPlace, from scripted demos to finetuning.

Each arm is one pretraining method through the recipe's own stages (:mod:`postbc.pipeline`): the scripted
expert's demos, (PostBC) the posterior ensemble, pretraining, coverage on the held-out pool
(:func:`~postbc.pipeline.coverage_point`: solved within k of the policy's own samples), then success-filtered BC
(:func:`~postbc.pipeline.finetuning.filtered_bc_stage`) with the held-out success at each evaluation point.
:func:`clean_updates_control` is the control filtered BC needs, one per arm: the same count of clean BC updates on
the demos alone, which tells the policy's own kept successes apart from the switch to the clean loss and from
more training.

The arms run in worker processes (one per core): they take the config as YAML and return plain dicts.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from postbc import keys, pipeline
from postbc.data.buffers import demo_buffer
from postbc.envs.configs import config_pool
from postbc.losses import DiffusionLoss
from postbc.pipeline import StageCache, stream_seed
from postbc.train.pretrain import pretrain

CONFIGS = Path(__file__).resolve().parent / "configs"
TASK = "robotics/fetch-pick-place"
# filtered BC at 1500 updates per round and lr 3e-4 (the recipe's 500 and 1e-4 kept the demo's rise at +0.01,
# chosen by hand at the demo's seed 0: see the README)
FULL = {"demos.num": 10, "demos.noise_std": 0.1, "finetune.env_steps": 6000, "eval.episodes": 100, "eval.points": 1,
        "finetune.filtered_bc.updates_per_round": 1500, "finetune.filtered_bc.lr": 0.0003}  # fmt: skip
QUICK = {"demos.num": 2, "demos.noise_std": 0.1, "finetune.env_steps": 60, "eval.episodes": 2, "eval.points": 1,
         "pretrain.steps": 20, "posterior.steps": 20, "posterior.num_members": 2,
         "finetune.filtered_bc.episodes_per_round": 2, "finetune.filtered_bc.updates_per_round": 2}  # fmt: skip


def demo_config(out: Path, quick: bool) -> str:
    """The demo's recipe config (the ``fetch_push`` preset on PickAndPlace, filtered BC), checked, as YAML."""
    settings = {"env.task": TASK, "finetune.method": "filtered_bc", "cache_dir": out / "cache",
                "run_dir": out / "chain", "progress": "false", "threads": 1, **(QUICK if quick else FULL)}  # fmt: skip
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        cfg = compose(config_name="fetch_push", overrides=[f"{k}={v}" for k, v in settings.items()])
    return OmegaConf.to_yaml(pipeline.check_config(cfg), resolve=True)


def _stages(cfg_yaml: str, method: str, seed: int):
    """``(cfg, demos, policy)`` in a worker process; ``policy()`` loads a fresh copy of the pretrained policy from
    the stage cache (finetuning changes the copy it gets)."""
    torch.set_num_threads(1)
    cfg = pipeline.check_config(OmegaConf.create(cfg_yaml))
    cache = StageCache(cfg.cache_dir)
    demos = pipeline.demo_stage(cfg, seed, cache)
    normalizer = pipeline.fit_normalizer(cfg, demos)
    return cfg, demos, lambda: pipeline.pretrain_stage(cfg, method, seed, demos, normalizer, cache)


def arm(cfg_yaml: str, method: str, seed: int, configs: int, tries: int) -> dict:
    """One pretraining method: coverage of the pretrained policy, then filtered BC (its curve starts pretrained)."""
    t0 = time.perf_counter()
    cfg, demos, policy = _stages(cfg_yaml, method, seed)
    ids = config_pool(pipeline.task_name(cfg), str(cfg.eval.split), configs)
    coverage = pipeline.coverage_point(cfg, policy(), ids, tries, stream_seed("pass_at_k", seed))
    run_dir = Path(str(cfg.run_dir))
    out = pipeline.finetune_stage(cfg, policy(), seed, run_dir / "checkpoints" / f"{method}_seed{seed}.pt",
                                  pipeline.make_logger(cfg, run_dir, f"{method}_seed{seed}"), demos=demos)  # fmt: skip
    return {"method": method, "seed": seed, "episodes": int(demos[keys.EPISODE].max()) + 1,
            "solved_within": coverage["solved_within"], "coverage_configs": len(ids),
            "curve": [{k: p[k] for k in ("env_steps", "success_rate", "success_ci")} for p in out["curve"]],
            "updates": int(out["updates"]), "wall_s": time.perf_counter() - t0}  # fmt: skip


def clean_updates_control(cfg_yaml: str, method: str, seed: int, updates: int) -> dict:
    """The pretrained policy + ``updates`` clean BC updates on the demos alone, in filtered BC's rounds.

    Filtered BC trains with the family's clean BC loss whatever the pretraining method, so part of a PostBC
    policy's rise can come from that switch alone; this arm makes the same updates (rounds of
    ``finetune.filtered_bc.updates_per_round``, its learning rate, warm-up + cosine per round) without any new
    episode and is evaluated on the same held-out episodes.
    """
    t0 = time.perf_counter()
    cfg, demos, policy = _stages(cfg_yaml, method, seed)
    policy = policy()
    b, loss = cfg.finetune.filtered_bc, DiffusionLoss(policy)
    data = demos.select(keys.OBSERVATION, keys.ACTION, keys.EPISODE).clone()
    for r in range(1, updates // int(b.updates_per_round) + 1):
        buffer = demo_buffer(data, batch_size=int(cfg.pretrain.batch_size), horizon=int(policy.horizon), seed=seed + r)
        pretrain(loss, buffer, steps=int(b.updates_per_round), lr=float(b.lr), progress=False)
    policy.eval()
    point = pipeline.eval_point(cfg, policy, seed)
    return {"method": method, "updates": updates, "success_rate": point["success_rate"],
            "success_ci": point["success_ci"], "wall_s": time.perf_counter() - t0}  # fmt: skip
