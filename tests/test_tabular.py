"""Tabular PostBC: exact values, the coverage lemma on random instances, the 3-armed bandit where BC fails."""

from __future__ import annotations

import math

import pytest
import torch

from postbc.posterior import (
    bc_policy,
    coverage_bound,
    postbc_policy,
    posterior_policy,
    theory_alpha,
    theory_prior_strength,
)


def test_hand_computed_values():
    counts = torch.tensor([[3.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    torch.testing.assert_close(bc_policy(counts), torch.tensor([[0.75, 0.25, 0.0], [1 / 3] * 3, [0.0, 1.0, 0.0]]))
    # lambda = A = 3: (T + 1) / (T(s) + 3)
    torch.testing.assert_close(
        posterior_policy(counts), torch.tensor([[4 / 7, 2 / 7, 1 / 7], [1 / 3] * 3, [1 / 8, 6 / 8, 1 / 8]])
    )
    # lambda = 6: (T + 2) / (T(s) + 6)
    torch.testing.assert_close(posterior_policy(counts, prior_strength=6.0)[0], torch.tensor([0.5, 0.3, 0.2]))
    mix = postbc_policy(counts, alpha=0.5)
    torch.testing.assert_close(mix[0], 0.5 * torch.tensor([0.75, 0.25, 0.0]) + 0.5 * torch.tensor([4, 2, 1]) / 7)
    torch.testing.assert_close(mix[1], torch.full((3,), 1 / 3))  # unseen state: uniform
    torch.testing.assert_close(postbc_policy(counts, alpha=0.0), bc_policy(counts))
    torch.testing.assert_close(postbc_policy(counts, alpha=1.0), posterior_policy(counts))
    # integer counts and any leading shape
    assert postbc_policy(torch.ones(2, 4, 5, dtype=torch.long), 0.3).shape == (2, 4, 5)
    torch.testing.assert_close(postbc_policy(torch.rand(2, 4, 5), 0.3).sum(-1), torch.ones(2, 4))


def test_theory_constants():
    assert theory_prior_strength(3, 1, 10) == pytest.approx(4 * math.log(10))
    assert theory_prior_strength(50, 2, 3) == 50.0
    assert theory_alpha(3, 2, 1000) == pytest.approx(1 / math.log(2000))
    assert theory_alpha(3, 10, 2) == pytest.approx(1 / 10)
    b = coverage_bound(torch.tensor([0.9, 1e-3]), alpha=0.2, prior_strength=5.0, num_states=4, horizon=2, delta=0.1)
    log_term = 64 * math.log(4 * 2 / 0.1)
    torch.testing.assert_close(b, torch.tensor([0.2 * min(0.9 / log_term, 0.1), 0.2 * 1e-3 / log_term]))


def test_errors():
    with pytest.raises(ValueError, match="alpha"):
        postbc_policy(torch.ones(3), alpha=1.5)
    with pytest.raises(ValueError, match="non-negative"):
        bc_policy(torch.tensor([1.0, -1.0]))
    with pytest.raises(ValueError, match="prior_strength"):
        posterior_policy(torch.ones(3), prior_strength=0.0)
    with pytest.raises(ValueError, match="delta"):
        coverage_bound(torch.ones(3), alpha=0.1, prior_strength=1.0, num_states=1, horizon=1, delta=0.0)


def test_coverage_lemma_on_random_instances():
    """Random episodic MDPs and experts; T demos -> counts per (h, s); Lemma 1 must hold on >= 1-delta of runs."""
    torch.manual_seed(0)  # the Dirichlet draws use the global RNG
    gen = torch.Generator().manual_seed(0)
    S, A, H, T, delta, runs = 6, 4, 5, 30, 0.1, 200
    held = 0
    for _ in range(runs):
        # sparse-ish experts: Dirichlet(0.3), so some actions have tiny probability
        expert = torch.distributions.Dirichlet(torch.full((A,), 0.3)).sample((H, S))  # (H, S, A)
        expert = expert.clamp_min(1e-6) / expert.clamp_min(1e-6).sum(-1, keepdim=True)
        trans = torch.distributions.Dirichlet(torch.ones(S)).sample((H, S, A))  # (H, S, A, S')
        counts = torch.zeros(H, S, A)
        s = torch.randint(S, (T,), generator=gen)
        for h in range(H):
            a = torch.multinomial(expert[h, s], 1, generator=gen).squeeze(-1)  # (T,)
            counts[h].index_put_((s, a), torch.ones(T), accumulate=True)
            s = torch.multinomial(trans[h, s, a], 1, generator=gen).squeeze(-1)
        lam, alpha = theory_prior_strength(A, H, T), theory_alpha(A, H, T)
        pi = postbc_policy(counts, alpha, prior_strength=lam)
        bound = coverage_bound(expert, alpha=alpha, prior_strength=lam, num_states=S, horizon=H, delta=delta)
        held += bool((pi >= bound).all())
    assert held / runs >= 1 - delta


def test_three_armed_bandit_bc_drops_arms_postbc_does_not():
    eps = 0.01
    T = int(1 / (20 * eps))  # 5 demos
    expert = torch.tensor([1 - 4 * eps, 2 * eps, 2 * eps])
    gen = torch.Generator().manual_seed(0)
    seeds = 400
    demos = torch.multinomial(expert.expand(seeds, 3), T, replacement=True, generator=gen)  # (seeds, T)
    counts = torch.nn.functional.one_hot(demos, 3).sum(1).float()  # (seeds, 3)
    bc = bc_policy(counts)
    alpha = theory_alpha(3, 1, T)
    post = postbc_policy(counts, alpha, prior_strength=theory_prior_strength(3, 1, T))
    bc_drops = ((bc[:, 1] == 0) & (bc[:, 2] == 0)).float().mean()
    assert bc_drops >= 0.5, bc_drops  # theory: >= 1/2; here (1-4 eps)^T ~ 0.82
    assert (post > 0).all()
    # and PostBC's floor is at least the lemma's 1/(2 lambda) term times alpha
    assert post.min() >= alpha / (2 * theory_prior_strength(3, 1, T))
