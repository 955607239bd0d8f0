"""The toy/fork study's report: its summary rows, markdown table and plots (fork-action histogram, trajectories)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from postbc.envs import fork as F


def summary_rows(results: dict) -> list[dict]:
    rows = []
    for name, r in results.items():
        e, f = r["eval"], r["fork"]
        rows.append(
            {
                "family": name,
                "success": e["success"],
                "success_ci": [round(x, 3) for x in e["success_ci"]],
                "collision": e["collision"],
                "timeout": e["timeout"],
                "left_share_of_successes": e["left_share_of_successes"],
                "fork_left": f["left"],
                "fork_average": f["average"],
                "fork_right": f["right"],
                "train_s": r.get("train", {}).get("wall_s"),
            }
        )
    return rows



def without_raw(result: dict) -> dict:
    """The result without its raw samples (episode paths, sampled ``a_x``): what the summary keeps."""
    out = json.loads(json.dumps(result))
    out["eval"].pop("paths", None)
    out["fork"].pop("a_x", None)
    return out



def format_table(rows: list[dict]) -> str:
    head = "| family | success [95% CI] | collision | timeout | left share of successes | fork L / avg / R | train s |"
    lines = [head, "|" + "---|" * 7]
    for r in rows:
        left = "-" if r["left_share_of_successes"] is None else f"{r['left_share_of_successes']:.2f}"
        lo, hi = r["success_ci"]
        lines.append(
            f"| {r['family']} | {r['success']:.2f} [{lo:.2f}, {hi:.2f}] | {r['collision']:.2f} | {r['timeout']:.2f} "
            f"| {left} | {r['fork_left']:.2f} / {r['fork_average']:.2f} / {r['fork_right']:.2f} "
            f"| {'-' if r['train_s'] is None else r['train_s']} |"
        )
    return "\n".join(lines)


def _draw_scene(ax) -> None:
    from matplotlib.patches import Circle, Polygon

    cx, cy = F.OBSTACLE_CENTER
    w, h = F.OBSTACLE_HALF_WIDTH, F.OBSTACLE_HALF_HEIGHT
    ax.add_patch(Polygon([(cx, cy - h), (cx + w, cy), (cx, cy + h), (cx - w, cy)], color="0.55", zorder=1))
    ax.add_patch(Circle(F.GOAL, F.GOAL_RADIUS, color="tab:green", alpha=0.3, zorder=1))
    ax.plot(*F.FORK_STATE, "k+", ms=8, zorder=4)
    ax.set_xlim(-0.75, 0.75)
    ax.set_ylim(-1.1, 0.85)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_trajectories(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    cols = 3
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 4.0 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        _draw_scene(ax)
        e = results[name]["eval"]
        for p in e["paths"]:
            xy = torch.tensor(p["xy"])
            color = "tab:red" if p["collision"] else ("tab:blue" if p["success"] else "tab:orange")
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=0.8, alpha=0.6, zorder=2)
            if p["collision"]:
                ax.plot(xy[-1, 0], xy[-1, 1], "x", color="tab:red", ms=4, zorder=3)
        left = e["left_share_of_successes"]
        ax.set_title(
            f"{name}\nsuccess {e['success']:.2f}, collision {e['collision']:.2f}\n"
            f"left share {'-' if left is None else f'{left:.2f}'}",
            fontsize=9,
        )
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color="tab:blue", label="success"),
        Line2D([], [], color="tab:red", label="collision"),
        Line2D([], [], color="tab:orange", label="timeout"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=3, frameon=False)
    n = len(results[names[0]]["eval"]["paths"])
    fig.suptitle(f"toy/fork: {n} closed-loop trajectories per policy (held-out eval starts)", fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_histogram(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    cats = [
        ("left", "left\na_x < -0.5", "tab:blue"),
        ("average", "averaged\n|a_x| <= 0.5", "tab:red"),
        ("right", "right\na_x > 0.5", "tab:purple"),
    ]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [1.1, 1]})
    width = 0.8 / len(cats)
    for i, (key, label, color) in enumerate(cats):
        vals = [results[n]["fork"][key] for n in names]
        ax.bar(
            [j + (i - 1) * width for j in range(len(names))], vals, width, label=label.replace("\n", " "), color=color
        )
    ax.set_xticks(range(len(names)), names)
    ax.set_ylim(0, 1.22)
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_ylabel("share of actions at F")
    ax.set_title("open-loop actions at the fork state F", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", ncol=3, frameon=False)
    # the raw a_x distribution, one row per family
    for j, n in enumerate(names):
        ax_ = torch.tensor(results[n]["fork"]["a_x"])
        jitter = (torch.rand(len(ax_)) - 0.5) * 0.5
        ax2.scatter(ax_, j + jitter, s=3, alpha=0.4, color="k")
    ax2.axvspan(-0.5, 0.5, color="tab:red", alpha=0.12, lw=0)
    ax2.set_yticks(range(len(names)), names)
    ax2.invert_yaxis()
    ax2.set_xlim(-1.1, 1.1)
    ax2.set_xlabel("a_x of the first action at F (shaded: averaged)")
    ax2.set_title("every sample", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

