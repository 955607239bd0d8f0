r"""``robotics/pointmaze-fork``: gymnasium-robotics' PointMaze on a map with two equally long routes to the goal.

A second multimodality benchmark beside ``toy/fork``, on a physical simulator. The map :data:`FORK_MAP` is
7 x 7 cells of 1 m (row ``i`` counts down from the top, column ``j`` to the right; cell ``(i, j)`` has its
center at ``x = j - 3``, ``y = 3 - i``): a border wall and a 3 x 3 wall block in the middle, so the free
cells form a ring one cell wide::

    # # # # # # #        row 1: the upper corridor (y = +2)
    # . . . . . #
    # . # # # . #
    # S # # # G #        S: start cell (3, 1), x = -2, y = 0;  G: goal cell (3, 5), x = +2, y = 0
    # . # # # . #
    # . . . . . #        row 5: the lower corridor (y = -2)
    # # # # # # #

From S the ball reaches G by the upper corridor (:data:`UP`) or the lower one (:data:`DOWN`); the two
routes are mirror images, equally long (8 cells). Averaging the two (straight right from S) runs into the
block.

The ball is PointMaze's: a sphere of radius 0.1 m on two slide joints, force actuated (the 2-D action in
``[-1, 1]`` is the force, gear 100), velocity clipped to 5 m/s, one MuJoCo step of 0.01 s per env step;
the walls are physical (the ball slides along them). Observation, float32 [6]: the dict's ``observation``
(ball x, y, vx, vy) then ``desired_goal`` (goal x, y). Reward: PointMaze's sparse one (1 within 0.45 m
of the goal); ``("next", "success")`` is PointMaze's own ``info["success"]`` (the same 0.45 m test). The
inner env is built with ``continuing_task=False``, whose ``terminated`` is exactly that test, so with
``terminate_on_success`` (the default) the episode ends at the first success; without it success is
reported but the episode runs on (the goal stays where it is). ``("next", "collision")`` is
:func:`wall_contact` (the ball touching a wall block, MuJoCo's contact test); it does not end the
episode, so a chunk env reports a contact anywhere in the chunk only with
``ExecuteChunk(h, any_keys=["collision"])`` (otherwise the chunk's last step). Episodes are truncated
at :data:`EPISODE_STEPS` = 300 steps: PointMaze's own limit for its small maps (UMaze's registered
``max_episode_steps``), about 1.7x the scripted expert's 166-186 steps, so a policy that hesitates
at the fork or brushes a wall still has time, and below the recipe's 500.

A configuration is what PointMaze draws at a reset: the goal's and the ball's offsets inside their cells,
each ``U(-0.25, 0.25)`` m per axis, from the env's ``np_random``. :func:`configure` sets that generator to
``np.random.default_rng(config_id)`` before each reset (the cells are fixed by the reset options), so a
config id always reproduces the same initial observation (the ball starts at rest).

>>> import pytest
>>> _ = pytest.importorskip("gymnasium_robotics")
>>> env = make_pointmaze_fork_env(configs=[2000000])
>>> td = env.reset()
>>> td["observation"].shape, int(td["config_id"]), td["observation"][2:4].tolist()
(torch.Size([6]), 2000000, [0.0, 0.0])
>>> rollout = env.rollout(EPISODE_STEPS, PointMazeForkExpert(seed=0))
>>> bool(rollout["next", "success"][-1]), route_of(rollout["next", "observation"]) in (UP, DOWN)
(True, True)
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import DoubleToFloat, TransformedEnv

from postbc.envs.configs import ConfigSchedule
from postbc.envs.expert_base import TwoRouteExpert
from postbc.envs.wrappers import ConfiguredEnv, to_torchrl

FORK_MAP: list[list[int]] = [
    [1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 0, 1],
    [1, 0, 1, 1, 1, 0, 1],
    [1, 0, 1, 1, 1, 0, 1],
    [1, 0, 1, 1, 1, 0, 1],
    [1, 0, 0, 0, 0, 0, 1],
    [1, 1, 1, 1, 1, 1, 1],
]
START_CELL, GOAL_CELL = (3, 1), (3, 5)
EPISODE_STEPS = 300
UP, DOWN, NO_ROUTE = 1, -1, 0
BALL_RADIUS = 0.1  # PointMaze's particle geom
CONTACT_MARGIN = 0.002  # wall_contact: PointMaze's geom margin, inside which MuJoCo reports a contact
CELL = 1.0  # PointMaze's maze_size_scaling
CORRIDOR_Y = 2.0  # the corridors' center lines at y = +-2
SIDE_X = 2.0  # the start and goal columns' center lines at x = -+2
BLOCK_HALF = 1.5  # the middle block spans |x| <= 1.5, |y| <= 1.5


def cell_center(i: int, j: int) -> tuple[float, float]:
    """The (x, y) center of cell ``(i, j)`` of :data:`FORK_MAP` (PointMaze's ``cell_rowcol_to_xy``).

    >>> cell_center(*START_CELL), cell_center(*GOAL_CELL)
    ((-2.0, 0.0), (2.0, 0.0))
    """
    rows, cols = len(FORK_MAP), len(FORK_MAP[0])
    return ((j + 0.5) * CELL - cols / 2 * CELL, rows / 2 * CELL - (i + 0.5) * CELL)


WALL_CENTERS = np.array([cell_center(i, j) for i, row in enumerate(FORK_MAP) for j, v in enumerate(row) if v == 1])


def wall_contact(positions: np.ndarray | torch.Tensor) -> np.ndarray:
    """Whether balls at ``positions`` [..., 2] (x, y; extra trailing columns ignored) touch a wall block.

    True where the distance from the ball's center to the nearest wall block (an axis-aligned 1 m square)
    is below ``BALL_RADIUS + CONTACT_MARGIN``, with PointMaze's own geom margin (2 mm): exactly the steps at
    which MuJoCo holds a ball-wall contact at the ball's new position (checked on 3000 random steps, and by
    the tests). PointMaze's walls are physical, so touching one costs time but does not end the episode;
    this is the PointMaze analogue of toy/fork's collision rate.

    >>> wall_contact(np.array([[-2.0, 0.0], [-1.595, 0.0], [-2.0, 2.399], [0.0, 2.0]])).tolist()
    [False, True, True, False]
    """
    p = np.asarray(positions, dtype=np.float64)[..., None, :2]  # (..., 1, 2)
    gap = np.clip(np.abs(p - WALL_CENTERS) - CELL / 2, 0.0, None)  # (..., W, 2): per-axis distance to each block
    return np.sqrt((gap**2).sum(-1)).min(-1) < BALL_RADIUS + CONTACT_MARGIN


def route_of(observations: torch.Tensor | np.ndarray) -> int:
    """The route of one trajectory of observations [T, >= 2] (ball x, y first): UP (+1) / DOWN (-1) by the
    sign of y where the ball first reaches the middle column (x >= 0), NO_ROUTE (0) if it never gets there.

    Mirrors :func:`postbc.envs.fork.route_of`: the middle block fills ``|y| <= 1.5`` there, so a ball at
    ``x >= 0`` is in one of the two corridors.

    >>> route_of(torch.tensor([[-2.0, 0.0], [-2.0, 2.0], [0.1, 2.0], [2.0, 0.0]]))
    1
    >>> route_of(np.array([[-2.0, 0.0], [-2.0, -1.0]]))
    0
    """
    obs = torch.as_tensor(observations)
    past = (obs[:, 0] >= 0.0).nonzero()
    if len(past) == 0:
        return NO_ROUTE
    return UP if obs[past[0, 0], 1] > 0 else DOWN


class PointMazeForkGym(gym.Env):
    """PointMaze on :data:`FORK_MAP` with a flat observation (see the module docstring).

    Args:
        terminate_on_success: end the episode (``terminated``) at the first success.

    ``self.env`` is gymnasium-robotics' ``PointMazeEnv`` itself (no gymnasium wrappers); ``info`` carries
    ``success`` (PointMaze's own) and ``collision`` (:func:`wall_contact`).
    """

    metadata = {"render_modes": []}

    def __init__(self, *, terminate_on_success: bool = True):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.terminate_on_success = terminate_on_success
        # continuing_task=False: PointMaze's `terminated` is its success test (never a goal re-draw)
        self.env = gym.make("PointMaze_UMaze-v3", maze_map=FORK_MAP, continuing_task=False).unwrapped
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)  # PointMaze's own range

    @staticmethod
    def _flat(obs: dict) -> np.ndarray:
        return np.concatenate([obs["observation"], obs["desired_goal"]])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.env.reset(options={"reset_cell": START_CELL, "goal_cell": GOAL_CELL})
        return self._flat(obs), {"success": float(info["success"]), "collision": False}

    def step(self, action):
        obs, reward, terminated, _, info = self.env.step(np.asarray(action, dtype=np.float64))
        flat = self._flat(obs)
        success = bool(info["success"])
        info = {"success": float(success), "collision": bool(wall_contact(flat[:2]))}
        return flat, float(reward), bool(terminated) and self.terminate_on_success, False, info


def configure(unwrapped: PointMazeForkGym, config_id: int) -> None:
    """Make the next reset draw configuration ``config_id``: PointMaze's ``np_random`` gets that seed.

    PointMaze's reset draws the goal's and then the ball's offset inside their (fixed) cells from it and
    nothing else, so the initial observation is a function of the id alone.
    """
    unwrapped.env.np_random = np.random.default_rng(int(config_id))


def make_pointmaze_fork_env(
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    pool_size: int = 100,
) -> TransformedEnv:
    """PointMaze's two-route fork map as a torchrl env (see the module docstring).

    Args:
        seed: the order in which the config pool is visited (the configuration comes from the id alone).
        configs: ``None`` (fresh ids outside the named splits), a split name or a list of config ids.
        terminate_on_success: end the episode at the first success.
        pool_size: ids taken from a split when ``configs`` is a split name.

    Keys: "observation" float32 [6], "action" [2] in ``[-1, 1]``, ("next", "success"|"collision") bool [1],
    "config_id" int64 [1], "step_count" (truncates at :data:`EPISODE_STEPS`), "is_init".
    """
    genv = PointMazeForkGym(terminate_on_success=terminate_on_success)
    schedule = ConfigSchedule(configs, seed=seed, pool_size=pool_size)
    env = ConfiguredEnv(genv, configure, schedule, bool_info=("collision",))
    return to_torchrl(env, max_steps=EPISODE_STEPS, transforms=[DoubleToFloat()])


# ------------------------------------------------------------------------------------- scripted expert
KP, KD = 10.0, 1.0  # PD gains: action = clip(KP * (target - p) - KD * v, -1, 1)
TURN = 1.8  # a corner is taken once the ball is this far along the next leg's axis (0.2 short of its center line)


def waypoint(obs: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """The expert's target for observations ``obs [*B, 6]`` on routes ``route [*B]`` (UP +1 / DOWN -1).

    Chosen by position alone (the route's sign ``r`` mirrors the map): in the start column (``x < -1.5``)
    until ``r * y >= 1.8`` -> the route's corner cell ``(-2, 2r)``; in the goal column past ``x >= 1.8`` or
    already below the corridor there (``x > 1.5``, ``r * y < 1.5``) -> the goal; else -> the far corner
    ``(2, 2r)``, along the corridor. Each leg keeps the coordinate the ball is centered on, so the ball runs
    down the middle of each corridor, 0.4 m from the walls.

    >>> waypoint(torch.tensor([[-2.0, 0.0, 0, 0, 2.1, 0.1], [-2.0, -1.9, 0, 0, 2.1, 0.1]]), torch.tensor([1, -1]))
    tensor([[-2.,  2.],
            [ 2., -2.]])
    """
    x, y, r = obs[..., 0], obs[..., 1], route.to(obs.dtype)
    ry = r * y
    first = torch.stack([torch.full_like(x, -SIDE_X), r * CORRIDOR_Y], -1)  # (*B, 2)
    second = torch.stack([torch.full_like(x, SIDE_X), r * CORRIDOR_Y], -1)  # (*B, 2)
    goal = obs[..., 4:6]
    in_start_column = (x < -BLOCK_HALF) & (ry < TURN)
    in_goal_column = (x >= TURN) | ((x > BLOCK_HALF) & (ry < BLOCK_HALF))
    out = torch.where(in_goal_column.unsqueeze(-1), goal, second)
    return torch.where(in_start_column.unsqueeze(-1), first, out)


def expert_action(obs: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """PD control to :func:`waypoint`: ``clip(KP * (target - p) - KD * v, -1, 1)`` (``obs [*B, 6]`` -> ``[*B, 2]``)."""
    return (KP * (waypoint(obs, route) - obs[..., 0:2]) - KD * obs[..., 2:4]).clamp(-1.0, 1.0)


class PointMazeForkExpert(TwoRouteExpert):
    """The fork map's scripted expert: one route per episode, UP or DOWN with probability 1/2.

    A new route is drawn (a fair coin from the expert's generator) for every row that starts an episode:
    where "is_init" is True, else where "step_count" is 0; if neither key is present, routes are redrawn
    only when the batch shape changes (:class:`postbc.envs.experts.TwoRouteExpert`). Set ``force_route``
    (UP or DOWN) to take that route in every episode. The action is :func:`expert_action` on the row's route.

    Args:
        noise_std: std of the Gaussian action noise (before clipping to ``[-1, 1]``).
        seed: seed of the route and noise generator.

    Keys: reads "observation" ``[*B, 6]`` (and "is_init" or "step_count" ``[*B, 1]`` when present); writes
    "action" ``[*B, 2]``.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"observation": torch.tensor([[-2.0, 0, 0, 0, 2, 0]]), "is_init": torch.tensor([[True]])}, [1])
    >>> PointMazeForkExpert(seed=0)(td)["action"].abs().tolist()
    [[0.0, 1.0]]
    """

    def route_action(self, obs: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        return expert_action(obs, route)
