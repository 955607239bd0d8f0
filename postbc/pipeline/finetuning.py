"""Stage 4, finetuning: ``finetune.method`` from the pretrained policy (or SAC from scratch), evaluated on its
schedule; the loops checkpoint into the run directory and resume from it.
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.modules import MLP, ValueOperator

from postbc import keys
from postbc.data import offline_to_online_buffer
from postbc.losses.diffusion import DiffusionLoss
from postbc.losses.flow import FlowMatchingLoss
from postbc.pipeline.config_checks import run_device
from postbc.pipeline.envs import (
    NORMALIZED_OBSERVATION,
    append_finetune_tail,
    append_reward_scale,
    make_base_env,
    make_chunk_env,
    normalized_observation,
    with_time_feature,
)
from postbc.pipeline.evaluation import eval_point
from postbc.pipeline.finetune_data import best_of_n_critic_key, demo_critic_transitions, demo_noise_env_transitions
from postbc.pipeline.seeds import stream_seed
from postbc.train import FinetuneSchedule, finetune_best_of_n, finetune_filtered_bc, make_best_of_n
from postbc.train.driver import finetune_collector


def critics(cfg, obs_dim: int, chunk_dim: int, width: int, observation_key=keys.OBSERVATION):
    q = ValueOperator(MLP(in_features=obs_dim + chunk_dim, out_features=1, num_cells=[width, width]),
                      in_keys=[observation_key, keys.ACTION])  # fmt: skip
    v = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[width, width]), in_keys=[observation_key])
    return q, v


def collector(env, actor, frames_per_batch: int, device=None) -> Collector:
    """TorchRL's Collector of Best-of-N and DPPO, the env left as it was seeded: the one
    :func:`~postbc.train.driver.finetune_collector` builds inside ``finetune_best_of_n`` / ``finetune_dppo``
    (which the stages below now call with their env); on a ``device`` the actor moves there first."""
    return finetune_collector(env, actor, frames_per_batch, seed=None, device=device)


def finetune_schedule(cfg, seed: int, ckpt: Path, **changes) -> FinetuneSchedule:
    """The recipe's schedule: ``finetune.env_steps`` env steps, ``eval.points`` evaluation points of ``eval.episodes``
    episodes on the evaluation stream's seed, the run's checkpoint (resumed); ``changes`` on top."""
    return FinetuneSchedule(total_steps=int(cfg.finetune.env_steps), eval_points=int(cfg.eval.points),
                            eval_episodes=int(cfg.eval.episodes), eval_seed=stream_seed("eval", seed),
                            checkpoint=ckpt, resume=True, progress=bool(cfg.progress), **changes)  # fmt: skip


def sac_loop(cfg, env, eval_env, actor, loss, seed: int, ckpt: Path, logger, demos=None, env_fn=None) -> dict:
    """The off-policy loop shared by DSRL-SAC, DSRL-NA and SAC from scratch (``finetune.dsrl``'s settings).

    ``demos`` (DSRL-NA's demo transitions) take ``finetune.dsrl.na_demo_fraction`` of every batch.
    ``env_fn`` (a picklable callable building ``env``) is what remote collectors build their envs from
    (``finetune.dsrl.collector_backend=ray``).
    """
    from postbc.losses.dsrl_na import DSRLNALoss
    from postbc.train.finetune_dsrl import finetune_dsrl

    d = cfg.finetune.dsrl
    remote = d.collector_backend == "ray"
    if remote and env_fn is None:
        raise ValueError("finetune.dsrl.collector_backend=ray is supported by DSRL-SAC and DSRL-NA, not by this method")
    schedule = finetune_schedule(cfg, seed, ckpt, other_actor_episodes=int(cfg.eval.other_actor_episodes))
    return finetune_dsrl(
        env_fn if remote else env, eval_env, actor, loss, schedule=schedule, warmup_steps=int(d.warmup_steps),
        utd_ratio=float(d.utd_ratio), batch_size=int(cfg.replay_buffer.batch_size),
        buffer_size=int(cfg.replay_buffer.size), frames_per_batch=int(d.frames_per_batch), lr=float(d.lr),
        alpha_lr=float(d.alpha_lr), tau=float(d.tau), logger=logger, seed=seed, demos=demos,
        demo_fraction=float(d.na_demo_fraction),
        mc_prefit_updates=int(d.mc_prefit_updates) if isinstance(loss, DSRLNALoss) else 0,
        collector_backend=str(d.collector_backend), num_collectors=int(d.num_collectors), device=run_device(cfg),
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


def best_of_n_stage(cfg, policy, seed: int, ckpt: Path, logger, demos=None) -> dict:
    """Q-ranked Best-of-N: K pessimistic IQL heads on normalized observations, demos in the critic's buffer.

    The critic learns from the demos (as chunk transitions, ``best_of_n.demo_fraction`` of every batch)
    and the base policy's first round, is pre-fit (``best_of_n.prefit_updates``) before the first
    Best-of-N decision, and ranks the N candidates by the minimum over its heads (``LossQEnsemble``).
    """
    f, b, h = cfg.finetune, cfg.finetune.best_of_n, int(cfg.policy.action_steps)
    eval_seed = stream_seed("eval", seed)
    key, timed = best_of_n_critic_key(cfg), b.time_limit == "terminal"

    def env_for(split, s, base: bool = False):
        env = make_base_env(cfg, split, s) if base else make_chunk_env(cfg, split, s)
        env.append_transform(normalized_observation(policy.normalizer))
        return with_time_feature(env, NORMALIZED_OBSERVATION, int(cfg.env.max_episode_steps)) if timed else env

    q, v = critics(cfg, policy.obs_dim + int(timed), h * policy.action_dim, int(b.width), observation_key=key)
    actor, loss = make_best_of_n(policy, q, v, int(b.num_samples), num_qvalue_nets=int(b.num_qvalue_nets),
                                 expectile=float(b.expectile), aggregate=str(b.aggregate), action_steps=h,
                                 critic_observation_key=key, bootstrap_truncated=not timed)  # fmt: skip
    device = run_device(cfg)
    normalizer = policy.normalizer if device is None else copy.deepcopy(policy.normalizer)  # the demos' (CPU) copy
    env = env_for("finetune", stream_seed("finetune_env", seed))
    size, batch = int(cfg.replay_buffer.size), int(cfg.replay_buffer.batch_size)
    if demos is not None and float(b.demo_fraction) > 0:  # the demos offline, the rounds online
        buffer = {"replay_buffer": offline_to_online_buffer(demo_critic_transitions(cfg, demos, normalizer),
                                                            online_capacity=size, batch_size=batch,
                                                            offline_fraction=float(b.demo_fraction))}  # fmt: skip
    else:  # the loop's own (unseeded: the env as it was seeded, samples from torch's generator)
        buffer = {"buffer_size": size, "batch_size": batch}
    return finetune_best_of_n(
        env, actor, loss, finetune_schedule(cfg, seed, ckpt, checkpoint_every=1),  # checkpoint after each round
        frames_per_batch=int(f.frames_per_batch), **buffer, utd_ratio=float(b.utd_ratio),
        base_rounds=int(b.base_rounds), prefit_updates=int(b.prefit_updates), lr=float(b.lr), tau=float(b.tau),
        gamma=float(cfg.env.gamma), eval_env=env_for(cfg.eval.split, eval_seed, base=True), logger=logger,
        device=device,
    )  # fmt: skip


def filtered_bc_stage(cfg, policy, seed: int, ckpt: Path, logger, demos=None) -> dict:
    """Success-filtered BC: the policy's own successful episodes on the finetuning pool join its demos.

    The policy continues with its family's plain BC loss (clean targets, whatever its pretraining
    method), on the demos (if given) and every episode it has solved so far.
    """
    b = cfg.finetune.filtered_bc
    eval_seed = stream_seed("eval", seed)
    loss = DiffusionLoss(policy) if cfg.policy.family == "diffusion" else FlowMatchingLoss(policy)
    return finetune_filtered_bc(
        make_base_env(cfg, "finetune", stream_seed("finetune_env", seed)), loss,
        finetune_schedule(cfg, seed, ckpt, checkpoint_every=1), demos=demos,  # checkpoint after each round
        episodes_per_round=int(b.episodes_per_round), updates_per_round=int(b.updates_per_round),
        batch_size=int(cfg.pretrain.batch_size), lr=float(b.lr), action_steps=int(cfg.policy.action_steps),
        exploration_std=float(b.exploration_std), seed=seed, eval_env=make_base_env(cfg, cfg.eval.split, eval_seed),
        logger=logger, device=run_device(cfg),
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
    _, _, loss = make_dppo(policy, finetune_steps=int(p.finetune_steps), action_steps=h,
                           critic_width=int(p.critic_width))  # fmt: skip
    env = make_chunk_env(cfg, "finetune", stream_seed("finetune_env", seed))
    append_reward_scale(env, float(p.reward_scale))
    device = run_device(cfg)
    return finetune_dppo(
        env, loss, finetune_schedule(cfg, seed, ckpt, checkpoint_every=1),  # checkpoint after each collection
        frames_per_batch=int(f.frames_per_batch),
        num_epochs=int(p.num_epochs), minibatch_size=int(p.minibatch_size),
        critic_warmup_batches=int(p.critic_warmup_batches), actor_lr=float(p.actor_lr),
        critic_lr=float(p.critic_lr), gamma=float(cfg.env.gamma),
        eval_env=make_base_env(cfg, cfg.eval.split, eval_seed), logger=logger, device=device,
    )  # fmt: skip
