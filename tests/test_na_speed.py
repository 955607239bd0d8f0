"""The cheap DSRL-NA update: fast Mish / Tanh, the oneDNN linear, the fused loss path and the cached distillation pairs.

Each fast piece computes what it replaces within float rounding (values and gradients); the fused loss
gives the reference path's losses and gradients; the distillation cache (a change of estimator, off by
default) reads its pairs from the batch, and the finetuner writes them once per row, keeps them across a
checkpoint and gives demo rows theirs.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.modules import MLP as TorchRLMLP
from torchrl.modules import ValueOperator

from postbc.losses.dsrl import make_dsrl_na
from postbc.losses.dsrl_na import DSRLNALoss
from postbc.modules import backbones
from postbc.modules.backbones import DenoisingMLP, Linear, Mish, Tanh, linear, mish, tanh
from postbc.modules.diffusion import DiffusionPolicy
from postbc.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from postbc.train.finetune_dsrl import DSRLFinetuner, finetune_dsrl
from postbc.train.schedule import FinetuneSchedule
from postbc.transforms.noise_to_action import decode_executed
from tests.test_dsrl import noise_env


def _wide_range() -> torch.Tensor:
    """float32 inputs from -100 to 100 (dense near 0), extremes and normal draws: ``[N]``."""
    g = torch.Generator().manual_seed(0)
    return torch.cat([
        torch.linspace(-100, 100, 400_001), torch.linspace(-12, 12, 200_001), 3 * torch.randn(100_000, generator=g),
        torch.tensor([0.0, -0.0, 1e-30, -1e-30, 1e-40, 88.0, 89.0, -88.0, -89.0, 1e30, -1e30, 3e38, -3e38]),
    ])  # fmt: skip


# ------------------------------------------------------------------------------------ activations
def test_mish_is_within_1e6_of_f_mish_over_a_wide_range():
    x = _wide_range()
    y = mish(x)
    assert torch.isfinite(y).all()
    assert (y - F.mish(x)).abs().max() <= 1e-6
    exact = F.mish(x.double())  # and at least as close to the float64 value as F.mish (to an ulp of x)
    assert (y.double() - exact).abs().max() <= (F.mish(x).double() - exact).abs().max() + 1e-6
    small = torch.randn(100)  # below MISH_MIN_NUMEL: F.mish itself
    assert torch.equal(mish(small), F.mish(small))
    assert isinstance(DenoisingMLP(4, 3, width=8).net.blocks[0].net[2], Mish)


def test_mish_gradient_is_f_mishs():
    x = _wide_range()[:-4]  # (the +-3e38 ends: F.mish's own gradient is nan there)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    F.mish(a).backward(torch.ones_like(a))
    mish(b).backward(torch.ones_like(b))
    assert torch.isfinite(b.grad).all()
    torch.testing.assert_close(b.grad, a.grad, rtol=0, atol=2e-6)
    xd = torch.randn(20_000, dtype=torch.double, requires_grad=True)  # analytic slope, and its own derivative
    (g,) = torch.autograd.grad(mish(xd).sum(), xd, create_graph=True)
    (ref,) = torch.autograd.grad(F.mish(xd).sum(), xd, create_graph=True)
    torch.testing.assert_close(g, ref, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradgradcheck(mish, (xd[:16384 + 8].detach().requires_grad_(),), fast_mode=True)


def test_tanh_is_torch_tanh_within_float_rounding():
    x = _wide_range()
    torch.testing.assert_close(tanh(x), torch.tanh(x), rtol=0, atol=2.5e-7)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    torch.tanh(a).backward(torch.ones_like(a))
    tanh(b).backward(torch.ones_like(b))
    torch.testing.assert_close(b.grad, a.grad, rtol=0, atol=1e-6)
    small = torch.randn(10)
    assert torch.equal(tanh(small), torch.tanh(small)) and torch.equal(Tanh()(small), torch.tanh(small))


# ------------------------------------------------------------------------------------ the oneDNN linear
@pytest.mark.parametrize("rows", [1, 31, 256])
def test_linear_is_f_linear_within_float_rounding_and_so_is_its_gradient(rows):
    g = torch.Generator().manual_seed(rows)
    x, w, b = torch.randn(rows, 48, generator=g), torch.randn(32, 48, generator=g), torch.randn(32, generator=g)
    exact = F.linear(x.double(), w.double(), b.double())
    ours, theirs = linear(x, w, b), F.linear(x, w, b)
    assert (ours.double() - exact).abs().max() <= 2 * (theirs.double() - exact).abs().max() + 1e-6
    if rows < backbones.ONEDNN_MIN_ROWS:
        assert torch.equal(ours, theirs)
    grads = []
    for fn in (linear, F.linear):
        args = [t.clone().requires_grad_() for t in (x, w, b)]
        fn(*args).pow(2).sum().backward()
        grads.append([a.grad for a in args])
    for mine, ref in zip(*grads):
        torch.testing.assert_close(mine, ref, rtol=1e-5, atol=1e-4)
    assert torch.equal(linear(x.double(), w.double()), F.linear(x.double(), w.double()))  # float64: F.linear
    layer = Linear(48, 32)
    assert isinstance(layer, nn.Linear) and set(layer.state_dict()) == {"weight", "bias"}


# ------------------------------------------------------------------------------------ the policy
def test_fast_denoiser_matches_pytorchs_modules_on_a_random_policy():
    """The denoiser with Mish + oneDNN Linear against ``nn.Mish`` + ``nn.Linear`` on the same weights: within 1e-5.

    The 8-step DDIM decode amplifies any rounding of the first step's epsilon (its ``x0`` estimate divides
    by ``sqrt(alpha_bar_99)``): the fast decode stays as close to the float64 decode as the reference does.
    """
    torch.manual_seed(0)
    fast = DiffusionPolicy(19, 7, horizon=4)
    ref = DiffusionPolicy(19, 7, horizon=4, backbone=DenoisingMLP(28, 19, activation=nn.Mish, linear=nn.Linear))
    ref.load_state_dict(fast.state_dict())
    g = torch.Generator().manual_seed(1)
    x, cond = torch.randn(512, 28, generator=g), torch.randn(512, 19, generator=g)
    t = torch.randint(0, 100, (512,), generator=g).float()
    with torch.no_grad():
        torch.testing.assert_close(fast.backbone(x, t, cond), ref.backbone(x, t, cond), rtol=0, atol=1e-5)
    obs, noise = torch.randn(256, 19, generator=g), torch.randn(256, 28, generator=g)
    exact = decode_executed(copy.deepcopy(ref).double(), obs.double(), noise.double(), 4)
    err_fast = (decode_executed(fast, obs, noise, 4).double() - exact).abs().max()
    err_ref = (decode_executed(ref, obs, noise, 4).double() - exact).abs().max()
    assert err_fast <= 2 * err_ref + 1e-5, (err_fast, err_ref)


# ------------------------------------------------------------------------------------ the fused loss
def _batch(n=64, h=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {"observation": torch.randn(n, 2, generator=g), "action": torch.randn(n, 6, generator=g).clamp(-1.5, 1.5),
         "next": {"observation": torch.randn(n, 2, generator=g),
                  "executed_chunk": torch.rand(n, 2 * h, generator=g) * 2 - 1,
                  "reward": -torch.rand(n, 1, generator=g), "terminated": torch.rand(n, 1, generator=g) < 0.2,
                  "executed_steps": torch.randint(1, h + 1, (n, 1), generator=g)}},
        batch_size=[n],
    )  # fmt: skip


def _run(loss, batch, seed=3):
    torch.manual_seed(seed)
    loss.zero_grad(set_to_none=True)
    out = loss(batch.clone())
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    return out, {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None}


def _na_loss(**kwargs):
    torch.manual_seed(0)
    policy = DiffusionPolicy(2, 2, horizon=3, width=64, num_blocks=2)
    return make_dsrl_na(noise_env(policy, 2), hidden=64, num_layers=2, **kwargs)[-1]


def test_fused_loss_gives_the_reference_paths_losses_and_gradients():
    loss = _na_loss()
    assert all(plan is not None for plan in loss._fused_plans().values())
    ref = copy.deepcopy(loss)
    ref.fused, ref._plans = False, None
    assert all(plan is None for plan in ref._fused_plans().values())
    batch = _batch()
    (out, grads), (out_ref, grads_ref) = _run(loss, batch), _run(ref, batch)
    for key in out_ref.keys():
        torch.testing.assert_close(out[key], out_ref[key], rtol=1e-6, atol=1e-6)
    assert set(grads) == set(grads_ref)
    for name, g in grads_ref.items():
        scale = g.abs().max().clamp_min(1e-12)
        assert (grads[name] - g).abs().max() <= 1e-5 * scale, name
        if name.startswith("actor_network_params"):  # one network: the same calls as its modules
            assert torch.equal(grads[name], g), name
    # the whole change against the old modules (nn.Linear, nn.Mish, nn.Tanh) and the reference path
    old = copy.deepcopy(ref)
    for module in [old.policy, old.actor_network, old.action_qvalue_network, old.noise_qvalue_network]:
        for child in list(module.modules()):
            for attr, sub in list(child.named_children()):
                if isinstance(sub, Linear):
                    plain = nn.Linear(sub.in_features, sub.out_features)
                    plain.load_state_dict(sub.state_dict())
                    setattr(child, attr, plain)
                elif isinstance(sub, (Mish, Tanh)):
                    setattr(child, attr, nn.Mish() if isinstance(sub, Mish) else nn.Tanh())
    assert not any(isinstance(m, (Linear, Mish, Tanh)) for m in old.policy.modules())
    out_old, grads_old = _run(old, batch)
    for key in out_old.keys():
        torch.testing.assert_close(out[key], out_old[key], rtol=1e-4, atol=1e-5)
    for name, g in grads_old.items():
        assert (grads[name] - g).abs().max() <= 1e-3 * g.abs().max().clamp_min(1e-12), name


def test_fused_path_falls_back_for_networks_it_does_not_know():
    loss = _na_loss()
    qa = ValueOperator(TorchRLMLP(in_features=2 + 4, out_features=1, num_cells=[16]),
                       in_keys=["observation", "executed_chunk"], out_keys=["state_action_value"])  # fmt: skip
    other = DSRLNALoss(loss.actor_network, qa, loss.noise_qvalue_network, loss.policy, action_steps=2)
    plans = other._fused_plans()
    assert plans["qa"] is None and plans["qw"] is not None and plans["actor"] is not None
    out, _ = _run(other, _batch())
    assert torch.isfinite(out["loss_qvalue_action"])
    other.set_keys(observation="obs2")  # keys the networks do not read: nothing fused
    assert all(plan is None for plan in other._fused_plans().values())


# ------------------------------------------------------------------------------------ cached pairs
def test_distill_pairs_are_the_decoded_noise_and_the_cached_loss_reads_them():
    loss = _na_loss(distill_cache=True)
    batch = _batch()
    with pytest.raises(KeyError, match="distill_noise"):
        loss(batch.clone())
    loss.distill_pairs(batch, generator=torch.Generator().manual_seed(0))
    w, chunk = batch["distill_noise"], batch["distill_chunk"]
    assert w.shape == (64, 6) and chunk.shape == (64, 4) and w.abs().max() <= 1.5
    torch.testing.assert_close(chunk, decode_executed(loss.policy, batch["observation"], w, 2), rtol=0, atol=0)
    out = loss(batch.clone())
    with torch.no_grad():  # Q^W regressed on min_j Q^A of the cached chunk at the cached noise
        target = loss._q_action(batch["observation"], chunk, loss.action_qvalue_network_params).min(0).values
        q_w = loss._q_noise(batch["observation"], w)
    torch.testing.assert_close(out["loss_qvalue_noise"], ((q_w - target) ** 2).mean())
    # the same pairs give the same loss: no fresh distillation noise is drawn
    torch.manual_seed(7)
    first = loss(batch.clone())["loss_qvalue_noise"]
    torch.manual_seed(8)
    assert torch.equal(loss(batch.clone())["loss_qvalue_noise"], first)
    assert not _na_loss().distill_cache  # off by default


def _cached_finetuner(seed, demos=None):
    torch.manual_seed(0)  # the frozen policy is the same artifact in every build
    policy = DiffusionPolicy(2, 2, horizon=2, width=16, num_blocks=1)
    torch.manual_seed(seed)
    env = noise_env(policy, 2)
    actor, _, _, loss = make_dsrl_na(env, hidden=16, num_layers=1, distill_cache=True)
    finetuner = DSRLFinetuner(env, actor, loss, batch_size=32, buffer_size=1000, lr=1e-3, seed=0, demos=demos,
                              demo_fraction=0.25)  # fmt: skip
    return env, actor, loss, finetuner


def test_cached_pairs_enter_with_each_row_and_survive_a_checkpoint(tmp_path):
    env, actor, loss, finetuner = _cached_finetuner(0)
    with torch.no_grad():  # as DSRLFinetuner.collect hands them over
        rows = env.rollout(64, actor, break_when_any_done=False).select(*finetuner.env_keys).rename(None)
    finetuner.train(rows, env_steps=0)  # warmup_steps 0: stored with their pairs, then updated on
    stored = finetuner.buffer.storage.get(torch.arange(len(finetuner.buffer)))
    assert "distill_noise" not in rows.keys() and "distill_noise" in stored.keys()  # the driver's batch untouched
    torch.testing.assert_close(stored["distill_chunk"], decode_executed(loss.policy, stored["observation"],
                                                                        stored["distill_noise"], 2), rtol=0, atol=0)
    path = tmp_path / "na_cache.pt"
    save_checkpoint({"finetuner": finetuner.state_dict(), "rng": rng_state()}, path)
    with torch.no_grad():
        more = env.rollout(8, actor, break_when_any_done=False).select(*finetuner.env_keys).rename(None)
    finetuner.train(more.clone(), env_steps=100)
    expected = {k: v.clone() for k, v in loss.state_dict().items()}
    expected_rows = finetuner.buffer.storage.get(torch.arange(len(finetuner.buffer)))

    _, _, loss2, finetuner2 = _cached_finetuner(1)  # other weights, until the checkpoint is loaded
    ckpt = load_checkpoint(path)
    finetuner2.load_state_dict(ckpt["finetuner"])
    set_rng_state(ckpt["rng"])
    finetuner2.train(more.clone(), env_steps=100)
    for k, v in expected.items():
        assert torch.equal(loss2.state_dict()[k], v), k
    got_rows = finetuner2.buffer.storage.get(torch.arange(len(finetuner2.buffer)))
    assert torch.equal(got_rows["distill_noise"], expected_rows["distill_noise"])
    # a checkpoint without the pairs does not resume into a cached run, nor the other way round
    _, actor3, loss3, _ = _cached_finetuner(0)
    plain = DSRLFinetuner(env, actor3, _na_loss(), batch_size=32, buffer_size=1000)
    with pytest.raises(ValueError, match="distillation pairs"):
        finetuner2.load_state_dict(plain.state_dict())
    with pytest.raises(ValueError, match="distillation pairs"):
        plain.load_state_dict(finetuner2.state_dict())


def test_demo_rows_get_the_same_pairs_in_every_build_and_the_loop_resumes(tmp_path):
    env, actor, loss, _ = _cached_finetuner(0)
    with torch.no_grad():
        demos = env.rollout(20, actor, break_when_any_done=False).select(*loss.in_keys)
    demos["observation"] = torch.full_like(demos["observation"], 7.0)  # the demo rows' mark
    offline = [_cached_finetuner(s, demos)[-1].buffer.offline_buffer.storage.get(torch.arange(20)) for s in (0, 1)]
    assert torch.equal(offline[0]["distill_noise"], offline[1]["distill_noise"])
    assert "distill_noise" not in demos.keys()  # the caller's demos are not written to
    torch.testing.assert_close(offline[0]["distill_chunk"], decode_executed(
        loss.policy, offline[0]["observation"], offline[0]["distill_noise"], 2), rtol=0, atol=0)  # fmt: skip
    eval_env = noise_env(loss.policy, 2, configs=[5, 6], seed=1)
    schedule = FinetuneSchedule(total_steps=48, eval_every=24, eval_episodes=2, eval_seed=12345,
                                checkpoint=tmp_path / "na.pt", progress=False)  # fmt: skip
    kwargs = dict(warmup_steps=8, utd_ratio=0.5, batch_size=16, frames_per_batch=2, demos=demos, demo_fraction=0.25)
    first = finetune_dsrl(env, eval_env, actor, loss, schedule.replace(stop_after=24), **kwargs)
    second = finetune_dsrl(env, eval_env, actor, loss, schedule, **kwargs)
    assert first["updates"] > 0 and second["resumed_from"] == first["env_steps"] and second["env_steps"] >= 48
