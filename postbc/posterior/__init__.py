"""Posterior estimation: the stacked bootstrap ensemble (continuous) and exact tabular PostBC."""

from postbc.posterior.ensemble import PosteriorEnsemble, StackedMLP, psd_factor
from postbc.posterior.tabular import (
    bc_policy,
    coverage_bound,
    postbc_policy,
    posterior_policy,
    theory_alpha,
    theory_prior_strength,
)

__all__ = [
    "PosteriorEnsemble",
    "StackedMLP",
    "bc_policy",
    "coverage_bound",
    "posterior_policy",
    "postbc_policy",
    "psd_factor",
    "theory_alpha",
    "theory_prior_strength",
]
