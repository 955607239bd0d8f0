"""Success-filtered BC: what a round keeps, that a round without success leaves the policy alone, resume, the ladder."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from postbc import keys
from postbc.envs.bandit import ContextualBandit
from postbc.losses import DiffusionLoss, RegressionLoss
from postbc.modules import DiffusionPolicy, RegressionPolicy
from postbc.train import FilteredBCFinetuner, FinetuneSchedule, finetune_filtered_bc
from postbc.train.driver import ended_episodes
from postbc.train.finetune_filtered_bc import successful_prefix
from tests.test_dppo import BANDIT_RADIUS, bandit_eval_env, weak_bandit_policy


def tiny_policy(horizon: int = 1, seed: int = 0) -> DiffusionPolicy:
    torch.manual_seed(seed)
    return DiffusionPolicy(2, 2, horizon=horizon, width=16, num_blocks=1, num_inference_steps=2)


def bandit_demos(n_episodes: int = 3, steps: int = 2) -> TensorDict:
    """Step-level demos on the bandit's observation and action sizes, ``steps`` rows per episode, ids 0..n-1."""
    n = n_episodes * steps
    return TensorDict(observation=torch.randn(n, 2), action=torch.rand(n, 2) * 2 - 1,
                      episode=torch.arange(n) // steps, batch_size=[n])  # fmt: skip


def test_successful_prefix_names_a_missing_success_key():
    with pytest.raises(KeyError, match="success"):
        successful_prefix(TensorDict(observation=torch.zeros(3, 1), batch_size=[3]))


def test_a_round_keeps_exactly_the_successful_prefixes_with_fresh_episode_ids():
    """Bandit with 3 tries per episode and a chunk policy (H = 2, one action per step): the kept rows are each
    successful episode's steps up to its first success, with the actions that were executed, and new ids."""
    env = ContextualBandit(radius=0.8, max_steps=3, configs=range(1000, 2000), seed=0)  # untrained: box corners
    demos = bandit_demos()
    ft = FilteredBCFinetuner(DiffusionLoss(tiny_policy(horizon=2)), env, demos, episodes_per_round=12,
                             updates_per_round=2, batch_size=8, action_steps=1)  # fmt: skip
    torch.manual_seed(0)
    batch = ft.collect()
    assert batch.get(keys.EPISODE).unique().tolist() == list(range(12))
    expected = []
    for i in range(12):
        ep = batch[batch.get(keys.EPISODE) == i]
        hits = ep.get((keys.NEXT, keys.SUCCESS)).reshape(-1).nonzero().flatten()
        if hits.numel():
            expected.append(ep.get(keys.ACTION)[: int(hits[0]) + 1])
    assert 0 < len(expected) < 12, "the test needs both outcomes; change the radius or seed"
    stats = ft.train(batch, int(batch.numel()))
    assert stats["updates"] == 2 and ended_episodes(batch) == (12, len(expected))  # the driver's success count
    assert ft.point_info(False)["kept_episodes"] == len(expected)
    ids = ft.kept.get(keys.EPISODE)
    assert ids.unique().tolist() == list(range(3, 3 + len(expected)))  # after the demos' 0, 1, 2
    assert torch.equal(ft.kept.get(keys.ACTION), torch.cat(expected))
    assert torch.equal(ft.demos.get(keys.ACTION), demos.get(keys.ACTION))  # the demos stay as they were


def test_exploration_noise_perturbs_the_executed_actions_inside_the_box():
    """With ``exploration_std`` the executed (and kept) actions are the policy's plus Gaussian noise, clipped:
    a deterministic policy (regression, acting inside the box) on the same contexts moves by about std."""
    actions = []
    for std in (0.0, 0.3):
        env = ContextualBandit(max_steps=1, configs=range(1000, 2000), seed=0)
        torch.manual_seed(0)
        policy = RegressionPolicy(2, 2, width=16, num_blocks=1)
        ft = FilteredBCFinetuner(RegressionLoss(policy), env, episodes_per_round=64, exploration_std=std)
        torch.manual_seed(0)
        actions.append(ft.collect().get(keys.ACTION))
    clean, noisy = actions  # (64, 2) each
    assert noisy.abs().max() <= 1.0
    moved = (noisy - clean).std()
    assert 0.2 < moved < 0.4, moved
    with pytest.raises(ValueError, match="exploration_std"):
        FilteredBCFinetuner(DiffusionLoss(tiny_policy()), ContextualBandit(), exploration_std=-1.0)


class TargetChunks(torch.nn.Module):
    """Observation -> the bandit's rewarding action as a one-step chunk (a stand-in for a deployment wrapper)."""

    def __init__(self, env: ContextualBandit) -> None:
        super().__init__()
        self.target = env.target

    def forward(self, observation):
        return self.target(observation).unsqueeze(-2)  # (*B, H=1, A)


def test_rounds_roll_out_the_given_rollout_policy_and_the_policy_learns_its_actions():
    env = ContextualBandit(max_steps=1, configs=range(1000, 2000), seed=0)
    chunks = TensorDictModule(TargetChunks(env), in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION])
    ft = FilteredBCFinetuner(DiffusionLoss(tiny_policy()), env, episodes_per_round=16, updates_per_round=1,
                             rollout_policy=chunks)  # fmt: skip
    batch = ft.collect()
    assert bool(batch.get((keys.NEXT, keys.SUCCESS)).all())  # the rollout policy's actions, not the untrained one's
    stats = ft.train(batch, 16)
    assert stats["updates"] == 1 and ft.point_info(False)["kept_episodes"] == 16
    assert torch.allclose(ft.kept.get(keys.ACTION), env.target(ft.kept["observation"]))


def test_a_round_without_success_leaves_the_policy_alone():
    env = ContextualBandit(radius=1e-4, max_steps=1, configs=range(1000, 2000), seed=0)  # a disc nobody hits
    policy = tiny_policy()
    ft = FilteredBCFinetuner(DiffusionLoss(policy), env, bandit_demos(), episodes_per_round=8, updates_per_round=3)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    stats = ft.train(ft.collect(), 8)
    assert stats["updates"] == 0 and ft.point_info(False)["kept_episodes"] == 0 and ft.kept is None
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


def test_state_dict_round_trip_restores_policy_and_kept_episodes():
    env = ContextualBandit(radius=0.8, max_steps=1, configs=range(1000, 2000), seed=0)
    ft = FilteredBCFinetuner(DiffusionLoss(tiny_policy()), env, None, episodes_per_round=16, updates_per_round=2)
    ft.train(ft.collect(), 16)
    assert ft.kept is not None
    other = FilteredBCFinetuner(DiffusionLoss(tiny_policy(seed=1)), env, None, episodes_per_round=16)
    other.load_state_dict(ft.state_dict())
    assert other.rounds == 1 and torch.equal(other.kept.get(keys.ACTION), ft.kept.get(keys.ACTION))
    assert all(torch.equal(a, b) for a, b in zip(other.policy.state_dict().values(), ft.policy.state_dict().values()))


def test_bad_arguments_are_named():
    env = ContextualBandit()
    with pytest.raises(ValueError, match="action_steps"):
        FilteredBCFinetuner(DiffusionLoss(tiny_policy(horizon=2)), env, action_steps=3)
    with pytest.raises(KeyError, match="episode"):
        FilteredBCFinetuner(DiffusionLoss(tiny_policy()), env, bandit_demos().exclude(keys.EPISODE))
    with pytest.raises(ValueError, match="episodes_per_round"):
        FilteredBCFinetuner(DiffusionLoss(tiny_policy()), env, episodes_per_round=0)


@pytest.mark.learning
def test_filtered_bc_improves_a_weak_pretrained_policy(tmp_path):
    """The ladder's rung: the weak bandit policy (~0.1 held-out) after 2048 env steps of filtered BC on its own
    successes (8 rounds of 256 one-step episodes). Measured (seeds 1, 2; 200 held-out episodes, one uninterrupted
    run each): 0.095 -> 0.965 at 512 and 0.995 at 2048 for both. Tolerances: pretrained <= 0.2, final >= 0.8;
    keeping the failures instead (the filter inverted) takes the policy to 0.00, and a finetuner that never updates
    stays at 0.095 (measured the same way). A stop after the first round and a resume from the checkpoint finish
    the same budget."""
    policy = weak_bandit_policy()
    torch.manual_seed(1)
    env = ContextualBandit(radius=BANDIT_RADIUS, max_steps=1, configs=range(1000, 2000), seed=1)
    schedule = FinetuneSchedule(total_steps=2048, eval_every=1024, eval_episodes=200, checkpoint=tmp_path / "ckpt.pt",
                                checkpoint_every=1, progress=False)  # fmt: skip
    kwargs = dict(episodes_per_round=256, updates_per_round=200, lr=1e-3, eval_env=bandit_eval_env())
    first = finetune_filtered_bc(env, DiffusionLoss(policy), schedule.replace(stop_after=256), **kwargs)
    assert first["stopped"] and first["env_steps"] == 256
    out = finetune_filtered_bc(env, DiffusionLoss(policy), schedule, **kwargs)
    assert out["resumed_from"] == 256 and out["env_steps"] == 2048
    curve = out["curve"]
    assert [p["env_steps"] for p in curve] == [0, 1024, 2048]
    assert curve[0]["success_rate"] <= 0.2, curve
    assert curve[-1]["success_rate"] >= 0.8, curve
    assert curve[-1]["kept_episodes"] >= 200  # the successes it learned from
