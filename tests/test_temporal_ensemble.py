"""TemporalEnsembleActor: ACT's exponentially weighted mean of the overlapping chunk predictions."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import GymEnv, InitTracker, SerialEnv, TransformedEnv

from postbc.modules import POLICY_FAMILIES, DiffusionPolicy, TemporalEnsembleActor

H = 3


class KnownChunks(torch.nn.Module):
    """The c-th call returns the chunk [10 c + k for k < H] (A = 1), whatever the observation."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, obs):
        chunk = 10.0 * self.calls + torch.arange(H, dtype=obs.dtype)  # (H,)
        self.calls += 1
        return chunk.expand(*obs.shape[:-1], H).unsqueeze(-1)  # (*B, H, 1)


def _actor(m):
    return TemporalEnsembleActor(TensorDictModule(KnownChunks(), ["observation"], ["action"]), horizon=H, m=m)


def _step(actor, td, start):
    td.set("is_init", torch.tensor([start]))
    return actor(td)["action"].item()


def test_known_chunks_give_the_hand_computed_weighted_means():
    actor, td = _actor(m=0.5), TensorDict(observation=torch.zeros(1))
    # step t: the chunk of step t - j predicts 10 (t - j) + j, weight exp(0.5 j), for j <= min(t, H - 1)
    e = math.exp(0.5)
    expected = [
        0.0,  # only the newest chunk
        (10 * 1 + 1 * e) / (1 + e),  # 10 from step 1's chunk, 1 from step 0's
        (20 + 11 * e + 2 * e**2) / (1 + e + e**2),
        (30 + 21 * e + 12 * e**2) / (1 + e + e**2),  # step 0's chunk has run out
    ]
    got = [_step(actor, td, t == 0) for t in range(4)]
    assert got == pytest.approx(expected, rel=1e-6)


def test_m_zero_is_the_plain_mean_and_an_episode_start_forgets_the_chunks():
    actor, td = _actor(m=0.0), TensorDict(observation=torch.zeros(1))
    got = [_step(actor, td, t == 0) for t in range(3)]
    assert got == pytest.approx([0.0, (10 + 1) / 2, (20 + 11 + 2) / 3])
    assert _step(actor, td, True) == 30.0  # a new episode: only its own first chunk
    assert td["te_age"].item() == 1


def test_large_m_follows_the_oldest_chunk_and_negative_m_the_newest():
    old, new = _actor(m=50.0), _actor(m=-50.0)
    td_old, td_new = TensorDict(observation=torch.zeros(1)), TensorDict(observation=torch.zeros(1))
    got_old = [_step(old, td_old, t == 0) for t in range(5)]
    got_new = [_step(new, td_new, t == 0) for t in range(5)]
    assert got_old == pytest.approx([0, 1, 2, 12, 22])  # the chunk of step t - 2 at index 2 once it exists
    assert got_new == pytest.approx([0, 10, 20, 30, 40])  # each new chunk's first action


def test_on_envs_the_actions_lie_in_the_spec_and_unbatched_equals_a_batch_of_one():
    torch.manual_seed(0)
    policy = DiffusionPolicy(3, 1, horizon=4, width=16, num_blocks=1, num_inference_steps=2)

    def rollout(env):
        env.set_seed(0)
        torch.manual_seed(1)
        return env.rollout(12, TemporalEnsembleActor(policy, horizon=4), break_when_any_done=False)

    single = rollout(TransformedEnv(GymEnv("Pendulum-v1"), InitTracker()))
    batched = rollout(TransformedEnv(SerialEnv(1, lambda: GymEnv("Pendulum-v1")), InitTracker()))
    assert single["action"].shape == (12, 1)
    assert torch.equal(single["action"], batched["action"][0])
    assert GymEnv("Pendulum-v1").action_spec.is_in(single["action"])
    assert single["te_age"].flatten().tolist() == list(range(1, 13))


def test_a_policy_of_another_horizon_is_named():
    actor = TemporalEnsembleActor(TensorDictModule(KnownChunks(), ["observation"], ["action"]), horizon=4)
    with pytest.raises(ValueError, match=r"expected a chunk \[\*B, 4, A\]"):
        actor(TensorDict(observation=torch.zeros(1)))


@pytest.mark.parametrize("family", sorted(POLICY_FAMILIES))
def test_every_policy_family_runs_through_it(family):
    torch.manual_seed(0)
    policy = POLICY_FAMILIES[family](3, 2, horizon=4)
    if family == "bet":
        policy.fit_bins(torch.randn(64, 4, 2), torch.zeros(64, 4, dtype=torch.bool), seed=0)  # its k-means, once
    actor = TemporalEnsembleActor(policy, horizon=4)
    td = TensorDict(observation=torch.randn(5, 3), is_init=torch.ones(5, 1, dtype=torch.bool), batch_size=[5])
    first = actor(td)["action"].clone()
    second = actor(td.set("is_init", torch.zeros(5, 1, dtype=torch.bool)))  # (5,) envs, the history carried
    assert first.shape == second["action"].shape == (5, 2)
    assert second["te_age"].flatten().tolist() == [2] * 5
    assert torch.isfinite(second["action"]).all()
