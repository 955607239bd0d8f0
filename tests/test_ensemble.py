"""PosteriorEnsemble: bootstrap variance where data is sparse, the mean fits, Cov definitions, annotation."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from postbc import keys
from postbc.data.normalizer import Normalizer
from postbc.posterior import PosteriorEnsemble
from postbc.posterior import ensemble as ensemble_mod
from postbc.posterior.stacked import StackedMLP, psd_factor

# --------------------------------------------------------------------------- synthetic 1-D data

DENSE_EPISODES, DENSE_LEN, SPARSE_POINTS = 20, 20, 8


def sparse_dense_demos(seed: int = 0) -> TensorDict:
    """a = sin(3 s) + N(0, 0.1^2). Dense: 20 episodes x 20 steps on s in [-1, 0] (400 rows, 400 per unit
    of s); sparse: 8 one-step episodes on s in [0.5, 1] (16 per unit). Rows of an episode are contiguous."""
    gen = torch.Generator().manual_seed(seed)
    dense = torch.sort(torch.rand(DENSE_EPISODES, DENSE_LEN, generator=gen) - 1.0, dim=1).values.reshape(-1)
    sparse = torch.rand(SPARSE_POINTS, generator=gen) * 0.5 + 0.5
    s = torch.cat([dense, sparse]).unsqueeze(-1)  # (N, 1)
    a = torch.sin(3 * s) + 0.1 * torch.randn(s.shape, generator=gen)  # (N, 1)
    episode = torch.cat(
        [torch.arange(DENSE_EPISODES).repeat_interleave(DENSE_LEN), DENSE_EPISODES + torch.arange(SPARSE_POINTS)]
    )
    return TensorDict(observation=s, action=a, episode=episode, batch_size=[s.shape[0]])


DENSE_Q = torch.linspace(-0.9, -0.1, 17).unsqueeze(-1)
SPARSE_Q = torch.linspace(0.55, 0.95, 17).unsqueeze(-1)

# Ratio of mean variances sparse/dense. A bootstrap mean's variance scales like noise^2 / (local count),
# and the local density differs 25x (400 vs 16 rows per unit of s); we require 10x (measured ~50x with
# these seeds) plus an absolute floor on the sparse std, so that identical members (variance ~0 everywhere,
# where a ratio of two tiny numbers could be anything) fail as well.
MIN_RATIO = 10.0
MIN_SPARSE_STD = 0.05


def fit_small(demos, bootstrap="trajectory", seed=0, steps=1500, **kw):
    ens = PosteriorEnsemble(1, 1, num_members=16, hidden_sizes=(64, 64), **kw)
    return ens.fit(demos, bootstrap=bootstrap, steps=steps, batch_size=128, lr=3e-3, seed=seed, progress=False)


def variance_check(ens) -> tuple[bool, float, float]:
    with torch.no_grad():
        var_dense = ens.posterior(DENSE_Q)["cov"].mean().item()
        var_sparse = ens.posterior(SPARSE_Q)["cov"].mean().item()
    ok = var_sparse / var_dense >= MIN_RATIO and math.sqrt(var_sparse) >= MIN_SPARSE_STD
    return ok, var_dense, var_sparse


@pytest.mark.parametrize("bootstrap", ["trajectory", "transition"])
def test_variance_is_larger_where_data_is_sparse_and_mean_fits(bootstrap):
    demos = sparse_dense_demos()
    ens = fit_small(demos, bootstrap=bootstrap)
    ok, var_dense, var_sparse = variance_check(ens)
    assert ok, f"sparse/dense variance ratio {var_sparse / var_dense:.1f}, sparse std {math.sqrt(var_sparse):.3f}"
    with torch.no_grad():
        mean = ens(TensorDict(observation=DENSE_Q, batch_size=[17]))["action_mean"]
        # dense region: 400 rows of noise 0.1 -> the mean is within 0.05 of sin(3s)
        assert (mean - torch.sin(3 * DENSE_Q)).abs().max() < 0.05
        # on the data itself (incl. the sparse points): RMS residual near the noise level 0.1
        resid = ens(demos.select("observation").clone())["action_mean"] - demos["action"]
        assert resid.square().mean().sqrt() < 0.15


def test_broken_bootstrap_fails_the_variance_check(monkeypatch):
    """Same data and same init for every member (a broken bootstrap) must fail the check above."""
    demos = sparse_dense_demos()

    def same_rows(self, demos, n, bootstrap, gen):
        return torch.arange(n).expand(self.num_members, n), torch.full((self.num_members,), n)

    original_reset = StackedMLP.reset_parameters

    def same_init(self, generator=None):
        original_reset(self, generator)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(p[:1].expand_as(p))

    monkeypatch.setattr(PosteriorEnsemble, "_resample", same_rows)
    monkeypatch.setattr(StackedMLP, "reset_parameters", same_init)
    ok, var_dense, var_sparse = variance_check(fit_small(demos, bootstrap="transition"))
    assert not ok, f"broken bootstrap passed: dense {var_dense:.2e}, sparse {var_sparse:.2e}"


def test_stacked_members_are_independent_mlps():
    torch.manual_seed(0)
    net = StackedMLP(3, 2, num_members=4, hidden_sizes=(5, 6))
    x = torch.randn(7, 3)
    out = net(x)  # (K, M, 2)
    for k in range(4):
        seq = nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 6), nn.ReLU(), nn.Linear(6, 2))
        with torch.no_grad():
            for lin, w, b in zip(seq[::2], net.weights, net.biases):
                lin.weight.copy_(w[k].T)
                lin.bias.copy_(b[k, 0])
        torch.testing.assert_close(out[k], seq(x))
    # per-member inputs [K, M, in] go through baddbmm and agree with the shared-input path
    torch.testing.assert_close(net(x.expand(4, 7, 3)), out)
    # member 0's loss moves only member 0's parameters
    out[0].sum().backward()
    for w in net.weights:
        assert w.grad[1:].abs().max() == 0 and w.grad[0].abs().max() > 0
    # the cache-blocked path (groups of G < K members per batched call) computes the same thing
    grouped = StackedMLP(3, 2, num_members=4, hidden_sizes=(5, 6), group_floats=7 * 6 * 3)
    grouped.load_state_dict(net.state_dict())
    assert grouped.group_size(7) == 3  # groups of 3 + 1
    net.zero_grad()
    for model in (net, grouped):
        y = model(x.expand(4, 7, 3).clone())
        (y * torch.arange(1.0, 5.0).view(4, 1, 1)).sum().backward()
    torch.testing.assert_close(grouped(x), net(x))
    for p, q in zip(net.parameters(), grouped.parameters()):
        torch.testing.assert_close(p.grad, q.grad)


def box_normalizer(obs_dim: int, action_dim: int) -> Normalizer:
    return Normalizer(
        torch.full((obs_dim,), -3.0),
        torch.full((obs_dim,), 5.0),
        torch.zeros(action_dim),
        torch.full((action_dim,), 10.0),
    )


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_forward_keys_units_and_cov_definition(covariance):
    torch.manual_seed(0)
    norm = box_normalizer(3, 2)
    ens = PosteriorEnsemble(3, 4, num_members=5, hidden_sizes=(8,), covariance=covariance, normalizer=norm)
    obs = torch.rand(2, 3, 3) * 8 - 3  # (B1, B2, obs)
    out = ens(TensorDict(observation=obs, batch_size=[2, 3]))
    preds = ens.members(obs)  # (K, 2, 3, D) normalized
    flat_preds = preds.reshape(5, 6, 4)
    cov = torch.stack([torch.cov(flat_preds[:, i].T) for i in range(6)]).reshape(2, 3, 4, 4)  # unbiased /(K-1)
    expected = cov if covariance == "full" else cov.diagonal(dim1=-2, dim2=-1)
    torch.testing.assert_close(out["action_cov"], expected, rtol=1e-4, atol=1e-6)
    # mean in env units, flat [*B, D]: chunk (H=2, A=2) denormalized per action dim
    mean_env = preds.mean(0).unflatten(-1, (2, 2)) * 5.0 + 5.0
    torch.testing.assert_close(out["action_mean"], mean_env.flatten(-2))


@pytest.mark.parametrize("num_members", [3, 8])
def test_annotate_factors(num_members):
    torch.manual_seed(0)
    demos = TensorDict(
        observation=torch.randn(30, 2), action=torch.randn(30, 2), episode=torch.arange(30) // 10, batch_size=[30]
    )
    ens = PosteriorEnsemble(2, 4, num_members=num_members, hidden_sizes=(16,))
    ens.fit(demos, horizon=2, steps=20, batch_size=16, progress=False)
    ann = ens.annotate(demos, horizon=2, batch_size=7, store_cov=True)
    cov = ann["action_cov"]  # (N, D, D)
    chol = ann["action_chol"]
    assert chol.shape == (30, 4, 4) and "action" in ann.keys() and "action_chol" not in demos.keys()
    torch.testing.assert_close(chol @ chol.mT, cov, atol=1e-5, rtol=1e-4)
    if num_members <= 4:  # K <= D: exact deviations, Cov = dev^T dev
        dev = ann["action_deviations"]
        assert dev.shape == (30, num_members, 4)
        torch.testing.assert_close(dev.mT @ dev, cov)
    else:
        assert "action_deviations" not in ann.keys()
    diag = PosteriorEnsemble(2, 4, num_members=num_members, hidden_sizes=(16,), covariance="diag")
    diag.load_state_dict(ens.state_dict())
    ann_d = diag.annotate(demos, horizon=2)
    torch.testing.assert_close(ann_d["action_chol"].square(), cov.diagonal(dim1=-2, dim2=-1), atol=1e-6, rtol=1e-4)
    assert "action_deviations" not in ann_d.keys()
    with pytest.raises(ValueError, match="horizon"):
        ens.annotate(demos, horizon=3)  # D=4 is not 3 steps
    with pytest.raises(ValueError, match="horizon"):  # with a normalizer A=2 is known, so H=2 is too
        PosteriorEnsemble(2, 4, num_members=2, normalizer=Normalizer.identity(2, 2)).annotate(demos, horizon=1)


def test_psd_factor_singular_and_zero():
    v = torch.randn(3, 5, 2)
    cov = v @ v.mT  # (3, 5, 5) rank 2
    cov = torch.cat([cov, torch.zeros(1, 5, 5)])
    L = psd_factor(cov)
    torch.testing.assert_close(L @ L.mT, cov, atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="square"):
        psd_factor(torch.zeros(3, 4))


def test_padded_chunk_entries_are_masked():
    """Pre-chunked demos whose padded entries hold 1e3: a masked loss never sees them."""
    n = 64
    obs = torch.rand(n, 1) * 2 - 1
    action = torch.zeros(n, 2, 1)  # (N, H, A)
    is_pad = torch.zeros(n, 2, dtype=torch.bool)
    is_pad[::2, 1] = True
    action[is_pad] = 1e3
    demos = TensorDict(observation=obs, action=action, action_is_pad=is_pad, episode=torch.arange(n), batch_size=[n])
    ens = PosteriorEnsemble(1, 2, num_members=4, hidden_sizes=(16,))
    ens.fit(demos, horizon=2, steps=200, batch_size=32, lr=1e-2, progress=False)
    with torch.no_grad():
        assert ens.members(obs).abs().max() < 1.0


def test_horizon_chunking_from_flat_demos_and_gaussian_head():
    torch.manual_seed(0)
    s = torch.rand(60, 1) * 2 - 1
    demos = TensorDict(observation=s, action=torch.cat([s, -s], -1), episode=torch.arange(60) // 6, batch_size=[60])
    norm = Normalizer.identity(1, 2)
    ens = PosteriorEnsemble(1, 6, num_members=4, hidden_sizes=(32,), gaussian=True, normalizer=norm)  # H=3, A=2
    assert ens.horizon == 3
    ens.fit(demos, horizon=3, steps=300, batch_size=32, lr=3e-3, progress=False)
    with torch.no_grad():
        out = ens(TensorDict(observation=s, batch_size=[60]))
    assert out["action_mean"].shape == (60, 6) and out["action_cov"].shape == (60, 6, 6)
    # step 0 of each chunk is the current action: fits a = (s, -s)
    assert (out["action_mean"][:, :2] - demos["action"]).abs().mean() < 0.1
    # Cov is the spread of the member means only (no Gaussian-head variances added)
    dev = ens.posterior(s)["deviations"]
    torch.testing.assert_close(out["action_cov"], dev.mT @ dev)


def test_noise_bootstrap_runs_and_errors():
    demos = sparse_dense_demos()
    ens = PosteriorEnsemble(1, 1, num_members=4, hidden_sizes=(16,))
    ens.fit(demos, bootstrap="noise", steps=10, batch_size=16, progress=False)
    with pytest.raises(ValueError, match="bootstrap"):
        ens.fit(demos, bootstrap="bayes", steps=1, progress=False)
    with pytest.raises(ValueError, match="num_members"):
        PosteriorEnsemble(1, 1, num_members=1)
    with pytest.raises(ValueError, match="covariance"):
        PosteriorEnsemble(1, 1, covariance="banded")
    with pytest.raises(ValueError, match="action_dim"):
        PosteriorEnsemble(1, 3, normalizer=Normalizer.identity(1, 2))
    with pytest.raises(ValueError, match="fit"):
        PosteriorEnsemble(1, 2, num_members=2).fit(demos, steps=1, progress=False)  # D=2 but A=1, H=1
    with pytest.raises(KeyError, match="episode"):
        ens.fit(demos.exclude(keys.EPISODE), bootstrap="trajectory", steps=1, progress=False)
    with pytest.raises(KeyError, match="observation"):
        ens(TensorDict(batch_size=[2]))


def test_fit_is_reproducible():
    demos = sparse_dense_demos()
    a = PosteriorEnsemble(1, 1, num_members=3, hidden_sizes=(8,)).fit(demos, steps=20, seed=3, progress=False)
    b = PosteriorEnsemble(1, 1, num_members=3, hidden_sizes=(8,)).fit(demos, steps=20, seed=3, progress=False)
    with torch.no_grad():
        torch.testing.assert_close(a.members(DENSE_Q), b.members(DENSE_Q))


def test_module_has_no_python_loop_over_members():
    """The K members live in stacked tensors, not K submodules."""
    ens = PosteriorEnsemble(2, 2, num_members=7, hidden_sizes=(4, 4))
    assert all(p.shape[0] == 7 for p in ens.net.parameters())
    assert not any(isinstance(m, nn.Linear) for m in ens.modules())
    assert ensemble_mod.StackedMLP is StackedMLP
