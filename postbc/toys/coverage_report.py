"""The coverage toy's report: the mean over seeds with a 95% bootstrap interval, the paired PostBC - BC
difference, a printed table and a bar plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from postbc.metrics import stratified_bootstrap_ci
from postbc.toys.coverage import HALVES, METHODS


def bootstrap_ci(values: torch.Tensor, *, reps: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean over seeds (the library's bootstrap, one stratum)."""
    _, lo, hi = stratified_bootstrap_ci({"seeds": values.tolist()}, np.mean, reps=reps, seed=seed)
    return lo, hi


def summarize(results: list[dict], best_of: int) -> dict:
    metrics = ("success", f"best_of_{best_of}", "action_std")
    summary = {"num_seeds": len(results), "table": {}, "paired_postbc_minus_bc": {}, "per_seed": {}}
    for method in METHODS:
        for half in HALVES:
            for metric in metrics:
                v = torch.tensor([r["methods"][method][half][metric] for r in results])
                lo, hi = bootstrap_ci(v)
                summary["table"][f"{method}/{half}/{metric}"] = {"mean": v.mean().item(), "ci95": [lo, hi]}
                summary["per_seed"][f"{method}/{half}/{metric}"] = v.tolist()  # a later summary needs no rerun
    finetuned = all("finetune" in r["methods"][m] for r in results for m in METHODS)
    getters = {f"{half}/{metric}": (lambda r, m, h=half, k=metric: r["methods"][m][h][k])
               for half in HALVES for metric in metrics[:2]}  # fmt: skip
    if finetuned:
        for method in METHODS:
            for name, get in (
                ("finetuned/sparse_auc", lambda r, m: r["methods"][m]["finetune"]["sparse_auc"]),
                *((f"finetuned/{h}/success", lambda r, m, h=h: r["methods"][m]["finetune"]["final_success"][h])
                  for h in HALVES),
            ):  # fmt: skip
                v = torch.tensor([get(r, method) for r in results])
                lo, hi = bootstrap_ci(v)
                summary["table"][f"{method}/{name}"] = {"mean": v.mean().item(), "ci95": [lo, hi]}
                summary["per_seed"][f"{method}/{name}"] = v.tolist()
        getters["finetuned/sparse_auc"] = lambda r, m: r["methods"][m]["finetune"]["sparse_auc"]
        for h in HALVES:
            getters[f"finetuned/{h}/success"] = lambda r, m, h=h: r["methods"][m]["finetune"]["final_success"][h]
    for name, get in getters.items():
        d = torch.tensor([get(r, "postbc") - get(r, "bc") for r in results])
        lo, hi = bootstrap_ci(d)
        summary["paired_postbc_minus_bc"][name] = {"mean": d.mean().item(), "ci95": [lo, hi]}
    return summary


def format_summary(summary: dict, best_of: int) -> str:
    t = summary["table"]
    lines = [f"coverage toy: {summary['num_seeds']} seeds, mean [95% bootstrap CI] on held-out contexts"]
    best = f"best-of-{best_of} (true reward)"
    head = f"{'method':<9} {'half':<7} {'pretrained success':>22} {best:>26} {'action std':>11}"
    lines += [head, "-" * len(head)]
    for method in METHODS:
        for half in HALVES:
            cells = []
            for metric in ("success", f"best_of_{best_of}"):
                e = t[f"{method}/{half}/{metric}"]
                cells.append(f"{e['mean']:.3f} [{e['ci95'][0]:.3f}, {e['ci95'][1]:.3f}]")
            std = t[f"{method}/{half}/action_std"]["mean"]
            lines.append(f"{method:<9} {half:<7} {cells[0]:>22} {cells[1]:>26} {std:>11.3f}")
    if "bc/finetuned/sparse_auc" in t:
        lines.append("")
        lines.append(f"Best-of-{best_of} with a learned IQL critic (finetuning), held-out contexts:")
        head = f"{'method':<9} {'success dense':>22} {'success sparse':>22} {'AUC sparse':>22}"
        lines += [head, "-" * len(head)]
        for method in METHODS:
            cells = []
            for name in ("finetuned/dense/success", "finetuned/sparse/success", "finetuned/sparse_auc"):
                e = t[f"{method}/{name}"]
                cells.append(f"{e['mean']:.3f} [{e['ci95'][0]:.3f}, {e['ci95'][1]:.3f}]")
            lines.append(f"{method:<9} {cells[0]:>22} {cells[1]:>22} {cells[2]:>22}")
        lines.append("")
    for key, e in summary["paired_postbc_minus_bc"].items():
        lines.append(f"PostBC - BC, {key}: {e['mean']:+.3f} [{e['ci95'][0]:+.3f}, {e['ci95'][1]:+.3f}]")
    return "\n".join(lines)


def plot(summary: dict, best_of: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), sharey=True)
    width = 0.26
    for ax, metric, title in zip(
        axes, ("success", f"best_of_{best_of}"), ("pretrained success", f"best-of-{best_of} success (true reward)")
    ):
        for i, method in enumerate(METHODS):
            means = [summary["table"][f"{method}/{h}/{metric}"]["mean"] for h in HALVES]
            cis = [summary["table"][f"{method}/{h}/{metric}"]["ci95"] for h in HALVES]
            err = [[m - c[0] for m, c in zip(means, cis)], [c[1] - m for m, c in zip(means, cis)]]
            ax.bar([x + (i - 1) * width for x in range(2)], means, width, yerr=err, capsize=3, label=method)
        ax.set_xticks(range(2), [f"{h} demos" for h in HALVES])
        ax.set_title(title)
        ax.set_ylim(0, 1)
    axes[0].set_ylabel(f"held-out contexts, {summary['num_seeds']} seeds")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(METHODS), frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=120)
