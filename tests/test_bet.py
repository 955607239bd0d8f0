"""BeTPolicy / BeTLoss / kmeans: contract, multimodality, loss behaviour, explicit bin fitting."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from postbc import keys
from postbc.data.buffers import chunk_demos, demo_buffer
from postbc.data.normalizer import Normalizer
from postbc.losses.bet import BeTLoss, focal_loss
from postbc.modules.bet import BeTPolicy
from postbc.modules.kmeans import kmeans
from tests.contract import box_normalizer, check_policy_contract
from tests.loss_contract import check_loss_contract, optimize

TINY = dict(num_bins=6, width=16, depth=1, num_heads=2, dropout=0.0)


def chunk_batch(n=32, obs_dim=3, horizon=3, action_dim=2, obs_history=None, seed=0, low=-1.0, high=1.0):
    """A demo_buffer-style sample: observation (history), action chunk, pad mask (a few rows end early)."""
    g = torch.Generator().manual_seed(seed)
    obs_shape = (n, obs_history, obs_dim) if obs_history else (n, obs_dim)
    action = low + (high - low) * torch.rand(n, horizon, action_dim, generator=g)  # (n, H, A)
    is_pad = torch.zeros(n, horizon, dtype=torch.bool)
    is_pad[: n // 4, -1] = True  # a quarter of the rows end one step early
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(obs_shape, generator=g),
            keys.ACTION: action,
            keys.ACTION_IS_PAD: is_pad,
        },
        batch_size=[n],
    )


def fitted_policy(obs_history=None, horizon=3, seed=0, **kw):
    torch.manual_seed(seed)
    policy = BeTPolicy(3, 2, horizon=horizon, obs_history=obs_history or 1, **{**TINY, **kw})
    batch = chunk_batch(64, horizon=horizon, obs_history=obs_history, seed=seed)
    return policy.fit_bins(batch[keys.ACTION], batch[keys.ACTION_IS_PAD]), batch


# ----------------------------------------------------------------------------------------- k-means
def test_kmeans_recovers_separated_clusters_and_is_seeded():
    g = torch.Generator().manual_seed(0)
    true = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [0.0, -1.0, -0.5]])
    labels_true = torch.arange(4).repeat_interleave(50)  # (200,)
    x = true[labels_true] + 0.05 * torch.randn(200, 3, generator=g)  # (200, 3)
    centers, labels = kmeans(x, 4, seed=0)
    # every true centre has a fitted centre within 0.05, and each cluster maps to exactly one label
    err = torch.cdist(true, centers).min(-1).values
    assert err.max() < 0.05, err
    for k in range(4):
        assert labels[labels_true == k].unique().numel() == 1
    assert labels.unique().numel() == 4
    again, _ = kmeans(x, 4, seed=0)
    torch.testing.assert_close(again, centers, rtol=0, atol=0)


def test_kmeans_errors():
    with pytest.raises(ValueError, match="fewer than num_clusters"):
        kmeans(torch.randn(3, 2), 4)
    with pytest.raises(ValueError, match=r"\[N, D\]"):
        kmeans(torch.randn(3), 2)
    centers, _ = kmeans(torch.zeros(5, 2), 3)  # duplicates only: still runs, centres are the point
    assert torch.equal(centers, torch.zeros(3, 2))


# ----------------------------------------------------------------------------------------- fitting
def test_forward_before_fit_bins_raises():
    policy = BeTPolicy(3, 2, horizon=3, **TINY)
    batch = chunk_batch()
    with pytest.raises(RuntimeError, match="fit_bins"):
        policy(batch.select(keys.OBSERVATION))
    with pytest.raises(RuntimeError, match="fit_bins"):
        policy.sample(batch, num_samples=2)
    with pytest.raises(RuntimeError, match="fit_bins"):
        BeTLoss(policy)(batch)


def test_fit_bins_normalizes_drops_padded_chunks_and_checks_shapes():
    norm = box_normalizer(3, 2)  # action box [0, 10]
    policy = BeTPolicy(3, 2, horizon=2, normalizer=norm, num_bins=2, width=16, depth=1, num_heads=2)
    actions = torch.cat([torch.full((10, 2, 2), 2.0), torch.full((10, 2, 2), 8.0), torch.full((5, 2, 2), 1e4)])
    is_pad = torch.zeros(25, 2, dtype=torch.bool)
    is_pad[20:, 1] = True  # the outliers are padded chunks: left out
    policy.fit_bins(actions, is_pad)
    assert bool(policy.bins_fitted)
    centers = policy.bin_centers.sort(0).values  # normalized: 2 -> -0.6, 8 -> 0.6
    torch.testing.assert_close(centers, torch.tensor([[-0.6] * 4, [0.6] * 4]))
    with pytest.raises(ValueError, match=r"\[N, H=2, A=2\]"):
        policy.fit_bins(torch.zeros(25, 3, 2))
    with pytest.raises(ValueError, match="fewer than num_bins"):
        policy.fit_bins(actions[:1])


# ----------------------------------------------------------------------------------------- contract
@pytest.mark.parametrize("obs_history", [None, 3])
def test_policy_contract(obs_history):
    torch.manual_seed(0)
    To = obs_history or 1
    policy = BeTPolicy(3, 2, horizon=2, obs_history=To, normalizer=box_normalizer(3, 2), **TINY)
    policy.fit_bins(torch.rand(40, 2, 2) * 10)  # env units, box [0, 10]

    def make_fresh():
        return BeTPolicy(3, 2, horizon=2, obs_history=To, **TINY)

    check_policy_contract(policy, make_fresh, obs_history=obs_history)
    assert policy.supports_noise is False
    assert (policy.obs_dim, policy.action_dim, policy.horizon) == (3, 2, 2)


def test_observation_layout_is_checked():
    policy, _ = fitted_policy(obs_history=4)
    with pytest.raises(ValueError, match=r"\[\*B, To, D\]"):
        policy(TensorDict({keys.OBSERVATION: torch.randn(5, 3)}, batch_size=[5]))
    with pytest.raises(KeyError, match="observation"):
        policy.sample(TensorDict({}, batch_size=[5]), num_samples=2)


def test_temperature_zero_is_argmax():
    policy, batch = fitted_policy()
    policy.temperature = 0.0
    samples = policy.sample(batch[:4], num_samples=5)  # (5, 4, H, A)
    torch.testing.assert_close(samples, samples[:1].expand_as(samples), rtol=0, atol=0)


# ----------------------------------------------------------------------------------------- multimodality
def bimodal_data(n=512, seed=0):
    """Obs x0=-1: two equally likely actions (+0.8, +0.5) / (-0.8, -0.5); obs x0=+1: one action (0, -0.6)."""
    g = torch.Generator().manual_seed(seed)
    which = torch.arange(n) % 2  # 0: bimodal observation, 1: unimodal observation
    sign = (torch.rand(n, generator=g) < 0.5).float() * 2 - 1
    bimodal = torch.stack([0.8 * sign, 0.5 * sign], -1)  # (n, 2)
    unimodal = torch.tensor([0.0, -0.6]).expand(n, 2)
    action = torch.where(which[:, None] == 0, bimodal, unimodal) + 0.03 * torch.randn(n, 2, generator=g)
    obs = torch.stack([which.float() * 2 - 1, torch.zeros(n)], -1)  # (n, 2)
    return TensorDict({keys.OBSERVATION: obs, keys.ACTION: action.unsqueeze(1)}, batch_size=[n])  # action (n, 1, 2)


def mode_shares(actions: torch.Tensor) -> dict[str, float]:
    x, y = actions[..., 0].flatten(), actions[..., 1].flatten()
    return {
        "pos": (x > 0.4).float().mean().item(),
        "neg": (x < -0.4).float().mean().item(),
        "mid": (x.abs() <= 0.4).float().mean().item(),
        "agree": (x * y > 0).float().mean().item(),  # the two coordinates come from the same mode
    }


def test_bet_samples_both_modes():
    """Measured (seeds 0-4, 150 Adam steps): pos/neg 0.40-0.59 each, mid <= 0.007, agree >= 0.996,
    unimodal observation within 0.2 of its action >= 0.994.

    A policy stuck on one bin (or one mode) fails the >= 0.3 shares, one that averages the modes
    fails ``mid < 0.15``, one that ignores the observation puts 1/3 of its mass in the middle.
    """
    torch.manual_seed(0)
    data = bimodal_data()
    policy = BeTPolicy(2, 2, num_bins=8, width=32, depth=1, num_heads=2, dropout=0.0).fit_bins(data[keys.ACTION])
    optimize(BeTLoss(policy), data, "loss_bet", steps=150, lr=3e-3)
    policy.eval()
    obs = TensorDict({keys.OBSERVATION: torch.tensor([[-1.0, 0.0], [1.0, 0.0]])}, batch_size=[2])
    with torch.no_grad():
        samples = policy.sample(obs, num_samples=1000)  # (1000, 2, 1, 2)
    shares = mode_shares(samples[:, 0])
    assert shares["pos"] >= 0.3 and shares["neg"] >= 0.3, shares
    assert shares["mid"] < 0.15, shares
    assert shares["agree"] >= 0.9, shares
    # the unimodal observation is not confused with the bimodal one
    near = (samples[:, 1, 0] - torch.tensor([0.0, -0.6])).norm(dim=-1) < 0.2
    assert near.float().mean() >= 0.9
    # the tolerances bite: always taking the most likely bin collapses onto one mode
    policy.temperature = 0.0
    with torch.no_grad():
        greedy = mode_shares(policy.sample(obs, num_samples=200)[:, 0])
    assert max(greedy["pos"], greedy["neg"]) == 1.0, greedy


# ----------------------------------------------------------------------------------------- loss
def test_bins_stay_fixed_buffers_while_the_loss_trains_the_network():
    """BeT-specific, on an observation history; the generic loss checks are in test_shared_loss_contract."""
    policy, batch = fitted_policy(obs_history=2)
    centers = policy.bin_centers.clone()
    assert not any("bin_centers" in n for n, _ in policy.named_parameters())
    optimize(BeTLoss(policy), batch, "loss_bet", steps=5, lr=1e-2)
    assert policy.head.weight.grad.abs().sum() > 0
    assert policy.bin_centers.grad is None and torch.equal(policy.bin_centers, centers)


@pytest.mark.parametrize("normalizer", [None, "box"])
def test_shared_loss_contract(normalizer):
    torch.manual_seed(0)
    norm = box_normalizer(3, 2) if normalizer else None
    policy = BeTPolicy(3, 2, horizon=3, normalizer=norm, **TINY)
    low, high = (0.0, 10.0) if normalizer else (-1.0, 1.0)
    policy.fit_bins(chunk_batch(64, horizon=3, low=low, high=high)[keys.ACTION])
    start, end = check_loss_contract(BeTLoss(policy), loss_key="loss_bet")
    assert end < 0.7 * start


def test_padded_targets_change_nothing():
    policy, batch = fitted_policy()
    loss = BeTLoss(policy)
    ref = loss(batch)
    changed = batch.clone()
    pad = changed[keys.ACTION_IS_PAD]
    changed[keys.ACTION][pad] = 123.0  # padded steps hold garbage
    got = loss(changed)
    for key in ref.keys():
        torch.testing.assert_close(got[key], ref[key], rtol=0, atol=0)
    # ...whereas changing a valid target does change the loss
    changed[keys.ACTION][~pad] += 0.3
    assert loss(changed)["loss_bet"].item() != ref["loss_bet"].item()


def test_set_keys_and_missing_keys():
    policy, batch = fitted_policy()
    loss = BeTLoss(policy)
    target = (batch[keys.ACTION] + 0.2).clamp(-1, 1)
    ref = loss(batch.clone().set(keys.ACTION, target))["loss_bet"]
    loss.set_keys(action=keys.ACTION_TARGET)
    assert keys.ACTION_TARGET in loss.in_keys
    got = loss(batch.clone().set(keys.ACTION_TARGET, target))["loss_bet"]
    torch.testing.assert_close(got, ref)
    with pytest.raises(KeyError, match="action_target"):
        loss(batch)
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    no_pad = batch.exclude(keys.ACTION_IS_PAD).set(keys.ACTION_TARGET, target)
    assert torch.isfinite(loss(no_pad)["loss_bet"])  # the pad mask is optional
    with pytest.raises(TypeError, match="BeTPolicy"):
        BeTLoss(torch.nn.Linear(2, 2))


def test_focal_loss_downweights_easy_examples():
    logits = torch.tensor([[3.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    target = torch.tensor([0, 0])
    ce = focal_loss(logits, target, gamma=0.0)
    fl = focal_loss(logits, target, gamma=2.0)
    torch.testing.assert_close(ce, torch.nn.functional.cross_entropy(logits, target, reduction="none"))
    p = torch.softmax(logits, -1)[:, 0]
    torch.testing.assert_close(fl, (1 - p) ** 2 * ce)
    assert fl[0] / ce[0] < fl[1] / ce[1]  # the confident row is down-weighted more


def synthetic_demos(num_episodes=4, length=10, obs_dim=3, action_dim=2, seed=0):
    """A flat demos TensorDict in the collect_demos layout (observation, action, episode)."""
    g = torch.Generator().manual_seed(seed)
    n = num_episodes * length
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(n, obs_dim, generator=g) * 2 + 1,
            keys.ACTION: torch.rand(n, action_dim, generator=g) * 4 - 2,
            keys.EPISODE: torch.arange(n) // length,
        },
        batch_size=[n],
    )


def test_end_to_end_with_demo_buffer_history_and_normalizer():
    """chunk_demos -> fit_bins, demo_buffer(obs_history=3) sample -> BeTLoss step -> act on the sample."""
    demos = synthetic_demos()
    norm = Normalizer.fit(demos, action_low=torch.full((2,), -2.0), action_high=torch.full((2,), 2.0))
    torch.manual_seed(0)
    policy = BeTPolicy(3, 2, horizon=2, obs_history=3, normalizer=norm, **TINY)
    rows = chunk_demos(demos, horizon=2, obs_history=3)
    policy.fit_bins(rows[keys.ACTION], rows[keys.ACTION_IS_PAD])
    batch = demo_buffer(demos, batch_size=16, horizon=2, obs_history=3, seed=0).sample()
    values = optimize(BeTLoss(policy), batch, "loss_bet", steps=10, lr=1e-2)
    assert values[-1] < values[0]
    action = policy(batch.select(keys.OBSERVATION))[keys.ACTION]
    assert action.shape == (16, 2, 2) and (action.abs() <= 2.0).all()
