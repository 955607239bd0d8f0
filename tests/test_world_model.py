"""GPC: the world model learns known dynamics, RANK / OPT reduce to vanilla at N = 1 / 0 steps, and with the true
simulator RANK avoids the collisions a mixed policy makes on toy/fork."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from postbc import keys
from postbc.envs import config_pool, make_env
from postbc.envs import fork as F
from postbc.evaluate import evaluate
from postbc.modules import ChunkQueueActor, DiffusionPolicy, FlowPolicy
from postbc.modules.best_of_n import BestOfNActor
from postbc.modules.world_model import (
    ChunkWorldModel,
    WorldModelOptActor,
    WorldModelScore,
    exploration_transitions,
    fit_world_model,
)


def _linear_system(n=4096, seed=0):
    """s' = s + 0.1 a, reward s'_0, failure when s'_1 > 0.8 (a known system with all three heads)."""
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 2, generator=g) * 2 - 1
    a = torch.rand(n, 2, generator=g) * 2 - 1
    nxt = s + 0.1 * a
    return TensorDict({"observation": s, "action": a, "next": {
        "observation": nxt, "reward": nxt[:, :1].clone(), "terminated": nxt[:, 1:] > 0.8,
        "success": torch.zeros(n, 1, dtype=torch.bool)}}, batch_size=[n])  # fmt: skip


def test_world_model_learns_a_known_system_and_rolls_it_over_a_chunk():
    torch.manual_seed(0)
    model = ChunkWorldModel(2, 2, hidden=64, num_layers=2)
    stats = fit_world_model(model, _linear_system(), steps=1500, batch_size=256, lr=3e-3, progress=False)
    assert stats["loss_dynamics"] < 0.02 and stats["loss_reward"] < 1e-3
    s0 = torch.tensor([[0.0, 0.0], [-0.5, 0.3]])
    actions = torch.tensor([[[1.0, 0.5]] * 3, [[-0.5, 1.0]] * 3])  # (2, 3, 2)
    with torch.no_grad():
        states, rewards, failure = model.rollout(s0, actions)
    truth = s0.unsqueeze(1) + 0.1 * actions.cumsum(1)  # (2, 3, 2)
    torch.testing.assert_close(states, truth, atol=0.02, rtol=0)
    torch.testing.assert_close(rewards, truth[..., 0], atol=0.02, rtol=0)
    with torch.no_grad():  # the failure head separates the states below and above the line s_1 = 0.8
        _, _, p = model.step(torch.tensor([[0.0, 0.3], [0.0, 0.95]]), torch.tensor([[0.0, 0.0], [0.0, 1.0]]))
    assert p[0] < 0.1 and p[1] > 0.9


def test_fit_names_the_missing_key_and_the_shape():
    model = ChunkWorldModel(2, 2, hidden=8, num_layers=1)
    with pytest.raises(KeyError, match="terminated"):
        fit_world_model(model, _linear_system(16).exclude(("next", "terminated")), steps=1, progress=False)
    with pytest.raises(ValueError, match="obs_dim=3"):
        fit_world_model(ChunkWorldModel(3, 2, hidden=8, num_layers=1), _linear_system(16), steps=1, progress=False)


def test_score_by_hand():
    class Known:
        def rollout(self, obs, actions):  # rewards 1, 2; failure 0.5 then 0.5
            shape = actions.shape[:-1]
            return torch.zeros(*shape, 2), torch.tensor([1.0, 2.0]).expand(shape), torch.full(shape, 0.5)

    score = WorldModelScore(Known(), action_dim=2, gamma=0.5, failure_cost=4.0)
    td = score(TensorDict(observation=torch.zeros(3, 2), action=torch.zeros(3, 4), batch_size=[3]))
    # 1 * 1 + 0.5 * 0.5 * 2 - 4 * (1 - 0.25) = 1.5 - 3 = -1.5
    torch.testing.assert_close(td["state_action_value"], torch.full((3, 1), -1.5))


def _trained_pair(family=DiffusionPolicy):
    torch.manual_seed(0)
    steps = {"num_inference_steps": 2} if family is DiffusionPolicy else {"num_steps": 2}
    policy = family(2, 2, horizon=4, width=16, num_blocks=1, **steps)
    model = ChunkWorldModel(2, 2, hidden=16, num_layers=1)
    fit_world_model(model, _linear_system(256), steps=20, progress=False)
    return policy, WorldModelScore(model, action_dim=2)


@pytest.mark.parametrize("family", [DiffusionPolicy, FlowPolicy])
def test_rank_with_one_sample_and_opt_with_zero_steps_are_vanilla_bit_for_bit(family):
    policy, score = _trained_pair(family)
    td = TensorDict(observation=torch.rand(6, 2), batch_size=[6])
    torch.manual_seed(5)
    vanilla = policy(td.clone())["action"]  # (6, 4, 2)
    torch.manual_seed(5)
    ranked = BestOfNActor(policy, score, num_samples=1, action_steps=2)(td.clone())["action_chunk"]
    torch.manual_seed(5)
    opt = WorldModelOptActor(policy, score, steps=0, action_steps=2)(td.clone())["action"]
    assert torch.equal(ranked, vanilla) and torch.equal(opt, vanilla)


@pytest.mark.parametrize("family", [DiffusionPolicy, FlowPolicy])
def test_opt_raises_the_score_inside_the_box_and_keeps_the_unexecuted_tail(family):
    policy, score = _trained_pair(family)
    score.model.zero_grad(set_to_none=True)  # the fit's last gradients
    td = TensorDict(observation=torch.rand(16, 2), batch_size=[16])
    torch.manual_seed(5)
    vanilla = policy(td.clone())["action"]
    torch.manual_seed(5)
    out = WorldModelOptActor(policy, score, steps=20, lr=0.05, action_steps=2)(td.clone())
    refined = out["action"]
    before = score.score(td["observation"], vanilla[:, :2]).detach()
    after = out["gpc_score"].squeeze(-1)
    assert bool((after >= before - 1e-5).all()) and float((after - before).mean()) > 1e-3
    assert bool(refined.abs().max() <= 1.0) and torch.equal(refined[:, 2:], vanilla[:, 2:])
    assert not any(p.grad is not None for p in score.model.parameters())  # only the actions were optimized


class _MixedForkPolicy(TensorDictModuleBase):
    """A chunk policy for toy/fork: the expert's action towards a random route, with its x part dropped
    half of the time (the averaged action, which runs into the obstacle at the fork)."""

    in_keys, out_keys = ["observation"], ["action"]
    horizon = 4

    def sample(self, td, n):
        obs = td["observation"].expand(n, *td["observation"].shape)  # (N, *B, 2)
        route = torch.randint(0, 2, obs.shape[:-1]) * 2 - 1
        action = F.expert_action(obs, route)
        average = torch.rand(obs.shape[:-1]) < 0.5
        action = torch.where(average.unsqueeze(-1), action * torch.tensor([0.0, 1.0]), action)
        return action.unsqueeze(-2).expand(*action.shape[:-1], self.horizon, 2)  # (N, *B, H, A)

    def forward(self, td):
        return td.set("action", self.sample(td, 1).squeeze(0))


def test_rank_with_the_true_simulator_beats_vanilla_on_the_fork():
    policy = _MixedForkPolicy()
    env = make_env("toy/fork", seed=0, configs=config_pool("toy/fork", "eval", 40))
    torch.manual_seed(0)
    vanilla = evaluate(policy, env, 40, seed=0, action_steps=2, progress=False)
    rank = BestOfNActor(policy, WorldModelScore(F.ChunkModel(), action_dim=2), num_samples=8, action_steps=2)
    torch.manual_seed(0)
    ranked = evaluate(rank.chunk_policy(), env, 40, seed=0, action_steps=2, progress=False)
    blind = BestOfNActor(policy, WorldModelScore(F.ChunkModel(), action_dim=2, failure_cost=0.0), num_samples=8,
                         action_steps=2)  # fmt: skip
    torch.manual_seed(0)
    unaware = evaluate(blind.chunk_policy(), env, 40, seed=0, action_steps=2, progress=False)
    assert vanilla["success_rate"] < 0.2  # the averaged chunks collide (measured 0.025)
    assert ranked["success_rate"] >= vanilla["success_rate"] + 0.5  # measured 0.75
    assert unaware["success_rate"] < 0.3  # a score blind to the collisions ranks no better than chance


def test_exploration_data_contains_the_failures_the_demos_lack():
    expert = _MixedForkPolicy()
    env = make_env("toy/fork", seed=0, configs=config_pool("toy/fork", "demo", 10))
    actor = ChunkQueueActor(expert, n_steps=4, replan_interval=2, action_keys=["action"])
    torch.manual_seed(0)
    data = exploration_transitions(env, actor, 10, noise_std=0.3, seed=0)
    assert data[keys.ACTION].abs().max() <= 1.0 and data.shape[0] > 50
    assert data["next", "terminated"].any() and data["next", "success"].sum() < data["next", "terminated"].sum()


def test_fork_chunk_model_is_the_simulator_step_for_step():
    """``ChunkModel`` against ``ForkEnv.step``: same positions, the collision flag as failure, the goal as reward."""
    import numpy as np

    g = torch.Generator().manual_seed(0)
    starts = torch.tensor([[0.0, -0.35], [0.02, -0.3], [-0.05, 0.58], [0.3, -0.2]])  # near the apex and the goal
    actions = torch.rand(4, 6, 2, generator=g) * 2 - 1  # (B, h, A)
    actions[0] = torch.tensor([0.0, 1.0])  # straight into the obstacle's lower apex
    actions[2] = torch.tensor([0.0, 1.0])  # straight into the goal disc
    states, rewards, failure = F.ChunkModel().rollout(starts, actions)
    collisions = successes = 0
    for b in range(4):
        env = F.ForkEnv()
        env._p = starts[b].double().numpy()
        for k in range(6):
            obs, reward, terminated, _, info = env.step(actions[b, k].numpy())
            np.testing.assert_allclose(states[b, k].numpy(), obs, atol=1e-5)
            assert float(failure[b, k]) == float(info["collision"]) and float(rewards[b, k]) == reward
            collisions, successes = collisions + int(info["collision"]), successes + int(reward > 0)
            if terminated:  # the model scores nothing after the episode ends
                assert float(rewards[b, k + 1 :].sum() + failure[b, k + 1 :].sum()) == 0.0
                break
    assert collisions >= 1 and successes >= 1  # both events are compared
