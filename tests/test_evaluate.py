import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import StepCounter, TransformedEnv

from postbc.evaluate import evaluate, wilson_interval
from tests.toy_envs import CoinEnv, CountingEnv


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-3) and hi == pytest.approx(0.5962, abs=1e-3)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0) and wilson_interval(10, 10)[0] == pytest.approx(
        0.7225, abs=1e-3
    )


def test_single_step_policy_success_rate():
    env = TransformedEnv(CoinEnv(length=1), StepCounter())
    gen = torch.Generator().manual_seed(0)
    coin = TensorDictModule(
        lambda o: torch.randn(1, generator=gen), in_keys=["observation"], out_keys=["action"]
    )
    result = evaluate(coin, env, 400, progress=False)
    assert result["success_rate"] == pytest.approx(0.5, abs=0.08)
    lo, hi = result["success_ci"]
    assert lo < result["success_rate"] < hi


class CountingChunkPolicy(torch.nn.Module):
    """Chunk [H, 1] whose k-th action is k + 1; counts its calls."""

    def __init__(self, horizon):
        super().__init__()
        self.horizon, self.calls = horizon, 0

    def forward(self, obs):
        self.calls += 1
        return torch.arange(1.0, self.horizon + 1).unsqueeze(-1) + 0 * obs  # (H, 1)


def test_chunk_policy_is_executed_receding_horizon():
    env = TransformedEnv(CountingEnv(), StepCounter(max_steps=12))
    net = CountingChunkPolicy(horizon=4)
    policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    result = evaluate(policy, env, 1, action_steps=3, progress=False)
    assert result["lengths"] == [12]
    # 4 replans of 3 executed actions (1 + 2 + 3 each); +1 call to read the policy's chunk shape
    assert net.calls == 5
    assert result["returns"] == [4 * 6.0]
    assert env.action_spec.shape == (1,), "evaluate must not modify the caller's env"


def test_episode_info_sees_each_chunk_level_rollout_and_changes_nothing_else():
    env = TransformedEnv(CountingEnv(), StepCounter(max_steps=10))
    policy = TensorDictModule(CountingChunkPolicy(horizon=4), in_keys=["observation"], out_keys=["action"])
    plain = evaluate(policy, env, 2, action_steps=3, progress=False)
    info = evaluate(policy, env, 2, action_steps=3, progress=False,
                    episode_info=lambda r: (r.shape[0], r["next", "executed_steps"].flatten().tolist()))  # fmt: skip
    assert info["episode_info"] == [(4, [3, 3, 3, 1])] * 2  # 10 steps in decisions of 3: one row per decision
    assert {k: v for k, v in info.items() if k != "episode_info"} == plain
    assert "episode_info" not in plain


def test_closing_a_batched_env_keeps_the_thread_count():
    """TorchRL's batched-env close raises torch's thread count; close_keeping_threads puts it back."""
    import torchrl
    from torchrl.envs import SerialEnv

    from postbc.envs.bandit import ContextualBandit
    from postbc.evaluate import close_keeping_threads

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        plain = SerialEnv(2, ContextualBandit)
        plain.reset()
        plain.close()
        if torchrl._THREAD_POOL_INIT > 1:  # the pitfall itself: a plain close leaves the process on more threads
            assert torch.get_num_threads() == min(torchrl._THREAD_POOL_INIT, 3)
        torch.set_num_threads(1)
        env = SerialEnv(2, ContextualBandit)
        env.reset()
        close_keeping_threads(env)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
