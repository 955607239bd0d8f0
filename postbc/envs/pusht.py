"""Push-T (gym-pusht's ``PushT-v0``, state observations) as a torchrl env, and a simulator-in-the-loop expert.

A disc (the agent, radius 15 px) pushes a T-shaped block on a 512 x 512 px table until the T covers a
fixed goal T (at ``(256, 256)``, angle pi/4). The physics is pymunk with damping 0: the T stops as soon
as it is not pushed.

* Observation: float32 ``[5]`` = ``[agent_x, agent_y, block_x, block_y, block_angle]``, positions in
  pixels (the table spans ``[0, 512]``; y as pymunk's), ``block_x, block_y`` the T's body origin (the
  middle of the top edge of its bar), ``block_angle`` in radians in ``[0, 2 pi)``. It is not normalized
  here; postbc's policies normalize from the demos.
* Action: ``[2]`` in ``[-1, 1]``, mapped affinely to the agent's target position in pixels,
  ``target = (action + 1) * 256`` (so -1 -> 0 px, 0 -> 256 px, 1 -> 512 px); gym-pusht tracks the target
  with a PD controller (kp 100, kv 20) for 10 physics steps of 10 ms per env step (10 Hz).
* Success: gym-pusht's own ``info["is_success"]``, the T's coverage of the goal (intersection area over
  the T's area) above 0.95. The reward is gym-pusht's ``clip(coverage / 0.95, 0, 1)``. The coverage is
  also a float32 ``[1]`` key ("coverage", at reset and as ("next", "coverage") after every step); the
  standard Push-T metric is its maximum over the episode. :func:`coverage_of` computes it from an observation.
* Episode: :data:`EPISODE_STEPS` = 300 steps (gym-pusht's own limit); with ``terminate_on_success`` the
  episode ends (``terminated``) at the first success.
* Config ids: gym-pusht draws the start (agent position, block position and angle) from its own
  generator at reset; :func:`configure` replaces that generator by ``np.random.default_rng(config_id)``,
  so config id ``i`` is "the i-th start of gym-pusht's reset distribution" and always gives the same
  initial observation.

:class:`PushTExpert` plans with a second simulator: at each decision it samples push primitives, runs
each on its own copy of the physics loaded with the observed state and executes the best one.

>>> import pytest
>>> _ = pytest.importorskip("gym_pusht")
>>> env = make_pusht_env(configs=[2000000])
>>> td = env.reset()
>>> td["observation"].shape, int(td["config_id"]), td["coverage"].shape
(torch.Size([5]), 2000000, torch.Size([1]))
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import DoubleToFloat, TransformedEnv

from postbc import keys
from postbc.envs.configs import ConfigSchedule
from postbc.envs.expert_base import IS_INIT, _NoisyExpert, episode_starts
from postbc.envs.wrappers import ConfiguredEnv, to_torchrl

EPISODE_STEPS = 300
COVERAGE = "coverage"
SIZE = 512.0  # the table, in px; action a in [-1, 1] -> target (a + 1) * SIZE / 2
SUCCESS_COVERAGE = 0.95
GOAL_POSE = (256.0, 256.0, math.pi / 4)
AGENT_RADIUS = 15.0
KP, KV, DT, SUBSTEPS = 100.0, 20.0, 0.01, 10  # gym-pusht's PD gains and physics steps per env step
# The T in its body frame (px): the bar and the stem, gym-pusht's two polygons (``add_tee`` with scale 30).
BAR = ((-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0))
STEM = ((-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0))
KEYPOINTS = np.array(BAR + STEM)  # (8, 2), gym-pusht's ``get_keypoints`` order
# The outline of the T (body frame, counter-clockwise in a y-up frame) and its edges' outward normals.
OUTLINE = np.array([(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)], float)
NEAR_PX = 20.0  # keypoint error (px) below which the planner scores coverage and pushes short
REPLAN_PX, REPLAN_RAD = 2.0, 0.03  # replan when the T is this far from where the plan put it
COG = np.array([0.0, 45.0])  # the T's centre of gravity in its body frame (gym-pusht: the mean of its parts')


def action_to_target(action):
    """The agent's target position in px of an action in ``[-1, 1]``: ``(action + 1) * 256``."""
    return (action + 1.0) * (SIZE / 2)


def target_to_action(target):
    """The action in ``[-1, 1]`` whose target is ``target`` px: ``target / 256 - 1``."""
    return target / (SIZE / 2) - 1.0


def _t_polygon(pose):
    """The T at ``pose`` as one shapely polygon, its outline (the union of gym-pusht's two touching rectangles,
    the same area; a single valid polygon intersects ~10x faster than their MultiPolygon)."""
    import shapely.geometry as sg

    x, y, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    return sg.Polygon([(x + c * px - s * py, y + s * px + c * py) for px, py in OUTLINE])


_GOAL_GEOM = None


def _pose_coverage(pose) -> float:
    global _GOAL_GEOM
    if _GOAL_GEOM is None:
        _GOAL_GEOM = _t_polygon(GOAL_POSE)
    return _GOAL_GEOM.intersection(_t_polygon(pose)).area / _GOAL_GEOM.area


def coverage_of(observation) -> torch.Tensor:
    """gym-pusht's coverage (T-goal intersection area over the goal T's area) of observations ``[*B, 5]`` -> ``[*B]``.

    The same geometry as gym-pusht's ``_get_coverage`` (shapely, the T's two polygons at the observed pose).

    >>> import pytest
    >>> _ = pytest.importorskip("shapely")
    >>> round(float(coverage_of(torch.tensor([0.0, 0.0, 256.0, 256.0, math.pi / 4]))), 6)
    1.0
    """
    obs = torch.as_tensor(observation)
    flat = obs.reshape(-1, obs.shape[-1]).double().numpy()
    out = [_pose_coverage(o[2:5]) for o in flat]
    return torch.tensor(out, dtype=torch.float32).reshape(obs.shape[:-1])


def _pusht_class():
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # gym-pusht imports pygame
    from gym_pusht.envs.pusht import PushTEnv

    return PushTEnv


class PushTGym(gym.Wrapper):
    """gym-pusht's ``PushTEnv(obs_type="state")`` with actions in ``[-1, 1]`` and success/coverage in ``info``.

    No ``TimeLimit`` (the torchrl ``StepCounter`` truncates); ``terminated`` is the success when
    ``terminate_on_success``, else always False.
    """

    def __init__(self, *, terminate_on_success: bool = True):
        super().__init__(_pusht_class()(obs_type="state"))
        self.terminate_on_success = terminate_on_success
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, _ = self.env.reset(seed=seed, options=options)
        return obs, {"success": 0.0, COVERAGE: float(self.env.unwrapped._get_coverage())}

    def step(self, action):
        target = action_to_target(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        obs, reward, _, _, info = self.env.step(target)
        success = bool(info["is_success"])
        info = {"success": float(success), COVERAGE: float(info["coverage"])}
        return obs, float(reward), success and self.terminate_on_success, False, info


def configure(unwrapped, config_id: int) -> None:
    """Make the next reset draw start ``config_id``: gym-pusht's generator becomes ``default_rng(config_id)``."""
    unwrapped.np_random = np.random.default_rng(int(config_id))


def make_pusht_env(
    *,
    seed: int = 0,
    configs: str | Sequence[int] | None = None,
    terminate_on_success: bool = True,
    pool_size: int = 100,
) -> TransformedEnv:
    """Push-T as a torchrl env (see the module docstring).

    Args:
        seed: the order in which the config pool is visited (the start comes from the config id alone).
        configs: ``None`` (fresh ids outside the named splits), a split name or a list of config ids.
        terminate_on_success: end the episode at the first success (coverage > 0.95).
        pool_size: ids taken from a split when ``configs`` is a split name.

    Keys: "observation" float32 [5], "action" [2] in ``[-1, 1]``, ("next", "success") bool [1],
    "coverage" / ("next", "coverage") float32 [1], "config_id" int64 [1], "step_count" (truncates at 300),
    "is_init".
    """
    genv = PushTGym(terminate_on_success=terminate_on_success)
    schedule = ConfigSchedule(configs, seed=seed, pool_size=pool_size)
    env = ConfiguredEnv(genv, configure, schedule, float_info=(COVERAGE,))
    return to_torchrl(env, max_steps=EPISODE_STEPS, transforms=[DoubleToFloat()])


# ------------------------------------------------------------------------------------- the planning expert
def _keypoint_error(x: float, y: float, th: float) -> float:
    """Mean distance (px) between the T's 8 keypoints at pose ``(x, y, th)`` and at the goal."""
    c, s = math.cos(th), math.sin(th)
    total = 0.0
    for (px, py), (gx, gy) in zip(_KP_LIST, _GOAL_KP):
        total += math.hypot(x + c * px - s * py - gx, y + s * px + c * py - gy)
    return total / len(_KP_LIST)


_KP_LIST = [tuple(map(float, k)) for k in KEYPOINTS]
_GOAL_KP = [
    (GOAL_POSE[0] + math.cos(GOAL_POSE[2]) * px - math.sin(GOAL_POSE[2]) * py,
     GOAL_POSE[1] + math.sin(GOAL_POSE[2]) * px + math.cos(GOAL_POSE[2]) * py)
    for px, py in _KP_LIST
]  # fmt: skip
_EDGES = [(OUTLINE[i], OUTLINE[(i + 1) % len(OUTLINE)]) for i in range(len(OUTLINE))]
_EDGE_LEN = np.array([np.linalg.norm(b - a) for a, b in _EDGES])
_EDGE_CUM = np.cumsum(_EDGE_LEN) / _EDGE_LEN.sum()
_EDGE_NORMAL = np.array([[(b - a)[1], -(b - a)[0]] / np.linalg.norm(b - a) for a, b in _EDGES])  # outward


def _pd_matrix() -> np.ndarray:
    """The per-axis linear map ``(p - target, v) -> (p' - target, v')`` of one env step of gym-pusht's PD tracking."""
    one = np.array([[1 - KP * DT * DT, (1 - KV * DT) * DT], [-KP * DT, 1 - KV * DT]])
    return np.linalg.matrix_power(one, SUBSTEPS)


_PD = _pd_matrix()


def _no_op(*_):
    return None


def estimate_velocity(prev_pos, pos, prev_target) -> np.ndarray:
    """The agent's velocity (px/s) after a step, from its positions before/after it and the step's target.

    The agent is kinematic (contacts do not move it), so one step of PD tracking is linear in its
    position and velocity: the start velocity is solved from the two positions, then stepped.
    """
    e0 = np.asarray(prev_pos, float) - prev_target
    e1 = np.asarray(pos, float) - prev_target
    v0 = (e1 - _PD[0, 0] * e0) / _PD[0, 1]
    return _PD[1, 0] * e0 + _PD[1, 1] * v0


class _Row:
    """One batch row's planner memory: the plan left to execute and what the last step was."""

    def __init__(self):
        self.plan: list[tuple[float, float]] = []  # targets (px) still to execute
        self.predicted: list[tuple[float, float, float]] = []  # the block pose expected after each
        self.expect: tuple[float, float, float] | None = None  # expected block pose at this observation
        self.prev_pos: np.ndarray | None = None
        self.prev_target: np.ndarray | None = None


class PushTExpert(_NoisyExpert):
    """A sampling planner on a second gym-pusht simulator: push primitives, simulated, the best one executed.

    At a decision it loads the observed state into its own ``PushTEnv`` (created on first use) and samples
    ``num_candidates`` push primitives from its own generator: a contact point on the T's outline (an edge
    drawn by length), a push direction (the edge's inward normal turned by up to +-0.6 rad), a push length
    (20-90 px; 3-25 px near the goal) and an approach to the push's start, direct or around the T (on a
    circle of 105 px about its centre of gravity). Each is simulated step by step; every prefix of it that
    reaches the push is scored (the mean distance of the T's 8 keypoints to the goal's, in px, plus 0.02 px
    per step; once that error is below :data:`NEAR_PX` = 20 px, minus the coverage, computed only where the
    keypoint error is at most 3 px above the current one, since the coverage alone has local optima around
    0.69 farther out; a step that reaches coverage > 0.95 scores best), and the best
    prefix over all candidates becomes the plan. The plan is executed step by step and replanned when it is
    used up or when the observed T leaves the predicted pose by more than 2 px or 0.03 rad (noise, contact
    warm starts). The candidates' random contacts, directions and approaches give different contact
    sequences from the same start: the demos are multimodal.

    The agent's velocity is not observed: it is recovered exactly from the previous observation and the
    previous (noisy, executed) action (:func:`estimate_velocity`; zero at "is_init"). Rows of a batch are
    planned one after the other, each with its own plan; episode starts are read from "is_init" (else
    "step_count" == 0; without either, plans reset when the batch shape changes).

    Args:
        noise_std: std of the Gaussian action noise (before clipping to ``[-1, 1]``; 0.1 = 25.6 px).
        seed: seed of the noise generator and of the planner's candidate sampling.
        num_candidates: push primitives sampled per decision (K).
        assume_rest: plan with the agent at rest instead of the estimated velocity (for measuring its cost).

    Keys: reads "observation" ``[*B, 5]`` (and "is_init" ``[*B, 1]``); writes "action" ``[*B, 2]``.
    """

    def __init__(self, *, noise_std: float = 0.0, seed: int = 0, num_candidates: int = 48, assume_rest: bool = False):
        super().__init__(noise_std, seed)
        if num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        self.num_candidates = int(num_candidates)
        self.assume_rest = bool(assume_rest)
        self.rng = np.random.default_rng(seed)
        self.in_keys = [keys.OBSERVATION, IS_INIT]
        self.out_keys = [keys.ACTION]
        self._sim = None
        self._rows: list[_Row] = []
        self._shape: torch.Size | None = None
        self.decisions = 0  # planning calls so far (for measurements)

    # -- the planning simulator
    def _simulator(self):
        if self._sim is None:
            sim = _pusht_class()(obs_type="state")
            sim.reset(seed=0)
            sim.collision_handeler.post_solve = _no_op  # its contact counter is not needed here
            self._sim = sim
        return self._sim

    def _load(self, state) -> None:
        ax, ay, vx, vy, bx, by, th = state
        sim = self._sim
        sim.agent.position = (ax, ay)
        sim.agent.velocity = (vx, vy)
        sim.block.angle = th  # angle first: setting the position then puts the body origin there exactly
        sim.block.position = (bx, by)
        sim.block.velocity = (0.0, 0.0)
        sim.block.angular_velocity = 0.0

    def _advance(self, tx: float, ty: float) -> None:
        agent, space = self._sim.agent, self._sim.space
        for _ in range(SUBSTEPS):  # gym-pusht's PD step, done here without its coverage/observation
            px, py = agent.position
            vx, vy = agent.velocity
            agent.velocity = (vx + (KP * (tx - px) - KV * vx) * DT, vy + (KP * (ty - py) - KV * vy) * DT)
            space.step(DT)

    # -- candidates
    def _candidate(self, agent: np.ndarray, pose, near: bool) -> tuple[list, int]:
        """Targets (px) of one sampled primitive and the index of its first push step."""
        rng = self.rng
        x, y, th = pose
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        edge = min(int(np.searchsorted(_EDGE_CUM, rng.random())), len(_EDGES) - 1)
        a, b = _EDGES[edge]
        contact = np.array([x, y]) + rot @ (a + rng.uniform(0.1, 0.9) * (b - a))
        turn = rng.uniform(-0.6, 0.6)
        n = rot @ _EDGE_NORMAL[edge]
        d = -np.array([n[0] * math.cos(turn) - n[1] * math.sin(turn), n[0] * math.sin(turn) + n[1] * math.cos(turn)])
        length = rng.uniform(3.0, 25.0) if near else rng.uniform(20.0, 90.0)
        speed = 6.0 if near else 12.0  # px of target motion per step while pushing
        gap = AGENT_RADIUS + 4.0
        start = contact - gap * d
        targets: list[np.ndarray] = []
        if rng.random() < 0.5:  # around the T: out to a circle about its centre of gravity, along it, in
            cog = np.array([x, y]) + rot @ COG
            radius = 105.0
            ang0 = math.atan2(agent[1] - cog[1], agent[0] - cog[0])
            ang1 = math.atan2(start[1] - cog[1], start[0] - cog[0])
            if np.linalg.norm(agent - cog) < radius:
                targets.append(cog + radius * np.array([math.cos(ang0), math.sin(ang0)]))
            delta = (ang1 - ang0 + math.pi) % (2 * math.pi) - math.pi
            if rng.random() < 0.25:  # sometimes the long way round
                delta -= math.copysign(2 * math.pi, delta)
            n_arc = max(1, math.ceil(abs(delta) * radius / 30.0))
            for k in range(1, n_arc + 1):
                ang = ang0 + delta * k / n_arc
                targets.append(cog + radius * np.array([math.cos(ang), math.sin(ang)]))
        here = targets[-1] if targets else agent
        n_in = max(1, math.ceil(np.linalg.norm(start - here) / 30.0))
        targets += [here + (start - here) * k / n_in for k in range(1, n_in + 1)]
        targets.append(start)  # settle before the push
        first_push = len(targets)
        n_push = max(1, math.ceil((gap - AGENT_RADIUS + length) / speed))
        targets += [start + d * (4.0 + length) * k / n_push for k in range(1, n_push + 1)]
        return [tuple(np.clip(t, 0.0, SIZE)) for t in targets], first_push

    def _score(self, pose, near: float | None) -> tuple[float, bool]:
        err = _keypoint_error(*pose)
        if near is None:
            return err, False
        if err > near:  # far worse than now: not worth a coverage (shapely) evaluation
            return 1.0, False
        cov = _pose_coverage(pose)
        return -cov, cov > SUCCESS_COVERAGE

    def _plan(self, state) -> tuple[list, list]:
        self._simulator()
        self.decisions += 1
        agent, pose = np.array(state[:2]), tuple(state[4:])
        err = _keypoint_error(*pose)
        near = err < NEAR_PX  # the coverage has local optima (~0.69) far from the goal: keypoints until close
        bound = err + 3.0 if near else None  # near the goal: coverage only where the keypoint error stays below
        best = (math.inf, [], [])
        for _ in range(self.num_candidates):
            targets, first_push = self._candidate(agent, pose, near)
            self._load(state)
            poses = []
            for k, (tx, ty) in enumerate(targets):
                self._advance(tx, ty)
                b = self._sim.block
                poses.append((float(b.position.x), float(b.position.y), float(b.angle)))
                if k + 1 < first_push:
                    continue  # score the pushes (and the whole approach) only: every plan pushes
                score, solved = self._score(poses[-1], bound)
                score += (0.0005 if near else 0.02) * (k + 1)  # shorter, for the same result
                if solved:
                    score = -2.0 + 0.001 * (k + 1)
                if score < best[0]:
                    best = (score, targets[: k + 1], list(poses))
                if solved:
                    break
        return list(best[1]), list(best[2])

    # -- the policy
    def _rows_for(self, td: TensorDictBase, batch: torch.Size) -> torch.Tensor:
        start = episode_starts(td, batch)
        if self._shape != batch:
            self._shape, self._rows = batch, [_Row() for _ in range(batch.numel())]
            start = torch.ones(batch, dtype=torch.bool)
        return start.reshape(-1)

    def clean_action(self, td: TensorDictBase) -> torch.Tensor:
        obs = td.get(keys.OBSERVATION)
        batch = obs.shape[:-1]
        start = self._rows_for(td, batch)
        flat = obs.reshape(-1, obs.shape[-1]).detach().cpu().double().numpy()
        out = np.empty((flat.shape[0], 2))
        for i, o in enumerate(flat):
            row = self._rows[i]
            if bool(start[i]) or row.prev_pos is None:
                self._rows[i] = row = _Row()
                vel = np.zeros(2)
            else:
                vel = estimate_velocity(row.prev_pos, o[:2], row.prev_target)
            if self.assume_rest:
                vel = np.zeros(2)
            pose = (float(o[2]), float(o[3]), float(o[4]))
            if row.expect is not None:
                dev = math.hypot(pose[0] - row.expect[0], pose[1] - row.expect[1])
                dth = abs((pose[2] - row.expect[2] + math.pi) % (2 * math.pi) - math.pi)
                if dev > REPLAN_PX or dth > REPLAN_RAD:
                    row.plan, row.predicted = [], []
            if not row.plan:
                row.plan, row.predicted = self._plan((float(o[0]), float(o[1]), *vel, *pose))
            target = row.plan.pop(0)
            row.expect = row.predicted.pop(0)
            row.prev_pos = o[:2].copy()
            out[i] = target
        return target_to_action(torch.from_numpy(out).to(torch.float32)).reshape(*batch, 2)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        action = self.add_noise(self.clean_action(td))
        executed = action_to_target(action.detach().reshape(-1, 2).double().numpy())  # what the env will run
        for row, target in zip(self._rows, executed):
            row.prev_target = target
        return td.set(keys.ACTION, action)
