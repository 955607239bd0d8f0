"""PosteriorEnsemble early stopping on out-of-bag episodes and its calibration diagnostics.

Every number quoted in a comment was measured with these seeds on a 2-core CPU (torch 2.13).
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from tensordict import TensorDict

from postbc.posterior import CALIBRATION_BAND, FIT_FORMAT_VERSION, FitReport, PosteriorEnsemble, noise_scale_report

SIGMA = 0.1  # the demonstrator's noise on the synthetic tasks


def truth(s: torch.Tensor) -> torch.Tensor:
    return torch.sin(3 * s[:, :1]) * torch.cos(2 * s[:, 1:2])  # (N, 1)


def drifting_task(episodes: int, length: int, seed: int, noise: float = SIGMA) -> TensorDict:
    """2-D states drifting in straight lines from a uniform start in [-1, 1]^2; a = truth(s) + N(0, noise^2)."""
    gen = torch.Generator().manual_seed(seed)
    start = torch.rand(episodes, 1, 2, generator=gen) * 2 - 1
    velocity = torch.randn(episodes, 1, 2, generator=gen) * 0.05
    s = (start + velocity * torch.arange(length).view(1, length, 1)).reshape(-1, 2)  # (E*T, 2)
    a = truth(s) + noise * torch.randn(s.shape[0], 1, generator=gen)
    episode = torch.arange(episodes).repeat_interleave(length)
    return TensorDict(observation=s, action=a, episode=episode, batch_size=[s.shape[0]])


def quiet_fit(ens: PosteriorEnsemble, demos: TensorDict, **kw) -> PosteriorEnsemble:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ens.fit(demos, progress=False, **kw)


# --------------------------------------------------------------------------- the scale and the step cap


def test_oob_stopping_makes_the_scale_independent_of_the_step_cap():
    """S and 4S max steps: the out-of-bag rule moves the demo-state std by < 25% (measured 0.0741 -> 0.0751,
    +1.3%); the old fixed-step rule, on the same data and seeds, by more (0.0615 -> 0.0956, +55%), so the
    check can fail."""
    demos = drifting_task(20, 10, seed=0)
    std = {}
    for stopping in ("oob", "steps"):
        for cap in (1000, 4000):
            ens = PosteriorEnsemble(2, 1, num_members=8, hidden_sizes=(64, 64))
            quiet_fit(ens, demos, steps=cap, batch_size=64, lr=1e-2, seed=0, stopping=stopping)
            std[stopping, cap] = ens.fit_report.demo_std_median
    change = {rule: abs(std[rule, 4000] / std[rule, 1000] - 1) for rule in ("oob", "steps")}
    assert change["oob"] < 0.25, (change, std)
    assert change["steps"] > 0.25, (change, std)


def test_each_member_keeps_its_parameters_at_its_lowest_out_of_bag_loss():
    """A member that stopped at step t equals member l of a fixed-step fit of t steps (the minibatch draws are
    the same, so this is exact); members with no out-of-bag episode take the median of the others' steps; a
    sharded fit gives the same members."""
    demos = drifting_task(3, 12, seed=1)  # 3 episodes: some of K=12 resamples hold all three
    kw = {"batch_size": 16, "lr": 1e-2, "seed": 2, "eval_every": 10, "patience": 5}
    ens = quiet_fit(PosteriorEnsemble(2, 1, num_members=12, hidden_sizes=(16,)), demos, steps=400, **kw)
    report = ens.fit_report
    assert isinstance(report, FitReport) and report.format_version == FIT_FORMAT_VERSION == 2
    assert report.stopping == "oob" and report.no_oob_members, report  # the fallback is exercised
    stops = torch.tensor(report.stop_steps)
    with_oob = torch.tensor([m not in report.no_oob_members for m in range(12)])
    assert (stops % 10 == 0).all() and (stops > 0).all() and stops.max() <= report.steps_run <= 400
    assert (stops[~with_oob] == stops[with_oob].median()).all()  # the lower median: one of the steps
    assert len(set(stops.tolist())) > 1  # members do stop at different steps
    assert all(math.isfinite(x) for x in torch.tensor(report.oob_loss)[with_oob].tolist())
    obs = torch.rand(9, 2) * 2 - 1
    preds = ens.members(obs).detach()  # (K, 9, 1)
    for step in sorted(set(stops.tolist())):
        ref = quiet_fit(PosteriorEnsemble(2, 1, num_members=12, hidden_sizes=(16,)), demos, steps=step,
                        stopping="steps", **kw)  # fmt: skip
        same = stops == step
        torch.testing.assert_close(preds[same], ref.members(obs)[same].detach(), rtol=0, atol=0)
    half = quiet_fit(PosteriorEnsemble(2, 1, num_members=12, hidden_sizes=(16,)), demos, steps=400,
                     members=(0, 6), **kw)  # fmt: skip
    mine = torch.arange(12) < 6
    torch.testing.assert_close(half.members(obs)[mine & with_oob].detach(), preds[mine & with_oob], rtol=0, atol=0)


# --------------------------------------------------------------------------- what the spread measures


def shared_state_demos(trajectories: int, seed: int) -> TensorDict:
    """Every trajectory visits the same 10 states on [-1, 1]; a = sin(2 s) + N(0, 0.2^2) per visit."""
    gen = torch.Generator().manual_seed(seed)
    s = torch.linspace(-1, 1, 10).repeat(trajectories).unsqueeze(-1)  # (n * 10, 1)
    a = torch.sin(2 * s) + 0.2 * torch.randn(s.shape, generator=gen)
    episode = torch.arange(trajectories).repeat_interleave(10)
    return TensorDict(observation=s, action=a, episode=episode, batch_size=[s.shape[0]])


def test_demo_state_std_shrinks_like_one_over_sqrt_n_and_stays_below_held_out():
    """Where all n trajectories share the states, the posterior std of the mean action is 0.2 / sqrt(n)
    (0.071, 0.035): 8 -> 32 trajectories should halve it. Measured 0.055 -> 0.039, ratio 1.42 (the early
    stop keeps the members short of their own bootstrap means, more so at n=8), accepted within a factor 2
    of 2; off the data (s in [1.5, 2]) the spread is larger (measured 0.30 and 0.21)."""
    held_out = torch.linspace(1.5, 2.0, 11).unsqueeze(-1)
    demo_std, far_std = {}, {}
    for n in (8, 32):
        ens = PosteriorEnsemble(1, 1, num_members=16, hidden_sizes=(32, 32))
        quiet_fit(ens, shared_state_demos(n, seed=n), steps=3000, batch_size=64, lr=1e-2, seed=0)
        demo_std[n] = ens.fit_report.demo_std_median
        with torch.no_grad():
            far_std[n] = float(ens.posterior(held_out)["cov"].squeeze(-1).squeeze(-1).sqrt().median())
    ratio = demo_std[8] / demo_std[32]
    assert 1.0 < ratio < 4.0, (ratio, demo_std)
    assert 0.2 / math.sqrt(8) / 2 < demo_std[8] < 0.2 / math.sqrt(8) * 2, demo_std  # the right scale, too
    for n in (8, 32):
        assert demo_std[n] < far_std[n], (n, demo_std, far_std)


def test_held_out_error_over_std_is_calibrated_on_fresh_data():
    """Fresh episodes of the same task, used neither for stopping nor for anything else, compared with the
    noise-free truth: error / predictive std inside [0.7, 1.4] (measured 1.23, and 1.21 from the noisy
    actions with the known noise removed; other seeds of data and fit give 0.85, 1.12, 1.37: over-confident
    on the whole, as each member stops where it best predicts unseen data, short of its own fit). The same
    check catches an under-trained fixed-step fit (500 steps: 1.56)."""
    demos = drifting_task(30, 10, seed=0)
    fresh = drifting_task(200, 10, seed=1)
    fresh.set("action", truth(fresh["observation"]))  # the known noise removed: the expert's mean action
    ens = quiet_fit(PosteriorEnsemble(2, 1, num_members=16, hidden_sizes=(32, 32)), demos, steps=4000,
                    batch_size=64, lr=3e-3, seed=0, scatter=SIGMA)  # fmt: skip
    held = ens.calibration(fresh, band=None)
    assert held["rows"] == 2000
    lo, hi = CALIBRATION_BAND
    assert lo <= held["ratio"] <= hi, held
    # the same number from the noisy fresh actions and the known scatter removed in quadrature
    noisy = ens.calibration(drifting_task(200, 10, seed=1), scatter=SIGMA, band=None)
    assert abs(noisy["ratio"] / held["ratio"] - 1) < 0.1, (noisy, held)
    short = quiet_fit(PosteriorEnsemble(2, 1, num_members=16, hidden_sizes=(32, 32)), demos, steps=500,
                      batch_size=64, lr=3e-3, seed=0, stopping="steps")  # fmt: skip
    assert short.calibration(fresh, band=None)["ratio"] > hi
    with pytest.warns(UserWarning, match=r"held-out error / predicted std = .* outside \[0.7, 1.4\]"):
        short.calibration(fresh)


# --------------------------------------------------------------------------- the report and the edge cases


def test_report_warnings_and_bootstrap_levels():
    demos = drifting_task(12, 8, seed=3)
    ens = PosteriorEnsemble(2, 1, num_members=6, hidden_sizes=(16,))
    with pytest.warns(UserWarning, match="out-of-bag error / predicted std"):  # 20 steps: far too confident
        ens.fit(demos, steps=20, batch_size=16, seed=0, stopping="steps", progress=False)
    report = ens.fit_report
    assert report.stopping == "steps" and report.steps_run == 20 and set(report.stop_steps) == {20}
    assert report.oob_ratio > CALIBRATION_BAND[1] and report.oob_rows > 0
    assert set(report.as_dict()) >= {"oob_ratio", "demo_std_median", "stop_steps", "format_version"}
    for bootstrap in ("trajectory", "transition"):
        quiet_fit(ens, demos, bootstrap=bootstrap, steps=200, batch_size=16, seed=0, eval_every=10, patience=3)
        assert ens.fit_report.bootstrap == bootstrap and 0 < ens.fit_report.oob_rows <= demos.shape[0]
        assert math.isfinite(ens.fit_report.oob_ratio) and ens.fit_report.demo_std_median > 0
    with pytest.warns(UserWarning, match="no member has out-of-bag rows"):
        ens.fit(demos, bootstrap="noise", steps=30, batch_size=16, progress=False, band=None)
    assert set(ens.fit_report.stop_steps) == {30} and math.isnan(ens.fit_report.oob_ratio)
    with pytest.raises(ValueError, match="stopping"):
        ens.fit(demos, stopping="val", steps=1, progress=False)
    with pytest.raises(ValueError, match="patience"):
        ens.fit(demos, patience=0, steps=1, progress=False)


def test_noise_scale_report():
    out = noise_scale_report(0.5, 0.2, scatter=0.1, policy_std=0.04)
    assert out["noise_std"] == pytest.approx(0.1) and out["noise_over_scatter"] == pytest.approx(1.0)
    assert out["policy_over_scatter"] == pytest.approx(0.4) and out["noise_over_policy"] == pytest.approx(2.5)
    assert set(noise_scale_report(1.0, 0.3)) == {"noise_std"}
