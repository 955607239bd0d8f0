"""PointMaze's two-route fork map: specs, config ids, episode ends, wall contact, the two-route expert, chunks."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("gymnasium_robotics")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from postbc.envs import config_pool, make_env, make_expert  # noqa: E402
from postbc.envs.pointmaze import (  # noqa: E402
    DOWN,
    EPISODE_STEPS,
    NO_ROUTE,
    UP,
    PointMazeForkExpert,
    route_of,
    wall_contact,
)
from postbc.transforms import ExecuteChunk  # noqa: E402

NAME = "robotics/pointmaze-fork"


@pytest.fixture(scope="module")
def held_out():
    return make_env(NAME, configs="eval", seed=0)


def test_specs():
    env = make_env(NAME, configs="demo", seed=0)
    check_env_specs(env, seed=0)
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.shape == (6,) and obs_spec.dtype == torch.float32
    assert env.action_spec.shape == (2,)
    assert float(env.action_spec.space.low.min()) == -1.0 and float(env.action_spec.space.high.max()) == 1.0
    td = env.rollout(3)
    assert td["next", "collision"].dtype == torch.bool and td["next", "collision"].shape == (3, 1)
    assert td["config_id"].dtype == torch.int64 and td["config_id"].shape == (3, 1)


def test_a_config_id_reproduces_its_initial_state_and_ids_differ():
    env = make_env(NAME, configs=[7, 8], seed=0)
    first = {int(td["config_id"]): td["observation"] for td in (env.reset(), env.reset())}
    env.rollout(20, lambda td: td.set("action", torch.ones(2)))  # move the ball, then reset
    again = env.reset()
    assert set(first) == {7, 8} and torch.equal(again["observation"], first[int(again["config_id"])])
    assert not torch.equal(first[7][:2], first[8][:2]) and not torch.equal(first[7][4:], first[8][4:])  # ball, goal
    assert torch.equal(first[7][2:4], torch.zeros(2))  # at rest
    other = make_env(NAME, configs=[7], seed=3).reset()  # the visiting seed does not change a configuration
    assert torch.equal(other["observation"], first[7])
    start, goal = first[7][:2], first[7][4:]
    assert (start - torch.tensor([-2.0, 0.0])).abs().max() <= 0.25  # inside the start cell (3, 1)
    assert (goal - torch.tensor([2.0, 0.0])).abs().max() <= 0.25  # inside the goal cell (3, 5)


def test_pools_are_disjoint_and_an_env_stays_in_its_pool():
    pools = {s: set(config_pool(NAME, s, 100)) for s in ("demo", "finetune", "eval")}
    assert not (pools["demo"] & pools["finetune"] or pools["demo"] & pools["eval"] or pools["finetune"] & pools["eval"])
    env = make_env(NAME, configs="finetune", seed=0, pool_size=5)
    assert {int(env.reset()["config_id"]) for _ in range(5)} == set(config_pool(NAME, "finetune", 5))


def test_success_ends_the_episode_and_the_expert_takes_both_routes(held_out):
    expert = PointMazeForkExpert(seed=0)
    for route in (UP, DOWN):
        expert.force_route = route
        td = held_out.rollout(EPISODE_STEPS, expert)
        assert int(td["config_id"][0]) >= 2_000_000  # held out
        assert bool(td["next", "success"][-1]) and bool(td["next", "terminated"][-1]) and bool(td["next", "done"][-1])
        assert not td["next", "success"][:-1].any() and 120 < td.shape[0] < 230  # ~165-175 steps
        assert float(td["next", "reward"].sum()) == 1.0
        assert route_of(td["next", "observation"]) == route
        assert not td["next", "collision"].any()  # the noise-free expert keeps off the walls


def test_without_terminate_on_success_the_episode_runs_to_the_limit():
    env = make_env(NAME, configs=[2_000_001], terminate_on_success=False)
    td = env.rollout(1000, PointMazeForkExpert(seed=0))
    assert td.shape[0] == EPISODE_STEPS and bool(td["next", "truncated"][-1]) and not td["next", "terminated"].any()
    assert bool(td["next", "success"][-1]) and td["next", "success"].sum() > 50  # it stays at the goal


def test_truncation_at_the_episode_limit():
    env = make_env(NAME, configs=[3], seed=0)
    td = env.rollout(1000, lambda td: td.set("action", torch.zeros(2)))  # the ball stays in the start cell
    assert td.shape[0] == EPISODE_STEPS == 300 and bool(td["next", "truncated"][-1])
    assert not td["next", "success"].any() and route_of(td["next", "observation"]) == NO_ROUTE


def test_wall_contact_is_reported_and_does_not_end_the_episode():
    env = make_env(NAME, configs=[3], seed=0)
    td = env.rollout(40, lambda td: td.set("action", torch.tensor([1.0, 0.0])))  # straight into the middle block
    assert td.shape[0] == 40 and not td["next", "done"].any()
    hit = td["next", "collision"].squeeze(-1)
    assert not hit[0] and hit[-10:].all()  # starts clear, then leans on the block
    x = td["next", "observation"][:, 0]
    assert x.max() < -1.5 - 0.09 and torch.equal(hit, torch.as_tensor(wall_contact(td["next", "observation"])))


def test_wall_contact_is_mujocos_ball_wall_contact():
    import mujoco
    import numpy as np

    from postbc.envs.pointmaze import PointMazeForkGym, configure

    sim = PointMazeForkGym()
    configure(sim, 3)
    sim.reset()
    model, data = sim.env.model, sim.env.data
    ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "particle_geom")
    walls = {i for i in range(model.ngeom) if model.geom(i).name.startswith("block_")}
    rng, hits = np.random.default_rng(0), []
    for t in range(400):  # random pushes, and every 100 steps a run at the walls
        obs, _, _, _, info = sim.step(rng.uniform(-1, 1, 2) if t % 100 > 25 else np.array([1.0, 0.3]))
        mujoco.mj_forward(model, data)  # MuJoCo's contacts at the ball's new position
        pairs = {(int(data.contact[k].geom1), int(data.contact[k].geom2)) for k in range(data.ncon)}
        hits.append(any((ball in p) and bool(walls & set(p)) for p in pairs))
        assert info["collision"] == hits[-1] == bool(wall_contact(obs[:2])), t
    assert 20 < sum(hits) < 380


def test_route_shares_are_near_half_and_a_one_route_expert_fails_the_check(held_out):
    def up_share(expert, episodes=40, steps=30):
        ups = 0
        for _ in range(episodes):  # 30 steps take the ball out of the start cell towards its corridor
            obs = held_out.rollout(steps, expert)["next", "observation"]
            assert abs(float(obs[-1, 1] - obs[0, 1])) > 0.5
            ups += bool(obs[-1, 1] > obs[0, 1])
        return ups / episodes

    def balanced(share):
        return abs(share - 0.5) <= 0.2  # 40 fair coins: std 0.08

    assert balanced(up_share(make_expert(NAME, noise_std=0.1, seed=0)))
    one_route = PointMazeForkExpert(seed=0)
    one_route.force_route = UP
    assert not balanced(up_share(one_route, episodes=10))


def test_chunks_run_under_execute_chunk():
    h = 4
    env = make_env(NAME, configs=[2_000_002], seed=0).append_transform(ExecuteChunk(h, gamma=1.0))
    assert env.action_spec.shape == (h * 2,)
    check_env_specs(env, seed=0)
    expert = PointMazeForkExpert(seed=0)

    def chunk_policy(td):  # the expert's action at the chunk's first step, held for the chunk
        return td.set("action", expert(td.clone())["action"].repeat(h))

    td = env.rollout(EPISODE_STEPS, chunk_policy)
    executed = td["next", "executed_steps"].flatten()
    assert (executed[:-1] == h).all() and 1 <= int(executed[-1]) <= h
    assert int(td["next", "step_count"][-1]) == int(executed.sum()) < 230
    assert bool(td["next", "success"][-1]) and bool(td["next", "terminated"][-1])
    assert not td["next", "success"][:-1].any() and float(td["next", "reward"].sum()) == 1.0
    assert td["action"].shape[-1] == h * 2


def test_a_chunk_reports_a_wall_contact_anywhere_in_it_with_any_keys():
    h, steps = 4, 40
    actions = torch.tensor([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]).repeat_interleave(5, 0).repeat(2, 1)
    plain = make_env(NAME, configs=[2_000_002], seed=0).rollout(
        steps, lambda td: td.set("action", actions[int(td["step_count"]) % steps]), break_when_any_done=False
    )  # (40,) base steps: the ball bumps into walls on some of them
    per_step = plain["next", "collision"].reshape(steps // h, h)  # (10, 4) base steps by chunk
    per_chunk, last_step = per_step.any(-1), per_step[:, -1]  # (10,) OR over each chunk's steps; its last step
    assert per_chunk.any() and not last_step.equal(per_chunk)
    chunks = actions.reshape(steps // h, h * 2)  # (10, 8) the same actions, flat chunks
    for any_keys, expected in (([], last_step), (["collision"], per_chunk)):
        env = make_env(NAME, configs=[2_000_002], seed=0).append_transform(ExecuteChunk(h, any_keys=any_keys))
        chunked = env.rollout(steps // h, lambda td: td.set("action", chunks[int(td["step_count"]) // h]),
                              break_when_any_done=False)  # fmt: skip
        assert chunked["next", "collision"].flatten().equal(expected), any_keys
