"""robomimic's Lift and Can on robosuite: config ids that reproduce, specs, the scripted experts, robomimic files."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("robosuite")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from postbc import keys  # noqa: E402
from postbc.data import collect_demos  # noqa: E402
from postbc.data.formats import read_robomimic, write_robomimic  # noqa: E402
from postbc.envs import make_env, make_expert  # noqa: E402


@pytest.fixture(scope="module")
def lift():
    return make_env("robosuite/lift", configs="eval", seed=0)


def test_a_config_id_reproduces_its_initial_state_and_ids_differ():
    env = make_env("robosuite/lift", configs=[7, 8], seed=0)
    first = {int(td["config_id"]): td["observation"] for td in (env.reset(), env.reset())}
    again = env.reset()
    assert set(first) == {7, 8} and torch.equal(again["observation"], first[int(again["config_id"])])
    assert not torch.equal(first[7], first[8])  # the cube (and the arm's init noise) moved
    other = make_env("robosuite/lift", configs=[7], seed=3).reset()  # the visiting seed does not change a config
    assert torch.equal(other["observation"], first[7])


@pytest.mark.parametrize("name, obs_dim", [("robosuite/lift", 19), ("robosuite/can", 23), ("robosuite/square", 23)])
def test_specs(name: str, obs_dim: int):
    env = make_env(name, configs="demo", seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape == (obs_dim,) and env.action_spec.shape == (7,)
    assert float(env.action_spec.space.low.min()) == -1.0 and float(env.action_spec.space.high.max()) == 1.0


def test_lift_expert_solves_held_out_configs_and_success_ends_the_episode(lift):
    expert = make_expert("robosuite/lift")
    for _ in range(4):
        rollout = lift.rollout(200, expert)
        assert bool(rollout["next", "success"][-1]) and bool(rollout["next", "terminated"][-1])
        assert not rollout["next", "success"][:-1].any() and rollout.shape[0] < 80  # ~36 steps


def test_can_expert_places_the_can():
    env, expert = make_env("robosuite/can", configs="eval", seed=0), make_expert("robosuite/can")
    for _ in range(2):
        rollout = env.rollout(400, expert)
        assert bool(rollout["next", "success"][-1]) and rollout.shape[0] < 250  # ~120-170 steps


def test_square_expert_puts_the_nut_on_the_square_peg():
    env, expert = make_env("robosuite/square", configs="eval", seed=0), make_expert("robosuite/square")
    for _ in range(2):
        rollout = env.rollout(400, expert)
        assert bool(rollout["next", "success"][-1]) and rollout.shape[0] < 250  # ~110-200 steps
        nut = rollout["next", "observation"][-1, 16:19]
        assert (nut[:2] - torch.tensor([0.23, 0.1])).norm() < 0.03 and nut[2] < 0.87  # around the square peg
        assert rollout["action"][:, 5].abs().max() > 0.1  # it turned the gripper to the handle


def test_time_limit_truncates_at_200_steps():
    env = make_env("robosuite/lift", configs=[3], seed=0)
    rollout = env.rollout(1000, lambda td: td.set("action", torch.zeros(7)))  # the arm holds still
    assert rollout.shape[0] == 200 and bool(rollout["next", "truncated"][-1])


def test_expert_demos_round_trip_through_a_robomimic_file(tmp_path: Path, lift):
    demos = collect_demos(lift, make_expert("robosuite/lift", noise_std=0.1, seed=0), 2, progress=False)
    split = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}  # robomimic's keys
    path = write_robomimic(demos, tmp_path / "lift.hdf5", observation_keys=split,
                           env_args={"env_name": "Lift", "type": 1})  # fmt: skip
    back = read_robomimic(path, observation_keys=list(split))
    for key in (keys.OBSERVATION, keys.ACTION, (keys.NEXT, keys.OBSERVATION), (keys.NEXT, keys.SUCCESS), keys.EPISODE):
        assert torch.equal(back[key], demos[key]), key


def test_operators_solve_held_out_configs_with_their_approach(lift):
    from postbc.envs.operators import MH_OPERATORS, OPERATOR, approach_slopes, collect_operator_demos

    ops = [op for op in MH_OPERATORS if op.name in ("better_back", "okay_left")]  # -x and +y starts
    demos = collect_operator_demos(lift, "lift", 1, operators=ops, progress=False)
    assert demos[OPERATOR].unique().tolist() == [0, 1] and demos["episode"].unique().tolist() == [0, 1]
    slopes = approach_slopes(demos, "lift")  # (2, 2): sideways action per unit down on the first descent
    assert slopes[0, 0] > 0.5 and slopes[0, 1].abs() < 0.3  # from the base side: moves +x while descending
    assert slopes[1, 1] < -0.3  # from the left: moves -y
