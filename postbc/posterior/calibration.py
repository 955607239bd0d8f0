"""How well the ensemble's spread is calibrated: the fit report, the out-of-bag / held-out error ratio, the noise scale.

:class:`FitReport` is what :meth:`~postbc.posterior.ensemble.PosteriorEnsemble.fit` records;
:func:`spread_sums` and :func:`spread_ratio` compute the error / predicted-std ratio behind it and behind
:meth:`~postbc.posterior.ensemble.PosteriorEnsemble.calibration`; :func:`noise_scale_report` puts
``alpha`` times the spread next to the demonstrator's own scatter.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import torch

CALIBRATION_BAND = (0.7, 1.4)
"""Out-of-bag (or held-out) error / predicted std outside this band makes ``fit`` and ``calibration`` warn."""

FIT_FORMAT_VERSION = 2
"""Version of what :meth:`PosteriorEnsemble.fit` computes from its arguments: put it in a stage-cache key so
that a fit cached by an older version is not reused. 1: a fixed step count; 2: per-member out-of-bag early
stopping by default (``stopping="oob"``), :attr:`PosteriorEnsemble.fit_report`."""


@dataclasses.dataclass
class FitReport:
    """What one :meth:`PosteriorEnsemble.fit` did, and how calibrated its spread looks on out-of-bag rows.

    Attributes:
        stopping, bootstrap: the fit's rules.
        max_steps: the step cap (``fit``'s ``steps``).
        steps_run: Adam steps the stacked loop ran (every member trains until the last one has stopped).
        stop_steps: ``[K]`` the step whose parameters each member kept (0 outside a ``members=`` share).
        oob_loss: ``[K]`` each member's out-of-bag loss at that step (``nan``: no out-of-bag rows, or
            ``stopping="steps"``).
        no_oob_members: members whose resample holds every row (they took the median stopping step).
        oob_ratio: out-of-bag error / predicted std (:meth:`PosteriorEnsemble.fit`); ``nan`` if no row has
            two out-of-bag members.
        oob_rows: rows with at least two out-of-bag members, over which ``oob_ratio`` is measured.
        demo_std_median: median over the demo rows of ``sqrt(mean_d Cov_dd(s))`` (normalized units, valid
            entries): the scale of the PostBC noise at ``alpha = 1``.
        scatter: the demonstrator std removed from the out-of-bag error (``None``: none).
        format_version: :data:`FIT_FORMAT_VERSION`.
    """

    stopping: str
    bootstrap: str
    max_steps: int
    steps_run: int
    stop_steps: list[int]
    oob_loss: list[float]
    no_oob_members: list[int]
    oob_ratio: float
    oob_rows: int
    demo_std_median: float
    scatter: float | None = None
    format_version: int = FIT_FORMAT_VERSION

    def as_dict(self) -> dict:
        """A plain (JSON-ready) dict of the fields."""
        return dataclasses.asdict(self)


def noise_scale_report(
    alpha: float, posterior_std: float, *, scatter: float | None = None, policy_std: float | None = None
) -> dict[str, float]:
    """How big the PostBC target noise is next to the demonstrator's own scatter and the policy's spread.

    All in the same (normalized action) units: ``posterior_std`` a typical ``sqrt(Cov)`` (e.g.
    :attr:`FitReport.demo_std_median`), ``scatter`` the std of the expert's actions around its mean (if
    known), ``policy_std`` the spread of the trained PostBC / BC policy's actions at a state. Returns
    "noise_std" (``alpha * posterior_std``) and, where the inputs allow, "noise_over_scatter",
    "policy_over_scatter" and "noise_over_policy".

    >>> out = noise_scale_report(0.5, 0.2, scatter=0.1, policy_std=0.05)
    >>> {k: round(v, 3) for k, v in out.items()}
    {'noise_std': 0.1, 'noise_over_scatter': 1.0, 'policy_over_scatter': 0.5, 'noise_over_policy': 2.0}
    """
    noise = float(alpha) * float(posterior_std)
    out = {"noise_std": noise}
    if scatter is not None:
        out["noise_over_scatter"] = noise / float(scatter) if scatter > 0 else math.inf
    if scatter is not None and policy_std is not None:
        out["policy_over_scatter"] = float(policy_std) / float(scatter) if scatter > 0 else math.inf
    if policy_std is not None:
        out["noise_over_policy"] = noise / float(policy_std) if policy_std > 0 else math.inf
    return out


def warn_outside(ratio: float, band: tuple[float, float], what: str) -> None:
    lo, hi = band
    if math.isfinite(ratio) and not lo <= ratio <= hi:
        side = "over-confident: Cov too small" if ratio > hi else "over-dispersed: Cov too large"
        warnings.warn(
            f"PosteriorEnsemble: {what} error / predicted std = {ratio:.2f} is outside [{lo}, {hi}] ({side})",
            stacklevel=4,  # the caller of fit / calibration (under their grad-mode decorators)
        )


@torch.no_grad()
def spread_sums(net, action_dim: int, obs, target, valid, oob, share, sharded: bool, chunk: int = 2048) -> dict:
    """Sums behind the calibration numbers over the rows of ``obs``, for the members in ``share`` of ``net``.

    Per row ``i``, ``O_i`` are the members with ``oob[l, i]`` True (``n_i = |O_i| >= 2`` counted):
    squared error of the ``O_i`` mean against the target, and the predictive variance of one more draw,
    ``var_{O_i} (1 + 1/n_i)`` (unbiased), summed over valid entries. Also each row's std over all the
    share's members, ``sqrt(mean_d Cov_dd(s))`` over its valid entries.
    """
    err2 = var = entries = 0.0
    rows_used, stds = 0, []
    d = int(action_dim)
    for start in range(0, obs.shape[0], chunk):
        sl = slice(start, start + chunk)
        preds = net(obs[sl], members=share if sharded else None)[..., :d]  # (K', c, D)
        v = valid[sl]  # (c, D)
        if preds.shape[0] >= 2:
            spread = preds.var(0)  # (c, D) unbiased over the members
            stds.append(((spread * v).sum(-1) / v.sum(-1).clamp_min(1.0)).sqrt())  # (c,)
        o = oob[share, sl].to(preds.dtype)  # (K', c)
        n_o = o.sum(0)  # (c,)
        used = (n_o >= 2).to(preds.dtype)  # (c,)
        mean_o = (preds * o.unsqueeze(-1)).sum(0) / n_o.clamp_min(1.0).unsqueeze(-1)  # (c, D)
        var_o = ((preds - mean_o).square() * o.unsqueeze(-1)).sum(0) / (n_o - 1).clamp_min(1.0).unsqueeze(-1)
        w = v * used.unsqueeze(-1)  # (c, D)
        err2 += float(((target[sl] - mean_o).square() * w).sum())
        var += float((var_o * (1 + 1 / n_o.clamp_min(1.0)).unsqueeze(-1) * w).sum())
        entries += float(w.sum())
        rows_used += int(used.sum())
    std = torch.cat(stds) if stds else torch.full((1,), float("nan"))
    return {"err2": err2, "var": var, "entries": entries, "rows": rows_used, "std": std}


def spread_ratio(sums: dict, scatter: float | None) -> float:
    """``sqrt((sum err^2 - scatter^2 * entries) / sum var)``, clipped at 0; ``nan`` without counted rows."""
    if sums["var"] <= 0 or sums["entries"] == 0:
        return float("nan")
    err2 = sums["err2"] - (float(scatter) ** 2 * sums["entries"] if scatter else 0.0)
    return math.sqrt(max(err2, 0.0) / sums["var"])
