"""Collect noisy expert demos, save them, and evaluate the experts on held-out configurations.

Run ``python -m recipes.expert_demos --help`` from the repo root for the options. Demos come from the
"demo" configuration pool and the evaluation from the disjoint "eval" pool, so the table measures the
expert, not a replay of its own demonstrations.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch

from postbc.data import collect_demos, demo_summary, save_demos
from postbc.envs import config_pool, make_env, make_expert
from postbc.evaluate import evaluate

log = logging.getLogger("postbc.demo")


def run(tasks: list[str], *, num_demos: int, demo_noise: float, eval_episodes: int, out: Path, seed: int) -> list[dict]:
    rows = []
    for name in tasks:
        start = time.perf_counter()
        env = make_env(name, configs=config_pool(name, "demo", num_demos), seed=seed)
        expert = make_expert(name, noise_std=demo_noise, seed=seed)
        demos = collect_demos(env, expert, num_demos, seed=seed, only_success=True, progress=False)
        path = save_demos(
            demos,
            out / name.replace("/", "_"),
            metadata={"env": name, "expert": "scripted", "noise_std": demo_noise, "seed": seed},
            overwrite=True,
        )
        summary = demo_summary(demos)
        row = {
            "env": name,
            "demos": summary["num_episodes"],
            "transitions": summary["num_transitions"],
            "path": str(path),
        }
        eval_env = make_env(name, configs="eval", seed=seed + 1)
        for noise in (0.0, demo_noise):
            expert = make_expert(name, noise_std=noise, seed=seed + 7)
            result = evaluate(expert, eval_env, eval_episodes, seed=seed + 1, progress=False)
            row[f"eval_success@{noise:g}"] = result["success_rate"]
            row[f"eval_ci@{noise:g}"] = result["success_ci"]
            row[f"eval_length@{noise:g}"] = result["mean_length"]
        row["seconds"] = time.perf_counter() - start
        rows.append(row)
    return rows


def format_table(rows: list[dict], demo_noise: float, eval_episodes: int) -> str:
    head = (
        f"{'env':<36} {'demos':>5} {'trans':>6}   "
        f"{'expert succ (noise 0) [95% CI]':>30}   {f'expert succ (noise {demo_noise:g}) [95% CI]':>32}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        cells = []
        for noise in (0.0, demo_noise):
            lo, hi = r[f"eval_ci@{noise:g}"]
            cells.append(f"{r[f'eval_success@{noise:g}']:.2f} [{lo:.2f}, {hi:.2f}]")
        lines.append(
            f"{r['env']:<36} {r['demos']:>5} {r['transitions']:>6}   "
            f"{cells[0]:>30}   {cells[1]:>32}"
        )
    lines.append(
        f"successful demos only, from the 'demo' pool; evaluation: {eval_episodes} episodes per cell "
        "on the disjoint 'eval' pool"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["toy/fork", "metaworld/push-v3"])
    parser.add_argument("--num-demos", type=int, default=10)
    parser.add_argument("--demo-noise", type=float, default=0.1, help="std of the Gaussian noise on expert actions")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    start = time.perf_counter()
    rows = run(
        args.tasks,
        num_demos=args.num_demos,
        demo_noise=args.demo_noise,
        eval_episodes=args.eval_episodes,
        out=args.out,
        seed=args.seed,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    print(format_table(rows, args.demo_noise, args.eval_episodes))
    print(f"demos saved under {args.out}/, results in {args.out / 'results.json'}; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
