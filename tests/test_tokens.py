"""TokenPolicy / TokenLoss: contract, quantizer, multimodality with coupled dimensions, loss behaviour."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from postbc import keys
from postbc.data.buffers import demo_buffer
from postbc.data.chunks import flatten_chunk
from postbc.data.normalizer import Normalizer
from postbc.losses.tokens import TokenLoss
from postbc.modules.tokens import TokenPolicy
from tests.contract import box_normalizer, check_policy_contract
from tests.loss_contract import check_loss_contract, optimize
from tests.test_bet import bimodal_data, chunk_batch, mode_shares, synthetic_demos

TINY = dict(num_bins=8, width=16, depth=1, num_heads=2, dropout=0.0)


def tiny_policy(horizon=3, seed=0, **kw):
    torch.manual_seed(seed)
    return TokenPolicy(3, 2, horizon=horizon, **{**TINY, **kw})


# ----------------------------------------------------------------------------------------- quantizer
def test_quantize_dequantize_round_trip():
    policy = tiny_policy(num_bins=10)
    x = torch.linspace(-1, 1, 101)
    tokens = policy.quantize(x)
    assert tokens.dtype == torch.long and tokens.min() == 0 and tokens.max() == 9
    centres = policy.dequantize(tokens, dither=False)
    assert (centres - x).abs().max() <= 0.1 + 1e-6  # half a bin (2 / 10 / 2)
    torch.testing.assert_close(policy.quantize(centres), tokens, rtol=0, atol=0)
    torch.manual_seed(0)
    dithered = policy.dequantize(tokens, dither=True)
    torch.testing.assert_close(policy.quantize(dithered), tokens, rtol=0, atol=0)  # stays in its bin
    assert not torch.equal(dithered, centres)
    assert policy.quantize(torch.tensor([-5.0, 5.0])).tolist() == [0, 9]  # out-of-box targets clamp


def test_token_logits_checks_inputs():
    policy = tiny_policy()
    obs = torch.randn(4, 3)
    assert policy.token_logits(obs, torch.zeros(4, 6, dtype=torch.long)).shape == (4, 6, 8)
    with pytest.raises(ValueError, match="L=6"):
        policy.token_logits(obs, torch.zeros(4, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="batch"):
        policy.token_logits(obs, torch.zeros(3, 6, dtype=torch.long))


def test_token_logits_are_causal():
    """Logits of token j do not depend on tokens >= j (teacher forcing = autoregressive sampling)."""
    policy = tiny_policy()
    obs = torch.randn(2, 3)
    tokens = torch.randint(8, (2, 6), generator=torch.Generator().manual_seed(0))
    ref = policy.token_logits(obs, tokens)
    changed = tokens.clone()
    changed[:, 3:] = (changed[:, 3:] + 1) % 8
    got = policy.token_logits(obs, changed)
    torch.testing.assert_close(got[:, :4], ref[:, :4])
    assert not torch.allclose(got[:, 4:], ref[:, 4:])


# ----------------------------------------------------------------------------------------- contract
def test_policy_contract():
    policy = TokenPolicy(3, 2, horizon=2, normalizer=box_normalizer(3, 2), **TINY)

    def make_fresh():
        return TokenPolicy(3, 2, horizon=2, **TINY)

    check_policy_contract(policy, make_fresh)
    assert policy.supports_noise is False
    policy.dither = True
    check_policy_contract(policy, lambda: TokenPolicy(3, 2, horizon=2, dither=True, **TINY))


def test_temperature_zero_is_greedy():
    policy = tiny_policy()
    policy.temperature = 0.0
    td = TensorDict({keys.OBSERVATION: torch.randn(4, 3)}, batch_size=[4])
    samples = policy.sample(td, num_samples=5)  # (5, 4, H, A)
    torch.testing.assert_close(samples, samples[:1].expand_as(samples), rtol=0, atol=0)


# ----------------------------------------------------------------------------------------- multimodality
def test_token_policy_samples_both_modes_with_coupled_dimensions():
    """Measured (seeds 0-4, 150 Adam steps): pos/neg 0.44-0.56 each, mid <= 0.004, agree >= 0.988,
    unimodal observation within 0.2 of its action >= 0.987.

    ``agree`` (sign of y == sign of x) is what the autoregressive factorisation buys: a model of the
    two dimensions as independent tokens would agree only half of the time.
    """
    torch.manual_seed(0)
    data = bimodal_data()
    policy = TokenPolicy(2, 2, num_bins=16, width=32, depth=1, num_heads=2, dropout=0.0)
    optimize(TokenLoss(policy), data, "loss_tokens", steps=150, lr=3e-3)
    policy.eval()
    obs = TensorDict({keys.OBSERVATION: torch.tensor([[-1.0, 0.0], [1.0, 0.0]])}, batch_size=[2])
    samples = policy.sample(obs, num_samples=1000)  # (1000, 2, 1, 2)
    shares = mode_shares(samples[:, 0])
    assert shares["pos"] >= 0.3 and shares["neg"] >= 0.3, shares
    assert shares["mid"] < 0.15, shares
    assert shares["agree"] >= 0.9, shares
    near = (samples[:, 1, 0] - torch.tensor([0.0, -0.6])).norm(dim=-1) < 0.2
    assert near.float().mean() >= 0.9
    policy.temperature = 0.0  # greedy decoding collapses onto one mode: the shares test bites
    greedy = mode_shares(policy.sample(obs, num_samples=200)[:, 0])
    assert max(greedy["pos"], greedy["neg"]) == 1.0, greedy


# ----------------------------------------------------------------------------------------- loss
@pytest.mark.parametrize("normalizer", [None, "box"])
def test_shared_loss_contract(normalizer):
    torch.manual_seed(0)
    policy = TokenPolicy(3, 2, horizon=3, normalizer=box_normalizer(3, 2) if normalizer else None, **TINY)
    start, end = check_loss_contract(TokenLoss(policy), loss_key="loss_tokens")
    assert end < 0.7 * start


def test_padded_targets_change_nothing():
    policy = tiny_policy()
    batch = chunk_batch(32, horizon=3)
    loss = TokenLoss(policy)
    ref = loss(batch)
    changed = batch.clone()
    pad = changed[keys.ACTION_IS_PAD]
    changed[keys.ACTION][pad] = -0.77
    got = loss(changed)
    for key in ref.keys():
        torch.testing.assert_close(got[key], ref[key], rtol=0, atol=0)
    changed[keys.ACTION][~pad] = -changed[keys.ACTION][~pad]
    assert loss(changed)["loss_tokens"].item() != ref["loss_tokens"].item()


def test_set_keys_and_missing_keys():
    policy = tiny_policy()
    batch = chunk_batch(16, horizon=3)
    loss = TokenLoss(policy)
    target = (batch[keys.ACTION] * 0.5).clamp(-1, 1)
    ref = loss(batch.clone().set(keys.ACTION, target))["loss_tokens"]
    loss.set_keys(action=keys.ACTION_TARGET)
    assert keys.ACTION_TARGET in loss.in_keys
    torch.testing.assert_close(loss(batch.clone().set(keys.ACTION_TARGET, target))["loss_tokens"], ref)
    with pytest.raises(KeyError, match="action_target"):
        loss(batch)
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    with pytest.raises(TypeError, match="TokenPolicy"):
        TokenLoss(torch.nn.Linear(2, 2))


def test_loss_matches_manual_cross_entropy():
    policy = tiny_policy(horizon=2)
    batch = chunk_batch(8, horizon=2).exclude(keys.ACTION_IS_PAD)
    tokens = policy.quantize(flatten_chunk(batch[keys.ACTION]))  # identity normalizer
    logits = policy.token_logits(batch[keys.OBSERVATION], tokens)
    manual = torch.nn.functional.cross_entropy(logits.flatten(0, 1), tokens.flatten())
    torch.testing.assert_close(TokenLoss(policy)(batch)["loss_tokens"], manual)


def test_end_to_end_with_demo_buffer_and_normalizer():
    demos = synthetic_demos()
    norm = Normalizer.fit(demos, action_low=torch.full((2,), -2.0), action_high=torch.full((2,), 2.0))
    policy = TokenPolicy(3, 2, horizon=2, normalizer=norm, **TINY)
    batch = demo_buffer(demos, batch_size=16, horizon=2, seed=0).sample()
    values = optimize(TokenLoss(policy), batch, "loss_tokens", steps=10, lr=1e-2)
    assert values[-1] < values[0]
    action = policy(batch.select(keys.OBSERVATION))[keys.ACTION]
    assert action.shape == (16, 2, 2) and (action.abs() <= 2.0).all()
