"""DSRL: the noise-action env, DSRL-NA's targets, the finetuning loop, exact resume, and that it learns."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.record.loggers import CSVLogger

from postbc.data import demo_buffer
from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.losses.diffusion import DiffusionLoss
from postbc.losses.dsrl import find_noise_to_action, make_dsrl_na, make_dsrl_sac
from postbc.losses.dsrl_na import DSRLNALoss
from postbc.modules.diffusion import DiffusionPolicy
from postbc.modules.flow import FlowPolicy
from postbc.modules.regression import RegressionPolicy
from postbc.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.finetune_dsrl import (
    DSRLFinetuner,
    DSRLUpdater,
    GaussianNoisePolicy,
    finetune_dsrl,
)
from postbc.train.pretrain import pretrain
from postbc.train.schedule import FinetuneSchedule
from postbc.transforms.execute_chunk import ExecuteChunk
from postbc.transforms.noise_to_action import NoiseToAction


def noise_env(policy, h, *, max_steps=4, radius=0.15, configs=None, seed=0, bound=1.5):
    env = TransformedEnv(
        ContextualBandit(max_steps=max_steps, radius=radius, configs=configs, seed=seed), ExecuteChunk(h)
    )
    env.append_transform(NoiseToAction(policy, noise_bound=bound))
    return env


# ------------------------------------------------------------------------------------ the env
@pytest.mark.parametrize("family", [DiffusionPolicy, FlowPolicy])
def test_noise_env_specs_and_same_noise_same_action(family):
    torch.manual_seed(0)
    policy = family(2, 2, horizon=3, width=16, num_blocks=1)
    env = noise_env(policy, 2, max_steps=5)
    check_env_specs(env)
    spec = env.action_spec
    assert isinstance(spec, Bounded) and spec.shape == (6,)
    assert torch.all(spec.space.low == -1.5) and torch.all(spec.space.high == 1.5)
    assert find_noise_to_action(env).action_steps == 2
    td = env.reset()
    td["action"] = torch.randn(6)
    a = env.step(td.clone())["next", "executed_chunk"]
    b = env.step(td.clone())["next", "executed_chunk"]
    assert torch.equal(a, b)  # same state + same noise -> bit-identical executed chunk
    ref = policy.decode(td["observation"], td["action"].reshape(3, 2))[:2].reshape(4)  # (h*A,)
    assert torch.equal(a, ref)


def test_rollout_executed_chunk_matches_decode_and_bounds():
    torch.manual_seed(1)
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    env = noise_env(policy, 2, max_steps=5)
    env.set_seed(0)
    # noise far outside the box: it is clipped to [-1.5, 1.5] before decoding
    wide = TensorDictModule(lambda obs: 4 * torch.randn(6), in_keys=["observation"], out_keys=["action"])
    td = env.rollout(20, wide, break_when_any_done=False)
    noise = td["action"].clamp(-1.5, 1.5)
    for i in range(td.shape[0]):
        ref = policy.decode(td["observation"][i], noise[i].reshape(3, 2))[:2].reshape(4)
        assert torch.equal(td["next", "executed_chunk"][i], ref)
    assert td["next", "executed_chunk"].abs().max() <= 1.0  # inside the base action box
    # a chunk cut short by the episode end still records its chunk
    assert (td["next", "executed_steps"] == 1).any() and (td["next", "executed_steps"] == 2).any()


def test_noise_to_action_outside_a_serial_env_decodes_all_envs_in_one_batch():
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    env = TransformedEnv(
        SerialEnv(3, lambda: TransformedEnv(ContextualBandit(max_steps=3), ExecuteChunk(2))), NoiseToAction(policy)
    )
    check_env_specs(env)
    assert env.action_spec.shape == (3, 6) and find_noise_to_action(env).action_steps == 2
    td = env.rollout(4, break_when_any_done=False)  # (3, 4)
    ref = policy.decode(td["observation"], td["action"].unflatten(-1, (3, 2)))[..., :2, :].flatten(-2)  # (3, 4, 4)
    torch.testing.assert_close(td["next", "executed_chunk"], ref, rtol=0, atol=1e-6)


def test_rejects_policies_without_noise_and_freezes_its_own_copy_of_the_policy():
    with pytest.raises(TypeError, match="supports_noise"):
        NoiseToAction(RegressionPolicy(2, 2, width=8, num_blocks=1))
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1).train()
    env = noise_env(policy, 2)
    env.train()
    frozen = find_noise_to_action(env).policy
    assert frozen is not policy and not frozen.training and not any(p.requires_grad for p in frozen.parameters())
    assert policy.training and all(p.requires_grad for p in policy.parameters()), "the caller's policy is untouched"
    for a, b in zip(policy.parameters(), frozen.parameters(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="action_steps"):
        NoiseToAction(policy, action_steps=3)


def test_noise_to_action_without_execute_chunk_refuses_to_run_one_action_per_step():
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
    env = TransformedEnv(ContextualBandit(max_steps=4), NoiseToAction(policy))
    with pytest.raises(RuntimeError, match="no ExecuteChunk"):
        env.rollout(2)
    one = TransformedEnv(ContextualBandit(max_steps=4), NoiseToAction(policy, action_steps=1))
    assert one.rollout(2)["next", "executed_chunk"].shape[-1] == 2  # said explicitly: one action per step


def test_stock_sac_loss_over_noise_to_action_trains_and_leaves_the_users_policy_as_it_was():
    """A TorchRL user's loop: stock ProbabilisticActor + SACLoss on the noise env, no postbc builder."""
    from tensordict.nn import NormalParamExtractor
    from torchrl.modules import MLP as TorchRLMLP
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import SACLoss

    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1).train()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    env = noise_env(policy, 2)
    spec = env.action_spec
    dim = spec.shape[-1]
    net = torch.nn.Sequential(TorchRLMLP(in_features=2, out_features=2 * dim, num_cells=[32]), NormalParamExtractor())
    actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               spec=spec, distribution_class=TanhNormal,
                               distribution_kwargs={"low": spec.space.low, "high": spec.space.high})  # fmt: skip
    q = ValueOperator(TorchRLMLP(in_features=2 + dim, out_features=1, num_cells=[32]),
                      in_keys=["observation", "action"])
    loss = SACLoss(actor, q, num_qvalue_nets=2)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    with torch.no_grad():
        batch = env.rollout(16, actor, break_when_any_done=False)
    for _ in range(3):
        out = loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        opt.step()
        opt.zero_grad()
    assert all(torch.isfinite(out[k]) for k in ("loss_actor", "loss_qvalue", "loss_alpha"))
    assert policy.training and all(p.requires_grad for p in policy.parameters())
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


# ------------------------------------------------------------------------------------ DSRL-NA
def _na_batch(B=6, h=2, gamma_steps=(1, 2, 3, 1, 2, 3)):
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": torch.randn(B, 2, generator=g),
            "action": torch.randn(B, 6, generator=g).clamp(-1.5, 1.5),
            "next": {
                "observation": torch.randn(B, 2, generator=g),
                "executed_chunk": torch.rand(B, 2 * h, generator=g) * 2 - 1,
                "reward": torch.tensor([[-1.0], [-2.0], [0.0], [-1.0], [-0.5], [-3.0]]),
                "terminated": torch.tensor([[False], [False], [False], [True], [False], [True]]),
                "executed_steps": torch.tensor(gamma_steps).reshape(B, 1),
            },
        },
        batch_size=[B],
    )


def test_na_td_target_discounts_the_bootstrap_by_gamma_h():
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    env = noise_env(policy, 2)
    _, _, _, loss = make_dsrl_na(env, hidden=8, num_layers=1, gamma=0.9)
    # make every target critic output the constant c: zero last-layer weights, bias c
    c = -5.0
    with torch.no_grad():
        last = loss.target_action_qvalue_network_params["module", "net", "3"]
        last["weight"].zero_()
        last["bias"].fill_(c)
    batch = _na_batch()
    y = loss.td_target(batch)
    r = batch["next", "reward"].squeeze(-1)
    steps = batch["next", "executed_steps"].squeeze(-1).float()
    not_term = (~batch["next", "terminated"].squeeze(-1)).float()
    expected = r + 0.9**steps * not_term * c
    torch.testing.assert_close(y, expected, rtol=0, atol=1e-6)
    # hand-checked rows: -1 + 0.9 * -5, -2 + 0.81 * -5, 0 + 0.729 * -5, terminated: -1
    torch.testing.assert_close(y[:4], torch.tensor([-5.5, -6.05, -3.645, -1.0]), rtol=0, atol=1e-5)


def test_na_losses_reach_only_their_parameters_and_keys():
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    env = noise_env(policy, 2)
    _, _, _, loss = make_dsrl_na(env, hidden=8, num_layers=1)
    batch = _na_batch()
    before = batch.clone()
    groups = {
        "loss_actor": "actor_network_params",
        "loss_qvalue_action": "action_qvalue_network_params",
        "loss_qvalue_noise": "noise_qvalue_network_params",
        "loss_alpha": "log_alpha",
    }
    for name, owner in groups.items():
        loss.zero_grad(set_to_none=True)
        loss(batch.clone())[name].backward()
        for pname, p in loss.named_parameters():
            has = p.grad is not None and p.grad.abs().sum() > 0
            assert has == pname.startswith(owner), (name, pname)
    out = loss(batch)
    assert {"loss_qvalue_action", "loss_qvalue_noise", "loss_actor", "loss_alpha", "alpha", "entropy"} <= set(
        out.keys()
    )
    for key in before.keys(True, True):
        assert torch.equal(before[key], batch[key])  # only "td_error" is added
    loss.set_keys(executed_chunk="chunk")
    with pytest.raises(KeyError, match="chunk"):
        loss(batch)
    with pytest.raises(ValueError, match="distill"):
        DSRLNALoss(
            loss.actor_network,
            loss.action_qvalue_network,
            loss.noise_qvalue_network,
            policy,
            action_steps=1,
            distill="max",
        )


def test_gaussian_warmup_policy_is_clipped_standard_normal():
    td = TensorDict(observation=torch.zeros(20000, 2), batch_size=[20000])
    w = GaussianNoisePolicy(3, noise_bound=1.5, generator=torch.Generator().manual_seed(0))(td)["action"]
    assert w.shape == (20000, 3) and w.abs().max() <= 1.5
    assert w.mean().abs() < 0.02 and 0.88 < w.std() < 0.93  # std of N(0,1) clipped at 1.5: 0.904
    assert 0.12 < (w.abs() == 1.5).float().mean() < 0.15  # P(|z| > 1.5) = 0.134


# ------------------------------------------------------------------------------------ exact resume
@pytest.mark.parametrize("kind", ["sac", "na"])
def test_checkpoint_reproduces_the_next_update_bit_exactly(tmp_path, kind):
    def build(seed):
        torch.manual_seed(0)  # the frozen pretrained policy is the same artifact (it is not in the checkpoint)
        policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
        torch.manual_seed(seed)
        env = noise_env(policy, 2)
        parts = (
            make_dsrl_sac(env, hidden=16, num_layers=1) if kind == "sac" else make_dsrl_na(env, hidden=16, num_layers=1)
        )
        actor, loss = parts[0], parts[-1]
        return env, actor, loss, DSRLFinetuner(env, actor, loss, batch_size=32, buffer_size=1000, lr=1e-3, seed=seed)

    env, actor, loss, finetuner = build(0)
    with torch.no_grad():
        finetuner.buffer.extend(env.rollout(64, actor, break_when_any_done=False))
    for _ in range(3):
        finetuner.updater.update(finetuner.buffer.sample())
    path = tmp_path / "dsrl.pt"
    save_checkpoint({"finetuner": finetuner.state_dict(), "rng": rng_state()}, path)
    finetuner.updater.update(finetuner.buffer.sample())
    expected = {k: v.clone() for k, v in loss.state_dict().items()}

    env2, actor2, loss2, finetuner2 = build(1)  # fresh objects, other weights
    ckpt = load_checkpoint(path)
    finetuner2.load_state_dict(ckpt["finetuner"])
    set_rng_state(ckpt["rng"])
    assert len(finetuner2.buffer) == len(finetuner.buffer) and finetuner2.updater.num_updates == 3
    finetuner2.updater.update(finetuner2.buffer.sample())
    got = loss2.state_dict()
    assert set(got) == set(expected)
    for k, v in expected.items():
        assert torch.equal(got[k], v), k
    # the actor the collector runs shares the loss's parameters
    td = TensorDict(observation=torch.zeros(2), batch_size=[])
    assert torch.equal(actor2(td.clone())["loc"], actor(td.clone())["loc"])


def test_finetune_loop_counts_steps_and_resumes(tmp_path):
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    make = lambda configs, seed: noise_env(policy, 2, max_steps=4, configs=configs, seed=seed)  # noqa: E731
    env, eval_env = make(None, 0), make(list(range(1000, 1010)), 1)
    actor, _, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
    path = tmp_path / "loop.pt"
    schedule = FinetuneSchedule(total_steps=64, eval_every=32, eval_episodes=2, eval_seed=12345, checkpoint=path,
                                progress=False)  # fmt: skip
    kwargs = dict(warmup_steps=16, utd_ratio=0.5, batch_size=16, frames_per_batch=4)
    logger = CSVLogger("dsrl", log_dir=str(tmp_path))
    first = finetune_dsrl(env, eval_env, actor, loss, schedule.replace(stop_after=32), logger=logger, **kwargs)
    assert (tmp_path / "dsrl" / "scalars" / "eval_success_rate.csv").exists() or any(
        "success_rate" in p.name for p in (tmp_path / "dsrl").rglob("*")
    )
    assert first["stopped"] and 32 <= first["env_steps"] < 40 and first["decisions"] < first["env_steps"]
    # warm-up steps' updates are paid when it ends; the batch (4 chunks of 2 steps) that reached stop_after is
    # checkpointed but not yet trained on
    assert first["updates"] == int(0.5 * (first["env_steps"] - 8))
    assert [c["env_steps"] for c in first["curve"]][0] == 0
    torch.manual_seed(123)
    actor2, _, loss2 = make_dsrl_sac(env, hidden=16, num_layers=1)
    second = finetune_dsrl(env, eval_env, actor2, loss2, schedule, **kwargs)
    assert second["resumed_from"] == first["env_steps"] and not second["stopped"]
    assert second["env_steps"] >= 64 and second["updates"] == int(0.5 * second["env_steps"])  # every batch paid
    steps = [c["env_steps"] for c in second["curve"]]
    assert steps[: len(first["curve"])] == [c["env_steps"] for c in first["curve"]] and steps[-1] == second["env_steps"]


def test_na_loop_mixes_demo_transitions_into_every_batch_and_resumes(tmp_path, monkeypatch):
    """``finetune_dsrl(demos=...)``: each update's batch holds ``demo_fraction`` demo rows (marked here by an
    observation no env state has), the checkpoint holds only the online part, and a resume continues."""
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
    env, eval_env = noise_env(policy, 2, max_steps=4), noise_env(policy, 2, max_steps=4, configs=[5, 6], seed=1)
    actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1)
    with torch.no_grad():
        demos = env.rollout(20, actor, break_when_any_done=False).select(*loss.in_keys)
    demos["observation"] = torch.full_like(demos["observation"], 7.0)  # (20, 2): the demo rows' mark
    seen = []
    update = DSRLUpdater.update
    monkeypatch.setattr(DSRLUpdater, "update", lambda self, batch, **kw: seen.append(
        (batch["observation"] == 7.0).all(-1).float().mean().item()) or update(self, batch, **kw))  # fmt: skip
    schedule = FinetuneSchedule(total_steps=48, eval_every=24, eval_episodes=2, eval_seed=12345,
                                checkpoint=tmp_path / "na.pt", progress=False)  # fmt: skip
    kwargs = dict(warmup_steps=8, utd_ratio=0.5, batch_size=16, frames_per_batch=2, demos=demos, demo_fraction=0.25)
    first = finetune_dsrl(env, eval_env, actor, loss, schedule.replace(stop_after=24), **kwargs)
    assert seen and all(f == 0.25 for f in seen), seen  # 4 of 16 rows from the demos in every batch
    saved = torch.load(tmp_path / "na.pt", weights_only=True)["finetuner"]["buffer"]["_storage"]
    assert int(saved["_len"]) == first["decisions"]  # the online part only; the demos are rebuilt
    second = finetune_dsrl(env, eval_env, actor, loss, schedule, **kwargs)
    assert second["resumed_from"] == first["env_steps"] and second["env_steps"] >= 48
    with pytest.raises(ValueError, match="demos need DSRLNALoss"):
        finetune_dsrl(env, eval_env, *make_dsrl_sac(env, hidden=8, num_layers=1)[::2], FinetuneSchedule(total_steps=8),
                      demos=demos)  # fmt: skip


# ------------------------------------------------------------------------------------ it learns
RADIUS = 0.25


def _bandit_demos(n=400, good_fraction=0.15, seed=0):
    """Demos whose actions are 85% in a wrong mode (the disc mirrored through the origin), 15% in the disc."""
    g = torch.Generator().manual_seed(seed)
    theta = torch.rand(n, generator=g) * 2 * math.pi
    obs = torch.stack([theta.cos(), theta.sin()], -1)  # (n, 2)
    target = ContextualBandit(radius=RADIUS).target(obs)
    good = torch.rand(n, generator=g) < good_fraction
    centre = torch.where(good[:, None], target, -target)
    r, phi = 0.5 * RADIUS * torch.rand(n, generator=g).sqrt(), torch.rand(n, generator=g) * 2 * math.pi
    action = centre + torch.stack([r * phi.cos(), r * phi.sin()], -1)  # (n, 2)
    return TensorDict(observation=obs, action=action, episode=torch.arange(n), batch_size=[n])


@pytest.fixture(scope="module")
def weak_policy():
    torch.manual_seed(0)  # one thread (the root conftest): float sums differ across thread counts
    policy = DiffusionPolicy(2, 2, horizon=1, width=64, num_blocks=1)
    buffer = demo_buffer(_bandit_demos(), batch_size=128, horizon=1, seed=0)
    pretrain(DiffusionLoss(policy), buffer, steps=1500, lr=1e-3, progress=False)
    return policy


EVAL_CONFIGS = list(range(10_000, 10_200))




@pytest.mark.parametrize(
    ("kind", "budget", "threshold"), [("sac", 600, 0.4), pytest.param("na", 800, 0.4, marks=pytest.mark.slow)]
)
@pytest.mark.learning
def test_dsrl_improves_a_weak_pretrained_policy(weak_policy, kind, budget, threshold):
    """1-step bandit, H = h = 1, disc radius 0.25; demos 85% in the mirrored (wrong) mode.

    Measured here (seeds fixed, 1 thread): pretrained 0.02-0.065 (varies with the eval noise draw);
    DSRL-SAC after 600 env steps (600 updates, the warm-up's 200 fitting the critic alone) 0.58-0.80
    over loop seeds 0-2 with the shared driver, whose pretrained point at step 0 shifts the random
    stream (0.46-0.515 before it; before the critic-only pre-fit and the zero-loc actor start:
    0.55-0.755 with 400 updates); DSRL-NA after 800 env steps 0.47-0.55 (before the driver). 200 eval
    episodes: binomial sd <= 0.035, so 0.4 leaves >= 5 sd (NA learns slower on this bandit, hence marked
    slow: `pytest -m slow`). Both
    also require +0.3 over the pretrained rate; a loop that does not learn stays at ~0.05.
    """
    torch.manual_seed(0)  # evaluate draws the policy's noise from the global RNG
    pretrained = evaluate(
        weak_policy, ContextualBandit(radius=RADIUS, configs=EVAL_CONFIGS, seed=1), 200, progress=False
    )
    torch.manual_seed(0)
    env = noise_env(weak_policy, 1, max_steps=1, radius=RADIUS, seed=0)
    eval_env = noise_env(weak_policy, 1, max_steps=1, radius=RADIUS, configs=EVAL_CONFIGS, seed=1)
    if kind == "sac":
        actor, _, loss = make_dsrl_sac(env, hidden=64, num_layers=2, gamma=0.0, target_entropy=0.0, alpha_init=0.1)
    else:
        actor, _, _, loss = make_dsrl_na(env, hidden=64, num_layers=2, gamma=0.0, alpha_init=0.1)
    out = finetune_dsrl(
        env,
        eval_env,
        actor,
        loss,
        FinetuneSchedule(total_steps=budget, eval_episodes=200, eval_seed=12345, progress=False),
        warmup_steps=200,
        utd_ratio=1.0,
        batch_size=128,
        frames_per_batch=16,
        lr=1e-3,
    )
    finetuned = out["final"]["success_rate"]
    print(f"DSRL-{kind}: pretrained {pretrained['success_rate']:.3f} -> finetuned {finetuned:.3f}")
    assert pretrained["success_rate"] <= 0.25, pretrained["success_rate"]
    assert finetuned >= threshold and finetuned >= pretrained["success_rate"] + 0.3, (
        pretrained["success_rate"],
        finetuned,
    )


# ------------------------------------------------------------------------------------ temperature defaults
def _first_update_targets(alpha_init, target_entropy=None, seed=0, *, truncated=(False, False),
                          bootstrap_truncated=True, target_q=0.0):
    """SAC targets at the first update for a chunk that ends in success and one that goes on.

    Sizes H = h = 4 on the bandit's 2-dim actions (an 8-dim noise box), sparse ``success - 1`` reward: the
    success chunk earns -3 (three failing steps, then success, terminated); the other -4 and goes
    on. Critics start at 0 (their last layer zeroed), so the targets differ only by reward, terminal
    flag and the entropy bonus ``alpha * E[-log pi(w'|s')]`` of the fresh actor.
    """
    torch.manual_seed(seed)
    policy = DiffusionPolicy(2, 2, horizon=4, width=16, num_blocks=1)  # the bandit's 2-dim actions, h = H = 4
    base = ContextualBandit(max_steps=8, seed=0)
    env = TransformedEnv(base, ExecuteChunk(4, gamma=0.9975))
    env.append_transform(NoiseToAction(policy))
    _, qvalue, loss = make_dsrl_sac(env, hidden=32, num_layers=2, gamma=0.9975, alpha_init=alpha_init,
                                    target_entropy=target_entropy, bootstrap_truncated=bootstrap_truncated)  # fmt: skip
    with torch.no_grad():
        params = loss.target_qvalue_network_params.flatten_keys()
        for p in params.values():
            p.zero_()
        last_bias = max((k for k in params.keys() if k.endswith("bias")), key=lambda k: int(k.split(".")[-2]))
        params[last_bias].fill_(target_q)  # every target critic outputs target_q
    batch = env.rollout(2, break_when_any_done=False)  # two decisions; rewards and flags set by hand below
    batch["next", "reward"] = torch.tensor([[-3.0], [-4.0]])
    batch["next", "terminated"] = torch.tensor([[True], [False]])
    batch["next", "truncated"] = torch.tensor(truncated).reshape(2, 1)  # (2, 1)
    batch["next", "done"] = batch["next", "terminated"] | batch["next", "truncated"]
    y = loss._compute_target_v2(batch)  # (2,) the TD(0) targets SACLoss regresses Q onto
    return y[0].item(), y[1].item()


def test_success_ending_chunk_is_worth_more_from_the_first_update():
    """Default temperature (alpha_init 0.02, DSRL's target entropy): success > going on, for every seed.

    The old defaults (alpha_init 1, target "auto") give the going-on chunk a target of about
    -4 + 0.99 * 1 * 6.8 = +2.8 on this 8-dim box (about +12 on Meta-World's 16): the critic would learn
    that success is bad (measured on push-v3 before the fix). The test asserts that inversion too, so it
    fails if the entropy sign flips.
    """
    for seed in range(5):
        success, going_on = _first_update_targets(alpha_init=0.02, seed=seed)
        assert success == pytest.approx(-3.0)  # terminal: no bootstrap, no entropy bonus
        assert going_on < success - 0.5, (seed, success, going_on)  # -4 + 0.99 * 0.02 * E[-log pi] ~ -3.86
        old_success, old_going_on = _first_update_targets(alpha_init=1.0, target_entropy="auto", seed=seed)
        assert old_going_on > old_success + 5.0, (seed, old_success, old_going_on)  # the inversion


def test_sac_target_discounts_a_chunk_by_gamma_to_the_h():
    """With target critics at -10 and a negligible temperature, a going-on chunk's target is -4 + 0.9975^4 (-10)."""
    _, going_on = _first_update_targets(alpha_init=1e-8, target_q=-10.0)
    assert going_on == pytest.approx(-4.0 + 0.9975**4 * -10.0, abs=1e-4)  # gamma, not gamma^h: -13.975


def test_time_limit_cut_ends_the_target_only_when_not_bootstrapped():
    """``bootstrap_truncated=False``: a chunk cut by the time limit gets its reward only (DSRL's timeouts).

    The going-on chunk of ``_first_update_targets`` is cut here; by default it still bootstraps (its target
    carries the entropy bonus, so it differs from the reward), with the flag its target is the reward, -4.
    """
    for seed in range(3):
        _, bootstrapped = _first_update_targets(alpha_init=0.02, seed=seed, truncated=(False, True))
        assert abs(bootstrapped - (-4.0)) > 0.05, (seed, bootstrapped)  # -4 + 0.99 * 0.02 * E[-log pi]
        success, cut = _first_update_targets(alpha_init=0.02, seed=seed, truncated=(False, True),
                                             bootstrap_truncated=False)  # fmt: skip
        assert cut == pytest.approx(-4.0) and success == pytest.approx(-3.0), (seed, success, cut)
        _, going_on = _first_update_targets(alpha_init=0.02, seed=seed, bootstrap_truncated=False)
        assert going_on == pytest.approx(bootstrapped)  # an uncut chunk bootstraps either way


def test_dsrl_target_entropy_is_dsrl_zero_in_torchrl_units():
    """Target entropy default: D log b, the entropy of a unit-box density of log-volume 0 scaled by b."""
    policy = DiffusionPolicy(2, 4, horizon=4, width=16, num_blocks=1)
    env = noise_env(policy, 4)
    _, _, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
    assert float(loss.target_entropy) == pytest.approx(16 * math.log(1.5))
    assert float(loss.log_alpha.detach().exp()) == pytest.approx(0.02)


def test_critic_only_update_moves_the_critics_and_nothing_else():
    """The warm-up pre-fit: ``critic_only=True`` changes every critic weight, no actor weight, not alpha."""
    torch.manual_seed(0)
    env = noise_env(DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1), 2)
    actor, _, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
    updater = DSRLUpdater(loss, lr=1e-2)
    with torch.no_grad():
        batch = env.rollout(16, actor, break_when_any_done=False)
    before = {k: v.detach().clone() for k, v in loss.named_parameters()}
    updater.update(batch, critic_only=True)
    for name, p in loss.named_parameters():
        moved = not torch.equal(before[name], p.detach())
        assert moved == name.startswith("qvalue_network_params"), name
    updater.update(batch)  # a normal step then moves the actor and the temperature too
    assert not torch.equal(before["log_alpha"], loss.log_alpha.detach())


def test_na_actor_step_raises_entropy_when_the_noise_critic_is_flat():
    """With ``Q^W`` flat (its head zeroed), the actor loss is ``alpha E[log pi]``: one step on it must raise
    the actor's entropy (common random numbers before and after). A flipped bonus sign lowers it."""
    torch.manual_seed(0)
    env = noise_env(DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1), 2)
    _, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1, alpha_init=1.0)
    with torch.no_grad():
        params = loss.noise_qvalue_network_params.flatten_keys()
        head = max((k for k in params.keys() if k.endswith("weight")), key=lambda k: int(k.split(".")[-2]))
        params[head].zero_()  # Q^W(s, w) = its bias: no gradient reaches the noise
        batch = env.rollout(32, break_when_any_done=False)

    def entropy_and_loss():
        torch.manual_seed(1)
        out = loss(batch)
        return float(out["entropy"]), out["loss_actor"]

    before, loss_actor = entropy_and_loss()
    actor_params = [p for n, p in loss.named_parameters() if n.startswith("actor_network_params")]
    grads = torch.autograd.grad(loss_actor, actor_params)
    with torch.no_grad():
        for p, g in zip(actor_params, grads, strict=True):
            p -= 0.05 * g
    after, _ = entropy_and_loss()
    assert after > before + 0.05, (before, after)


def test_na_networks_read_their_key_and_the_policy_decodes_from_its_own():
    """``make_dsrl_na(observation_key=...)``: Q^A, Q^W and the actor read that key, the frozen policy decodes
    from "observation". Perturbing only "observation" changes the decoded chunks (the TD target), not Q^A."""
    from torchrl.envs import CatTensors

    torch.manual_seed(0)
    env = noise_env(DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1), 2)
    env.append_transform(CatTensors(in_keys=["observation"], out_key="net_observation", del_keys=False))
    actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1, observation_key="net_observation")
    assert {"observation", "net_observation"} <= set(loss.in_keys)
    with torch.no_grad():
        batch = env.rollout(8, actor, break_when_any_done=False)
        shifted = batch.clone()
        shifted["next", "observation"] = shifted["next", "observation"] + 1.0
        torch.manual_seed(1)
        out = loss(batch)
        torch.manual_seed(1)
        out_shifted = loss(shifted)
    assert torch.equal(out["q_action"], out_shifted["q_action"])  # the critics never read "observation"
    assert not torch.equal(out["td_target"], out_shifted["td_target"])  # the next chunk is decoded from it


# ------------------------------------------------------------------------------------ the value-scale pre-fit
def _returns_of_one_bandit_episode(gamma, max_steps=4):
    """Every return a 1-step-chunk bandit episode can have: -(1 + g + ... + g^{m-1}), m = 0 ... max_steps."""
    return torch.tensor([-sum(gamma**i for i in range(m)) for m in range(max_steps + 1)])


@pytest.mark.parametrize("num_envs", [1, 2])
def test_mc_prefit_fits_the_warmup_returns_and_copies_the_targets(num_envs):
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1)
    def bandit(seed):  # a wide disc: successes end episodes at every length, so the envs fall out of step
        return TransformedEnv(ContextualBandit(max_steps=4, radius=0.9, seed=seed), ExecuteChunk(1))

    if num_envs == 1:
        env = bandit(0).append_transform(NoiseToAction(policy))
    else:  # the collector's batches interleave the envs: the returns must follow each env's own episodes
        env = TransformedEnv(SerialEnv(num_envs, [lambda s=s: bandit(s) for s in range(num_envs)]),
                             NoiseToAction(policy))  # fmt: skip
    actor, _, _, loss = make_dsrl_na(env, hidden=32, num_layers=2, gamma=0.9)
    finetuner = DSRLFinetuner(env, actor, loss, warmup_steps=300, utd_ratio=0.0, batch_size=64,
                              frames_per_batch=3, mc_prefit_updates=400)  # fmt: skip
    finetuner.start(0)
    env_steps = 0
    while env_steps < 300:
        batch = finetuner.collect()
        env_steps += int(batch["next", "executed_steps"].sum())
        stats = finetuner.train(batch, env_steps)
    finetuner.close()
    rows, returns = finetuner._warmup_returns()
    possible = _returns_of_one_bandit_episode(0.9)
    assert rows.numel() > 200 and torch.isclose(returns[:, None], possible).any(1).all()  # no chain across envs
    assert returns.min() < -2 and returns.max() == 0  # both truncated and successful episodes
    assert finetuner.counters["mc_prefit"] == 400 and "loss_mc_prefit" in stats
    q = loss._q_action(rows["observation"], rows["next", "executed_chunk"], loss.action_qvalue_network_params)
    assert (q.mean(1) - returns.mean()).abs().max() < 0.15  # each member at the returns' level (init: ~0)
    assert float(((q.detach() - returns) ** 2).mean()) < float(((returns - returns.mean()) ** 2).mean())
    for a, t in zip(loss.action_qvalue_network_params.values(True, True),
                    loss.target_action_qvalue_network_params.values(True, True)):  # fmt: skip
        assert torch.equal(a.detach(), t.detach())  # the targets start where the pre-fit ended


def test_mc_prefit_needs_the_na_loss_and_a_warmup():
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=1, width=16, num_blocks=1)
    env = noise_env(policy, 1)
    actor, _, loss = make_dsrl_sac(env, hidden=16, num_layers=1)
    with pytest.raises(ValueError, match="mc_prefit_updates needs DSRLNALoss"):
        DSRLFinetuner(env, actor, loss, warmup_steps=8, mc_prefit_updates=10)
    actor, _, _, na = make_dsrl_na(env, hidden=16, num_layers=1)
    with pytest.raises(ValueError, match="give warmup_steps > 0"):
        DSRLFinetuner(env, actor, na, warmup_steps=0, mc_prefit_updates=10)


# ------------------------------------------------------------------------------------ Q-ranked deployment
def _ranked_setup(batch=()):
    from torchrl.envs import CatTensors

    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
    env = noise_env(policy, 2)
    env.append_transform(CatTensors(in_keys=["observation"], out_key="net_observation", del_keys=False))
    actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1, observation_key="net_observation")
    with torch.no_grad():  # a non-trivial actor: its mode is not w = 0
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    td = env.reset()
    if batch:
        td = td.expand(*batch).clone()
        td["observation"] = torch.rand(*batch, 2)
        td["net_observation"] = td["observation"] + 1.0
    return policy, actor, loss, td


@pytest.mark.parametrize("batch", [(), (3,)])
def test_noise_value_is_the_min_action_critic_of_the_decoded_chunk(batch):
    policy, actor, loss, td = _ranked_setup(batch)
    noise = torch.randn(5, *batch, 4).clamp(-1.5, 1.5)  # (N, *B, H*A)
    value = loss.noise_value(td, noise)
    assert value.shape == (5, *batch)
    ref = torch.empty(5, *batch)
    for i in range(5):  # by hand: decode from "observation", score on "net_observation", min over the 2 heads
        chunk = policy.decode(td["observation"], noise[i].unflatten(-1, (2, 2)))[..., :2, :].flatten(-2)
        heads = []
        for j in range(2):
            with loss.action_qvalue_network_params[j].to_module(loss.action_qvalue_network):
                q_td = TensorDict({"net_observation": td["net_observation"], "executed_chunk": chunk}, batch_size=batch)
                heads.append(loss.action_qvalue_network(q_td)["state_action_value"].squeeze(-1))
        ref[i] = torch.minimum(*heads)
    torch.testing.assert_close(value, ref, rtol=1e-5, atol=1e-6)


def test_ranked_noise_actor_with_one_sample_is_the_deterministic_actor():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from postbc.modules.best_of_n import RankedNoiseActor

    _, actor, loss, td = _ranked_setup((4,))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        plain = actor(td.clone())["action"]
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):  # whatever the outer exploration type
        with set_exploration_type(mode):
            ranked = RankedNoiseActor(actor, loss.noise_value, num_samples=1)(td.clone())["action"]
        assert torch.equal(ranked, plain)
    assert plain.abs().max() > 0.05  # the mode is not the trivial w = 0


def test_ranked_noise_actor_executes_the_best_candidate_and_never_scores_below_the_mode():
    from postbc.modules.best_of_n import RankedNoiseActor

    _, actor, _, td = _ranked_setup((6,))
    target = torch.tensor([1.0, -1.0, 0.5, 0.0])
    seen = {}

    def score(tensordict, noise):  # a known critic: closeness to a target noise
        seen["noise"] = noise
        return -(noise - target).norm(dim=-1)  # (N, *B)

    out = RankedNoiseActor(actor, score, num_samples=32)(td.clone())
    noise = seen["noise"]  # (N, B, D)
    assert noise.shape == (32, 6, 4) and bool(noise.abs().max() <= 1.5)
    best = score(None, noise).argmax(0)  # (B,)
    torch.testing.assert_close(out["action"], noise[best, torch.arange(6)])
    torch.testing.assert_close(out["bon_q"].squeeze(-1), score(None, out["action"][None]).squeeze(0))
    mode_score = score(None, noise[:1]).squeeze(0)
    assert bool((out["bon_q"].squeeze(-1) >= mode_score).all())
    assert bool((out["bon_q"].squeeze(-1) > mode_score).any())  # the draws are used, not only the mode
    with pytest.raises(ValueError, match="score returned shape"):
        RankedNoiseActor(actor, lambda t, w: w.sum(-1)[0], num_samples=4)(td.clone())
    with pytest.raises(KeyError, match="net_observation"):
        RankedNoiseActor(actor, score, num_samples=4)(td.exclude("net_observation"))
    with pytest.raises(TypeError, match="TensorDict module"):
        RankedNoiseActor(torch.nn.Linear(2, 2), score, num_samples=4)


def test_ranked_noise_actor_over_the_base_policys_noise_ranks_fresh_draws():
    from postbc.modules.best_of_n import RankedNoiseActor

    _, _, _, td = _ranked_setup((5,))
    seen = {}

    def score(tensordict, noise):
        seen["noise"] = noise
        return noise[..., 0]  # (N, *B): the first coordinate

    torch.manual_seed(3)
    out = RankedNoiseActor(GaussianNoisePolicy(4, noise_bound=1.5), score, num_samples=64)(td.clone())
    noise = seen["noise"]  # (64, 5, 4): every candidate a draw of N(0, I) clipped
    assert noise.shape == (64, 5, 4) and bool(noise.abs().max() <= 1.5)
    assert noise[:, 0].std() > 0.5 and not torch.equal(noise[0], noise[1])
    torch.testing.assert_close(out["action"][:, 0], noise[..., 0].max(0).values)


# ------------------------------------------------------------------------------------ DSRL's unit box
def test_unit_box_env_executes_the_same_chunk_for_u_as_the_b_box_for_b_u():
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    unit = TransformedEnv(ContextualBandit(max_steps=4, seed=0), ExecuteChunk(2))
    unit.append_transform(NoiseToAction(policy, noise_bound=1.5, unit_box=True))
    box = noise_env(policy, 2, bound=1.5)
    spec = unit.action_spec
    assert spec.space.low.min().item() == -1.0 and spec.space.high.max().item() == 1.0
    check_env_specs(unit)
    u = torch.rand(6) * 2 - 1
    a = unit.step(unit.reset().set("action", u.clone()))["next", "executed_chunk"]
    b = box.step(box.reset().set("action", 1.5 * u))["next", "executed_chunk"]
    torch.testing.assert_close(a, b)
    n2a = find_noise_to_action(unit)
    torch.testing.assert_close(n2a.decode(torch.zeros(2), u), find_noise_to_action(box).decode(torch.zeros(2), 1.5 * u))
    assert torch.equal(n2a.to_action(n2a.to_noise(u)), u)


def test_sac_on_the_unit_box_targets_entropy_zero_and_its_log_probs_drop_the_box_constant():
    """On [-1, 1] the actor's log-probability is the [-b, b] one plus H A log b (the Jacobian of w = b u):
    the soft value's bonus loses the constant H A log b per decision, and DSRL's target entropy is 0."""
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    unit = TransformedEnv(ContextualBandit(max_steps=4, seed=0), ExecuteChunk(2))
    unit.append_transform(NoiseToAction(policy, noise_bound=1.5, unit_box=True))
    actor_u, _, loss_u = make_dsrl_sac(unit, hidden=16, num_layers=1)
    actor_b, _, loss_b = make_dsrl_sac(noise_env(policy, 2, bound=1.5), hidden=16, num_layers=1)
    assert loss_u.target_entropy.item() == 0.0
    assert loss_b.target_entropy.item() == pytest.approx(6 * math.log(1.5))
    actor_b.load_state_dict(actor_u.state_dict())
    td = unit.reset()
    with torch.no_grad():
        dist_u, dist_b = actor_u.get_dist(td.clone()), actor_b.get_dist(td.clone())
        u = dist_u.sample((64,)).clamp(-0.999, 0.999)  # (64, 6)
        gap = dist_u.log_prob(u) - dist_b.log_prob(1.5 * u)  # (64,)
    torch.testing.assert_close(gap, torch.full_like(gap, 6 * math.log(1.5)), atol=1e-4, rtol=0)


def test_na_refuses_the_unit_box_and_the_warmup_policy_scales_to_it():
    policy = DiffusionPolicy(2, 2, horizon=3, width=16, num_blocks=1)
    unit = TransformedEnv(ContextualBandit(max_steps=4, seed=0), ExecuteChunk(2))
    unit.append_transform(NoiseToAction(policy, unit_box=True))
    with pytest.raises(ValueError, match="unit_box"):
        make_dsrl_na(unit, hidden=16, num_layers=1)
    td = TensorDict(observation=torch.zeros(64, 2), batch_size=[64])
    w = GaussianNoisePolicy(6, noise_bound=1.5, generator=torch.Generator().manual_seed(0))(td.clone())["action"]
    u = GaussianNoisePolicy(6, noise_bound=1.5, unit_box=True,
                            generator=torch.Generator().manual_seed(0))(td.clone())["action"]  # fmt: skip
    torch.testing.assert_close(u * 1.5, w)
    assert u.abs().max() <= 1.0
