import pytest
import torch
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from postbc.transforms import ExecuteChunk
from tests.toy_envs import CountingEnv


def chunk_env(h, gamma, **kw):
    max_steps = kw.pop("max_steps", None)
    env = TransformedEnv(CountingEnv(**kw), StepCounter(max_steps=max_steps))
    env.append_transform(ExecuteChunk(h, gamma))
    return env


def test_specs_check():
    env = chunk_env(3, 0.9, action_dim=2)
    assert env.action_spec.shape == (6,)
    check_env_specs(env)


def test_discounted_reward_sum_and_length():
    env = chunk_env(3, 0.5)
    td = env.reset()
    td["action"] = torch.tensor([1.0, 2.0, 4.0])
    out = env.step(td)
    # 1 + 0.5 * 2 + 0.25 * 4 = 3
    assert out["next", "reward"].item() == pytest.approx(3.0)
    assert out["next", "executed_steps"].item() == 3
    assert out["next", "step_count"].item() == 3
    assert out["next", "observation"].item() == 3.0
    assert out["action"].shape == (3,), "the rollout keeps the flat chunk the policy chose"


def test_early_stop_at_done_skips_the_rest():
    env = chunk_env(4, 1.0, terminate_at=2)
    td = env.reset()
    td["action"] = torch.tensor([1.0, 10.0, 100.0, 1000.0])
    out = env.step(td)
    assert out["next", "reward"].item() == pytest.approx(11.0), "actions after the terminal sub-step must not run"
    assert out["next", "executed_steps"].item() == 2
    assert out["next", "terminated"].item() and out["next", "done"].item()
    assert out["next", "observation"].item() == 2.0


def test_truncation_inside_a_chunk():
    env = chunk_env(4, 1.0, max_steps=6)
    td = env.rollout(10, lambda td: td.set("action", torch.ones(4)))
    assert td["next", "executed_steps"].flatten().tolist() == [4, 2]
    assert td["next", "reward"].flatten().tolist() == [4.0, 2.0]
    assert td["next", "truncated"][-1].item()


@pytest.mark.parametrize("success_at", [1, 2, 3])
def test_success_is_ored_over_sub_steps(success_at):
    env = chunk_env(3, 1.0, success_at=success_at)
    td = env.rollout(2, lambda td: td.set("action", torch.zeros(3)))
    assert td["next", "success"].flatten().tolist() == [True, False]


class BumpEnv(CountingEnv):
    """CountingEnv with a ``bump`` flag (a wall contact, say) true only at t == bump_at; the episode goes on."""

    def __init__(self, bump_at: int):
        super().__init__()
        self.bump_at = bump_at
        self.observation_spec["bump"] = self.observation_spec["success"].clone()

    def _reset(self, tensordict=None):
        return super()._reset(tensordict).set("bump", torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict):
        return super()._step(tensordict).set("bump", torch.tensor([self.t == self.bump_at]))


@pytest.mark.parametrize("bump_at", [1, 2, 3])
def test_any_keys_are_ored_over_sub_steps_other_keys_report_the_last(bump_at):
    policy = lambda td: td.set("action", torch.zeros(3))  # noqa: E731
    ored = TransformedEnv(BumpEnv(bump_at), ExecuteChunk(3, any_keys=["bump"])).rollout(2, policy)
    assert ored["next", "bump"].flatten().tolist() == [True, False]
    last = TransformedEnv(BumpEnv(bump_at), ExecuteChunk(3)).rollout(2, policy)
    assert last["next", "bump"].flatten().tolist() == [bump_at == 3, False]
    with pytest.raises(KeyError, match="nope"):
        TransformedEnv(BumpEnv(bump_at), ExecuteChunk(3, any_keys=["nope"])).rollout(1, policy)


def test_wrong_action_size_names_the_shape():
    env = chunk_env(3, 1.0)
    td = env.reset()
    td["action"] = torch.zeros(2)
    with pytest.raises(ValueError, match="expected"):
        env.step(td)


def test_in_a_replay_buffer_it_refuses():
    with pytest.raises(RuntimeError, match="env transform"):
        ExecuteChunk(2)(torch.zeros(1))


def test_a_bounded_reward_spec_widens_to_the_chunk_sum():
    """A per-step reward in [-1, 0] (e.g. a sparse success reward) sums to [-(1 + g + g^2), 0] over a chunk."""
    from torchrl.envs import GymEnv, RewardClipping

    env = TransformedEnv(GymEnv("Pendulum-v1"), RewardClipping(-1.0, 0.0))
    env.append_transform(StepCounter(max_steps=12))
    env.append_transform(ExecuteChunk(3, 0.5))
    spec = env.full_reward_spec["reward"]
    assert spec.space.low.item() == pytest.approx(-1.75) and spec.space.high.item() == 0.0
    check_env_specs(env)  # the chunk rewards (-1.75 when every step is clipped) lie inside the spec
