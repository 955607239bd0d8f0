"""The recipe's evaluation points and its logger: success on the held-out pool, coverage, TorchRL's loggers."""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type
from torchrl.record.loggers import get_logger

from postbc.evaluate import ChunkActor, close_keeping_threads, evaluate, solved_within
from postbc.pipeline.envs import configuration_envs, make_base_env
from postbc.pipeline.seeds import stream_seed
from postbc.transforms.noise_to_action import NoiseToAction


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


def coverage_point(cfg, policy, ids: list[int], tries: int, seed: int, sampler: str = "own") -> dict:
    """Per configuration of ``ids``, the first of ``tries`` episodes that succeeds ("solved within k tries").

    ``sampler="own"`` samples the policy's own actions; ``"ceiling"`` draws the diffusion noise of every chunk
    uniformly in DSRL's box ``[-b, b]`` (``finetune.dsrl.noise_bound``): what a noise-space finetuner could
    reach. The configurations run side by side, each stopped at its first success
    (:func:`postbc.evaluate.solved_within`). Returns its dict plus ``config_ids``, ``tries`` and ``wall_s``.
    """
    if sampler not in ("own", "ceiling"):
        raise ValueError(f"coverage_point: sampler must be 'own' or 'ceiling', got {sampler!r}")
    h = int(cfg.policy.action_steps)
    if sampler == "own":
        env, actor = configuration_envs(cfg, ids, seed), ChunkActor(policy, h)
    else:
        n2a = NoiseToAction(policy, noise_bound=float(cfg.finetune.dsrl.noise_bound), action_steps=h)
        env = TransformedEnv(configuration_envs(cfg, ids, seed), n2a)
        actor = RandomPolicy(env.action_spec)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    with set_exploration_type(ExplorationType.RANDOM):
        out = solved_within(actor, env, tries, seed=seed, progress=False)
    close_keeping_threads(env)  # a plain close would leave this process on more torch threads
    return {**out, "config_ids": list(ids), "tries": tries, "wall_s": time.perf_counter() - t0}
