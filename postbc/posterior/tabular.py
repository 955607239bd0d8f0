"""Exact tabular PostBC (Wagenmaker et al. 2025, appendix B) and the constants of its theory.

With demo counts ``T(s, a)``, ``T(s) = sum_a T(s, a)`` and ``A`` actions:

- BC:         ``pi_BC(a|s) = T(s, a) / T(s)``, uniform where ``T(s) = 0``;
- posterior:  ``pi_post(a|s) = (T(s, a) + lambda / A) / (T(s) + lambda)`` (the posterior predictive of a
  symmetric Dirichlet prior with ``lambda`` pseudo-counts; ``lambda = A`` is the uniform prior,
  ``(T(s, a) + 1) / (T(s) + A)``);
- PostBC:     ``pi(a|s) = (1 - alpha) pi_BC(a|s) + alpha pi_post(a|s)``, uniform where ``T(s) = 0``.

The theory picks ``lambda = max{A, 4 log(H T)}`` and ``alpha = 1 / max{A, H, log(H T)}`` (T demos, horizon
H) and proves (Lemma 1) that with probability at least ``1 - delta``, for every s and a,
``pi(a|s) >= alpha * min{pi_expert(a|s) / (64 log(S H / delta)), 1 / (2 lambda)}``.

Counts are any tensor ``[..., A]`` (for instance ``[S, A]`` or ``[H, S, A]``); every function works on the
last dimension.

>>> counts = torch.tensor([[3.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
>>> bc_policy(counts)
tensor([[0.7500, 0.2500, 0.0000],
        [0.3333, 0.3333, 0.3333]])
>>> postbc_policy(counts, alpha=0.5)[0]
tensor([0.6607, 0.2679, 0.0714])
"""

from __future__ import annotations

import math

import torch


def _check_counts(counts: torch.Tensor) -> torch.Tensor:
    counts = torch.as_tensor(counts)
    if counts.ndim < 1 or counts.shape[-1] < 1:
        raise ValueError(f"counts must be a tensor [..., A] with A >= 1, got shape {tuple(counts.shape)}")
    if (counts < 0).any():
        raise ValueError("counts must be non-negative")
    return counts.to(torch.get_default_dtype()) if not counts.is_floating_point() else counts


def bc_policy(counts: torch.Tensor) -> torch.Tensor:
    """``T(s, a) / T(s)``, uniform where ``T(s) = 0``.

    >>> bc_policy(torch.tensor([2, 0]))
    tensor([1., 0.])
    """
    counts = _check_counts(counts)
    total = counts.sum(-1, keepdim=True)  # (..., 1)
    uniform = torch.full_like(counts, 1.0 / counts.shape[-1])
    return torch.where(total > 0, counts / total.clamp_min(1e-30), uniform)


def posterior_policy(counts: torch.Tensor, prior_strength: float | None = None) -> torch.Tensor:
    """``(T(s, a) + lambda / A) / (T(s) + lambda)`` with ``lambda = prior_strength`` (default A).

    >>> posterior_policy(torch.tensor([3, 1, 0]))   # (T+1)/(T+A) = [4, 2, 1] / 7
    tensor([0.5714, 0.2857, 0.1429])
    """
    counts = _check_counts(counts)
    num_actions = counts.shape[-1]
    lam = float(num_actions if prior_strength is None else prior_strength)
    if lam <= 0:
        raise ValueError(f"prior_strength must be > 0, got {lam}")
    return (counts + lam / num_actions) / (counts.sum(-1, keepdim=True) + lam)


def postbc_policy(counts: torch.Tensor, alpha: float, prior_strength: float | None = None) -> torch.Tensor:
    """``(1 - alpha) * bc_policy + alpha * posterior_policy``; uniform where ``T(s) = 0``.

    >>> postbc_policy(torch.tensor([1, 0]), alpha=0.5)   # 0.5*[1, 0] + 0.5*[2/3, 1/3]
    tensor([0.8333, 0.1667])
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    return (1.0 - alpha) * bc_policy(counts) + alpha * posterior_policy(counts, prior_strength)


def theory_prior_strength(num_actions: int, horizon: int, num_demos: int) -> float:
    """The theory's ``lambda = max{A, 4 log(H T)}``.

    >>> theory_prior_strength(3, 1, 10)   # max(3, 4 log 10)
    9.210340371976184
    """
    return max(float(num_actions), 4.0 * math.log(horizon * num_demos))


def theory_alpha(num_actions: int, horizon: int, num_demos: int) -> float:
    """The theory's ``alpha = 1 / max{A, H, log(H T)}``.

    >>> theory_alpha(3, 1, 10)
    0.3333333333333333
    """
    return 1.0 / max(float(num_actions), float(horizon), math.log(horizon * num_demos))


def coverage_bound(
    expert_policy: torch.Tensor,
    *,
    alpha: float,
    prior_strength: float,
    num_states: int,
    horizon: int,
    delta: float,
) -> torch.Tensor:
    """Lemma 1's lower bound ``alpha * min{pi_expert(a|s) / (64 log(S H / delta)), 1 / (2 lambda)}``.

    >>> coverage_bound(torch.tensor([0.5, 0.5]), alpha=0.5, prior_strength=2.0, num_states=1, horizon=1,
    ...                delta=0.1)
    tensor([0.0017, 0.0017])
    """
    if not 0.0 < delta < 1.0:
        raise ValueError(f"delta must be in (0, 1), got {delta}")
    log_term = 64.0 * math.log(num_states * horizon / delta)
    expert_policy = torch.as_tensor(expert_policy)
    return alpha * torch.minimum(expert_policy / log_term, torch.full_like(expert_policy, 0.5 / prior_strength))
