"""Fetch Push and PickAndPlace (gymnasium-robotics): specs, config ids, success, time limit, experts, chunks."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("gymnasium_robotics")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from postbc import keys  # noqa: E402
from postbc.envs import config_pool, make_env, make_expert  # noqa: E402
from postbc.envs.fetch import EPISODE_STEPS, FetchExpert, make_fetch_env  # noqa: E402
from postbc.transforms import ExecuteChunk  # noqa: E402

NAMES = ["robotics/fetch-push", "robotics/fetch-pick-place"]
OBJ_AND_GOAL = [3, 4, 5, 25, 26, 27]  # the block's and the goal's position in the observation


def test_unknown_task_names_the_known_tasks():
    with pytest.raises(ValueError, match="fetch-pick-place"):
        make_fetch_env("fetch-slide")
    with pytest.raises(ValueError, match="known tasks"):
        FetchExpert("reach")


@pytest.mark.parametrize("name", NAMES)
def test_specs(name: str):
    env = make_env(name, configs="demo", seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec[keys.OBSERVATION].shape == (28,) and env.action_spec.shape == (4,)
    assert env.observation_spec[keys.OBSERVATION].dtype == torch.float32
    assert float(env.action_spec.space.low.min()) == -1.0 and float(env.action_spec.space.high.max()) == 1.0
    td = env.reset()
    assert td[keys.CONFIG_ID].dtype == torch.int64 and int(td[keys.CONFIG_ID]) in range(100)
    obs = td[keys.OBSERVATION]
    assert torch.allclose(obs[6:9], obs[3:6] - obs[0:3], atol=1e-5)  # object rel pos = object pos - grip pos
    assert abs(float(obs[5]) - 0.425) < 0.01  # the block rests on the table


@pytest.mark.parametrize("name", NAMES)
def test_a_config_id_reproduces_its_initial_state_and_ids_differ(name: str):
    env = make_env(name, configs=[7, 8], seed=0)
    first = {int(td[keys.CONFIG_ID]): td[keys.OBSERVATION] for td in (env.reset(), env.reset())}
    env.rollout(5, env.rand_action)  # the simulator and its generator move on
    again = env.reset()
    assert set(first) == {7, 8} and torch.equal(again[keys.OBSERVATION], first[int(again[keys.CONFIG_ID])])
    assert not torch.equal(first[7][OBJ_AND_GOAL], first[8][OBJ_AND_GOAL])  # the block and the goal moved
    other = make_env(name, configs=[7], seed=3).reset()  # another instance and visiting seed: the same state
    assert torch.equal(other[keys.OBSERVATION], first[7])


def test_disjoint_pools_give_different_initial_states():
    name = "robotics/fetch-push"
    starts = {}
    for split in ("demo", "eval"):
        env = make_env(name, configs=config_pool(name, split, 4), seed=0)
        starts[split] = [env.reset()[keys.OBSERVATION][OBJ_AND_GOAL] for _ in range(4)]
    for a in starts["demo"]:
        assert all(not torch.allclose(a, b, atol=1e-3) for b in starts["eval"])


@pytest.mark.parametrize("name, max_len", [("robotics/fetch-push", 35), ("robotics/fetch-pick-place", 30)])
def test_expert_solves_held_out_configs_and_success_ends_the_episode(name: str, max_len: int):
    env, expert = make_env(name, configs="eval", seed=0), make_expert(name)
    for _ in range(3):
        rollout = env.rollout(EPISODE_STEPS, expert)
        assert bool(rollout[keys.NEXT, keys.SUCCESS][-1]) and bool(rollout[keys.NEXT, "terminated"][-1])
        assert not rollout[keys.NEXT, keys.SUCCESS][:-1].any() and not rollout[keys.NEXT, "done"][:-1].any()
        assert rollout.shape[0] < max_len  # ~15 steps
        obs = rollout[keys.NEXT, keys.OBSERVATION][-1]
        assert (obs[3:6] - obs[25:28]).norm() < 0.05  # Fetch's own success test: the block within 5 cm of the goal


def test_time_limit_truncates_at_50_steps_and_the_counter_restarts():
    env = make_fetch_env("fetch-pick-place", configs=[3, 4], terminate_on_success=False)
    rollout = env.rollout(120, lambda td: td.set(keys.ACTION, torch.zeros(4)), break_when_any_done=False)  # holds still
    truncated = rollout[keys.NEXT, "truncated"].reshape(-1)
    assert truncated.nonzero().reshape(-1).tolist() == [49, 99] and not rollout[keys.NEXT, "terminated"].any()
    steps = rollout[keys.NEXT, keys.STEP_COUNT].reshape(-1)
    assert steps[:50].tolist() == list(range(1, 51)) and steps[50:100].tolist() == list(range(1, 51))
    assert rollout[keys.CONFIG_ID][0] != rollout[keys.CONFIG_ID][50]  # the second episode is the other config


def test_without_termination_the_expert_keeps_the_block_at_the_goal():
    env = make_fetch_env("fetch-push", configs="eval", terminate_on_success=False)
    rollout = env.rollout(200, make_expert("robotics/fetch-push"))
    success = rollout[keys.NEXT, keys.SUCCESS].reshape(-1)
    assert rollout.shape[0] == EPISODE_STEPS and bool(rollout[keys.NEXT, "truncated"][-1])
    assert success[-1] and success.nonzero()[0] < 35  # succeeds early, still successful at the limit


def test_chunks_run_under_execute_chunk():
    h, gamma = 4, 0.9
    env = make_env("robotics/fetch-push", configs="eval", seed=0, terminate_on_success=False).append_transform(
        ExecuteChunk(h, gamma)
    )
    assert env.action_spec.shape == (h * 4,)
    check_env_specs(env, seed=0)
    rollout = env.rollout(100, lambda td: td.set(keys.ACTION, torch.zeros(h * 4)))  # holds still: never succeeds
    assert rollout[keys.NEXT, "executed_steps"].reshape(-1).tolist() == [4] * 12 + [2]  # 50 = 12 * 4 + 2
    assert rollout[keys.NEXT, keys.STEP_COUNT].reshape(-1)[-1] == EPISODE_STEPS
    assert bool(rollout[keys.NEXT, "truncated"][-1]) and not rollout[keys.NEXT, keys.SUCCESS].any()
    assert rollout[keys.NEXT, keys.REWARD][0].item() == pytest.approx(-(1 + gamma + gamma**2 + gamma**3))  # sparse -1


def test_a_chunked_expert_succeeds_and_the_chunk_stops_at_success():
    env = make_env("robotics/fetch-pick-place", configs="eval", seed=0).append_transform(ExecuteChunk(2, 1.0))
    expert = make_expert("robotics/fetch-pick-place")

    def policy(td):  # the expert's action, repeated over the chunk
        return td.set(keys.ACTION, expert(td.clone())[keys.ACTION].repeat(2))

    rollout = env.rollout(50, policy)
    executed = rollout[keys.NEXT, "executed_steps"].reshape(-1)
    assert bool(rollout[keys.NEXT, keys.SUCCESS][-1]) and bool(rollout[keys.NEXT, "terminated"][-1])
    assert not rollout[keys.NEXT, keys.SUCCESS][:-1].any()
    assert int(executed.sum()) == int(rollout[keys.NEXT, keys.STEP_COUNT][-1]) < 40


def test_expert_is_a_batched_function_of_the_observation():
    env = make_env("robotics/fetch-pick-place", configs="eval", seed=0)
    obs = env.rollout(10, make_expert("robotics/fetch-pick-place"))[keys.OBSERVATION]  # (T, 28)
    expert = FetchExpert("fetch-pick-place")
    batched = expert(env.reset().expand(2).clone().set(keys.OBSERVATION, obs[:2]))[keys.ACTION]
    one = torch.stack([expert.action_fn(o) for o in obs[:2]])
    assert batched.shape == (2, 4) and torch.equal(batched, one)
    noisy = FetchExpert("fetch-pick-place", noise_std=0.3, seed=1).add_noise(torch.zeros(1000, 4))
    assert noisy.abs().max() <= 1.0 and 0.2 < noisy.std() < 0.4
