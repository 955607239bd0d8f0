"""postbc.envs scripted experts: success, 50/50 routes on toy/fork, determinism, noise, batching."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from postbc import keys
from postbc.envs import config_pool, make_env, make_expert
from postbc.envs import fork as fk


def _fork_rollouts(expert, n: int, seed: int = 0):
    env = make_env("toy/fork", configs=config_pool("toy/fork", "eval", n), seed=seed)
    return [env.rollout(100, expert) for _ in range(n)]


def test_fork_expert_succeeds_with_both_routes():
    n = 40
    tds = _fork_rollouts(make_expert("toy/fork", seed=0), n)
    assert all(td["next", keys.SUCCESS][-1].item() and td["next", keys.TERMINATED][-1].item() for td in tds)
    assert not any(td["next", "collision"].any() for td in tds)
    left = sum(fk.route_of(td["next", keys.OBSERVATION]) == fk.LEFT for td in tds)
    # Binomial(40, 1/2): sd 3.2; [10, 30] is +-3.2 sd, a one-route expert (0 or 40) fails
    assert 10 <= left <= 30, left
    # at the fork the demonstrated actions are the two diagonals, never their average
    fork = torch.tensor(fk.FORK_STATE)
    acts = torch.cat([td[keys.ACTION][(td[keys.OBSERVATION] - fork).norm(dim=-1) < 1e-6] for td in tds])
    assert len(acts) == n
    assert fk.fork_action_histogram(acts)["average"] == 0.0
    torch.testing.assert_close(acts.abs(), torch.ones_like(acts), atol=1e-4, rtol=0)


def test_fork_expert_is_deterministic_given_seeds():
    a = _fork_rollouts(make_expert("toy/fork", seed=3, noise_std=0.3), 5)
    b = _fork_rollouts(make_expert("toy/fork", seed=3, noise_std=0.3), 5)
    c = _fork_rollouts(make_expert("toy/fork", seed=4, noise_std=0.3), 5)
    for x, y in zip(a, b):
        torch.testing.assert_close(x[keys.ACTION], y[keys.ACTION], rtol=0, atol=0)
    assert any(x.shape != z.shape or not torch.equal(x[keys.ACTION], z[keys.ACTION]) for x, z in zip(a, c))


def test_fork_expert_noise_and_batching():
    obs = torch.tensor([[0.0, -0.6], *[fk.FORK_STATE] * 7])  # (8, 2)
    td = TensorDict({keys.OBSERVATION: obs, "is_init": torch.ones(8, 1, dtype=torch.bool)}, [8])
    clean = make_expert("toy/fork", seed=0)(td.clone())[keys.ACTION]
    assert clean.shape == (8, 2)
    assert set(clean[1:, 0].round().tolist()) == {-1.0, 1.0}  # routes drawn per row
    noisy = make_expert("toy/fork", seed=0, noise_std=0.5)(td.clone())[keys.ACTION]
    assert (noisy.abs() <= 1).all() and not torch.allclose(noisy, clean)
    # step_count == 0 also starts an episode; routes persist within an episode
    expert = make_expert("toy/fork", seed=1)
    sc = TensorDict({keys.OBSERVATION: obs[1:], keys.STEP_COUNT: torch.zeros(7, 1, dtype=torch.int64)}, [7])
    first = expert(sc.clone())[keys.ACTION]
    sc[keys.STEP_COUNT] += 1
    torch.testing.assert_close(expert(sc.clone())[keys.ACTION], first)
    with pytest.raises(ValueError, match="known envs"):
        make_expert("toy/spoon")


def test_fork_noisy_expert_mostly_succeeds():
    # measured: 20/20 at noise 0.1, 19/20 at 0.2, ~0.8 at 0.3 (the tight fork costs noisy experts)
    tds = _fork_rollouts(make_expert("toy/fork", seed=0, noise_std=0.1), 20)
    assert sum(td["next", keys.SUCCESS].any().item() for td in tds) >= 18


@pytest.mark.parametrize("task", ["reach-v3", "button-press-topdown-v3"])
def test_metaworld_expert_succeeds(task):
    name = f"metaworld/{task}"
    env = make_env(name, configs=config_pool(name, "eval", 3), seed=0)
    expert = make_expert(name)
    for _ in range(3):
        td = env.rollout(500, expert)
        assert td["next", keys.SUCCESS][-1].item(), f"{task}: expert failed on config {int(td['config_id'][0])}"
        assert td.shape[0] < 200


def test_metaworld_expert_batched():
    expert = make_expert("metaworld/reach-v3", noise_std=0.1, seed=0)
    obs = torch.randn(2, 3, 39)
    out = expert(TensorDict({keys.OBSERVATION: obs}, [2, 3]))[keys.ACTION]
    assert out.shape == (2, 3, 4) and out.dtype == torch.float32 and (out.abs() <= 1).all()
    single = make_expert("metaworld/reach-v3")(TensorDict({keys.OBSERVATION: obs[1, 2]}, []))[keys.ACTION]
    clean = make_expert("metaworld/reach-v3")(TensorDict({keys.OBSERVATION: obs}, [2, 3]))[keys.ACTION]
    torch.testing.assert_close(clean[1, 2], single)
