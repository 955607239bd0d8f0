"""PosteriorNoise / IsotropicNoise: the noise has covariance alpha^2 Cov in normalized units, fresh each sample,
reproducible from the generator state, storage untouched, replay buffers only."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv

from postbc.data.buffers import demo_buffer
from postbc.data.normalizer import Normalizer
from postbc.posterior import PosteriorEnsemble
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise
from tests.toy_envs import CountingEnv

H, A, D = 2, 2, 4
SCALE = 5.0  # action box [0, 10] -> half range 5


def box(obs_dim: int = 3) -> Normalizer:
    return Normalizer(torch.full((obs_dim,), -3.0), torch.full((obs_dim,), 5.0), torch.zeros(A), torch.full((A,), 10.0))


def covariances(n: int = 3) -> torch.Tensor:
    """n distinct full-rank covariances [n, D, D] with strong correlations (so L vs L^T or Cov vs L differ)."""
    gen = torch.Generator().manual_seed(1)
    m = torch.randn(n, D, D, generator=gen)
    return m @ m.mT / D + 0.05 * torch.eye(D)


def assert_cov_close(noise: torch.Tensor, expected: torch.Tensor, what: str) -> None:
    """Empirical covariance of ``noise [n, D]`` equals ``expected`` within 5 standard errors per entry.

    SE of a sample covariance entry: sqrt((S_ii S_jj + S_ij^2) / n) (Gaussian noise); at n = 20k this is
    about 1% of the variance scale, so a factor-alpha or units error, or L^T in place of L, fails.
    """
    n = noise.shape[0]
    emp = torch.cov(noise.T)
    diag = expected.diagonal()
    se = ((diag[:, None] * diag[None, :] + expected.square()) / n).sqrt()
    err = (emp - expected).abs()
    assert (err <= 5 * se + 1e-7).all(), f"{what}: max |emp - expected| / SE = {(err / se).max():.1f}"


def chunk_storage(cov: torch.Tensor) -> TensorDict:
    n = cov.shape[0]
    action = torch.rand(n, H, A) * 10  # env units
    obs = torch.rand(n, 3)
    return TensorDict(observation=obs, action=action, batch_size=[n])


def draw(rb: TensorDictReplayBuffer, n_per_row: int, rows: int):
    """Sample until every stored row has >= n_per_row draws; returns per-row normalized noise [n_per_row, D]."""
    out = [[] for _ in range(rows)]
    while min(sum(x.shape[0] for x in o) for o in [out[i] for i in range(rows)]) < n_per_row:
        batch = rb.sample()
        noise = ((batch["action_target"] - batch["action"]) / SCALE).flatten(-2)  # (B, D) normalized
        for i in range(rows):
            out[i].append(noise[batch["index"] == i])
    return [torch.cat(o)[:n_per_row] for o in out]


@pytest.mark.parametrize("form", ["deviations", "chol_full", "chol_diag", "cov_full", "cov_diag"])
def test_noise_covariance_matches_alpha2_cov(form):
    alpha, rows, n = 0.7, 3, 20_000
    cov = covariances(rows)
    td = chunk_storage(cov)
    if form == "deviations":  # K = 3 <= D = 4: rank-3 Cov = dev^T dev
        dev = torch.randn(rows, 3, D, generator=torch.Generator().manual_seed(2)) * 0.5  # (N, K, D)
        td["action_deviations"] = dev
        cov = dev.mT @ dev
    elif form == "chol_full":
        td["action_chol"] = torch.linalg.cholesky(cov)
    elif form == "chol_diag":
        cov = torch.diag_embed(cov.diagonal(dim1=-2, dim2=-1))
        td["action_chol"] = cov.diagonal(dim1=-2, dim2=-1).sqrt()  # (N, D) std
    elif form == "cov_full":
        td["action_cov"] = cov
    else:
        cov = torch.diag_embed(cov.diagonal(dim1=-2, dim2=-1))
        td["action_cov"] = cov.diagonal(dim1=-2, dim2=-1)  # (N, D) variances
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(rows),
        batch_size=8192,
        transform=PosteriorNoise(alpha, normalizer=box(), seed=0),
    )
    rb.extend(td)
    for i, noise in enumerate(draw(rb, n, rows)):
        assert noise.mean(0).abs().max() < 5 * (alpha**2 * cov[i].diagonal() / n).sqrt().max()
        assert_cov_close(noise, alpha**2 * cov[i], f"{form} row {i}")


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_ensemble_on_the_fly_matches_ensemble_cov(covariance):
    torch.manual_seed(0)
    alpha, n = 1.5, 20_000
    ens = PosteriorEnsemble(3, D, num_members=6, hidden_sizes=(16,), covariance=covariance, normalizer=box())
    obs = torch.rand(1, 3)
    td = TensorDict(observation=obs.expand(n, 3), action=torch.full((n, H, A), 5.0), batch_size=[n])
    t = PosteriorNoise(alpha, ensemble=ens, seed=0)  # normalizer taken from the ensemble
    with torch.enable_grad():
        out = t(td.clone())
    assert not out["action_target"].requires_grad
    noise = ((out["action_target"] - 5.0) / SCALE).flatten(-2)  # (n, D)
    cov = ens.posterior(obs)["cov"][0].detach()
    cov = cov if covariance == "full" else torch.diag(cov)
    assert_cov_close(noise, alpha**2 * cov, f"ensemble {covariance}")


def test_isotropic_units_on_a_box():
    """sigma-BC on an action box [0, 10]: the target's normalized std is sigma (env std 5 sigma)."""
    sigma, n = 0.1, 40_000
    td = TensorDict(action=torch.full((n, A), 3.0), batch_size=[n])
    out = IsotropicNoise(sigma, normalizer=box(), seed=0)(td)
    noise = (out["action_target"] - 3.0) / SCALE
    assert_cov_close(noise, sigma**2 * torch.eye(A), "isotropic")
    assert (out["action"] == 3.0).all()


def test_fresh_per_sample_and_per_row_and_storage_untouched():
    cov = covariances(3)
    td = chunk_storage(cov)
    td["action_chol"] = torch.linalg.cholesky(cov)
    stored = td.clone()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(3), batch_size=30, transform=PosteriorNoise(seed=0))
    rb.extend(td)
    b1, b2 = rb.sample(), rb.sample()
    assert (b1["action"] == stored["action"][b1["index"]]).all()
    for i in range(3):  # same row twice in one batch -> different noise; and across sample() calls
        t1 = b1["action_target"][b1["index"] == i]
        assert t1.shape[0] >= 2 and not torch.allclose(t1[0], t1[1])
        assert not torch.allclose(t1[0], b2["action_target"][b2["index"] == i][0])
    assert (rb.storage[:].exclude("index") == stored).all()  # nothing written back


def test_padded_entries_keep_the_original_action():
    is_pad = torch.tensor([[False, True], [False, False]])
    td = TensorDict(action=torch.rand(2, H, A), action_is_pad=is_pad, action_chol=torch.ones(2, D), batch_size=[2])
    out = PosteriorNoise(seed=0)(td.clone())
    assert (out["action_target"][is_pad] == td["action"][is_pad]).all()
    assert (out["action_target"][~is_pad] != td["action"][~is_pad]).all()


def test_generator_state_and_state_dict_round_trip():
    td = TensorDict(action=torch.zeros(16, H, A), action_chol=torch.ones(16, D), batch_size=[16])
    a, b = PosteriorNoise(seed=3), PosteriorNoise(seed=3)
    torch.testing.assert_close(a(td.clone())["action_target"], b(td.clone())["action_target"])
    a(td.clone())  # advance
    sd = a.state_dict()
    assert "generator_state" in sd
    expected = a(td.clone())["action_target"]
    c = PosteriorNoise(seed=99)
    c.load_state_dict(sd)
    torch.testing.assert_close(c(td.clone())["action_target"], expected)
    # a clone draws the same stream independently
    d = c.clone()
    torch.testing.assert_close(c(td.clone())["action_target"], d(td.clone())["action_target"])
    # isotropic: same handling
    i1 = IsotropicNoise(0.1, seed=4)
    i1(td.clone())
    i2 = IsotropicNoise(0.1, seed=5)
    i2.load_state_dict(i1.state_dict())
    torch.testing.assert_close(i1(td.clone())["action_target"], i2(td.clone())["action_target"])


def test_replay_buffer_checkpoint_restores_the_noise_stream():
    def make(seed):
        data = TensorDict(action=torch.zeros(8, H, A), action_chol=torch.ones(8, D), batch_size=[8])
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(8),
            sampler=SamplerWithoutReplacement(shuffle=False),
            batch_size=8,
            transform=PosteriorNoise(seed=seed),
        )
        rb.extend(data)
        return rb

    rb1 = make(0)
    rb1.sample()
    sd = rb1.state_dict()
    expected = rb1.sample()["action_target"]
    rb2 = make(1)
    rb2.load_state_dict(sd)
    torch.testing.assert_close(rb2.sample()["action_target"], expected)


def test_in_user_buffers_with_prefetch_and_demo_buffer():
    """A user's own TensorDictReplayBuffer (without-replacement sampler, prefetch threads) and the lead's
    chunked demo_buffer on annotated demos."""
    torch.manual_seed(0)
    n = 40
    demos = TensorDict(
        observation=torch.rand(n, 3), action=torch.rand(n, A) * 10, episode=torch.arange(n) // 10, batch_size=[n]
    )
    ens = PosteriorEnsemble(3, H * A, num_members=3, hidden_sizes=(8,), normalizer=box())
    ens.fit(demos, horizon=H, steps=5, batch_size=8, progress=False)
    ann = ens.annotate(demos, horizon=H)
    assert "action_deviations" in ann.keys()  # K = 3 <= D = 4
    rb = demo_buffer(ann, batch_size=16, horizon=H, transform=PosteriorNoise(0.5, normalizer=box(), seed=0), seed=0)
    batch = rb.sample()
    assert batch["action_target"].shape == batch["action"].shape == (16, H, A)
    user_rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n),
        sampler=SamplerWithoutReplacement(),
        batch_size=8,
        prefetch=2,
        transform=PosteriorNoise(ensemble=ens, seed=0),
    )
    rows = ann.exclude("action_deviations", "action_chol")
    rows.set("action", rows["action"].unsqueeze(1).expand(n, H, A).clone())  # (N, H, A)
    user_rb.extend(rows)
    with torch.enable_grad():
        for _ in range(3):
            b = user_rb.sample()
            assert b["action_target"].shape == (8, H, A) and not b["action_target"].requires_grad


def test_attached_to_an_env_raises():
    for t in (PosteriorNoise(seed=0), IsotropicNoise(0.1, seed=0)):
        with pytest.raises(RuntimeError, match="replay-buffer transform"):
            TransformedEnv(CountingEnv(), t)
    env = TransformedEnv(CountingEnv())
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        env.append_transform(PosteriorNoise(seed=0))


def test_malformed_shapes_name_the_key():
    base = TensorDict(action=torch.zeros(5, H, A), batch_size=[5])
    with pytest.raises(ValueError, match=r"'action_cov' has shape \(5, 4, 4, 1\)"):
        PosteriorNoise(seed=0)(base.clone().set("action_cov", torch.zeros(5, D, D, 1)))
    with pytest.raises(ValueError, match=r"'action_chol' has shape \(5, 3\)"):
        PosteriorNoise(seed=0)(base.clone().set("action_chol", torch.ones(5, 3)))
    with pytest.raises(ValueError, match=r"'action_cov' has shape \(5, 4, 3\)"):
        PosteriorNoise(seed=0)(base.clone().set("action_cov", torch.ones(5, 4, 3)))
    with pytest.raises(ValueError, match=r"'action_deviations' has shape \(5, 4\)"):
        PosteriorNoise(seed=0)(base.clone().set("action_deviations", torch.ones(5, 4)))
    with pytest.raises(KeyError, match="annotate"):
        PosteriorNoise(seed=0)(base.clone())
    with pytest.raises(KeyError, match="'action'"):
        IsotropicNoise(0.1, seed=0)(TensorDict(batch_size=[2]))
    with pytest.raises(ValueError, match="alpha"):
        PosteriorNoise(-1.0)


# --------------------------------------------------------------------------- BC limits and the beta mixture


def annotated_chunks(n: int, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    chol = torch.linalg.cholesky(covariances(1))[0]  # (D, D)
    is_pad = torch.zeros(n, H, dtype=torch.bool)
    is_pad[::7, 1] = True
    return TensorDict(
        action=torch.rand(n, H, A, generator=gen) * 10, action_chol=chol.expand(n, D, D), action_is_pad=is_pad,
        batch_size=[n],
    )  # fmt: skip


def test_alpha_zero_or_beta_zero_gives_bc_targets_bit_for_bit():
    td = annotated_chunks(500)
    norm = box()
    # the round trip through normalized units is not exact on these actions: a copy of it would fail below
    assert (norm.denormalize_action(norm.normalize_action(td["action"])) != td["action"]).any()
    for transform in (
        PosteriorNoise(0.0, normalizer=norm, seed=0),
        PosteriorNoise(0.8, beta=0.0, normalizer=norm, seed=0),
        IsotropicNoise(0.0, normalizer=norm, seed=0),
    ):
        out = transform(td.clone())
        assert torch.equal(out["action_target"], td["action"]), transform


def test_beta_one_keeps_every_random_draw():
    """beta=1 draws exactly what the transform drew before the option: the targets equal a hand computation
    from a generator of the same seed, and the generator ends in the same state."""
    td = annotated_chunks(64)
    norm, alpha = box(), 0.7
    t = PosteriorNoise(alpha, beta=1.0, normalizer=norm, seed=5)
    out = t(td.clone())
    gen = torch.Generator().manual_seed(5)
    w = torch.randn((64, D), generator=gen)  # the one draw per sample
    flat = norm.normalize_action(td["action"]).flatten(-2) + alpha * (td["action_chol"] @ w.unsqueeze(-1)).squeeze(-1)
    expected = norm.denormalize_action(flat.unflatten(-1, (H, A)))
    expected = torch.where(td["action_is_pad"].unsqueeze(-1), td["action"], expected)
    assert torch.equal(out["action_target"], expected)
    assert torch.equal(t.generator.get_state(), gen.get_state())
    assert torch.equal(PosteriorNoise(alpha, normalizer=norm, seed=5)(td.clone())["action_target"], expected)


@pytest.mark.parametrize("beta", [0.3, 0.8])
def test_beta_mixture_noises_a_beta_fraction_with_the_full_covariance(beta):
    n, alpha = 20_000, 0.7
    cov = covariances(1)[0]
    td = TensorDict(action=torch.full((n, H, A), 4.0), action_chol=torch.linalg.cholesky(cov).expand(n, D, D),
                    batch_size=[n])  # fmt: skip
    out = PosteriorNoise(alpha, beta=beta, normalizer=box(), seed=1)(td)
    noise = ((out["action_target"] - 4.0) / SCALE).flatten(-2)  # (n, D)
    noised = (noise != 0).any(-1)
    assert ((noise == 0).all(-1) | (noise != 0).all(-1)).all()  # a sample is noised whole, or not at all
    frac, se = noised.float().mean().item(), (beta * (1 - beta) / n) ** 0.5
    assert abs(frac - beta) < 4 * se, (frac, beta, se)  # binomial tolerance (4 SE, 0.013 at beta=0.3)
    assert_cov_close(noise[noised], alpha**2 * cov, f"beta={beta} noised samples")
    assert "beta=" in repr(PosteriorNoise(beta=beta)) and "beta" not in repr(PosteriorNoise())
    with pytest.raises(ValueError, match="beta"):
        PosteriorNoise(beta=1.5)


def test_torchrl_in_keys_out_keys_name_the_action_and_the_target_and_non_finite_scales_are_refused():
    from postbc.transforms import IsotropicNoise, PosteriorNoise

    iso = IsotropicNoise(0.1, in_keys=["clean"], out_keys=[("noised", "target")], seed=0)
    assert iso.action_key == "clean" and iso.out_key == ("noised", "target")
    assert iso.in_keys == ["clean"] and iso.out_keys == [("noised", "target")]
    post = PosteriorNoise(1.0, in_keys=["clean"], out_keys=["target"], seed=0)
    assert (post.action_key, post.out_key) == ("clean", "target")
    with pytest.raises(ValueError, match="in_keys takes a list of one key"):
        IsotropicNoise(0.1, in_keys=["a", "b"])
    with pytest.raises(ValueError, match="sigma must be a finite number"):
        IsotropicNoise(float("nan"))
    with pytest.raises(ValueError, match="alpha must be a finite number"):
        PosteriorNoise(float("inf"))
