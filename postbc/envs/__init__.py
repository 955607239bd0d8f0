"""Benchmark envs as torchrl envs, their initial-configuration pools and scripted experts.

* :func:`make_env` builds "toy/fork", "metaworld/<task>-v3" (all 50 tasks) or "robosuite/lift" / "can" /
  "square" (robomimic's Lift, Can and Square; ``pip install 'postbc[robosuite]'``) as a torchrl env with
  float32 "observation", ("next", "success") bool [1], "config_id" int64 [1], "step_count" and "is_init".
* :func:`config_pool` gives disjoint "demo" / "finetune" / "eval" pools of config ids; an id fixes the
  episode's initial configuration (see :mod:`postbc.envs.configs`).
* :func:`make_expert` gives the env's scripted expert as a tensordict policy.

>>> from postbc.envs import make_env, make_expert, config_pool
>>> env = make_env("toy/fork", configs=config_pool("toy/fork", "demo", 10), seed=0)
>>> td = env.rollout(100, make_expert("toy/fork"))
>>> int(td["config_id"][0]) in range(10), bool(td["next", "success"].any())
(True, True)
"""

from __future__ import annotations

from collections.abc import Sequence

from torchrl.envs import EnvBase

from postbc.envs.configs import SPLITS, ConfigSchedule, config_pool, split_of, split_range
from postbc.envs.experts import ForkExpert, MetaWorldExpert, make_expert
from postbc.envs.registry import (
    ENV_NAMES,
    METAWORLD_PREFIX,
    METAWORLD_TASKS,
    POINTMAZE_FORK,
    PUSHT,
    ROBOSUITE_PREFIX,
    ROBOTICS_PREFIX,
    TOY_FORK,
    available_envs,
)
from postbc.envs.registry import check_env_name as _check

__all__ = [
    "ENV_NAMES",
    "METAWORLD_TASKS",
    "SPLITS",
    "ConfigSchedule",
    "ForkExpert",
    "MetaWorldExpert",
    "available_envs",
    "config_pool",
    "make_env",
    "make_expert",
    "split_of",
    "split_range",
]


def make_env(
    name: str,
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    **kwargs,
) -> EnvBase:
    """Build benchmark env ``name`` as a torchrl env.

    Args:
        name: one of :data:`ENV_NAMES` ("toy/fork", "metaworld/push-v3", "robosuite/lift", ...).
        seed: seeds the simulator and the (shuffled, cycling) order in which ``configs`` is visited.
        configs: initial configurations: ``None`` (a fresh id per reset, outside the named splits), a
            split name ("demo", "finetune", "eval"; the first ``pool_size=100`` ids of it) or a list of ids.
        terminate_on_success: end the episode at the first success (Meta-World's own
            ``AutoTerminateOnSuccessWrapper``; toy/fork's goal disc).
        **kwargs: ``pool_size``; for toy/fork ``max_steps``; for Meta-World, kwargs of
            ``gym.make("Meta-World/MT1", ...)``.

    robosuite's tasks hold 19 (Lift) / 23 (Can, Square) observation numbers, 7 actions, and truncate at
    200 / 400 / 400 steps (see :mod:`postbc.envs.robosuite`).

    Keys: "observation" float32 [D], "action" [A] (Bounded ``[-1, 1]``), ("next", "reward"|"done"|
    "terminated"|"truncated"), ("next", "success") bool [1] from the simulator, "config_id" int64 [1],
    "step_count" int64 [1] (truncates at the task's episode length: 500 Meta-World, 80 toy/fork),
    "is_init" bool [1]; toy/fork also ("next", "collision") bool [1].

    Raises:
        ValueError: unknown ``name`` (the message lists the known names).
    """
    _check(name)
    if name == TOY_FORK:
        from postbc.envs.fork import make_fork_env

        return make_fork_env(seed=seed, configs=configs, terminate_on_success=terminate_on_success, **kwargs)
    if name.startswith(ROBOSUITE_PREFIX):
        from postbc.envs.robosuite import make_robosuite_env

        return make_robosuite_env(name[len(ROBOSUITE_PREFIX) :], seed=seed, configs=configs,
                                  terminate_on_success=terminate_on_success, **kwargs)  # fmt: skip
    if name == POINTMAZE_FORK:
        from postbc.envs.pointmaze import make_pointmaze_fork_env

        return make_pointmaze_fork_env(seed=seed, configs=configs, terminate_on_success=terminate_on_success, **kwargs)
    if name.startswith(ROBOTICS_PREFIX):
        from postbc.envs.fetch import make_fetch_env

        return make_fetch_env(name[len(ROBOTICS_PREFIX) :], seed=seed, configs=configs,
                              terminate_on_success=terminate_on_success, **kwargs)  # fmt: skip
    if name == PUSHT:
        from postbc.envs.pusht import make_pusht_env

        return make_pusht_env(seed=seed, configs=configs, terminate_on_success=terminate_on_success, **kwargs)
    from postbc.envs.metaworld import make_metaworld_env

    return make_metaworld_env(
        name[len(METAWORLD_PREFIX) :],
        seed=seed,
        configs=configs,
        terminate_on_success=terminate_on_success,
        **kwargs,
    )
