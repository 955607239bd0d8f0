"""Posterior estimation: the stacked bootstrap ensemble (continuous) and exact tabular PostBC."""

from postbc.posterior.ensemble import (
    CALIBRATION_BAND,
    FIT_FORMAT_VERSION,
    FitReport,
    PosteriorEnsemble,
    StackedMLP,
    noise_scale_report,
    psd_factor,
)
from postbc.posterior.tabular import (
    bc_policy,
    coverage_bound,
    postbc_policy,
    posterior_policy,
    theory_alpha,
    theory_prior_strength,
)

__all__ = [
    "CALIBRATION_BAND",
    "FIT_FORMAT_VERSION",
    "FitReport",
    "PosteriorEnsemble",
    "StackedMLP",
    "bc_policy",
    "coverage_bound",
    "noise_scale_report",
    "posterior_policy",
    "postbc_policy",
    "psd_factor",
    "theory_alpha",
    "theory_prior_strength",
]
