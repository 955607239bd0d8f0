"""The recipe's evaluation point and its logger: the pretrained policy on the held-out pool, TorchRL's loggers."""

from __future__ import annotations

from pathlib import Path

import torch
from torchrl.record.loggers import get_logger

from postbc.evaluate import evaluate
from postbc.pipeline.envs import make_base_env
from postbc.pipeline.seeds import stream_seed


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
