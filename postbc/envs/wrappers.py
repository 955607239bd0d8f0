"""Shared plumbing: a gymnasium wrapper that sets the initial configuration and a torchrl conversion.

:class:`ConfiguredEnv` asks a :class:`~postbc.envs.configs.ConfigSchedule` for the next config id at
every reset, hands it to a task-specific ``configure(unwrapped_env, config_id)`` callback *before* the
wrapped reset runs, and reports ``config_id`` (int64 [1]) and ``success`` (bool [1], from the
simulator's own ``info["success"]``) in ``info`` at reset and at every step. :func:`to_torchrl` wraps
that in a :class:`~torchrl.envs.GymWrapper` with an info reader for those keys and appends
``StepCounter(max_steps)`` and ``InitTracker()``.

>>> import gymnasium as gym
>>> from postbc.envs.configs import ConfigSchedule
>>> from postbc.envs.fork import ForkEnv
>>> env = ConfiguredEnv(ForkEnv(), lambda u, i: u.set_config(i), ConfigSchedule([7]))
>>> obs, info = env.reset()
>>> int(info["config_id"][0]), bool(info["success"][0])
(7, False)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Categorical, Unbounded
from torchrl.envs import GymWrapper, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader

from postbc import keys
from postbc.envs.configs import ConfigSchedule


class ConfiguredEnv(gym.Wrapper):
    """Reset from an explicit config id; report ``config_id`` and a boolean ``success`` in ``info``.

    Also replaces the observation space by an unbounded Box of the same shape and dtype (Meta-World's
    Box claims the goal slots are 0 although the goal is observed, which breaks spec checks).

    Args:
        env: the gymnasium env.
        configure: ``configure(env.unwrapped, config_id)``, called before each wrapped reset.
        schedule: where config ids come from.
        bool_info: extra ``info`` keys passed on as bool [1] (e.g. ``("collision",)``), ``False`` at reset.
        float_info: extra ``info`` keys passed on as float32 [1] (e.g. Push-T's ``("coverage",)``), at reset too.

    ``reset(seed=s)`` reseeds the schedule's visiting order with ``s`` (torchrl's ``set_seed`` does
    this), so a seeded run visits a reproducible sequence of configurations.
    """

    def __init__(
        self,
        env: gym.Env,
        configure: Callable[[gym.Env, int], None],
        schedule: ConfigSchedule,
        bool_info: Sequence[str] = (),
        float_info: Sequence[str] = (),
    ):
        super().__init__(env)
        self._configure = configure
        self.schedule = schedule
        self.bool_info = tuple(bool_info)
        self.float_info = tuple(float_info)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, space.shape, space.dtype)
        self.config_id = -1

    def _info(self, info: dict, at_reset: bool) -> dict:
        out = {
            keys.CONFIG_ID: np.array([self.config_id], dtype=np.int64),
            keys.SUCCESS: np.array([not at_reset and float(info.get("success", 0.0)) > 0.5]),
        }
        for key in self.bool_info:
            out[key] = np.array([not at_reset and bool(info.get(key, False))])
        for key in self.float_info:
            out[key] = np.array([info.get(key, 0.0)], dtype=np.float32)
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.schedule = ConfigSchedule(
                None if self.schedule.pool is None else self.schedule.pool.tolist(), seed=seed
            )
        self.config_id = self.schedule.next()
        self._configure(self.env.unwrapped, self.config_id)
        obs, info = self.env.reset(options=options)
        return obs, self._info(info, at_reset=True)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward), terminated, truncated, self._info(info, at_reset=False)


def to_torchrl(env: ConfiguredEnv, *, max_steps: int, transforms: Sequence = ()) -> TransformedEnv:
    """A :class:`ConfiguredEnv` as a torchrl env with ``success``/``config_id`` keys, step counter, init tracker.

    Args:
        env: the configured gymnasium env.
        max_steps: episode length; ``StepCounter`` truncates there.
        transforms: extra transforms appended before ``StepCounter`` (e.g. ``DoubleToFloat()``).

    Keys: "observation", "action", ("next", "reward"|"done"|"terminated"|"truncated"|"success"), "config_id"
    [1] int64 (in the observation spec), "step_count" [1] int64, "is_init" [1] bool, plus ``env.bool_info`` (bool [1])
    and ``env.float_info`` (float32 [1]).
    """
    base = GymWrapper(env)
    spec = {
        keys.SUCCESS: Categorical(2, shape=(1,), dtype=torch.bool),
        keys.CONFIG_ID: Unbounded(shape=(1,), dtype=torch.int64),
    }
    for key in env.bool_info:
        spec[key] = Categorical(2, shape=(1,), dtype=torch.bool)
    for key in env.float_info:
        spec[key] = Unbounded(shape=(1,), dtype=torch.float32)
    base.set_info_dict_reader(default_info_dict_reader(list(spec), spec=spec))
    out = TransformedEnv(base)
    for t in transforms:
        out.append_transform(t)
    out.append_transform(StepCounter(max_steps=max_steps))
    out.append_transform(InitTracker())
    return out
