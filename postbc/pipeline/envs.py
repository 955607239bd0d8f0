"""The recipe's envs: a benchmark task on one configuration pool, its chunk-level MDP, and the finetuning transforms.

:func:`make_base_env` cuts the task at ``env.max_episode_steps`` and pays the finetuning reward;
:func:`make_chunk_env` makes one step execute ``policy.action_steps`` actions (:func:`configuration_envs`: one
per configuration, side by side); the transforms write the
observation in the policy's units (:func:`normalized_observation`), append the elapsed share of the episode
(:func:`with_time_feature`, :func:`with_time_feature_rows` for stored transitions) and scale the reward
(:func:`append_reward_scale`).

Example:
    >>> rows = TensorDict({"observation": torch.zeros(2, 3), "episode_steps": torch.tensor([[1], [2]]),
    ...                    "next": {"observation": torch.ones(2, 3), "episode_steps": torch.tensor([[2], [3]])}}, [2])
    >>> with_time_feature_rows(rows, "observation", 4)["next", TIMED_OBSERVATION][:, -1]
    tensor([0.5000, 0.7500])
"""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDict
from torchrl.envs import CatTensors, ObservationNorm, RewardScaling, SerialEnv, StepCounter, UnaryTransform

from postbc import keys
from postbc.data import Normalizer
from postbc.envs import make_env
from postbc.pipeline.config_checks import EPISODE_LIMIT, task_name
from postbc.transforms import SparseSuccessReward, chunk_env

NORMALIZED_OBSERVATION = "observation_normalized"
TIMED_OBSERVATION = "observation_timed"


def make_base_env(cfg, split: str, seed: int, *, reward: bool = True):
    """The task on one config pool, cut at ``env.max_episode_steps``, with the finetuning reward."""
    env = make_env(task_name(cfg), seed=seed, configs=split)
    if cfg.env.max_episode_steps < EPISODE_LIMIT:
        env.append_transform(StepCounter(max_steps=int(cfg.env.max_episode_steps), step_count_key="episode_steps"))
    if reward and cfg.env.reward == "sparse":
        env.append_transform(SparseSuccessReward())
    return env


def make_chunk_env(cfg, split: str, seed: int):
    """The chunk-level MDP of the finetuning methods: one step executes ``policy.action_steps`` actions."""
    return chunk_env(make_base_env(cfg, split, seed), int(cfg.policy.action_steps), float(cfg.env.gamma))


def configuration_envs(cfg, ids: list[int], seed: int) -> SerialEnv:
    """One chunk env per configuration, side by side: sub-env ``i`` always plays configuration ``ids[i]``."""
    return SerialEnv(len(ids), [functools.partial(make_chunk_env, cfg, [cid], seed) for cid in ids])


@functools.cache
def action_spec(name: str):
    """The task's action spec (building a Meta-World env costs ~1 s, so once per task and process)."""
    return make_env(name, seed=0, configs="demo").action_spec


def normalized_observation(normalizer: Normalizer) -> ObservationNorm:
    """Env transform writing the observation in the demos' [-1, 1] units (the policy's normalizer) under its own key.

    Meta-World observations are positions in metres; the configurations of one task differ by a few
    centimetres, which the finetuning critics resolve far better after this affine map.
    """
    loc, scale = normalizer.obs_center.clone(), normalizer.obs_scale.clone()
    return ObservationNorm(loc=loc, scale=scale, in_keys=[keys.OBSERVATION], out_keys=[NORMALIZED_OBSERVATION],
                           standard_normal=True)  # fmt: skip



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
