"""Q-ranked Best-of-N: the actor, the IQL critic loop, exact resume and improvement on the bandit."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import IQLLoss

from postbc.modules import DiffusionPolicy
from postbc.modules.best_of_n import BestOfNActor
from postbc.train.finetune_best_of_n import finetune_best_of_n
from tests.test_dppo import bandit_eval_env, bandit_train_env, weak_bandit_policy


def distance_q(center: torch.Tensor) -> TensorDictModule:
    """Known critic ``Q(s, a) = -||a - c||`` on the flat executed chunk."""
    return TensorDictModule(
        lambda obs, a: -(a - center).norm(dim=-1, keepdim=True),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )


def small_policy(seed=0):
    torch.manual_seed(seed)
    return DiffusionPolicy(3, 2, horizon=4, width=16, num_blocks=1, num_inference_steps=4)


def test_known_q_argmax_chunk_is_executed():
    policy = small_policy()
    center = torch.tensor([0.3, -0.2, 0.1, 0.0])  # flat (h=2, A=2)
    actor = BestOfNActor(policy, distance_q(center), num_samples=16, action_steps=2)
    td = TensorDict(observation=torch.randn(6, 3), batch_size=[6])
    torch.manual_seed(7)
    chunks = policy.sample(td, 16)  # (N, B, H, A)
    torch.manual_seed(7)
    out = actor(td.clone())
    q = -(chunks[:, :, :2].flatten(-2) - center).norm(dim=-1)  # (N, B)
    best = q.argmax(0)
    expected = chunks[best, torch.arange(6)]  # (B, H, A)
    assert torch.equal(out["action_chunk"], expected)
    assert torch.equal(out["action"], expected[:, :2].flatten(-2))
    torch.testing.assert_close(out["bon_q"].squeeze(-1), q.max(0).values)
    # more samples can only get closer to the centre
    assert (q.max(0).values >= q[0]).all()


def test_one_sample_is_exactly_the_base_policy():
    policy = small_policy()
    actor = BestOfNActor(policy, distance_q(torch.zeros(8)), num_samples=1)
    td = TensorDict(observation=torch.randn(5, 3), batch_size=[5])
    torch.manual_seed(3)
    base = policy(td.clone())["action"]
    torch.manual_seed(3)
    out = actor(td.clone())
    assert torch.equal(out["action_chunk"], base)
    assert torch.equal(out["action"], base.flatten(-2))
    # unbatched input (what a collector passes)
    torch.manual_seed(4)
    base = policy(td[0].clone())["action"]
    torch.manual_seed(4)
    assert torch.equal(actor(td[0].clone())["action_chunk"], base)


def test_actor_errors():
    policy = small_policy()
    q = distance_q(torch.zeros(8))
    with pytest.raises(ValueError, match="num_samples"):
        BestOfNActor(policy, q, num_samples=0)
    with pytest.raises(ValueError, match="action_steps"):
        BestOfNActor(policy, q, num_samples=2, action_steps=5)
    bad_q = TensorDictModule(lambda o, a: a, in_keys=["observation", "action"], out_keys=["state_action_value"])
    with pytest.raises(ValueError, match="state_action_value"):
        BestOfNActor(policy, bad_q, num_samples=2)(TensorDict(observation=torch.randn(2, 3), batch_size=[2]))
    with pytest.raises(KeyError, match="observation"):
        BestOfNActor(policy, q, num_samples=2)(TensorDict(obs=torch.randn(2, 3), batch_size=[2]))


def _critics(seed=0, width=32):
    torch.manual_seed(seed)
    q = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[width, width]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[width, width]), in_keys=["observation"])
    return q, v


def _bon_run(tmp_path, *, init_seed, num_rounds, stop_after=None, checkpoint=True):
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    q, v = _critics(init_seed)
    actor = BestOfNActor(policy, q, num_samples=4)
    loss = IQLLoss(policy, q, v, num_qvalue_nets=1, expectile=0.7)
    collector = Collector(
        bandit_train_env(), actor, frames_per_batch=32, total_frames=-1, auto_register_policy_transforms=False
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=16)
    torch.manual_seed(1234)
    out = finetune_best_of_n(
        actor, loss, collector, rb, num_rounds=num_rounds, utd_ratio=0.5, gamma=0.9, progress=False,
        checkpoint=tmp_path / "bon.pt" if checkpoint else None, stop_after=stop_after,
    )  # fmt: skip
    return out, q, v, rb


def test_critic_training_updates_the_actors_qvalue_and_resume_is_bit_exact(tmp_path):
    q0, _ = _critics(0)
    full, q_full, v_full, rb_full = _bon_run(tmp_path / "a", init_seed=0, num_rounds=2, checkpoint=False)
    assert full["updates"] == 32 and len(rb_full) == 64
    assert any(not torch.equal(a, b) for a, b in zip(q0.state_dict().values(), q_full.state_dict().values()))
    part, *_ = _bon_run(tmp_path / "b", init_seed=0, num_rounds=2, stop_after=1)
    assert part["stopped"] and part["rounds"] == 1
    resumed, q_res, v_res, rb_res = _bon_run(tmp_path / "b", init_seed=99, num_rounds=2)
    assert resumed["resumed_from"] == 1 and len(rb_res) == 64
    for a, b in zip(list(q_full.state_dict().values()) + list(v_full.state_dict().values()),
                    list(q_res.state_dict().values()) + list(v_res.state_dict().values())):  # fmt: skip
        assert torch.equal(a, b)
    assert resumed["history"][-1] == full["history"][-1]


def test_loop_rejects_a_stacked_critic():
    policy = small_policy()
    q, v = _critics()
    actor = BestOfNActor(policy, q, num_samples=2)
    loss = IQLLoss(policy, q, v, num_qvalue_nets=2)
    with pytest.raises(ValueError, match="num_qvalue_nets=1"):
        finetune_best_of_n(actor, loss, None, None, num_rounds=1, progress=False)


def test_best_of_n_improves_a_weak_pretrained_policy():
    """Measured (seed 1, 200 held-out episodes): pretrained 0.095 -> 0.85 after one base round of 512 chunks.

    N = 16, IQL expectile 0.7, Q/V 2x128, utd 2. Tolerances: pretrained <= 0.2, Best-of-N >= 0.5.
    """
    policy = weak_bandit_policy()
    q, v = _critics(1, width=128)
    actor = BestOfNActor(policy, q, num_samples=16)
    loss = IQLLoss(policy, q, v, num_qvalue_nets=1, expectile=0.7)
    collector = Collector(
        bandit_train_env(), actor, frames_per_batch=512, total_frames=-1, auto_register_policy_transforms=False
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(2000), batch_size=256)
    out = finetune_best_of_n(
        actor, loss, collector, rb, num_rounds=1, utd_ratio=2.0, lr=1e-3, gamma=0.9,
        eval_env=bandit_eval_env(), eval_episodes=200, progress=False,
    )  # fmt: skip
    curve = out["curve"]
    assert [(p["env_steps"], p["num_samples"]) for p in curve] == [(0, 1), (512, 16)]
    assert curve[0]["success_rate"] <= 0.2, curve
    assert curve[-1]["success_rate"] >= 0.5, curve
    assert actor.num_samples == 16


def test_loop_discounts_a_chunk_by_gamma_to_its_executed_steps():
    """The loop's TD(0) target bootstraps ``V(s')`` by ``gamma ** executed_steps`` (h steps of a chunk), not gamma."""
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    q, v = _critics(0)
    loss = IQLLoss(policy, q, v, num_qvalue_nets=1)
    actor = BestOfNActor(policy, q, num_samples=2)
    collector = Collector(bandit_train_env(), actor, frames_per_batch=8, total_frames=-1,
                          auto_register_policy_transforms=False)  # fmt: skip
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
    finetune_best_of_n(actor, loss, collector, rb, num_rounds=1, utd_ratio=0.0, gamma=0.9, progress=False)
    with torch.no_grad():
        head = v.module[-1]
        head.weight.zero_()
        head.bias.fill_(-10.0)  # V(s') = -10 everywhere
    td = TensorDict({"observation": torch.zeros(2, 2), "action": torch.zeros(2, 2),
                     "next": {"observation": torch.zeros(2, 2), "reward": torch.zeros(2, 1),
                              "done": torch.zeros(2, 1, dtype=torch.bool),
                              "terminated": torch.zeros(2, 1, dtype=torch.bool),
                              "executed_steps": torch.tensor([[1], [3]])}}, batch_size=[2])  # fmt: skip
    target = loss.value_estimator.value_estimate(td).squeeze(-1)  # (2,)
    assert torch.allclose(target, torch.tensor([0.9 * -10.0, 0.9**3 * -10.0]), atol=1e-5), target
