"""robosuite's Lift, Can and Square (robomimic's tasks) as torchrl envs whose initial configuration is a config id.

robomimic's Lift, Can and Square are robosuite's ``Lift``, ``PickPlaceCan`` and ``NutAssemblySquare`` with a
Panda arm under the
``BASIC`` composite controller (OSC_POSE: the 7-D action is a position delta of up to 5 cm and an
orientation delta of up to 0.5 rad per step, in ``[-1, 1]``, then the gripper, -1 open / +1 close), at 20
Hz. The observation is robomimic's low-dimensional set, concatenated in this order: ``robot0_eef_pos``
(3), ``robot0_eef_quat`` (4), ``robot0_gripper_qpos`` (2) and ``object-state`` (robomimic's ``object``:
10 for Lift, 14 for Can and Square), i.e. 19, 23 and 23 numbers (DSRL's and DPPO's ``obs_dim`` for these
tasks).

A configuration is what robosuite draws at a reset: the object's placement and the robot's initial joint
noise, both from the env's own ``rng``. :func:`configure` sets that generator to
``np.random.default_rng(config_id)`` before each reset, so config id ``i`` is "the i-th configuration of
the task's own reset distribution" and always reproduces the same initial observation. Resets keep the
loaded model (``hard_reset=False``: ~2 ms instead of ~0.9 s). The reward is robosuite's sparse one (1
when the task is solved); ``("next", "success")`` is the env's ``_check_success()``; episodes end at
the first success (``terminate_on_success``) or at :data:`EPISODE_STEPS` (robomimic's rollout horizon
for Lift is 400; 200 steps are 4x the scripted expert's ~50 here; Can and Square keep 400).

Needs ``pip install 'postbc[robosuite]'`` (robosuite 1.5.2, which holds numpy below 2).

>>> import pytest
>>> _ = pytest.importorskip("robosuite")
>>> env = make_robosuite_env("lift", configs=[2000000])
>>> td = env.reset()
>>> td["observation"].shape, int(td["config_id"])
(torch.Size([19]), 2000000)
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import DoubleToFloat, TransformedEnv

from postbc.envs.configs import ConfigSchedule
from postbc.envs.wrappers import ConfiguredEnv, to_torchrl

TASKS = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare"}  # postbc name -> robosuite env name
EPISODE_STEPS = {"lift": 200, "can": 400, "square": 400}
OBSERVATION_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object-state")


@contextlib.contextmanager
def _quiet_robosuite():
    """robosuite's logger at ERROR: loading the BASIC controller config warns once per part a Panda lacks."""
    from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER as log

    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


class RobosuiteGym(gym.Env):
    """A robosuite task as a gymnasium env: the flat low-dimensional observation, success in ``info``.

    Args:
        task: "lift", "can" or "square".
        terminate_on_success: end the episode (``terminated``) at the first success.
        seed: robosuite's own seed (its ``rng``; :func:`configure` replaces its state at every reset).
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str, *, terminate_on_success: bool = True, seed: int = 0):
        if task not in TASKS:
            raise ValueError(f"unknown robosuite task {task!r}; known tasks: {sorted(TASKS)}")
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        self.task, self.terminate_on_success = task, terminate_on_success
        with _quiet_robosuite():
            self.env = self._make(robosuite, load_composite_controller_config, seed)
            obs = self._flat(self.env.reset())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, obs.shape, np.float64)
        low, high = self.env.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    def _make(self, robosuite, load_composite_controller_config, seed: int):
        return robosuite.make(
            TASKS[self.task],
            robots="Panda",
            controller_configs=load_composite_controller_config(controller="BASIC", robot="Panda"),
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            reward_shaping=False,
            control_freq=20,
            horizon=10**9,  # the episode limit is the torchrl StepCounter's
            ignore_done=True,
            hard_reset=False,
            seed=seed,
        )

    @staticmethod
    def _flat(obs: dict) -> np.ndarray:
        return np.concatenate([np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in OBSERVATION_KEYS])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        with _quiet_robosuite():  # every reset reloads the controllers
            return self._flat(self.env.reset()), {"success": 0.0}

    def step(self, action):
        obs, reward, _, _ = self.env.step(np.asarray(action, dtype=np.float64))
        success = bool(self.env._check_success())
        return self._flat(obs), float(reward), success and self.terminate_on_success, False, {"success": float(success)}


def configure(unwrapped: RobosuiteGym, config_id: int) -> None:
    """Make the next reset draw configuration ``config_id``: robosuite's ``rng`` gets that seed's state.

    The object placement sampler and the robots' initialization noise hold the same generator object,
    so replacing its state in place seeds both.
    """
    unwrapped.env.rng.bit_generator.state = np.random.default_rng(int(config_id)).bit_generator.state


def make_robosuite_env(
    task: str,
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    pool_size: int = 100,
) -> TransformedEnv:
    """robomimic's Lift, Can or Square as a torchrl env (see the module docstring).

    Args:
        task: "lift", "can" or "square".
        seed: the order in which the config pool is visited (robosuite's own seed stays 0: the
            configuration comes from the config id alone).
        configs: ``None`` (fresh ids outside the named splits), a split name or a list of config ids.
        terminate_on_success: end the episode at the first success.
        pool_size: ids taken from a split when ``configs`` is a split name.

    Keys: "observation" float32 [19] (Lift) / [23] (Can, Square), "action" [7] in ``[-1, 1]``, ("next", "success")
    bool [1], "config_id" int64 [1], "step_count" (truncates at :data:`EPISODE_STEPS`), "is_init".
    """
    genv = RobosuiteGym(task, terminate_on_success=terminate_on_success, seed=0)
    env = ConfiguredEnv(genv, configure, ConfigSchedule(configs, seed=seed, pool_size=pool_size))
    return to_torchrl(env, max_steps=EPISODE_STEPS[task], transforms=[DoubleToFloat()])


# ------------------------------------------------------------------------------------- scripted experts
# Stateless: the action is a function of the observation alone, so an expert is a plain policy that a
# batch of envs, a noisy rollout or a resumed episode can call at any step. Positions are tracked with a
# proportional step ``clip(GAIN * (target - eef), -1, 1)`` (1 = the controller's 5 cm per step); the
# orientation is held (0); the gripper is -1 (open) or +1 (close).
GAIN = 10.0
OPEN, CLOSE = torch.tensor(-1.0), torch.tensor(1.0)
UP = torch.tensor([0.0, 0.0, 1.0])  # times a height: an offset straight up
OBJECT_POSITION = {"lift": slice(9, 12), "can": slice(16, 19), "square": slice(16, 19)}  # the object's position
HOVER = {"lift": 0.06, "can": 0.08, "square": 0.06}  # the experts' approach height above the object


@dataclass(frozen=True)
class Style:
    """How an expert moves: the approach to the object, its speed and its precision.

    Attributes:
        offset: ``(x, y)`` in m of the approach's start from straight above the object: ``(0, 0)`` descends
            vertically; ``(-0.05, 0)`` starts 5 cm toward the robot's base and descends diagonally.
        speed: the largest per-axis move per step (1 = the controller's 5 cm); a slower move keeps its direction.
        tolerance: how close (m, sideways) over the object counts as aligned for the grasp; a looser
            operator closes off-center more often, misses, reopens and tries again.

    The default is the experts' own style.
    """

    offset: tuple[float, float] = (0.0, 0.0)
    speed: float = 1.0
    tolerance: float = 0.015

    def __post_init__(self):
        if not 0 < self.speed <= 1:
            raise ValueError(f"Style.speed must be in (0, 1], got {self.speed}")
        if not 0 < self.tolerance < 0.05:
            raise ValueError(f"Style.tolerance must be in (0, 0.05) m, got {self.tolerance}")


DEFAULT_STYLE = Style()


def _step_to(eef, target, gripper, speed: float = 1.0):
    """The OSC_POSE action ``[*B, 7]`` that moves ``eef [*B, 3]`` toward ``target [*B, 3]`` with ``gripper [*B]``.

    The proportional move is clipped per axis to ``[-1, 1]``, then scaled (direction kept) so that no axis
    exceeds ``speed``.
    """
    move = (GAIN * (target - eef)).clamp(-1.0, 1.0)  # (*B, 3)
    if speed < 1.0:
        move = move * (speed / move.abs().amax(-1, keepdim=True).clamp_min(speed))
    return torch.cat([move, torch.zeros_like(move), gripper.unsqueeze(-1)], -1)  # (*B, 7)


def _approach(eef, obj, aligned, grip, hover: float, offset: tuple[float, float] = (0.0, 0.0)):
    """The grasp target: in place while gripping, else down to ``obj`` once over it, else ``hover`` m above it.

    With an ``offset`` the approach starts ``offset`` m sideways of that point and descends along the line
    from there to ``obj``; over the object counts only within 2 cm of it (a retry), not passing high above.
    """
    start = obj + hover * UP  # (*B, 3)
    if offset != (0.0, 0.0):
        start = start + torch.tensor([*offset, 0.0])
        line = obj - start  # (*B, 3), the diagonal from the start down to the object
        t = ((eef - start) * line).sum(-1, keepdim=True) / line.pow(2).sum(-1, keepdim=True)  # (*B, 1)
        on_line = (eef - start - t.clamp(0.0, 1.0) * line).norm(dim=-1) < 0.015  # (*B,)
        low = (eef[..., 2] - obj[..., 2]) < 0.02  # passing high over the object does not start a descent
        aligned = on_line | (aligned & low)
    target = torch.where(aligned.unsqueeze(-1), obj, start)
    return torch.where(grip.unsqueeze(-1), eef, target)


def lift_action(obs, style: Style = DEFAULT_STYLE):
    """Lift's expert: above the cube, down to it, close, lift (``obs [*B, 19]`` -> action ``[*B, 7]``).

    Phases read from the observation: the cube between the fingers (within 1.5 cm sideways, 0-3 cm below
    the gripper) and the fingers closing -> keep closing, and go up once they touch it (gap < 6 cm; open
    is ~7.8 cm, the cube is 4-5.7 cm wide across its yaw); at the cube -> close in place; over it ->
    down to it, open; elsewhere -> to 6 cm above it, open. A missed grasp leaves the cube below the
    band, which reopens and starts over. ``style`` changes the approach, speed and precision (:class:`Style`).

    >>> obs = torch.zeros(19)
    >>> obs[0:3] = torch.tensor([0.0, 0.0, 1.0])          # the gripper 17 cm above the table
    >>> obs[7:9] = torch.tensor([0.04, -0.04])            # fingers open
    >>> obs[9:12] = torch.tensor([0.1, 0.0, 0.83])        # the cube 10 cm in front, at table height
    >>> lift_action(obs)[[0, 2, 6]].tolist()              # forward, down (clipped), gripper open
    [1.0, -1.0, -1.0]
    """
    eef, gap, cube = obs[..., 0:3], obs[..., 7] - obs[..., 8], obs[..., 9:12]
    rel = cube - eef  # (*B, 3)
    aligned = rel[..., :2].norm(dim=-1) < style.tolerance
    between = aligned & (rel[..., 2] > -0.03) & (rel[..., 2] < 0.01)
    at_cube = aligned & (rel[..., 2].abs() < 0.01)
    closing = between & (gap < 0.075)
    grip = closing | at_cube
    target = _approach(eef, cube, aligned, grip, HOVER["lift"], style.offset)
    target = torch.where((closing & (gap < 0.06)).unsqueeze(-1), eef + 0.1 * UP, target)  # touching: lift
    return _step_to(eef, target, torch.where(grip, CLOSE, OPEN), style.speed)


CAN_TARGET = (0.1975, 0.4025)  # the can's place in bin 2 (PickPlaceCan's target_bin_placements[3], x, y)
CAN_BIN = ((0.1, 0.295), (0.28, 0.525), (0.8, 0.9))  # the bin-2 quarter that counts as placed (x, y, z ranges)
CARRY_Z = 1.02  # gripper height while carrying (clears the bin walls)


def can_action(obs, style: Style = DEFAULT_STYLE):
    """Can's expert: grasp the can, lift it, carry it over its bin, lower, release, retreat (``obs [*B, 23]``).

    Phases read from the observation: the can placed (inside its bin quarter) and not held -> up, open;
    held (between the fingers, gap < 7 cm; open ~7.8, the can 6.6 wide) -> up to :data:`CARRY_Z`, then over
    :data:`CAN_TARGET`, then down until the can is 9 cm above the bin floor, then open; otherwise grasp
    as :func:`lift_action` does, from 8 cm above the can. ``style`` as in :func:`lift_action`.

    >>> obs = torch.zeros(23)
    >>> obs[0:3] = torch.tensor([0.1, -0.25, 1.0])         # above the can, high
    >>> obs[7:9] = torch.tensor([0.04, -0.04])              # fingers open
    >>> obs[16:19] = torch.tensor([0.1, -0.25, 0.86])      # the can on the floor of bin 1
    >>> can_action(obs)[[2, 6]].tolist()                   # down, open
    [-1.0, -1.0]
    """
    eef, gap, can = obs[..., 0:3], obs[..., 7] - obs[..., 8], obs[..., 16:19]
    rel = can - eef  # (*B, 3)
    (xl, xh), (yl, yh), (zl, zh) = CAN_BIN
    placed = (can[..., 0] > xl) & (can[..., 0] < xh) & (can[..., 1] > yl) & (can[..., 1] < yh) & (can[..., 2] < zh)
    aligned = rel[..., :2].norm(dim=-1) < style.tolerance
    between = (rel[..., :2].norm(dim=-1) < 0.025) & (rel[..., 2] > -0.04) & (rel[..., 2] < 0.01)
    at_can = aligned & (rel[..., 2] > -0.02) & (rel[..., 2] < 0.01)  # far from the base the arm stops ~1 cm high
    held = between & (gap < 0.07)
    closing = between & (gap < 0.077)
    grip = closing | at_can
    target = _approach(eef, can, aligned, grip, HOVER["can"], style.offset)  # grasping, as Lift
    # carrying
    goal_xy = torch.tensor(CAN_TARGET).expand_as(eef[..., :2])
    over = (can[..., :2] - goal_xy).norm(dim=-1) < 0.02
    high = eef[..., 2] > CARRY_Z - 0.02
    carry_xy = torch.where(high.unsqueeze(-1), goal_xy, eef[..., :2])
    carry = torch.cat([carry_xy, torch.full_like(eef[..., 2:], CARRY_Z)], -1)
    lower = torch.cat([goal_xy, eef[..., 2:] - 0.05], -1)
    release = held & over & (can[..., 2] < zl + 0.09)
    target = torch.where(held.unsqueeze(-1), torch.where(over.unsqueeze(-1), lower, carry), target)
    # placed: retreat upward, open
    done = placed & ~held
    target = torch.where(done.unsqueeze(-1), eef + 0.1 * UP, target)
    gripper = torch.where((grip | held) & ~release & ~done, CLOSE, OPEN)
    return _step_to(eef, target, gripper, style.speed)


SQUARE_PEG = torch.tensor([0.23, 0.1])  # the square peg's axis (NutAssemblySquare's peg1, x, y); top at z = 0.95
HANDLE = 0.054  # the nut's handle: this far from its center along the nut's own x axis
ROTATION_GAIN = 3.0  # yaw action per radian of yaw error (1 = the controller's 0.5 rad per step)


def _wrap(angle, period: float):
    """``angle`` into ``[-period / 2, period / 2)``."""
    return torch.remainder(angle + period / 2, period) - period / 2


def _yaw_of_quat(quat):
    """The yaw (about world z) of an ``xyzw`` quaternion ``[*B, 4]`` whose axis is vertical (the nut's)."""
    return 2 * torch.atan2(quat[..., 2], quat[..., 3])


def _finger_axis_yaw(quat):
    """The world yaw of the gripper's finger axis (the eef frame's y axis) from its ``xyzw`` quaternion."""
    x, y, z, w = quat.unbind(-1)
    return torch.atan2(1 - 2 * (x * x + z * z), 2 * (x * y - z * w))


def square_action(obs, style: Style = DEFAULT_STYLE):
    """Square's expert: grasp the nut's handle across its width, carry it over the square peg, square it, drop it.

    ``obs [*B, 23]`` -> action ``[*B, 7]``; the observation holds the nut's position (16:19) and ``xyzw``
    quaternion (19:23). Phases read from the observation: the nut on the peg (within 2 cm of its axis,
    below its top) and not held -> up, open; held (the handle between the fingers, 2.4-3.7 cm apart: the
    handle is 3.2 cm wide) -> straight up to 1 m, then the nut's center over the peg's axis while its
    yaw turns square to the peg (mod 90 degrees), down once within 6 mm and 4 degrees, and open once the
    peg is inside the ring (1.2 cm, below 0.92 m): it drops; otherwise the grasp: to 6 cm above the
    handle while the fingers turn across it, down once over it (``style.tolerance``) and within 5
    degrees, close at it. The yaw action (index 5) is ``ROTATION_GAIN`` times the yaw error.

    >>> import math
    >>> obs = torch.zeros(23)
    >>> obs[0:3] = torch.tensor([0.0, 0.0, 1.0])           # high over the table
    >>> obs[3:7] = torch.tensor([1.0, 0.0, 0.0, 0.0])       # pointing down, fingers along world -y
    >>> obs[7:9] = torch.tensor([0.04, -0.04])              # open
    >>> obs[16:19] = torch.tensor([-0.054, 0.0, 0.83])      # the nut, its handle under the gripper
    >>> obs[19:23] = torch.tensor([0.0, 0.0, math.sin(0.15), math.cos(0.15)])  # the nut turned by 0.3 rad
    >>> [round(v, 2) for v in square_action(obs)[[2, 5, 6]].tolist()]   # down to the hover height, turn 0.3 rad, open
    [-1.0, 0.9, -1.0]
    """
    eef, gap, nut = obs[..., 0:3], obs[..., 7] - obs[..., 8], obs[..., 16:19]
    yaw, fingers = _yaw_of_quat(obs[..., 19:23]), _finger_axis_yaw(obs[..., 3:7])
    along = torch.stack([torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)], -1)  # (*B, 3) the handle's axis
    handle = nut + HANDLE * along
    rel = handle - eef  # (*B, 3)
    near = rel[..., :2].norm(dim=-1)
    peg = SQUARE_PEG.expand_as(nut[..., :2])
    to_peg = (nut[..., :2] - peg).norm(dim=-1)
    held = (near < 0.02) & (rel[..., 2].abs() < 0.03) & (gap > 0.024) & (gap < 0.037)
    on_peg = (to_peg < 0.02) & (nut[..., 2] < 0.95) & ~held
    # the grasp: the finger axis across the handle (the handle's axis + 90 degrees, mod 180)
    grasp_turn = _wrap(yaw + torch.pi / 2 - fingers, torch.pi)
    aligned = (near < style.tolerance) & (grasp_turn.abs() < 0.087)  # 5 degrees
    descending = aligned | ((near < 0.015) & (rel[..., 2] > -0.05) & (rel[..., 2] < 0))
    at = aligned & (rel[..., 2].abs() < 0.01)
    closing = (near < 0.015) & (rel[..., 2] > -0.02) & (rel[..., 2] < 0.01) & (gap < 0.075)
    grip = closing | at
    target = _approach(eef, handle, descending, grip, HOVER["square"], style.offset)
    # carrying: the nut's center over the peg (the eef keeps its offset from the center), squared to it
    square_turn = _wrap(-yaw, torch.pi / 2)
    goal = peg + (eef[..., :2] - nut[..., :2])
    far = to_peg >= 0.01
    rising = (eef[..., 2] < 0.98) & far
    over = (to_peg < 0.006) & (square_turn.abs() < 0.07)  # 4 degrees
    eef_z = eef[..., 2:]
    up = torch.cat([torch.where((nut[..., 2:] < 0.97), eef[..., :2], goal), torch.ones_like(eef_z)], -1)
    level = torch.where(far.unsqueeze(-1), eef_z.clamp_min(0.99), eef_z)
    carry = torch.cat([goal, level], -1)
    lower = torch.cat([goal, eef_z - 0.05], -1)
    carried = torch.where(rising.unsqueeze(-1), up, torch.where(over.unsqueeze(-1), lower, carry))
    drop = (to_peg < 0.012) & (nut[..., 2] < 0.92)
    target = torch.where(held.unsqueeze(-1), carried, target)
    target = torch.where(on_peg.unsqueeze(-1), eef + 0.1 * UP, target)  # placed: retreat upward
    turn = torch.where(held, square_turn, torch.where(on_peg, torch.zeros_like(yaw), grasp_turn))
    gripper = torch.where((grip & ~on_peg) | (held & ~drop), CLOSE, OPEN)
    action = _step_to(eef, target, gripper, style.speed)  # (*B, 7)
    yaw_action = (ROTATION_GAIN * turn).clamp(-1.0, 1.0).unsqueeze(-1)  # (*B, 1)
    return torch.cat([action[..., :5], yaw_action, action[..., 6:]], -1)


EXPERT_ACTIONS = {"lift": lift_action, "can": can_action, "square": square_action}  # task -> expert
