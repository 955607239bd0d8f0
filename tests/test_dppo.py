"""DPPO: the chain actor, DPPOLoss (per-step ratios), the finetuning loop and its exact resume."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import ClipPPOLoss

from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.losses import DiffusionLoss
from postbc.losses.dppo import DPPOLoss, clip_epsilon_schedule
from postbc.modules import DiffusionPolicy
from postbc.modules.dppo import ChainDistribution, DiffusionChainActor
from postbc.train import FinetuneSchedule, pretrain
from postbc.train.finetune_dppo import finetune_dppo
from postbc.transforms.execute_chunk import ExecuteChunk

BANDIT_RADIUS = 0.15


# ------------------------------------------------------------------ shared helpers (also used by test_best_of_n)
def weak_bandit_demos(n: int = 2000, good_fraction: float = 0.15, seed: int = 0) -> TensorDict:
    """Contextual-bandit demos: ``good_fraction`` inside the rewarding disc, the rest in a wrong mode at -target."""
    g = torch.Generator().manual_seed(seed)
    env = ContextualBandit(radius=BANDIT_RADIUS)
    theta = torch.rand(n, generator=g) * 2 * math.pi
    obs = torch.stack([theta.cos(), theta.sin()], -1)  # (n, 2)
    target = env.target(obs)  # (n, 2)
    good = torch.rand(n, generator=g) < good_fraction
    r = 0.7 * BANDIT_RADIUS * torch.rand(n, generator=g).sqrt()
    phi = torch.rand(n, generator=g) * 2 * math.pi
    in_disc = target + torch.stack([r * phi.cos(), r * phi.sin()], -1)  # (n, 2)
    wrong = -target + 0.05 * torch.randn(n, 2, generator=g)  # (n, 2)
    action = torch.where(good.unsqueeze(-1), in_disc, wrong).clamp(-1, 1)
    return TensorDict(
        observation=obs,
        action=action.unsqueeze(1),  # (n, H=1, A=2)
        action_is_pad=torch.zeros(n, 1, dtype=torch.bool),
        batch_size=[n],
    )


@functools.lru_cache(maxsize=1)
def _weak_policy_state() -> dict:
    torch.manual_seed(0)
    demos = weak_bandit_demos()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(demos.shape[0]), batch_size=256)
    buffer.extend(demos)
    policy = DiffusionPolicy(2, 2, horizon=1, width=64, num_blocks=2, num_inference_steps=8)
    pretrain(DiffusionLoss(policy), buffer, steps=1000, lr=3e-3, ema=False, progress=False)
    return {k: v.clone() for k, v in policy.state_dict().items()}


def weak_bandit_policy() -> DiffusionPolicy:
    """A tiny diffusion policy pretrained (1000 steps, cached per session) on :func:`weak_bandit_demos`."""
    policy = DiffusionPolicy(2, 2, horizon=1, width=64, num_blocks=2, num_inference_steps=8)
    policy.load_state_dict(_weak_policy_state())
    return policy


def bandit_train_env(seed: int = 0):
    env = ContextualBandit(radius=BANDIT_RADIUS, max_steps=1, configs=range(1000, 2000), seed=seed)
    return TransformedEnv(env, ExecuteChunk(1, gamma=0.9))


def bandit_eval_env():
    return ContextualBandit(radius=BANDIT_RADIUS, max_steps=1, configs=range(5000, 5200), seed=123)


class RecordingLogger:
    """Stands in for a TorchRL logger: records ``log_scalar`` calls."""

    def __init__(self):
        self.scalars: list[tuple[str, float, int]] = []

    def log_scalar(self, name, value, step=None):
        self.scalars.append((name, float(value), step))


def small_actor(finetune_steps=2, *, seed=0, per_step=True, **kwargs):
    torch.manual_seed(seed)
    policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=4)
    return DiffusionChainActor(policy, finetune_steps=finetune_steps, action_steps=3, per_step=per_step, **kwargs)


def value_net(obs_dim=3):
    return ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[16]), in_keys=["observation"])


def rollout_batch(actor, n=32, seed=1):
    torch.manual_seed(seed)
    td = actor(TensorDict(observation=torch.randn(n, 3), batch_size=[n]))
    td["advantage"] = torch.randn(n, 1)
    td["value_target"] = torch.randn(n, 1)
    return td


# ------------------------------------------------------------------ the actor
@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_actor_keys_shapes_and_stored_log_prob(sampler):
    actor = small_actor(3, sampler=sampler, num_steps=5 if sampler == "ddpm" else None)
    td = actor(TensorDict(observation=torch.randn(7, 3), batch_size=[7]))
    assert td["action"].shape == (7, 3 * 2)  # flat executed chunk (h=3 of H=4)
    assert td["chain"].shape == (7, 4, 4, 2)  # K'+1 states
    assert td["action_log_prob"].shape == (7, 3)
    assert not td["action_log_prob"].requires_grad
    torch.testing.assert_close(td["action"], td["action_chunk"][:, :3].flatten(-2), rtol=0, atol=0)
    assert (td["action_chunk"].abs() <= 1).all()
    lp = actor.get_dist(td).log_prob(td["chain"])
    assert (lp - td["action_log_prob"]).abs().max() < 1e-6
    assert (lp >= -5).all() and (lp <= 2).all()


def test_chain_distribution_entropy_is_that_of_its_gaussians():
    """What TorchRL's PPO entropy bonus reads: closed form, -E[log_prob] of the chain's own samples."""
    from torchrl.modules.distributions.utils import has_analytic_entropy

    torch.manual_seed(0)
    means, stds, start = torch.randn(5, 3, 4, 2), 0.1 + 0.9 * torch.rand(5, 3, 4, 2), torch.randn(5, 4, 2)
    dist = ChainDistribution(means, stds, action_steps=3, log_prob_clamp=(-math.inf, math.inf), start=start)
    assert dist.has_rsample is False and has_analytic_entropy(dist)
    known = torch.distributions.Normal(means[..., :3, :], stds[..., :3, :]).entropy().mean((-2, -1))  # (B, K')
    torch.testing.assert_close(dist.entropy(), known)
    chains = dist.sample((4000,))  # (S, B, K'+1, H, A)
    assert chains.shape == (4000, 5, 4, 4, 2) and torch.equal(chains[:, :, 0], start.expand(4000, 5, 4, 2))
    torch.testing.assert_close(-dist.log_prob(chains).mean(0), known, atol=0.03, rtol=0)  # Monte Carlo
    mean = ChainDistribution(means, stds, action_steps=3, per_step=False)
    torch.testing.assert_close(mean.entropy(), known.mean(-1))  # [B]: on the scale of its log_prob
    torch.testing.assert_close(dist.deterministic_sample[..., 1:, :, :], means)


def test_log_prob_counts_only_executed_actions():
    actor = small_actor(2)
    td = actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
    chain = td["chain"].clone()
    chain[..., 3:, :] += 10.0  # the unexecuted 4th action of every state
    torch.testing.assert_close(actor.get_dist(td).log_prob(chain), td["action_log_prob"])
    chain[..., 0, :] += 1.0
    assert not torch.allclose(actor.get_dist(td).log_prob(chain), td["action_log_prob"])


def test_deterministic_chain_equals_policy_ddim_decode_at_init():
    """Before any update the copy equals the original: deterministic DDIM (eta 0) = policy.decode."""
    actor = small_actor(2)
    obs = torch.randn(4, 3)
    torch.manual_seed(5)
    noise = torch.randn(4, 4, 2)
    torch.manual_seed(5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chunk = actor(TensorDict(observation=obs, batch_size=[4]))["action_chunk"]
    torch.testing.assert_close(chunk, actor.policy.decode(obs, noise), rtol=0, atol=1e-6)
    assert actor.chunk_policy()(TensorDict(observation=obs, batch_size=[4]))["action"].shape == (4, 4, 2)


def test_actor_state_dict_is_complete_and_original_frozen():
    actor = small_actor(2)
    names = set(actor.state_dict())
    assert any(n.startswith("policy.backbone.") for n in names)
    assert any(n.startswith("finetuned.") for n in names)
    assert any(n.startswith("policy.normalizer.") for n in names)
    assert not any(p.requires_grad for p in actor.policy.parameters())
    assert all(p.requires_grad for p in actor.finetuned.parameters())
    caller = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=4)
    DiffusionChainActor(caller, finetune_steps=2)
    assert all(p.requires_grad for p in caller.parameters())  # the caller's policy is not frozen


def test_actor_errors():
    policy = DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=4)
    with pytest.raises(ValueError, match="finetune_steps"):
        DiffusionChainActor(policy, finetune_steps=5)
    with pytest.raises(ValueError, match="action_steps"):
        DiffusionChainActor(policy, finetune_steps=2, action_steps=5)
    with pytest.raises(ValueError, match="sampler"):
        DiffusionChainActor(policy, finetune_steps=2, sampler="euler")
    with pytest.raises(TypeError, match="DiffusionPolicy"):
        DiffusionChainActor(torch.nn.Linear(2, 2), finetune_steps=1)
    actor = DiffusionChainActor(policy, finetune_steps=2)
    with pytest.raises(KeyError, match="observation"):
        actor(TensorDict(obs=torch.randn(2, 3), batch_size=[2]))
    td = actor(TensorDict(observation=torch.randn(2, 3), batch_size=[2]))
    td["chain"] = td["chain"][:, :2]
    with pytest.raises(ValueError, match="chain"):
        actor.get_dist(td)


# ------------------------------------------------------------------ the loss
def test_first_epoch_per_step_ratios_are_one():
    actor = small_actor(3)
    loss = DPPOLoss(actor, value_net())
    out = loss(rollout_batch(actor, n=64))
    assert out["ratio_per_step"].shape == (3,)
    assert (out["ratio_per_step"] - 1).abs().max() < 1e-6
    assert abs(float(out["max_ratio"]) - 1) < 1e-6 and float(out["clip_fraction"]) == 0.0


def test_only_the_finetuned_copy_gets_gradients():
    actor = small_actor(2)  # K' = 2 of K = 4
    critic = value_net()
    loss = DPPOLoss(actor, critic)
    out = loss(rollout_batch(actor))
    (out["loss_objective"] + out["loss_critic"]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.finetuned.parameters() if p.ndim > 1)
    assert all(p.grad is None for p in actor.policy.parameters())
    assert all(p.grad is not None for p in critic.parameters())
    # the critic loss does not reach the actor and the objective does not reach the critic
    actor.finetuned.zero_grad(set_to_none=True)
    loss(rollout_batch(actor))["loss_critic"].backward()
    assert all(p.grad is None for p in actor.finetuned.parameters())


def test_advantage_weights_and_clip_schedule():
    actor = small_actor(4, num_steps=4)
    loss = DPPOLoss(actor, value_net(), gamma_denoise=0.5, clip_epsilon=(1e-3, 1e-2))
    torch.testing.assert_close(loss.denoise_weight.squeeze(-1), torch.tensor([0.125, 0.25, 0.5, 1.0]))
    eps = loss.step_clip_epsilon.squeeze(-1)
    assert eps[0] == pytest.approx(1e-3) and eps[-1] == pytest.approx(1e-2) and (eps.diff() > 0).all()
    assert clip_epsilon_schedule(1).tolist() == [pytest.approx(1e-2)]
    # a shifted log-prob of the noisiest step is clipped at its (tight) bound, the last step's at a wider one
    td = rollout_batch(actor)
    td["advantage"] = torch.ones(32, 1)
    td["action_log_prob"] = td["action_log_prob"] - 0.005  # ratio exp(0.005) ~ 1.005 at every step
    out = loss(td)
    assert 0.2 < float(out["clip_fraction"]) < 0.8  # clipped at steps with eps < 0.005 only


def test_gae_discounts_by_gamma_power_executed_steps():
    actor = small_actor(2)
    critic = value_net()
    loss = DPPOLoss(actor, critic)
    loss.make_value_estimator(gamma=0.9, lmbda=1.0)
    obs = torch.randn(2, 3)
    nxt = torch.randn(2, 3)
    td = TensorDict(
        {
            "observation": obs,
            "next": {
                "observation": nxt,
                "reward": torch.tensor([[1.0], [2.0]]),
                "done": torch.tensor([[False], [True]]),
                "terminated": torch.tensor([[False], [False]]),
                "executed_steps": torch.tensor([[4], [2]]),
            },
        },
        batch_size=[2],
    )
    with torch.no_grad():
        loss.value_estimator(td)
        v, v_next = (
            critic(TensorDict(observation=obs))["state_value"],
            critic(TensorDict(observation=nxt))["state_value"],
        )
    delta = torch.tensor([[1.0], [2.0]]) + torch.tensor([[0.9**4], [0.9**2]]) * v_next - v
    expected = delta.clone()
    expected[0] += 0.9**4 * delta[1]  # lambda = 1, not done after step 0
    torch.testing.assert_close(td["advantage"], expected)


def test_stock_clip_ppo_loss_runs_on_the_mean_log_prob_actor():
    actor = small_actor(3, per_step=False)
    stock = ClipPPOLoss(actor, value_net(), entropy_bonus=False)
    assert stock.tensor_keys.action == "chain" and stock.tensor_keys.sample_log_prob == "action_log_prob"
    td = rollout_batch(actor)
    assert td["action_log_prob"].shape == (32,)
    out = stock(td)
    assert abs(float(out["max_ratio"]) - 1) < 1e-6
    (out["loss_objective"] + out["loss_critic"]).backward()
    assert all(p.grad is not None for p in actor.finetuned.parameters())
    assert all(p.grad is None for p in actor.policy.parameters())


def test_dppo_loss_reads_the_per_step_log_probs_whatever_the_actors_per_step():
    """A mean-log-prob actor (the default, for stock ClipPPOLoss) still gets DPPO's per-step ratios."""
    per_step, mean = small_actor(3, per_step=True), small_actor(3, per_step=False)  # same weights (same seed)
    batch = rollout_batch(per_step)
    assert batch["action_log_prob"].shape == batch["step_log_prob"].shape == (32, 3)
    torch.testing.assert_close(batch["action_log_prob"], batch["step_log_prob"])
    td = rollout_batch(mean)  # same draws: the same chain
    torch.testing.assert_close(td["chain"], batch["chain"])
    assert td["action_log_prob"].shape == (32,) and td["step_log_prob"].shape == (32, 3)
    with torch.no_grad():  # a step from the behaviour policy, so the ratios differ per step
        for actor in (per_step, mean):
            for p in actor.finetuned.parameters():
                p.add_(0.01 * torch.sin(torch.arange(p.numel(), dtype=p.dtype)).reshape(p.shape))
    torch.manual_seed(0)
    out_per_step = DPPOLoss(per_step, value_net(), clip_epsilon=(0.05, 0.2))(batch)
    torch.manual_seed(0)
    out_mean = DPPOLoss(mean, value_net(), clip_epsilon=(0.05, 0.2))(td)
    assert out_mean["ratio_per_step"].shape == (3,)
    for key in ("loss_objective", "loss_critic", "ratio_per_step", "clip_fraction"):
        torch.testing.assert_close(out_mean[key], out_per_step[key])


# ------------------------------------------------------------------ the loop
def _dppo_run(tmp_path, *, init_seed, total_steps, stop_after=None, checkpoint=True, logger=None):
    torch.manual_seed(init_seed)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=4)
    actor = DiffusionChainActor(policy, finetune_steps=2)
    loss = DPPOLoss(actor, value_net(obs_dim=2), clip_epsilon=(0.05, 0.2))
    torch.manual_seed(1234)
    schedule = FinetuneSchedule(total_steps=total_steps, progress=False, log_every=32, stop_after=stop_after,
                                checkpoint=tmp_path / "dppo.pt" if checkpoint else None, checkpoint_every=1)
    out = finetune_dppo(bandit_train_env(), loss, schedule, frames_per_batch=32, num_epochs=2, minibatch_size=16,
                        gamma=0.9, logger=logger)  # fmt: skip
    return out, actor


def test_resume_reproduces_the_next_update_bit_exactly(tmp_path):
    logger = RecordingLogger()
    full, actor_full = _dppo_run(tmp_path / "a", init_seed=0, total_steps=64, checkpoint=False, logger=logger)
    assert {"train/loss_objective", "train/loss_critic", "train/mean_ratio"} <= {name for name, _, _ in logger.scalars}
    assert [step for name, _, step in logger.scalars if name == "train/loss_objective"] == [32, 64]  # base-env steps
    part, _ = _dppo_run(tmp_path / "b", init_seed=0, total_steps=64, stop_after=40)
    assert part["stopped"] and part["iterations"] == 2  # the second batch is checkpointed, not yet trained on
    resumed, actor_resumed = _dppo_run(tmp_path / "b", init_seed=99, total_steps=64)  # fresh, differently initialized
    assert resumed["resumed_from"] == 64 and resumed["iterations"] == 2 and resumed["env_steps"] == full["env_steps"]
    for (name, a), b in zip(actor_full.state_dict().items(), actor_resumed.state_dict().values()):
        assert torch.equal(a, b), name
    assert resumed["history"][-1] == full["history"][-1]


def test_critic_warmup_batches_train_the_critic_only():
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=4)
    actor = DiffusionChainActor(policy, finetune_steps=2)
    critic = value_net(obs_dim=2)
    loss = DPPOLoss(actor, critic, clip_epsilon=(0.05, 0.2))
    actor0 = {k: v.clone() for k, v in actor.state_dict().items()}
    critic0 = {k: v.clone() for k, v in critic.state_dict().items()}
    out = finetune_dppo(bandit_train_env(), loss, FinetuneSchedule(total_steps=64, progress=False),
                        frames_per_batch=32, critic_warmup_batches=2, num_epochs=2, minibatch_size=16,
                        gamma=0.9)  # fmt: skip
    assert out["updates"] == 8 and out["env_steps"] == 64  # warm-up batches count their env steps and updates
    assert all(torch.equal(actor0[k], v) for k, v in actor.state_dict().items())
    assert any(not torch.equal(critic0[k], v) for k, v in critic.state_dict().items())
    finetune_dppo(bandit_train_env(), loss, FinetuneSchedule(total_steps=32, progress=False), frames_per_batch=32,
                  num_epochs=1, minibatch_size=16, gamma=0.9)  # fmt: skip
    assert any(not torch.equal(actor0[k], v) for k, v in actor.state_dict().items())  # after it, the actor learns


@pytest.mark.learning
def test_dppo_improves_a_weak_pretrained_policy():
    """Measured (seed 1, 200 held-out episodes): pretrained 0.09 -> 0.90 after 2048 env steps (8 batches of 256).

    DPPO's default clip range (1e-3 -> 1e-2) is sized for 10^6-10^7 env steps; in this 2k-step
    budget it reached 0.23, so the test uses (0.05, 0.2). Tolerances: pretrained <= 0.2, final >= 0.5.
    """
    policy = weak_bandit_policy()
    torch.manual_seed(1)
    actor = DiffusionChainActor(policy, finetune_steps=8)
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[64, 64]), in_keys=["observation"])
    loss = DPPOLoss(actor, critic, clip_epsilon=(0.05, 0.2))
    out = finetune_dppo(
        bandit_train_env(), loss, FinetuneSchedule(total_steps=2048, eval_every=2048, eval_episodes=200,
                                                   progress=False),
        frames_per_batch=256, num_epochs=5, minibatch_size=64, actor_lr=1e-3, critic_lr=1e-3, gamma=0.9,
        eval_env=bandit_eval_env(),
    )  # fmt: skip
    curve = out["curve"]
    assert [p["env_steps"] for p in curve] == [0, 2048]
    assert curve[0]["success_rate"] <= 0.2, curve
    assert curve[-1]["success_rate"] >= 0.5, curve
    # the finetuned deterministic chain is what evaluate() sees through chunk_policy
    again = evaluate(actor.chunk_policy(), bandit_eval_env(), 200, seed=0, progress=False)
    assert again["success_rate"] == pytest.approx(curve[-1]["success_rate"], abs=0.1)


def test_stock_ppo_loss_on_a_raw_policy_names_the_fix():
    """ClipPPOLoss(DiffusionPolicy, critic) fails at its first call with a message naming DiffusionChainActor."""
    from torchrl.objectives import ClipPPOLoss

    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    loss = ClipPPOLoss(policy, value_net(obs_dim=2))
    data = policy(TensorDict(observation=torch.randn(4, 2), batch_size=[4]))
    data["action_log_prob"] = torch.zeros(4)
    data["advantage"], data["value_target"] = torch.zeros(4, 1), torch.zeros(4, 1)
    with pytest.raises(NotImplementedError, match="DiffusionChainActor"):
        loss(data)
