"""gymnasium-robotics' FetchPush-v4 and FetchPickAndPlace-v4 as torchrl envs whose initial state is a config id.

Both tasks are a 7-DoF Fetch arm over a table with one 5 cm block, at 25 Hz (20 MuJoCo substeps of 2 ms).
The action is Fetch's own 4-D action in ``[-1, 1]``: a Cartesian displacement of the gripper's mocap target
(1 = 5 cm per step, the orientation fixed, fingers pointing down) and the fingers' command (positive opens,
negative closes; ignored by Push, whose fingers are blocked closed).

The observation is the goal env's dict flattened: its ``observation`` (25) then its ``desired_goal`` (3),
28 float32 numbers::

    0:3   grip pos        the gripper's site (between the fingertips' roots), world frame, m
    3:6   object pos      the block's centre
    6:9   object rel pos  object pos - grip pos
    9:11  gripper state   the two finger joints (0 closed .. 0.05 open each; 0.025 closed on the block)
    11:14 object rot      the block's Euler angles
    14:17 object velp     the block's linear velocity relative to the gripper's, times dt (m per step)
    17:20 object velr     the block's angular velocity times dt
    20:23 grip velp       the gripper's linear velocity times dt
    23:25 gripper vel     the finger joints' velocities times dt
    25:28 goal            the target position of the block

Push's goal lies on the table, PickAndPlace's on the table or (half the time) up to 45 cm above it.

Success (``("next", "success")``) is the env's own ``info["is_success"]``: the block within 5 cm of the
goal. Fetch envs never terminate by themselves; with ``terminate_on_success`` (the default) the episode
ends (``terminated``) at the first success, otherwise it runs to Fetch's registered limit of
:data:`EPISODE_STEPS` = 50 steps, where the torchrl ``StepCounter`` truncates (gymnasium's own ``TimeLimit``
is left out: the env is built from the unwrapped Fetch env, so only one counter decides the limit). The
reward is Fetch's sparse one: 0 when successful, -1 otherwise.

A configuration is what Fetch draws at a reset: the block's position (uniform within 15 cm of the
gripper's start, at least 10 cm from it) and the goal's, both from the env's ``np_random``.
:func:`configure` replaces that generator by ``np.random.default_rng(config_id)`` before each
reset (the simulator's state is reset to the same initial state every time), so config id ``i`` is "the
i-th configuration of the task's own reset distribution" and always gives the same initial observation.

>>> import pytest
>>> _ = pytest.importorskip("gymnasium_robotics")
>>> env = make_fetch_env("fetch-push", configs=[2000000])
>>> td = env.reset()
>>> td["observation"].shape, int(td["config_id"]), env.action_spec.shape
(torch.Size([28]), 2000000, torch.Size([4]))
>>> td = env.rollout(50, FetchExpert("fetch-push"))
>>> bool(td["next", "success"][-1]), bool(td["next", "terminated"][-1])
(True, True)
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import DoubleToFloat, TransformedEnv

from postbc import keys
from postbc.envs.configs import ConfigSchedule
from postbc.envs.expert_base import _NoisyExpert
from postbc.envs.wrappers import ConfiguredEnv, to_torchrl

TASKS = {"fetch-push": "FetchPush-v4", "fetch-pick-place": "FetchPickAndPlace-v4"}  # postbc name -> gymnasium id
EPISODE_STEPS = 50  # both tasks' registered max_episode_steps
OBS_DIM, ACTION_DIM = 28, 4


def _check_task(task: str) -> str:
    if task not in TASKS:
        raise ValueError(f"unknown Fetch task {task!r}; known tasks: {sorted(TASKS)}")
    return task


class FetchGym(gym.Wrapper):
    """A Fetch goal env with a flat observation, ``success`` in ``info`` and termination at success.

    Wraps the *unwrapped* Fetch env (no gymnasium ``TimeLimit``: the torchrl ``StepCounter`` holds the limit).

    Args:
        task: "fetch-push" or "fetch-pick-place".
        terminate_on_success: end the episode (``terminated``) at the first success.
    """

    def __init__(self, task: str, *, terminate_on_success: bool = True):
        import gymnasium_robotics

        _check_task(task)
        gym.register_envs(gymnasium_robotics)
        spec = gym.spec(TASKS[task])
        assert spec.max_episode_steps == EPISODE_STEPS, spec.max_episode_steps
        super().__init__(gym.make(TASKS[task]).unwrapped)
        self.task, self.terminate_on_success = task, terminate_on_success
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
        self.action_space = self.env.action_space  # Box(-1, 1, (4,), float32)

    @staticmethod
    def _flat(obs: dict) -> np.ndarray:
        return np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, _ = self.env.reset(seed=seed, options=options)
        return self._flat(obs), {"success": 0.0}

    def step(self, action):
        obs, reward, _, _, info = self.env.step(np.asarray(action, dtype=np.float32))
        success = bool(info["is_success"] > 0.5)
        return self._flat(obs), float(reward), success and self.terminate_on_success, False, {"success": float(success)}


def configure(unwrapped: gym.Env, config_id: int) -> None:
    """Make the next reset draw configuration ``config_id``: the Fetch env's ``np_random`` seeded by it.

    Block and goal positions are the only random draws of a Fetch reset (``_reset_sim`` then
    ``_sample_goal``), both from ``np_random``; the simulator's state is reset to the same initial state.
    """
    unwrapped.np_random = np.random.default_rng(int(config_id))  # gymnasium's own seeding.np_random(id) stream


def make_fetch_env(
    task: str,
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    pool_size: int = 100,
) -> TransformedEnv:
    """FetchPush-v4 or FetchPickAndPlace-v4 as a torchrl env (see the module docstring).

    Args:
        task: "fetch-push" or "fetch-pick-place".
        seed: the order in which the config pool is visited (the configuration comes from the config id alone).
        configs: ``None`` (fresh ids outside the named splits), a split name or a list of config ids.
        terminate_on_success: end the episode at the first success.
        pool_size: ids taken from a split when ``configs`` is a split name.

    Keys: "observation" float32 [28], "action" [4] in ``[-1, 1]``, ("next", "success") bool [1],
    "config_id" int64 [1], "step_count" (truncates at :data:`EPISODE_STEPS`), "is_init".

    Raises:
        ValueError: unknown ``task`` (the message lists the known tasks).
    """
    genv = FetchGym(_check_task(task), terminate_on_success=terminate_on_success)
    env = ConfiguredEnv(genv, configure, ConfigSchedule(configs, seed=seed, pool_size=pool_size))
    return to_torchrl(env, max_steps=EPISODE_STEPS, transforms=[DoubleToFloat()])


# ------------------------------------------------------------------------------------- scripted experts
# Stateless: the action is a function of the observation alone (a plain policy for batches of envs, noisy
# rollouts and resumed episodes). Positions are tracked with a proportional step ``clip((target - grip) /
# STEP, -1, 1)`` (STEP = Fetch's 5 cm per unit action).
STEP = 0.05
OPEN, CLOSE = 1.0, -1.0  # Fetch's finger command
GRIP, OBJ, GOAL, FINGERS = slice(0, 3), slice(3, 6), slice(25, 28), slice(9, 11)


def _move(grip, target):
    """The displacement action ``[*B, 3]`` that moves ``grip`` toward ``target`` (one step covers up to 5 cm)."""
    return ((target - grip) / STEP).clamp(-1.0, 1.0)


def _with_z(xy, z):
    return torch.cat([xy, z.unsqueeze(-1)], -1)


# Push: the gripper (fingers closed) pushes the block along the block -> goal line.
PUSH_SAFE = 0.06  # transit height of the grip site above the block's centre (clears the block's top)
PUSH_BEHIND = 0.06  # where the descent starts: this far behind the block's centre, along the push direction
PUSH_CONTACT = 0.04  # the grip site's distance from the block's centre while pushing
PUSH_AHEAD = 0.04  # the push's look-ahead (it shrinks to the remaining distance near the goal)
PUSH_HOLD = 0.02  # hold still once the block is this close to the goal
PUSH_LINE = 0.02  # the largest sideways offset from the push line that still pushes
PUSH_KEEP = 0.025  # distance from the descent's start that keeps a descent going once below the safe height
PUSH_LOW = 0.015  # the grip site at most this far above the block's centre counts as at pushing height


def push_action(obs):
    """FetchPush's expert: behind the block, down, push it along the block -> goal line, hold at the goal.

    ``obs [*B, 28]`` -> action ``[*B, 4]``. Phases read from the observation (``d`` the unit block -> goal
    direction on the table): within :data:`PUSH_HOLD` of the goal -> hold still; at pushing height, on the
    push line and behind the block -> push (target: :data:`PUSH_CONTACT` behind the block plus a look-ahead
    that shrinks to the remaining distance); over the start of the descent (within 1 cm, or :data:`PUSH_KEEP` once
    below the safe height) -> down to pushing height; low
    and near the block but not behind it -> straight up first (moving sideways at table height would push the
    block aside or off the table); elsewhere -> to :data:`PUSH_BEHIND` behind the block at
    :data:`PUSH_SAFE` above it. The finger command is 0 (Push blocks the fingers).

    >>> obs = torch.zeros(28)
    >>> obs[0:3] = torch.tensor([1.34, 0.75, 0.42])    # the gripper at its start
    >>> obs[3:6] = torch.tensor([1.34, 0.85, 0.425])   # the block 10 cm to its left
    >>> obs[25:28] = torch.tensor([1.34, 1.0, 0.425])  # the goal further left
    >>> [round(a, 3) for a in push_action(obs).tolist()]  # toward the point behind it (+y), and up
    [0.0, 0.8, 1.0, 0.0]
    """
    grip, obj, goal = obs[..., GRIP], obs[..., OBJ], obs[..., GOAL]
    to_goal = goal[..., :2] - obj[..., :2]  # (*B, 2)
    dist = to_goal.norm(dim=-1)  # (*B,)
    d = to_goal / dist.clamp_min(1e-6).unsqueeze(-1)
    rel = grip[..., :2] - obj[..., :2]  # (*B, 2) the gripper relative to the block
    along = (rel * d).sum(-1)  # negative behind the block
    side = (rel - along.unsqueeze(-1) * d).norm(dim=-1)
    height = grip[..., 2] - obj[..., 2]
    low = height < PUSH_LOW
    on_line = side < PUSH_LINE
    pushing = low & on_line & (along < -0.02) & (along > -PUSH_BEHIND - 0.02)
    start = obj[..., :2] - PUSH_BEHIND * d  # (*B, 2) the descent's start
    from_start = (grip[..., :2] - start).norm(dim=-1)
    over_start = (from_start < 0.01) | ((from_start < PUSH_KEEP) & (height < PUSH_SAFE - 0.01))
    near = rel.norm(dim=-1) < 0.08
    # elsewhere: to the start at the safe height; over it: down (below the table: the fingertips stop there)
    target = _with_z(start, obj[..., 2] + PUSH_SAFE)
    target = torch.where(over_start.unsqueeze(-1), _with_z(start, obj[..., 2] - 0.02), target)
    lift = low & near & ~pushing & ~over_start
    target = torch.where(lift.unsqueeze(-1), _with_z(grip[..., :2], obj[..., 2] + PUSH_SAFE), target)
    ahead = torch.minimum(dist, torch.full_like(dist, PUSH_AHEAD)).unsqueeze(-1)
    push = _with_z(obj[..., :2] + (ahead - PUSH_CONTACT) * d, obj[..., 2] - 0.02)
    target = torch.where(pushing.unsqueeze(-1), push, target)
    move = _move(grip, target)
    move = torch.where((dist < PUSH_HOLD).unsqueeze(-1), torch.zeros_like(move), move)
    return torch.cat([move, torch.zeros_like(move[..., :1])], -1)


# PickAndPlace: grasp the block from above, carry it (the block, not the gripper) to the goal.
PICK_HOVER = 0.05  # approach height of the grip site above the block's centre
PICK_ALIGN = 0.01  # sideways distance over the block that starts the descent
PICK_KEEP = 0.025  # sideways distance that keeps a descent going once below the hover height
PICK_AT = 0.012  # vertical distance to the block's centre that closes the fingers (within PICK_KEEP sideways)
OPEN_WIDTH = 0.09  # finger joints summed: the fingers count as open above this (fully open 0.1)
HELD_WIDTH = (0.035, 0.07)  # closed on the block (5 cm wide: ~0.05); below: closed on nothing


def pick_place_action(obs):
    """FetchPickAndPlace's expert: above the block, down open, close on it, carry the block to the goal.

    ``obs [*B, 28]`` -> action ``[*B, 4]``. Phases read from the observation: the block between the fingers
    (within 2 cm of the grip site) and the fingers closed on it (summed width in :data:`HELD_WIDTH`) ->
    carry: move by the block's offset to the goal, closed; at the block (within :data:`PICK_KEEP` sideways
    and :data:`PICK_AT` vertically) and not closed on nothing -> close in place (~4 steps); fingers closed
    on nothing (a missed or dropped grasp, or the start) -> open, rising to the hover height; over the block
    (:data:`PICK_ALIGN`, or :data:`PICK_KEEP` once below the hover height) -> down to it, open; elsewhere ->
    to :data:`PICK_HOVER` above the block, open (a dropped block is re-grasped this way).

    >>> obs = torch.zeros(28)
    >>> obs[0:3] = torch.tensor([1.34, 0.75, 0.53])    # the gripper at its start, 11 cm above the block
    >>> obs[3:6] = torch.tensor([1.34, 0.75, 0.425])   # the block below it
    >>> obs[9:11] = torch.tensor([0.05, 0.05])         # fingers open
    >>> obs[25:28] = torch.tensor([1.3, 0.8, 0.6])
    >>> pick_place_action(obs).tolist()                # down, open
    [0.0, 0.0, -1.0, 1.0]
    """
    grip, obj, goal = obs[..., GRIP], obs[..., OBJ], obs[..., GOAL]
    width = obs[..., FINGERS].sum(-1)  # (*B,)
    rel = obj - grip  # (*B, 3)
    xy = rel[..., :2].norm(dim=-1)
    between = (xy < 0.02) & (rel[..., 2].abs() < 0.02)
    held = between & (width > HELD_WIDTH[0]) & (width < HELD_WIDTH[1])
    empty = width <= HELD_WIDTH[0]  # closed on nothing
    below_hover = -rel[..., 2] < PICK_HOVER - 0.01
    aligned = (xy < PICK_ALIGN) | ((xy < PICK_KEEP) & below_hover)
    at = (xy < PICK_KEEP) & (rel[..., 2].abs() < PICK_AT)
    closing = (at | (between & (width < OPEN_WIDTH))) & ~empty & ~held
    hover = _with_z(obj[..., :2], obj[..., 2] + PICK_HOVER)
    target = torch.where(aligned.unsqueeze(-1), obj, hover)
    target = torch.where(empty.unsqueeze(-1), _with_z(grip[..., :2], grip[..., 2].clamp_min(obj[..., 2] + PICK_HOVER)),
                         target)  # fmt: skip
    target = torch.where(closing.unsqueeze(-1), grip, target)
    target = torch.where(held.unsqueeze(-1), grip + (goal - obj), target)
    fingers = torch.where(held | closing, torch.tensor(CLOSE), torch.tensor(OPEN))
    return torch.cat([_move(grip, target), fingers.unsqueeze(-1)], -1)


EXPERT_ACTIONS = {"fetch-push": push_action, "fetch-pick-place": pick_place_action}  # task -> expert


class FetchExpert(_NoisyExpert):
    """FetchPush's or FetchPickAndPlace's scripted expert (stateless: :func:`push_action`,
    :func:`pick_place_action`), batched over leading dims.

    Args:
        task: "fetch-push" or "fetch-pick-place".
        noise_std: std of the Gaussian action noise (before clipping to ``[-1, 1]``).
        seed: seed of the noise generator.

    Keys: reads "observation" ``[*B, 28]``; writes "action" ``[*B, 4]``.

    >>> from tensordict import TensorDict
    >>> FetchExpert("fetch-pick-place")(TensorDict({"observation": torch.zeros(2, 28)}, [2]))["action"].shape
    torch.Size([2, 4])
    """

    def __init__(self, task: str, *, noise_std: float = 0.0, seed: int = 0):
        super().__init__(noise_std, seed)
        self.task = _check_task(task)
        self.action_fn = EXPERT_ACTIONS[task]
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION]

    def clean_action(self, td: TensorDictBase) -> torch.Tensor:
        return self.action_fn(td.get(keys.OBSERVATION).float())
