"""postbc's policies in a TorchRL user's own code: stock rollouts, collectors, buffers and losses, no postbc loop.

Each use comes with its error-path twin: a raw policy on an env that steps one action, a critic that
the IQL loss never trains.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type
from torchrl.modules import MLP, AdditiveGaussianModule, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, IQLLoss, SoftUpdate
from torchrl.objectives.value import GAE

from postbc.envs import make_env
from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.modules import BestOfNActor, DiffusionChainActor, DiffusionPolicy, as_actor
from postbc.modules.best_of_n import LossQEnsemble
from postbc.transforms import ExecuteChunk, chunk_env

PUSH, OBS, ACT = "metaworld/push-v3", 39, 4
H, STEPS, CHUNKS = 4, 3, 5  # chunk length, actions executed per chunk, chunks per rollout
DETERMINISTIC = ExplorationType.DETERMINISTIC


def push_env():
    env = make_env(PUSH, seed=0, configs="eval")
    env.set_seed(0)
    return env


@pytest.fixture(scope="module")
def push_policy():
    torch.manual_seed(0)
    return DiffusionPolicy(OBS, ACT, horizon=H, width=16, num_blocks=1, num_inference_steps=2)


# ---------------------------------------------------------------------------- 1. a policy as an actor of the env
def test_rollout_and_collector_execute_what_evaluate_executes(push_policy):
    """The deterministic chain (noise 0) for the same env seed: one action per step, evaluate's actions."""
    with set_exploration_type(DETERMINISTIC):
        evaluated = evaluate(push_policy, push_env(), 1, seed=0, action_steps=STEPS, max_steps=CHUNKS,
                             progress=False, episode_info=lambda rollout: rollout["action"].clone())  # fmt: skip
    expected = evaluated["episode_info"][0].reshape(CHUNKS * STEPS, ACT)  # flat chunks [T, h*A] -> [T*h, A]

    env = push_env()
    actor = as_actor(push_policy, STEPS, env=env)
    with set_exploration_type(DETERMINISTIC):
        rollout = env.rollout(CHUNKS * STEPS, actor)
    assert rollout["action"].shape == (CHUNKS * STEPS, ACT) == (CHUNKS * STEPS, *env.action_spec.shape)
    torch.testing.assert_close(rollout["action"], expected, rtol=0, atol=1e-6)

    collector = Collector(push_env(), as_actor(push_policy, STEPS), frames_per_batch=CHUNKS * STEPS,
                          total_frames=CHUNKS * STEPS, exploration_type=DETERMINISTIC)  # fmt: skip
    batch = next(iter(collector))
    collector.shutdown()
    torch.testing.assert_close(batch["action"], expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(batch["observation"], rollout["observation"], rtol=0, atol=1e-6)


def test_the_actor_takes_torchrl_exploration_wrappers(push_policy):
    """TorchRL's exploration modules read the env's action spec [A]: the actor's action is what they expect."""
    env = push_env()
    noisy = TensorDictSequential(as_actor(push_policy, STEPS), AdditiveGaussianModule(env.action_spec, sigma_init=0.3))
    rollout = env.rollout(6, noisy)
    assert rollout["action"].shape == (6, ACT)
    assert all(env.action_spec.is_in(a) for a in rollout["action"])
    chunks = rollout["action_orig"]  # (T, H, A): the queued chunk the noise was added to
    assert not torch.equal(rollout["action"], torch.stack([chunks[t, t % STEPS] for t in range(6)]))


def test_a_raw_policy_on_an_env_of_one_action_names_as_actor(push_policy):
    env = push_env()
    with pytest.raises(ValueError, match=r"chunk of shape \(4, 4\).*as_actor"):
        env.rollout(3, push_policy)
    with pytest.raises(ValueError, match=r"chunk of shape \(4, 4\).*as_actor"):
        Collector(env, push_policy, frames_per_batch=4, total_frames=4)
    chunked = chunk_env(push_env(), STEPS)  # an env that executes 3 actions per step takes ChunkActor
    with pytest.raises(ValueError, match="ChunkActor"):
        chunked.rollout(2, push_policy)
    with pytest.raises(ValueError, match="ChunkActor"):
        as_actor(push_policy, STEPS, env=chunked)


# ---------------------------------------------------------------------------- 2. stock PPO on the DPPO chain
def bandit_chunk_env(seed=0):
    """A contextual bandit of 4 tries, 2 actions executed per env step (its action spec: [2 * 2])."""
    bandit = ContextualBandit(max_steps=4, configs=range(1000, 2000), seed=seed)
    return TransformedEnv(bandit, ExecuteChunk(2, gamma=0.9))


def test_stock_clip_ppo_loss_with_its_defaults_trains_the_chain():
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=2, width=32, num_blocks=1, num_inference_steps=4)
    actor = DiffusionChainActor(policy, finetune_steps=2)
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[32]), in_keys=["observation"])
    loss = ClipPPOLoss(actor, critic)  # default arguments: entropy bonus, critic, GAE
    advantage = GAE(gamma=0.9, lmbda=0.95, value_network=critic)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    frozen = {k: v.clone() for k, v in actor.policy.state_dict().items()}
    start = {k: v.clone() for k, v in actor.finetuned.state_dict().items()}
    collector = Collector(bandit_chunk_env(), actor, frames_per_batch=64, total_frames=128,
                          auto_register_policy_transforms=False)  # fmt: skip
    buffer = ReplayBuffer(storage=LazyTensorStorage(64), sampler=SamplerWithoutReplacement(), batch_size=16)
    ratios = []
    for batch in collector:  # [T]: one row per executed chunk
        with torch.no_grad():
            advantage(batch)
        buffer.extend(batch.reshape(-1))
        for _ in range(2):  # epochs
            for _ in range(64 // 16):
                out = loss(buffer.sample())
                assert all(v.numel() == 1 and bool(v.isfinite().all()) for v in out.values()), out
                (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
                optim.step()
                optim.zero_grad()
                ratios.append(float(out["max_ratio"]))
    collector.shutdown()
    assert ratios[0] == pytest.approx(1.0, abs=1e-5) and max(ratios) > 1.0  # updates move the chain off-policy
    assert all(torch.equal(frozen[k], v) for k, v in actor.policy.state_dict().items())  # the copy it finetunes
    assert any(not torch.equal(start[k], v) for k, v in actor.finetuned.state_dict().items())
    # the entropy it reports is the chain's Gaussians' (per executed element, mean over steps and batch)
    sample = buffer.sample()
    dist = actor.get_dist(sample)
    per_element = torch.distributions.Normal(dist.means, dist.stds).entropy()  # (B, K', H, A)
    torch.testing.assert_close(loss(sample)["entropy"], per_element.mean())


def test_stock_ppo_on_the_raw_policy_names_the_chain_actor():
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1, num_inference_steps=2)
    critic = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[16]), in_keys=["observation"])
    data = policy(TensorDict(observation=torch.randn(4, 2), batch_size=[4]))
    data["action_log_prob"] = torch.zeros(4)
    data["advantage"], data["value_target"] = torch.zeros(4, 1), torch.zeros(4, 1)
    with pytest.raises(NotImplementedError, match="DiffusionChainActor"):
        ClipPPOLoss(policy, critic)(data)


# ---------------------------------------------------------------------------- 3. Best-of-N under a stock IQL critic
def iql_pieces(env):
    """A stock TorchRL IQL setup on the chunk env's flat action [h*A]: Gaussian actor, Q template, V."""
    net = nn.Sequential(MLP(in_features=2, out_features=8, num_cells=[32]), NormalParamExtractor())
    iql_actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                                   distribution_class=TanhNormal, spec=env.action_spec)  # fmt: skip
    q = ValueOperator(MLP(in_features=2 + 4, out_features=1, num_cells=[32, 32]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[32, 32]), in_keys=["observation"])
    return iql_actor, q, v


def test_best_of_n_ranks_with_the_critic_a_stock_iql_loss_trains():
    torch.manual_seed(0)
    env = bandit_chunk_env()
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1, num_inference_steps=2)
    iql_actor, q, v = iql_pieces(env)
    loss = IQLLoss(iql_actor, q, v)  # default: 2 Q heads, drawn afresh from q's parameters
    loss.make_value_estimator(gamma=0.9)
    target = SoftUpdate(loss, tau=0.05)
    template = {k: t.clone() for k, t in q.state_dict().items()}
    heads = loss.qvalue_network_params.clone()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(256), batch_size=64)
    for batch in Collector(env, RandomPolicy(env.action_spec), frames_per_batch=256, total_frames=256,
                           auto_register_policy_transforms=False):  # fmt: skip
        buffer.extend(batch)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(100):
        out = loss(buffer.sample())
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_value"]).backward()
        optim.step()
        optim.zero_grad()
        target.step()
    assert all(torch.equal(template[k], t) for k, t in q.state_dict().items())  # the template never trains
    assert not torch.equal(heads["module", "0", "weight"], loss.qvalue_network_params["module", "0", "weight"])

    bon = BestOfNActor(policy, loss, num_samples=16)  # the loss: its trained heads rank the chunks
    assert isinstance(bon.qvalue, LossQEnsemble) and bon.qvalue.loss is loss
    obs = TensorDict(observation=torch.randn(8, 2), batch_size=[8])
    torch.manual_seed(3)
    candidates = policy.sample(obs, 16).flatten(-2)  # (N, B, h*A)
    torch.manual_seed(3)
    chosen = bon(obs.clone())
    scores = []
    for k in range(2):  # each trained head, by hand
        with loss.qvalue_network_params[k].to_module(loss.qvalue_network), torch.no_grad():
            td = TensorDict(observation=obs["observation"].expand(16, 8, 2), action=candidates, batch_size=[16, 8])
            scores.append(loss.qvalue_network(td)["state_action_value"].squeeze(-1))
    best = torch.stack(scores).min(0).values.argmax(0)  # (B,) argmax of the pessimistic score
    torch.testing.assert_close(chosen["action"], candidates[best, torch.arange(8)])

    # the error-path twin: the module the loss was built from holds the template's untrained weights
    with pytest.warns(UserWarning, match="template of a TorchRL loss's 'qvalue_network'"):
        untrained = BestOfNActor(policy, q, num_samples=16)
    torch.manual_seed(3)
    assert not torch.equal(untrained(obs.clone())["action"], chosen["action"])  # it would rank otherwise
