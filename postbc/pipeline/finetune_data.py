"""The demos as finetuning data: chunk transitions of the finetuning MDP, in the keys each method's critic reads."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from postbc import keys
from postbc.data import Normalizer, chunk_transitions
from postbc.pipeline.envs import (
    NORMALIZED_OBSERVATION,
    TIMED_OBSERVATION,
    normalized_observation,
    with_time_feature_rows,
)

BEST_OF_N_NEXT_KEYS = [(keys.NEXT, keys.REWARD), (keys.NEXT, keys.DONE), (keys.NEXT, keys.TERMINATED),
                       (keys.NEXT, keys.EXECUTED_STEPS)]  # fmt: skip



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


def best_of_n_critic_key(cfg) -> str:
    """The observation key of the Best-of-N critic: normalized, plus the time with terminal time-limit cuts."""
    return TIMED_OBSERVATION if cfg.finetune.best_of_n.time_limit == "terminal" else NORMALIZED_OBSERVATION
