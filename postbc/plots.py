"""Tables and learning-curve plots of results: a markdown table, success vs env steps over seeds.

Matplotlib is optional: it is imported when a plot is drawn, and without it the plots return None.

Example:
    >>> print(markdown_table([{"method": "bc", "success": 0.5}, {"method": "postbc", "success": 0.75}],
    ...                      ["method", "success"]))
    | method | success |
    |---|---|
    | bc | 0.500 |
    | postbc | 0.750 |
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from postbc.files import atomic_write


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A GitHub markdown table of ``rows`` (floats with 3 digits)."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _draw_curves(ax, curves: Mapping[str, Sequence[Sequence[Mapping[str, float]]]], title: str) -> None:
    """One line per method on ``ax``: mean over seeds and a 95% band (normal approx.)."""
    for method, runs in curves.items():
        runs = [r for r in runs if r]
        if not runs:
            continue
        grid = np.unique(np.concatenate([[p["env_steps"] for p in r] for r in runs]).astype(float))
        ys = np.stack(
            [np.interp(grid, [p["env_steps"] for p in r], [p["success_rate"] for p in r]) for r in runs]
        )  # (seeds, T)
        mean = ys.mean(0)
        half = 1.96 * ys.std(0, ddof=1) / np.sqrt(len(runs)) if len(runs) > 1 else np.zeros_like(mean)
        ax.plot(grid, mean, label=f"{method} (n={len(runs)})")
        ax.fill_between(grid, np.clip(mean - half, 0, 1), np.clip(mean + half, 0, 1), alpha=0.2)
    ax.set_xlabel("finetuning env steps")
    ax.set_ylabel("success rate (held-out configs)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)


def plot_curves(
    curves: Mapping[str, Sequence[Sequence[Mapping[str, float]]]], path: str | os.PathLike, *, title: str = ""
) -> Path | None:
    """Success vs env steps: mean and 95% CI (normal approx. over seeds), one line per method.

    ``curves``: method -> one curve per seed (lists of {"env_steps", "success_rate"}); seeds are
    interpolated onto the union of their x values. Returns the PNG path (None without matplotlib).
    """
    return plot_curve_panels({title: curves}, path)


def plot_curve_panels(
    panels: Mapping[str, Mapping[str, Sequence[Sequence[Mapping[str, float]]]]], path: str | os.PathLike
) -> Path | None:
    """Several :func:`plot_curves` panels side by side in one PNG: ``{panel title: curves}``."""
    return plot_panels(panels, path, lambda ax, title, curves: _draw_curves(ax, curves, title))


def plot_panels(
    panels: Mapping[str, Any], path: str | os.PathLike, draw: Callable[[Any, str, Any], None], *, width: float = 6
) -> Path | None:
    """One PNG of panels side by side (``width`` x 4 inches each), written atomically.

    ``draw(ax, title, data)`` fills one panel per ``{title: data}`` item of ``panels``. Returns the PNG path
    (None without matplotlib).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(width * len(panels), 4), squeeze=False)
    for ax, (title, data) in zip(axes[0], panels.items(), strict=True):
        draw(ax, title, data)
    fig.tight_layout()
    path = atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    return path
