r"""``toy/fork``: a 2-D point that must pass a diamond obstacle by one of two equally good diagonal routes.

Geometry (all constants are module attributes)::

                          G (0, 0.7)              goal disc, radius GOAL_RADIUS = 0.1
                        /            \
           (-0.37, 0.35)     /\      (0.37, 0.35)
                 |          /  \          |        obstacle |x| / 0.267 + |y - 0.15| / 0.4 < 1 (a tall
                 |          \  /          |        diamond; its lower apex (0, -0.25) points at F)
           (-0.37, 0.10)     \/      (0.37, 0.10)
                        \            /
                          F (0, -0.27)            the fork, 0.02 below the apex
                          |
           start (x0, y0), x0 ~ U(-0.25, 0.25), y0 ~ -1 + U(-0.05, 0.05)  (drawn from the config id)

Dynamics: ``p <- clip(p + STEP * a, -1.5, 1.5)`` with ``a`` in ``[-1, 1]^2`` and ``STEP = 0.05``. The
expert drives to F, leaves it along ``(-1, +1)`` (left) or ``(+1, +1)`` (right), climbs past the
obstacle at ``x = -+0.37`` and heads in to the goal (about 34 steps; both routes equally long). At F the
two demonstrated actions are ``(-1, 1)`` and ``(1, 1)``; their average ``(0, 1)`` hits the apex in one
step. The diamond's sides (slope 1.5) are steeper than the routes (slope 1), so a route gains clearance
at every step after F, while a path that leaves F with ``|a_x| < a_y / 1.5`` runs into the obstacle.
The price of the tight fork: Gaussian action noise of std 0.3 makes the expert touch the apex in
about 1 episode in 5 (see ``studies/results/expert_success.json``).

Reward is sparse: 1 on a step that ends inside the goal disc, else 0. Touching the obstacle (any of 5
points on the step's segment inside the diamond) terminates the episode with ``info["collision"]``;
reaching the goal terminates it when ``terminate_on_success`` (the default). Episodes are truncated at
``MAX_STEPS = 80``. Observation: the position, float32 [2].

>>> env = ForkEnv()
>>> env.set_config(3)
>>> obs, _ = env.reset()
>>> obs.shape, obs.dtype.name
((2,), 'float32')
>>> obs, r, term, trunc, info = env.step(np.array([0.0, 1.0], np.float32))
>>> info["collision"], info["success"]
(False, 0.0)
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import TransformedEnv

from postbc.envs.configs import ConfigSchedule
from postbc.envs.wrappers import ConfiguredEnv, to_torchrl

STEP = 0.05
MAX_STEPS = 80
OBSTACLE_CENTER = (0.0, 0.15)
OBSTACLE_HALF_WIDTH = 0.4 / 1.5  # the diamond |x| / 0.267 + |y - 0.15| / 0.4 < 1: sides of slope 1.5
OBSTACLE_HALF_HEIGHT = 0.4
MARGIN = 0.02  # F lies this far below the lower apex, less than half a step
FORK_STATE = (0.0, OBSTACLE_CENTER[1] - OBSTACLE_HALF_HEIGHT - MARGIN)  # (0, -0.27)
SIDE_X = 0.37  # the routes pass the obstacle at x = -+0.37, 0.1 clear of its widest point
SIDE_LOW_Y = FORK_STATE[1] + SIDE_X  # (+-0.37, 0.10): reached from F along (+-1, 1)
SIDE_HIGH_Y = 0.35  # (+-0.37, 0.35): from there straight to the goal clears the upper apex
GOAL = (0.0, 0.7)
GOAL_RADIUS = 0.1
START_Y = -1.0
START_X_NOISE = 0.25
START_Y_NOISE = 0.05
BOUND = 1.5
LEFT, RIGHT, NO_ROUTE = -1, 1, 0


def start_of(config_id: int) -> np.ndarray:
    """The start position of configuration ``config_id`` (a float64 [2] array, deterministic).

    >>> np.allclose(start_of(4), start_of(4)), bool(np.allclose(start_of(4), start_of(5)))
    (True, False)
    """
    rng = np.random.default_rng(int(config_id))
    x = rng.uniform(-START_X_NOISE, START_X_NOISE)
    y = START_Y + rng.uniform(-START_Y_NOISE, START_Y_NOISE)
    return np.array([x, y])


def in_obstacle(p):
    """Whether points ``p`` [..., 2] (a numpy array or a torch tensor) lie strictly inside the diamond obstacle."""
    dx = abs(p[..., 0] - OBSTACLE_CENTER[0]) / OBSTACLE_HALF_WIDTH
    dy = abs(p[..., 1] - OBSTACLE_CENTER[1]) / OBSTACLE_HALF_HEIGHT
    return dx + dy < 1.0


def waypoint(p: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """The expert's current waypoint for positions ``p`` [*B, 2] on routes ``route`` [*B] (-1 left, +1 right).

    Chosen by height alone: below F -> F; below ``SIDE_LOW_Y`` -> ``(route * SIDE_X, SIDE_LOW_Y)``;
    below ``SIDE_HIGH_Y`` -> ``(route * SIDE_X, SIDE_HIGH_Y)``; above -> the goal.

    >>> waypoint(torch.tensor([[0.0, -0.27]]), torch.tensor([-1]))
    tensor([[-0.3700,  0.1000]])
    """
    side_x = route.to(p.dtype) * SIDE_X
    low = torch.stack([side_x, torch.full_like(side_x, SIDE_LOW_Y)], -1)  # (*B, 2)
    high = torch.stack([side_x, torch.full_like(side_x, SIDE_HIGH_Y)], -1)  # (*B, 2)
    fork = p.new_tensor(FORK_STATE).expand_as(p)
    goal = p.new_tensor(GOAL).expand_as(p)
    y = p[..., 1:2]
    out = torch.where(y < SIDE_HIGH_Y - 1e-6, high, goal)
    out = torch.where(y < SIDE_LOW_Y - 1e-6, low, out)
    return torch.where(y < FORK_STATE[1] - 1e-6, fork, out)


def expert_action(p: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """Straight-line move to :func:`waypoint` at full speed in the max-norm, landing exactly when close.

    ``a = d / max(|d|_inf, STEP)`` with ``d = waypoint - p``, so ``|a|_inf <= 1``. (When the last
    approach step is a hair longer than ``STEP`` the expert lands ~1e-4 short and takes one tiny extra
    step; match the fork state with a tolerance of 1e-6, not 1e-4.)

    >>> expert_action(torch.tensor([[0.0, -0.27], [0.0, -0.27]]), torch.tensor([-1, 1])).round(decimals=4)
    tensor([[-1.,  1.],
            [ 1.,  1.]])
    """
    d = waypoint(p, route) - p
    scale = d.abs().amax(-1, keepdim=True).clamp_min(STEP)  # (*B, 1)
    return d / scale


def route_of(observations: torch.Tensor | np.ndarray) -> int:
    """The route of one trajectory of positions [T, 2]: LEFT (-1) / RIGHT (+1) by the sign of x where it
    first reaches the obstacle's middle height, NO_ROUTE (0) if it never gets there.

    >>> route_of(torch.tensor([[0.0, -1.0], [-0.5, 0.2], [0.0, 0.7]]))
    -1
    """
    obs = torch.as_tensor(observations)
    above = (obs[:, 1] >= OBSTACLE_CENTER[1]).nonzero()
    if len(above) == 0:
        return NO_ROUTE
    return LEFT if obs[above[0, 0], 0] < 0 else RIGHT


def fork_action_histogram(actions: torch.Tensor, threshold: float = 0.5) -> dict[str, float]:
    """Share of actions [N, 2] that go left (a_x < -threshold), average (|a_x| <= threshold) or right.

    >>> fork_action_histogram(torch.tensor([[-1.0, 1.0], [0.0, 1.0], [1.0, 1.0], [0.9, 1.0]]))
    {'left': 0.25, 'average': 0.25, 'right': 0.5}
    """
    ax = torch.as_tensor(actions)[:, 0]
    n = max(len(ax), 1)
    return {
        "left": float((ax < -threshold).sum()) / n,
        "average": float((ax.abs() <= threshold).sum()) / n,
        "right": float((ax > threshold).sum()) / n,
    }


class ChunkModel:
    """The true ``toy/fork`` dynamics as a world model (the ``rollout`` of :class:`~postbc.modules.ChunkWorldModel`).

    ``rollout(observation [*B, 2], actions [*B, h, 2])`` -> states ``[*B, h, 2]``, rewards ``[*B, h]`` (1 on the
    step that reaches the goal, 0 after the episode ended) and failure ``[*B, h]`` (1 on a colliding step): the
    simulator's own step in torch, batched. GPC-RANK with it is planning with the true simulator.

    >>> states, rewards, failure = ChunkModel().rollout(torch.tensor([[0.0, -0.27]]), torch.tensor([[[0.0, 1.0]]]))
    >>> failure.tolist(), rewards.tolist()
    ([[1.0]], [[0.0]])
    """

    def rollout(self, observation: torch.Tensor, actions: torch.Tensor):
        p = observation
        ended = torch.zeros(p.shape[:-1], dtype=torch.bool, device=p.device)
        frac = torch.linspace(0.2, 1.0, 5, dtype=p.dtype, device=p.device)[:, None]  # (5, 1), as ForkEnv.step
        states, rewards, failures = [], [], []
        for k in range(actions.shape[-2]):
            new = (p + STEP * actions[..., k, :].clamp(-1.0, 1.0)).clamp(-BOUND, BOUND)
            segment = p.unsqueeze(-2) + frac * (new - p).unsqueeze(-2)  # (*B, 5, 2)
            collision = in_obstacle(segment).any(-1) & ~ended
            success = ((new - p.new_tensor(GOAL)).norm(dim=-1) < GOAL_RADIUS) & ~collision & ~ended
            states.append(new)
            rewards.append(success.to(p.dtype))
            failures.append(collision.to(p.dtype))
            ended = ended | collision | success
            p = new
        return torch.stack(states, -2), torch.stack(rewards, -1), torch.stack(failures, -1)


class ForkEnv(gym.Env):
    """The numpy simulator of ``toy/fork`` (see the module docstring); use :func:`postbc.envs.make_env`.

    Args:
        terminate_on_success: end the episode at the first step inside the goal disc.

    ``info`` carries ``success`` (float 0/1, Meta-World's convention) and ``collision`` (bool).
    """

    metadata = {"render_modes": []}

    def __init__(self, terminate_on_success: bool = True):
        self.terminate_on_success = terminate_on_success
        self.observation_space = gym.spaces.Box(-BOUND, BOUND, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._config_id = 0
        self._p = start_of(0)

    def set_config(self, config_id: int) -> None:
        """The next reset starts from ``start_of(config_id)``."""
        self._config_id = int(config_id)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._p = start_of(self._config_id)
        return self._p.astype(np.float32), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        new = np.clip(self._p + STEP * a, -BOUND, BOUND)
        frac = np.linspace(0.2, 1.0, 5)[:, None]  # (5, 1)
        segment = self._p[None] + frac * (new - self._p)[None]  # (5, 2), ends at new
        collision = bool(in_obstacle(segment).any())
        self._p = new
        success = bool(np.hypot(*(new - np.asarray(GOAL))) < GOAL_RADIUS) and not collision
        terminated = collision or (success and self.terminate_on_success)
        info = {"success": float(success), "collision": collision}
        return new.astype(np.float32), float(success), terminated, False, info


def make_fork_env(
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    pool_size: int = 100,
    max_steps: int = MAX_STEPS,
) -> TransformedEnv:
    """``toy/fork`` as a torchrl env.

    Args:
        seed: seeds the order in which the config pool is visited.
        configs: ``None`` (fresh ids outside the named splits), a split name or a list of config ids.
        terminate_on_success: end the episode when the goal is reached.
        pool_size: ids taken from a split when ``configs`` is a split name.
        max_steps: truncation length.

    Keys: "observation" float32 [2], "action" [2] in ``[-1, 1]``, ("next", "success"|"collision") bool [1],
    "config_id" int64 [1], "step_count", "is_init".

    >>> env = make_fork_env(configs="eval")
    >>> td = env.rollout(100)
    >>> bool(td["next", "done"][-1]), td["observation"].dtype
    (True, torch.float32)
    """
    genv = ConfiguredEnv(
        ForkEnv(terminate_on_success=terminate_on_success),
        lambda u, i: u.set_config(i),
        ConfigSchedule(configs, seed=seed, pool_size=pool_size),
        bool_info=("collision",),
    )
    return to_torchrl(genv, max_steps=max_steps)
