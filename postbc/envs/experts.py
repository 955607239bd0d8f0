"""Scripted experts as tensordict policies: Meta-World's built-in policies and the ``toy/fork`` waypoint expert.

Both read "observation" and write "action" [*B, A]; with ``noise_std > 0`` they add Gaussian noise
``a <- clip(a + N(0, noise_std^2 I), -1, 1)`` drawn from their own generator (seeded by ``seed``), so a
rollout is a deterministic function of the env's seed and the expert's seed.

>>> from postbc.envs import make_env, make_expert
>>> env, expert = make_env("toy/fork", configs="eval"), make_expert("toy/fork", seed=0)
>>> td = env.rollout(100, expert)
>>> bool(td["next", "success"][-1])
True
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from postbc import keys
from postbc.envs import fork
from postbc.envs.expert_base import IS_INIT, TwoRouteExpert, _NoisyExpert, episode_starts  # noqa: F401 (re-exported)
from postbc.envs.registry import (
    METAWORLD_PREFIX,
    METAWORLD_TASKS,
    POINTMAZE_FORK,
    PUSHT,
    ROBOSUITE_PREFIX,
    ROBOSUITE_TASKS,
    ROBOTICS_PREFIX,
    TOY_FORK,
    check_env_name,
)


class MetaWorldExpert(_NoisyExpert):
    """A Meta-World task's scripted policy (``metaworld.policies.ENV_POLICY_MAP``), batched by looping rows.

    Args:
        task: e.g. "push-v3".
        noise_std: std of the Gaussian action noise (before clipping to ``[-1, 1]``).
        seed: seed of the noise generator.

    Keys: reads "observation" ``[*B, 39]``; writes "action" ``[*B, 4]`` float32.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> expert = MetaWorldExpert("reach-v3")
    >>> expert(TensorDict({"observation": torch.zeros(3, 39)}, [3]))["action"].shape
    torch.Size([3, 4])
    """

    def __init__(self, task: str, *, noise_std: float = 0.0, seed: int = 0):
        super().__init__(noise_std, seed)
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"no scripted Meta-World policy for {task!r}; known: {sorted(ENV_POLICY_MAP)}")
        self.task = task
        self.policy = ENV_POLICY_MAP[task]()
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION]

    def clean_action(self, td: TensorDictBase) -> torch.Tensor:
        obs = td.get(keys.OBSERVATION)
        flat = obs.reshape(-1, obs.shape[-1]).detach().cpu().double().numpy()  # (N, 39)
        acts = np.stack([self.policy.get_action(o) for o in flat]).astype(np.float32)  # (N, 4)
        return torch.from_numpy(acts).reshape(*obs.shape[:-1], acts.shape[-1])  # (*B, 4)


class ForkExpert(TwoRouteExpert):
    """The ``toy/fork`` waypoint expert: one route per episode, left or right with probability 1/2.

    A new route is drawn (from the expert's generator) for every row that starts an episode: where
    "is_init" is True, else where "step_count" is 0; if neither key is present, routes are redrawn only
    when the batch shape changes. The action is :func:`postbc.envs.fork.expert_action` on the row's route.

    Args:
        noise_std: std of the Gaussian action noise (before clipping to ``[-1, 1]``).
        seed: seed of the route and noise generator.

    Keys: reads "observation" ``[*B, 2]`` (and "is_init" or "step_count" ``[*B, 1]`` when present); writes
    "action" ``[*B, 2]``.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"observation": torch.tensor([[0.0, -0.27]]), "is_init": torch.tensor([[True]])}, [1])
    >>> ForkExpert(seed=0)(td)["action"].abs().round(decimals=4).tolist()
    [[1.0, 1.0]]
    """

    def route_action(self, obs: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        return fork.expert_action(obs, route)


class RobosuiteExpert(_NoisyExpert):
    """robomimic Lift's, Can's or Square's scripted expert (stateless: :func:`postbc.envs.robosuite.lift_action`,
    :func:`~postbc.envs.robosuite.can_action`, :func:`~postbc.envs.robosuite.square_action`), batched.

    Args:
        task: "lift", "can" or "square".
        noise_std: std of the Gaussian action noise (before clipping to ``[-1, 1]``).
        seed: seed of the noise generator.
        style: the approach, speed and precision (:class:`postbc.envs.robosuite.Style`; default: the expert's own).

    Keys: reads "observation" ``[*B, 19]`` (Lift) / ``[*B, 23]`` (Can, Square); writes "action" ``[*B, 7]``.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> RobosuiteExpert("lift")(TensorDict({"observation": torch.zeros(2, 19)}, [2]))["action"].shape
    torch.Size([2, 7])
    """

    def __init__(self, task: str, *, noise_std: float = 0.0, seed: int = 0, style=None):
        super().__init__(noise_std, seed)
        from postbc.envs import robosuite as tasks  # no simulator import: the experts are torch functions

        if task not in ROBOSUITE_TASKS:
            raise ValueError(f"no scripted robosuite expert for {task!r}; known: {list(ROBOSUITE_TASKS)}")
        self.task, self.style = task, tasks.DEFAULT_STYLE if style is None else style
        self.action_fn = tasks.EXPERT_ACTIONS[task]
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION]

    def clean_action(self, td: TensorDictBase) -> torch.Tensor:
        return self.action_fn(td.get(keys.OBSERVATION).float(), self.style)


def make_expert(name: str, *, noise_std: float = 0.0, seed: int = 0) -> _NoisyExpert:
    """The scripted expert of env ``name`` (see :data:`postbc.envs.ENV_NAMES`).

    Args:
        name: "toy/fork", "metaworld/<task>-v3", "robosuite/lift" | "can" | "square", "robotics/fetch-push" |
            "fetch-pick-place" | "pointmaze-fork" or "pusht/push-t".
        noise_std: std of Gaussian action noise added before clipping to ``[-1, 1]``.
        seed: seed of the expert's own generator (route choice on toy/fork, noise).

    >>> make_expert("toy/fork", noise_std=0.3).noise_std
    0.3
    """
    check_env_name(name)
    if name == TOY_FORK:
        return ForkExpert(noise_std=noise_std, seed=seed)
    if name.startswith(ROBOSUITE_PREFIX):
        return RobosuiteExpert(name[len(ROBOSUITE_PREFIX) :], noise_std=noise_std, seed=seed)
    if name == POINTMAZE_FORK:
        from postbc.envs.pointmaze import PointMazeForkExpert

        return PointMazeForkExpert(noise_std=noise_std, seed=seed)
    if name.startswith(ROBOTICS_PREFIX):
        from postbc.envs.fetch import FetchExpert

        return FetchExpert(name[len(ROBOTICS_PREFIX) :], noise_std=noise_std, seed=seed)
    if name == PUSHT:
        from postbc.envs.pusht import PushTExpert

        return PushTExpert(noise_std=noise_std, seed=seed)
    task = name[len(METAWORLD_PREFIX) :]
    assert task in METAWORLD_TASKS
    return MetaWorldExpert(task, noise_std=noise_std, seed=seed)
