"""Meta-World v3 tasks as torchrl envs whose initial configuration is a function of a config id.

A Meta-World configuration is the task's ``rand_vec`` (object and goal positions), drawn in
``reset_model`` from ``_random_reset_space``, including the task's own rejection loop (e.g. pick-place
redraws until object and goal are 15 cm apart). :func:`configure` makes that draw a deterministic
function of the config id: before each reset it unfreezes the rand vec, switches the env to its seeded
branch and gives it a fresh ``np.random.default_rng(config_id)``; the simulator then samples exactly as
it would on its own. So config id ``i`` is "the i-th configuration of the task's own reset
distribution", and the same id always reproduces the same initial observation.

Built on ``gym.make("Meta-World/MT1", env_name=task)`` (fully observable, goal in the observation;
``TimeLimit`` at the task's ``max_path_length`` = 500) with MT1's own random task selection switched
off.

>>> env = make_metaworld_env("reach-v3", configs=[2000000])
>>> td = env.reset()
>>> td["observation"].dtype, td["observation"].shape, int(td["config_id"])
(torch.float32, torch.Size([39]), 2000000)
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from torchrl.envs import DoubleToFloat, TransformedEnv

from postbc.envs.configs import ConfigSchedule
from postbc.envs.registry import METAWORLD_TASKS
from postbc.envs.wrappers import ConfiguredEnv, to_torchrl


def configure(unwrapped, config_id: int) -> None:
    """Make the next reset of a Meta-World env draw configuration ``config_id`` (see module docstring)."""
    unwrapped._freeze_rand_vec = False
    unwrapped.seeded_rand_vec = True
    unwrapped.np_random = np.random.default_rng(int(config_id))


def _find_wrapper(env: gym.Env, name: str) -> gym.Wrapper:
    e = env
    while isinstance(e, gym.Wrapper):
        if type(e).__name__ == name:
            return e
        e = e.env
    raise RuntimeError(f"no {name} in the Meta-World wrapper stack of {env}")


def make_metaworld_gym(
    task: str,
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    pool_size: int = 100,
    **kwargs,
) -> ConfiguredEnv:
    """The gymnasium side: MT1 env for ``task`` with config-id resets (see :func:`make_metaworld_env`)."""
    import metaworld  # noqa: F401  (registers "Meta-World/MT1")

    if task not in METAWORLD_TASKS:
        raise ValueError(f"unknown Meta-World task {task!r}; known tasks: {list(METAWORLD_TASKS)}")
    env = gym.make(
        "Meta-World/MT1",
        env_name=task,
        seed=seed,
        terminate_on_success=terminate_on_success,
        disable_env_checker=True,
        **kwargs,
    )
    selector = _find_wrapper(env, "RandomTaskSelectWrapper")
    selector.toggle_sample_tasks_on_reset(False)
    env.unwrapped.set_task(selector.tasks[0])  # fully observable (goal in obs); rand vec replaced per reset
    return ConfiguredEnv(env, configure, ConfigSchedule(configs, seed=seed, pool_size=pool_size))


def make_metaworld_env(
    task: str,
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    pool_size: int = 100,
    **kwargs,
) -> TransformedEnv:
    """A Meta-World v3 task as a torchrl env.

    Args:
        task: e.g. "push-v3".
        seed: seeds the simulator and the order in which the config pool is visited.
        configs: ``None`` (fresh ids outside the named splits), a split name or a list of config ids.
        terminate_on_success: end the episode at the first ``info["success"]``.
        pool_size: ids taken from a split when ``configs`` is a split name.
        **kwargs: passed to ``gym.make("Meta-World/MT1", ...)`` (e.g. ``reward_function_version``).

    Keys: "observation" float32 [39], "action" [4] in ``[-1, 1]``, ("next", "success") bool [1],
    "config_id" int64 [1], "step_count" (truncates at 500), "is_init".
    """
    genv = make_metaworld_gym(
        task,
        seed=seed,
        configs=configs,
        terminate_on_success=terminate_on_success,
        pool_size=pool_size,
        **kwargs,
    )
    max_steps = int(genv.unwrapped.max_path_length)
    return to_torchrl(genv, max_steps=max_steps, transforms=[DoubleToFloat()])
