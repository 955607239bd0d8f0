"""Posterior estimation: the stacked bootstrap ensemble (continuous) and exact tabular PostBC."""

from postbc._moved import moved_names
from postbc.posterior.calibration import CALIBRATION_BAND, FIT_FORMAT_VERSION, FitReport, noise_scale_report
from postbc.posterior.ensemble import PosteriorEnsemble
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
    "bc_policy",
    "coverage_bound",
    "noise_scale_report",
    "posterior_policy",
    "postbc_policy",
    "theory_alpha",
    "theory_prior_strength",
]

# helpers this package exported before; still importable from here, with a DeprecationWarning
__getattr__ = moved_names(
    __name__,
    {
        "StackedMLP": "postbc.posterior.stacked",
        "psd_factor": "postbc.posterior.stacked",
    },
)
