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

from postbc.data import chunk_transitions, offline_to_online_buffer
from postbc.modules import DiffusionPolicy
from postbc.modules.best_of_n import BestOfNActor, LossQEnsemble
from postbc.train import FinetuneSchedule
from postbc.train.finetune_best_of_n import finetune_best_of_n
from tests.test_dppo import bandit_eval_env, bandit_train_env, weak_bandit_demos, weak_bandit_policy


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


def _bon_run(tmp_path, *, init_seed, total_steps, stop_after=None, checkpoint=True):
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    q, v = _critics(init_seed)
    actor = BestOfNActor(policy, q, num_samples=4)
    loss = IQLLoss(policy, q, v, num_qvalue_nets=1, expectile=0.7)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=16)
    torch.manual_seed(1234)
    out = finetune_best_of_n(
        bandit_train_env(), actor, loss, FinetuneSchedule(total_steps=total_steps, progress=False,
                                                          stop_after=stop_after, checkpoint_every=1,
                                                          checkpoint=tmp_path / "bon.pt" if checkpoint else None),
        frames_per_batch=32, replay_buffer=rb, utd_ratio=0.5, gamma=0.9,
    )  # fmt: skip
    return out, q, v, rb


def test_critic_training_updates_the_actors_qvalue_and_resume_is_bit_exact(tmp_path):
    q0, _ = _critics(0)
    full, q_full, v_full, rb_full = _bon_run(tmp_path / "a", init_seed=0, total_steps=64, checkpoint=False)
    assert full["updates"] == 32 and len(rb_full) == 64
    assert any(not torch.equal(a, b) for a, b in zip(q0.state_dict().values(), q_full.state_dict().values()))
    part, *_ = _bon_run(tmp_path / "b", init_seed=0, total_steps=64, stop_after=40)
    assert part["stopped"] and part["iterations"] == 2 and part["updates"] == 16  # the 2nd batch is pending
    resumed, q_res, v_res, rb_res = _bon_run(tmp_path / "b", init_seed=99, total_steps=64)
    assert resumed["resumed_from"] == 64 and len(rb_res) == 64
    for a, b in zip(list(q_full.state_dict().values()) + list(v_full.state_dict().values()),
                    list(q_res.state_dict().values()) + list(v_res.state_dict().values())):  # fmt: skip
        assert torch.equal(a, b)
    assert resumed["history"][-1] == full["history"][-1]


def test_loop_rejects_a_critic_the_loss_does_not_train():
    policy = small_policy()
    q, v = _critics()
    loss = IQLLoss(policy, q, v, num_qvalue_nets=2)
    with pytest.warns(UserWarning, match="template"), pytest.raises(ValueError, match="trains 2 Q heads"):
        finetune_best_of_n(bandit_train_env(), BestOfNActor(policy, q, num_samples=2), loss,
                           FinetuneSchedule(total_steps=1))  # fmt: skip
    other = IQLLoss(policy, *_critics(1), num_qvalue_nets=2)
    with pytest.raises(ValueError, match="another loss"):
        finetune_best_of_n(bandit_train_env(), BestOfNActor(policy, LossQEnsemble(other), num_samples=2), loss,
                           FinetuneSchedule(total_steps=1))  # fmt: skip
    q_other, _ = _critics(2)
    single = IQLLoss(policy, q, v, num_qvalue_nets=1)
    with pytest.raises(ValueError, match="not the ones the loss trains"):
        finetune_best_of_n(bandit_train_env(), BestOfNActor(policy, q_other, num_samples=2), single,
                           FinetuneSchedule(total_steps=1))  # fmt: skip


def test_loss_q_ensemble_scores_with_the_losss_own_heads():
    policy = small_policy()
    q, v = _critics()
    loss = IQLLoss(policy, q, v, num_qvalue_nets=3)
    td = TensorDict(observation=torch.randn(7, 2), action=torch.randn(7, 2), batch_size=[7])
    heads = []
    for k in range(3):
        with loss.qvalue_network_params[k].to_module(loss.qvalue_network):
            heads.append(loss.qvalue_network(td.clone())["state_action_value"])
    heads = torch.stack(heads)  # (K, B, 1)
    assert not torch.allclose(heads[0], heads[1])  # the loss re-draws each head
    torch.testing.assert_close(LossQEnsemble(loss).heads(td), heads)
    torch.testing.assert_close(LossQEnsemble(loss)(td.clone())["state_action_value"], heads.min(0).values)
    pessimistic = LossQEnsemble(loss, aggregate="mean_std", std_coef=2.0)(td.clone())["state_action_value"]
    torch.testing.assert_close(pessimistic, heads.mean(0) - 2.0 * heads.std(0))
    with torch.no_grad():  # a change to the loss's parameters is what the actor sees next
        loss.qvalue_network_params["module", "4", "bias"].add_(1.0)  # the output layer
    torch.testing.assert_close(LossQEnsemble(loss).heads(td), heads + 1.0)
    with pytest.raises(ValueError, match="aggregate"):
        LossQEnsemble(loss, aggregate="max")


def test_the_actor_takes_the_loss_and_warns_on_the_template_it_trains_nothing_of():
    import warnings

    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    q, v = _critics()
    loss = IQLLoss(policy, q, v, num_qvalue_nets=2)
    actor = BestOfNActor(policy, loss, num_samples=4)  # a loss: ranks with its own heads
    assert isinstance(actor.qvalue, LossQEnsemble) and actor.qvalue.loss is loss
    td = TensorDict(observation=torch.randn(3, 2), action=torch.randn(3, 2), batch_size=[3])
    expected = LossQEnsemble(loss).heads(td).min(0).values
    torch.testing.assert_close(actor.qvalue(td.clone())["state_action_value"], expected)
    with pytest.warns(UserWarning, match="num_qvalue_nets=1"):
        BestOfNActor(policy, q, num_samples=4)  # the template of the 2 heads
    obs = TensorDict(observation=torch.randn(3, 2), batch_size=[3])
    q_late, v_late = _critics(1)
    late = BestOfNActor(policy, q_late, num_samples=2)  # no loss holds it yet: nothing to say
    late_loss = IQLLoss(policy, q_late, v_late, num_qvalue_nets=2)  # ... until one is built from it
    with pytest.warns(UserWarning, match="template"):
        late(obs.clone())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        late(obs.clone())  # said once
        q_one, v_one = _critics(2)
        one = IQLLoss(policy, q_one, v_one, num_qvalue_nets=1)  # trains q_one's own parameters
        BestOfNActor(policy, q_one, num_samples=2)(obs.clone())
        q_back, v_back = _critics(3)
        two = IQLLoss(policy, q_back, v_back, num_qvalue_nets=2)
        with torch.no_grad():  # a trained head loaded back into the module
            TensorDict.from_module(q_back).copy_(two.qvalue_network_params[1].detach())
        BestOfNActor(policy, q_back, num_samples=2)
    assert late_loss is not None and one is not None


def test_demo_rows_keep_the_named_keys_and_mix_with_collected_batches():
    """chunk_transitions(keys=...) keeps what the critic reads: a demo buffer's 'index' no longer breaks the mix."""
    torch.manual_seed(0)
    n = 64
    steps = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=n)
    obs, action = torch.rand(n, 2) * 2 - 1, torch.rand(n, 2) * 2 - 1
    steps.extend(TensorDict({"observation": obs, "action": action, "episode": torch.arange(n),
                             ("next", "observation"): obs, ("next", "reward"): -torch.ones(n, 1),
                             ("next", "done"): torch.ones(n, 1, dtype=torch.bool),
                             ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, batch_size=[n]))  # fmt: skip
    demos = steps[:]  # read back from a TensorDict buffer: an "index" column
    assert "index" in demos.keys()
    critic_keys = ["observation", ("next", "observation"), ("next", "done"), ("next", "terminated")]
    rows = chunk_transitions(demos, 1, gamma=0.9, keys=critic_keys)
    kept = {"observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
            ("next", "terminated"), ("next", "executed_steps")}  # fmt: skip
    assert set(rows.keys(True, True)) == kept
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    actor = BestOfNActor(policy, distance_q(torch.zeros(2)), num_samples=2)
    collector = Collector(bandit_train_env(), actor, frames_per_batch=16, total_frames=16,
                          auto_register_policy_transforms=False)  # fmt: skip
    batch = next(iter(collector))
    collector.shutdown()
    rb = offline_to_online_buffer(rows, online_capacity=100, batch_size=8)
    rb.extend(batch)
    assert rb.sample().shape == (8,)
    every = offline_to_online_buffer(chunk_transitions(demos, 1, gamma=0.9), online_capacity=100, batch_size=8)
    with pytest.raises(KeyError, match="index"):  # every column kept: the collected batch has no "index"
        every.extend(batch)
    with pytest.raises(KeyError, match="nope"):
        chunk_transitions(demos, 1, keys=["observation", ("next", "nope")])


def _bandit_demo_transitions(n=512, seed=0):
    """The weak policy's own demos as chunk transitions of the one-step bandit, labelled by the env's reward."""
    demos = weak_bandit_demos(n, seed=seed)
    bandit = bandit_train_env().base_env
    obs, action = demos["observation"], demos["action"][:, 0]  # (n, D), (n, A)
    success = bandit.is_success(obs, action.clamp(-1, 1))  # (n, 1)
    reward = success.float() if bandit.reward_type == "success" else success.float() - 1.0
    steps = TensorDict({"observation": obs, "action": action, "episode": torch.arange(n),
                        ("next", "observation"): obs, ("next", "reward"): reward, ("next", "success"): success,
                        ("next", "done"): torch.ones(n, 1, dtype=torch.bool), ("next", "terminated"): success,
                        ("next", "truncated"): ~success}, batch_size=[n])  # fmt: skip
    critic_keys = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
                   ("next", "terminated"), ("next", "executed_steps")]  # fmt: skip
    return chunk_transitions(steps, 1, gamma=0.9).select(*critic_keys)


def test_demo_transitions_join_the_online_data_and_resume_is_bit_exact(tmp_path):
    def run(path, *, init_seed, stop_after=None):
        torch.manual_seed(0)
        policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
        loss = IQLLoss(policy, *_critics(init_seed), num_qvalue_nets=2, expectile=0.7)
        actor = BestOfNActor(policy, LossQEnsemble(loss), num_samples=4)
        rb = offline_to_online_buffer(_bandit_demo_transitions(), online_capacity=1000, batch_size=16)
        torch.manual_seed(1234)
        schedule = FinetuneSchedule(total_steps=64, progress=False, checkpoint=path, checkpoint_every=1,
                                    stop_after=stop_after)  # fmt: skip
        out = finetune_best_of_n(bandit_train_env(), actor, loss, schedule, frames_per_batch=32, replay_buffer=rb,
                                 utd_ratio=0.5, prefit_updates=8, gamma=0.9)  # fmt: skip
        return out, loss, rb

    full, loss_full, rb_full = run(None, init_seed=0)
    assert full["updates"] == 16 + 16 + 8 and len(rb_full.online_buffer) == 64
    assert set(rb_full.online_buffer[:1].keys(True, True)) == set(rb_full.offline_buffer[:1].keys(True, True))
    part, *_ = run(tmp_path / "bon.pt", init_seed=0, stop_after=40)
    assert part["stopped"]
    resumed, loss_res, rb_res = run(tmp_path / "bon.pt", init_seed=99)
    assert resumed["resumed_from"] == 64 and len(rb_res.online_buffer) == 64
    for a, b in zip(loss_full.state_dict().values(), loss_res.state_dict().values()):
        assert torch.equal(a, b)


@pytest.mark.learning
def test_best_of_n_improves_a_weak_pretrained_policy():
    """Measured (seed 1, 200 held-out episodes): pretrained 0.07 -> 0.815 after one base round of 512 chunks.

    The recipe's critic: 2 IQL heads ranked by their minimum, a quarter of every batch from the demos
    as chunk transitions. N = 16, expectile 0.7, Q/V 2x128, utd 2 (seed 2: 0.09 -> 0.715; one head
    without demos, seed 1: 0.095 -> 0.85). Tolerances: pretrained <= 0.2, Best-of-N >= 0.5.
    """
    policy = weak_bandit_policy()
    torch.manual_seed(1)
    loss = IQLLoss(policy, *_critics(1, width=128), num_qvalue_nets=2, expectile=0.7)
    actor = BestOfNActor(policy, LossQEnsemble(loss), num_samples=16)
    rb = offline_to_online_buffer(_bandit_demo_transitions(), online_capacity=2000, batch_size=256)
    out = finetune_best_of_n(
        bandit_train_env(), actor, loss, FinetuneSchedule(total_steps=512, eval_episodes=200, progress=False),
        frames_per_batch=512, replay_buffer=rb, utd_ratio=2.0, lr=1e-3, gamma=0.9, eval_env=bandit_eval_env(),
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
    finetune_best_of_n(bandit_train_env(), actor, loss, FinetuneSchedule(total_steps=8, progress=False),
                       frames_per_batch=8, buffer_size=100, batch_size=4, utd_ratio=0.0, gamma=0.9)  # fmt: skip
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


def test_budget_in_env_steps_and_evaluation_schedule():
    """Rounds of 16 one-step decisions until 80 env steps; points at 0, each crossing of 32, and the end."""
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1, num_inference_steps=2)
    loss = IQLLoss(policy, *_critics(0), num_qvalue_nets=2)
    actor = BestOfNActor(policy, LossQEnsemble(loss), num_samples=2)
    schedule = FinetuneSchedule(total_steps=80, eval_every=32, eval_episodes=4, progress=False)
    out = finetune_best_of_n(bandit_train_env(), actor, loss, schedule, frames_per_batch=16, buffer_size=200,
                             batch_size=8, utd_ratio=0.25, gamma=0.9, eval_env=bandit_eval_env())  # fmt: skip
    assert out["env_steps"] == 80 and out["iterations"] == 5
    assert [p["env_steps"] for p in out["curve"]] == [0, 32, 64, 80]
    assert [p["num_samples"] for p in out["curve"]] == [1, 2, 2, 2]
    assert all(len(p["successes"]) == 4 for p in out["curve"])
