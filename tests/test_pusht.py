"""Push-T (gym-pusht, state observations): config ids that reproduce, specs, limits, the action map, the planner.

The planning expert is slow (~0.1-0.5 s per decision on one core), so it is tested on two held-out
episodes with its default K=48 and a generous step bound, and under ExecuteChunk for a few chunks.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")

from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from postbc.envs import config_pool, make_env, make_expert  # noqa: E402
from postbc.envs.pusht import (  # noqa: E402
    EPISODE_STEPS,
    PushTExpert,
    action_to_target,
    coverage_of,
    estimate_velocity,
    target_to_action,
)
from postbc.transforms import ExecuteChunk  # noqa: E402

NAME = "pusht/push-t"


def test_specs():
    env = make_env(NAME, configs="demo", seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape == (5,) and env.action_spec.shape == (2,)
    assert env.observation_spec["observation"].dtype == torch.float32
    assert float(env.action_spec.space.low.min()) == -1.0 and float(env.action_spec.space.high.max()) == 1.0
    assert env.observation_spec["coverage"].dtype == torch.float32


def test_a_config_id_reproduces_its_initial_state_and_ids_differ():
    env = make_env(NAME, configs=[7, 8], seed=0)
    first = {int(td["config_id"]): td["observation"] for td in (env.reset(), env.reset())}
    again = env.reset()
    assert set(first) == {7, 8} and torch.equal(again["observation"], first[int(again["config_id"])])
    assert not torch.equal(first[7], first[8])
    other = make_env(NAME, configs=[7], seed=3).reset()  # the visiting seed does not change a config
    assert torch.equal(other["observation"], first[7])
    obs = first[7]
    assert (obs[:4] >= 0).all() and (obs[:4] <= 512).all() and 0 <= float(obs[4]) < 2 * math.pi  # px, rad


def test_pools_are_disjoint():
    pools = [set(config_pool(NAME, split, 100)) for split in ("demo", "finetune", "eval")]
    assert not (pools[0] & pools[1] or pools[0] & pools[2] or pools[1] & pools[2])
    env = make_env(NAME, configs="eval", seed=0, pool_size=3)
    assert {int(env.reset()["config_id"]) for _ in range(6)} == set(config_pool(NAME, "eval", 3))


def test_do_nothing_truncates_at_300_steps():
    env = make_env(NAME, configs=[3], seed=0)
    td = env.reset()
    hold = target_to_action(td["observation"][:2])  # the agent's own position: it stays there
    rollout = env.rollout(1000, lambda td: td.set("action", hold.clone()))
    assert rollout.shape[0] == EPISODE_STEPS and bool(rollout["next", "truncated"][-1])
    assert not rollout["next", "terminated"].any() and not rollout["next", "success"].any()
    assert torch.allclose(rollout["next", "observation"][-1], td["observation"], atol=1e-3)  # nothing moved
    assert torch.allclose(rollout["next", "coverage"][-1], coverage_of(td["observation"]).reshape(1), atol=1e-5)


def test_the_action_maps_affinely_to_the_agent_target_in_pixels():
    assert action_to_target(torch.tensor([-1.0, 0.0, 1.0])).tolist() == [0.0, 256.0, 512.0]
    assert target_to_action(torch.tensor([128.0])).tolist() == [-0.5]
    env = make_env(NAME, configs=[5], seed=0)
    td = env.reset()
    for _ in range(30):  # the PD controller settles on the target
        td = env.step(td.set("action", torch.tensor([-0.5, 0.25])))["next"]
    assert torch.allclose(td["observation"][:2], torch.tensor([128.0, 320.0]), atol=0.5)


def test_success_ends_the_episode_and_the_coverage_is_reported():
    env = make_env(NAME, configs=[0], seed=0)
    base = env.base_env._env.unwrapped  # gym-pusht's PushTEnv
    td = env.reset()
    assert float(td["coverage"]) < 0.95
    base.agent.position = (50.0, 50.0)  # the agent away from the T, the T on the goal: the first step succeeds
    base.block.angle, base.block.position = math.pi / 4, (256.0, 256.0)
    td = env.step(td.set("action", target_to_action(torch.tensor([50.0, 50.0]))))
    assert bool(td["next", "success"]) and bool(td["next", "terminated"]) and bool(td["next", "done"])
    assert float(td["next", "coverage"]) > 0.95 and float(td["next", "reward"]) == pytest.approx(1.0)
    free = make_env(NAME, configs=[0], seed=0, terminate_on_success=False)
    base, td = free.base_env._env.unwrapped, free.reset()
    base.agent.position = (50.0, 50.0)
    base.block.angle, base.block.position = math.pi / 4, (256.0, 256.0)
    td = free.step(td.set("action", target_to_action(torch.tensor([50.0, 50.0]))))
    assert bool(td["next", "success"]) and not bool(td["next", "done"])


def test_coverage_of_matches_the_simulator():
    env = make_env(NAME, configs=config_pool(NAME, "eval", 2), seed=0)
    rollout = env.rollout(20, lambda td: td.set("action", torch.rand(2) * 2 - 1))
    assert torch.allclose(coverage_of(rollout["next", "observation"]), rollout["next", "coverage"][:, 0], atol=1e-4)


def test_the_velocity_estimate_is_exact():
    env = make_env(NAME, configs=[9], seed=0)
    sim = env.base_env._env.unwrapped
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        action = torch.rand(2, generator=gen) * 2 - 1
        prev = td["observation"][:2].double().numpy()
        td = env.step(td.set("action", action))["next"]
        est = estimate_velocity(prev, td["observation"][:2].double().numpy(), action_to_target(action.double().numpy()))
        assert np.allclose(est, np.array(sim.agent.velocity), atol=0.05)  # px/s (float32 observations)


def test_the_expert_solves_held_out_episodes():
    """Two held-out starts with the default K=48 (~70 steps each here, < 250 asserted)."""
    env = make_env(NAME, configs=config_pool(NAME, "eval", 2), seed=0)
    expert = make_expert(NAME)
    assert isinstance(expert, PushTExpert)
    for _ in range(2):
        rollout = env.rollout(EPISODE_STEPS, expert)
        start = float(rollout["coverage"][0])
        assert bool(rollout["next", "success"][-1]) and bool(rollout["next", "terminated"][-1])
        assert float(rollout["next", "coverage"][-1]) > 0.95 > start + 0.3 and rollout.shape[0] < 250
        assert rollout["action"].abs().max() <= 1.0


def test_the_expert_is_reproducible_and_batched():
    obs = make_env(NAME, configs=[2000001]).reset()["observation"]

    def td():
        return TensorDict({"observation": obs.expand(2, 5).clone(), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])

    a = PushTExpert(seed=1, num_candidates=8)(td())["action"]
    b = PushTExpert(seed=1, num_candidates=8)(td())["action"]
    c = PushTExpert(seed=2, num_candidates=8)(td())["action"]
    assert a.shape == (2, 2) and torch.equal(a, b) and not torch.equal(a, c)


def test_chunks_run_under_execute_chunk():
    """A chunk of 4 actions runs 4 base steps: the summed reward and the last observation of the same 4 steps."""
    ids = config_pool(NAME, "eval", 1)
    env = make_env(NAME, configs=ids, seed=0).append_transform(ExecuteChunk(4, 1.0))
    plain = make_env(NAME, configs=ids, seed=0)
    assert env.action_spec.shape == (8,)
    check_env_specs(env, seed=0)
    gen = torch.Generator().manual_seed(0)
    td, ref = env.reset(), plain.reset()
    for n in range(1, 4):
        chunk = torch.rand(4, 2, generator=gen) * 2 - 1
        out = env.step(td.set("action", chunk.flatten()))
        reward = 0.0
        for a in chunk:
            ref = plain.step(ref.set("action", a))
            reward += float(ref["next", "reward"])
            ref = plain.step_mdp(ref)
        assert int(out["next", "executed_steps"]) == 4 and int(out["next", "step_count"]) == 4 * n
        assert float(out["next", "reward"]) == pytest.approx(reward, rel=1e-5)
        assert torch.equal(out["next", "observation"], ref["observation"]) and not bool(out["next", "done"])
        td = env.step_mdp(out)
