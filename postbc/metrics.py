"""Learning-curve and success statistics: IQM, stratified bootstrap CIs, AUC, steps to a threshold, pass@k.

Plain NumPy on plain Python values (curves are lists of ``{"env_steps", "success_rate"}`` points, as
every finetuner returns them), so results files can be analysed without torch.

* :func:`iqm`, :func:`stratified_bootstrap_ci`: interquartile mean and its stratified bootstrap CI
  (Agarwal et al. 2021: resample runs with replacement within each task / cell); :func:`ratio_ci`
  the paired ratio of two IQMs.
* :func:`curve_auc`, :func:`steps_to_threshold`, :func:`steps_to_sustained`: a success curve's normalized area,
  its first crossing, and its first crossing that holds (interpolated).
* :func:`pass_at`: the unbiased pass@j estimate from n rollouts with c successes (Chen et al. 2021).

>>> curve = [{"env_steps": 0, "success_rate": 0.0}, {"env_steps": 100, "success_rate": 1.0}]
>>> curve_auc(curve, 200), steps_to_threshold(curve, 0.5), iqm([0, 1, 2, 3, 4, 5, 6, 100])
(0.75, 100.0, 3.5)
>>> round(pass_at(4, 1, 2), 3)
0.5
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np


def iqm(x: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the values (scipy's trim_mean(x, 0.25))."""
    x = np.sort(np.asarray(x, dtype=float).ravel())
    n = x.size
    if n == 0:
        return float("nan")
    lo = int(np.floor(0.25 * n))
    hi = n - lo
    return float(x[lo:hi].mean())


def stratified_bootstrap_ci(
    scores: Mapping[str, Sequence[float]],
    statistic: Callable[[np.ndarray], float] = iqm,
    *,
    reps: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``statistic`` over all runs pooled and its percentile CI, resampling runs within each stratum.

    ``scores``: stratum (task / cell) -> the runs' scores (one per seed). Returns ``(point, lo, hi)``.
    """
    rng = np.random.default_rng(seed)
    strata = [np.asarray(v, dtype=float) for v in scores.values() if len(v)]
    if not strata:
        return float("nan"), float("nan"), float("nan")
    point = statistic(np.concatenate(strata))
    boots = np.empty(reps)
    for r in range(reps):
        boots[r] = statistic(np.concatenate([s[rng.integers(0, s.size, s.size)] for s in strata]))
    a = (1 - level) / 2
    return point, float(np.quantile(boots, a)), float(np.quantile(boots, 1 - a))


def ratio_ci(
    num: Mapping[str, Sequence[float]], den: Mapping[str, Sequence[float]], *, reps: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """IQM(num) / IQM(den) with a paired stratified bootstrap CI (same resampled seeds for both)."""
    rng = np.random.default_rng(seed)
    cells = [c for c in num if c in den and len(num[c])]
    a = [np.asarray(num[c], dtype=float) for c in cells]
    b = [np.asarray(den[c], dtype=float) for c in cells]
    if not cells:
        return float("nan"), float("nan"), float("nan")

    def ratio(xs, ys):
        d = iqm(np.concatenate(ys))
        return iqm(np.concatenate(xs)) / d if d > 0 else float("nan")

    point = ratio(a, b)
    boots = []
    for _ in range(reps):
        idx = [rng.integers(0, x.size, x.size) for x in a]
        boots.append(ratio([x[i] for x, i in zip(a, idx)], [y[i] for y, i in zip(b, idx)]))
    boots = np.asarray(boots)
    boots = boots[np.isfinite(boots)]
    if boots.size == 0:
        return point, float("nan"), float("nan")
    return point, float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))


def curve_auc(curve: Sequence[Mapping[str, float]], budget: int) -> float:
    """Normalized area under success(env_steps) on [0, budget] (trapezoid; last value held to the budget)."""
    xs = [float(p["env_steps"]) for p in curve]
    ys = [float(p["success_rate"]) for p in curve]
    if not xs:
        return float("nan")
    if xs[-1] < budget:
        xs.append(float(budget))
        ys.append(ys[-1])
    xs_arr, ys_arr = np.clip(np.asarray(xs), 0, budget), np.asarray(ys)
    if budget <= 0:
        return float(ys_arr[0])
    area = np.sum(np.diff(xs_arr) * (ys_arr[1:] + ys_arr[:-1]) / 2)  # the trapezoid rule (numpy 1.x and 2.x alike)
    return float(area / budget)


def steps_to_threshold(curve: Sequence[Mapping[str, float]], threshold: float) -> float:
    """First evaluated env-step count with success >= ``threshold``; ``inf`` if never (censored)."""
    for p in curve:
        if p["success_rate"] >= threshold:
            return float(p["env_steps"])
    return float("inf")


def steps_to_sustained(curve: Sequence[Mapping[str, float]], threshold: float, consecutive: int = 2) -> float:
    """Env steps until success reaches ``threshold`` and stays there for ``consecutive`` evaluation points.

    The crossing is interpolated linearly between the point before the first of those points and that point;
    a curve whose held run starts at its first point (the pretrained policy is already there) counts one
    evaluation interval (its second point's steps minus its first's). ``inf`` if no run of ``consecutive``
    points reaches the threshold (censored at the budget).

    >>> curve = [{"env_steps": 0, "success_rate": 0.5}, {"env_steps": 10, "success_rate": 0.8},
    ...          {"env_steps": 20, "success_rate": 0.6}, {"env_steps": 30, "success_rate": 1.0},
    ...          {"env_steps": 40, "success_rate": 0.9}]
    >>> steps_to_sustained(curve, 0.75)  # 0.8 at 10 does not hold; 0.6 -> 1.0 crosses 0.75 at 20 + 10 * 0.15 / 0.4
    23.75
    >>> early = [{"env_steps": 0, "success_rate": 0.8}] + curve[1:]  # at the threshold from the start
    >>> steps_to_sustained(curve[:4], 0.75), steps_to_sustained(early, 0.75)
    (inf, 10.0)
    """
    if consecutive < 1:
        raise ValueError(f"steps_to_sustained: consecutive must be >= 1, got {consecutive}")
    xs = [float(p["env_steps"]) for p in curve]
    ys = [float(p["success_rate"]) for p in curve]
    for i in range(len(ys) - consecutive + 1):
        if all(y >= threshold for y in ys[i : i + consecutive]):
            if i == 0:
                return xs[1] - xs[0] if len(xs) > 1 else 0.0
            frac = (threshold - ys[i - 1]) / (ys[i] - ys[i - 1])  # ys[i - 1] < threshold <= ys[i]
            return xs[i - 1] + frac * (xs[i] - xs[i - 1])
    return float("inf")


def pass_at(n: int, c: int, j: int) -> float:
    """Unbiased P(at least one success in j of n rollouts with c successes), 1 - C(n-c, j) / C(n, j)."""
    return 1.0 - math.comb(n - c, j) / math.comb(n, j) if j <= n else float("nan")
