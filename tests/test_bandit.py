import torch
from torchrl.envs.utils import check_env_specs

from postbc.envs.bandit import ContextualBandit


def test_specs_and_rewards():
    env = ContextualBandit(max_steps=3, seed=1)
    check_env_specs(env)
    td = env.rollout(5, lambda td: td.set("action", torch.full((2,), 0.99)))
    assert td.shape[0] in (1, 2, 3)
    assert set(td["next", "reward"].flatten().tolist()) <= {-1.0, 0.0}


def test_the_target_succeeds_and_a_far_action_fails():
    env = ContextualBandit(seed=0)
    for _ in range(20):
        td = env.reset()
        target = env.target(td["observation"])
        assert env.is_success(td["observation"], target).item()
        assert not env.is_success(td["observation"], -target).item()
        td["action"] = target
        out = env.step(td)
        assert out["next", "success"].item() and out["next", "terminated"].item() and out["next", "reward"].item() == 0


def test_the_rewarding_disc_is_rare_under_uniform_actions():
    """Disc area pi r^2 / 4 ~ 1.8% of the box at r = 0.15: rare, as the finetuning tests need."""
    env = ContextualBandit(seed=0)
    gen = torch.Generator().manual_seed(0)
    wins = 0
    for _ in range(2000):
        td = env.reset()
        td["action"] = torch.rand(2, generator=gen) * 2 - 1
        wins += int(env.step(td)["next", "success"].item())
    assert 10 <= wins <= 70


def test_config_ids_fix_the_context():
    a = ContextualBandit(configs=[5, 6], seed=0)
    b = ContextualBandit(configs=[5, 6], seed=0)
    for _ in range(4):
        ta, tb = a.reset(), b.reset()
        assert torch.equal(ta["observation"], tb["observation"]) and ta["config_id"].item() in (5, 6)
    assert ContextualBandit.context_of(5) == ContextualBandit.context_of(5) != ContextualBandit.context_of(6)
