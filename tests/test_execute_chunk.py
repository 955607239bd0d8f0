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


# ---- transforms appended after ExecuteChunk see every chunk, also one the episode ends inside ------------------


def tail_env(h, *, max_steps=None, terminate_at=1000, success_at=1000, gamma=1.0):
    """CountingEnv + StepCounter + ExecuteChunk, then the finetuning envs' tail appended after the chunk:
    a reward scale, an observation normalization and a time feature."""
    from torchrl.envs import CatTensors, ObservationNorm, RewardScaling, UnaryTransform

    env = TransformedEnv(
        CountingEnv(terminate_at=terminate_at, success_at=success_at), StepCounter(max_steps=max_steps)
    )
    env.append_transform(ExecuteChunk(h, gamma))
    env.append_transform(RewardScaling(loc=0.0, scale=0.1))
    env.append_transform(ObservationNorm(loc=1.0, scale=2.0, in_keys=["observation"],
                                         out_keys=["observation_normalized"], standard_normal=False))  # fmt: skip
    env.append_transform(UnaryTransform(in_keys=["step_count"], out_keys=["time_fraction"],
                                        fn=lambda t: t.to(torch.float32) / 100))  # fmt: skip
    env.append_transform(CatTensors(in_keys=["observation_normalized", "time_fraction"], out_key="timed",
                                    del_keys=False))  # fmt: skip
    return env


def test_the_bandit_chunk_cut_by_the_time_limit_pays_the_scaled_reward():
    """The reproducer: a sparse ``success - 1`` bandit cut at 6 steps, chunks of 4, a reward scale of 0.1
    appended after the chunk: the second chunk runs 2 steps and pays 0.1 * (-2), not the unscaled -2."""
    from torchrl.envs import RewardScaling

    from postbc.envs.bandit import ContextualBandit

    bandit = ContextualBandit(max_steps=6)
    env = TransformedEnv(bandit, ExecuteChunk(4))
    env.append_transform(RewardScaling(loc=0.0, scale=0.1))

    def miss(td):  # the mirror image of the rewarding disc: -1 at every step
        return td.set("action", (-bandit.target(td["observation"])).repeat(4))

    td = env.rollout(5, miss, break_when_any_done=True)
    assert td["next", "executed_steps"].flatten().tolist() == [4, 2]
    torch.testing.assert_close(td["next", "reward"].flatten(), torch.tensor([-0.4, -0.2]))


@pytest.mark.parametrize("end", ["terminated", "truncated"])
@pytest.mark.parametrize("ends_at", [1, 2, 3, 4])
def test_a_chunk_ending_inside_is_processed_by_every_later_transform(end, ends_at):
    """A chunk whose episode ends at sub-step k pays scale x the discounted sum of its k executed rewards,
    and its ``next`` observation, normalized observation and time feature are those of step k."""
    h, gamma = 4, 0.5
    kw = {"terminate_at": 4 + ends_at} if end == "terminated" else {"max_steps": 4 + ends_at}
    env = tail_env(h, gamma=gamma, **kw)
    actions = torch.tensor([1.0, 2.0, 4.0, 8.0])
    td = env.rollout(5, lambda td: td.set("action", actions.clone()), break_when_any_done=True)
    assert td.shape == (2,)
    last = td[-1]
    expected = 0.1 * sum(actions[k].item() * gamma**k for k in range(ends_at))
    assert last["next", "executed_steps"].item() == ends_at
    assert last["next", "reward"].item() == pytest.approx(expected)
    t = 4 + ends_at
    assert last["next", "observation"].item() == t
    assert last["next", "step_count"].item() == t
    assert last["next", "observation_normalized"].item() == pytest.approx(1.0 + 2.0 * t)
    assert last["next", "time_fraction"].item() == pytest.approx(t / 100)
    torch.testing.assert_close(last["next", "timed"], torch.tensor([1.0 + 2.0 * t, t / 100]))
    assert last["next", end].item() and last["next", "done"].item()
    # the full chunk before it went through the same transforms
    assert td[0]["next", "reward"].item() == pytest.approx(0.1 * (1 + 0.5 * 2 + 0.25 * 4 + 0.125 * 8))
    assert td[0]["next", "observation_normalized"].item() == pytest.approx(9.0)


def test_a_success_inside_a_chunk_is_reported_after_the_later_transforms():
    env = tail_env(4, terminate_at=2, success_at=2)
    td = env.rollout(3, lambda td: td.set("action", torch.ones(4)), break_when_any_done=True)
    assert td.shape == (1,)
    assert td["next", "success"].item() and td["next", "executed_steps"].item() == 2
    assert td["next", "reward"].item() == pytest.approx(0.2)
    assert td["next", "observation_normalized"].item() == pytest.approx(5.0)
