"""Scripted-expert success on held-out "eval" configurations, noise-free and noisy.

For each env and noise level: ``episodes`` rollouts from the first ``episodes`` ids of the "eval" pool
(each id once), success = ("next", "success") at any step (episodes end at the first success),
mean episode length, collision rate and route split (toy/fork, robotics/pointmaze-fork), final and
max coverage (pusht/push-t), and env steps/s with the expert's time included (torchrl rollout loop,
one process, 1 thread).

Run (a few minutes on 2 CPU cores)::

    RL_LOGGING_LEVEL=WARNING .venv/bin/python -m studies.expert_success

Writes studies/results/expert_success.json (rewritten after every env, so a stopped run keeps
what it finished; ``--resume`` skips entries already there).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from postbc import keys
from postbc.envs import config_pool, fork, make_env, make_expert

ROUTES = {"toy/fork": ("left", "right"), "robotics/pointmaze-fork": ("up", "down")}  # the two routes' names


def route_fn(name: str):
    """(route_of, first route's id, second route's id) of a two-route env."""
    if name == "toy/fork":
        return fork.route_of, fork.LEFT, fork.RIGHT
    from postbc.envs import pointmaze

    return pointmaze.route_of, pointmaze.UP, pointmaze.DOWN


RESULTS = Path(__file__).parent / "results"
DEFAULT_ENVS = [
    "toy/fork",
    "metaworld/push-v3",
    "metaworld/hammer-v3",
    "metaworld/assembly-v3",
    "metaworld/pick-place-v3",
    "metaworld/button-press-topdown-v3",
    "metaworld/drawer-open-v3",
]


def run(name: str, noise_std: float, episodes: int, seed: int) -> dict:
    env = make_env(name, configs=config_pool(name, "eval", episodes), seed=seed)
    expert = make_expert(name, noise_std=noise_std, seed=seed)
    route_of, first_id, second_id = route_fn(name) if name in ROUTES else (None, None, None)
    succ, lengths, routes, collisions, coverage = 0, [], [], 0, []
    t0 = time.perf_counter()
    for _ in range(episodes):
        td = env.rollout(1000, expert)
        succ += bool(td["next", keys.SUCCESS].any())
        lengths.append(td.shape[0])
        if route_of is not None:
            routes.append(route_of(td["next", keys.OBSERVATION]))
            collisions += bool(td["next", "collision"].any())
        if name == "pusht/push-t":
            coverage.append((float(td["next", "coverage"][-1]), float(td["next", "coverage"].max())))
    wall = time.perf_counter() - t0
    out = {
        "env": name,
        "noise_std": noise_std,
        "episodes": episodes,
        "success": succ / episodes,
        "mean_length": sum(lengths) / episodes,
        "steps_per_s": round(sum(lengths) / wall, 1),
    }
    if route_of is not None:
        first, second = ROUTES[name]
        out.update({"collision": collisions / episodes, f"{first}_share": sum(r == first_id for r in routes) / episodes,
                    f"{second}_share": sum(r == second_id for r in routes) / episodes})  # fmt: skip
    if coverage:
        out.update(final_coverage=sum(c[0] for c in coverage) / episodes,
                   max_coverage=sum(c[1] for c in coverage) / episodes)  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--envs", nargs="+", default=DEFAULT_ENVS)
    p.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.3])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--fork-episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(RESULTS / "expert_success.json"))
    p.add_argument("--resume", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    path = Path(args.out)
    rows = json.loads(path.read_text())["results"] if args.resume and path.exists() else []
    done = {(r["env"], r["noise_std"]) for r in rows}
    for name in args.envs:
        for noise in args.noise:
            if (name, noise) in done:
                continue
            n = args.fork_episodes if name == "toy/fork" else args.episodes
            row = run(name, noise, n, args.seed)
            print(json.dumps(row), flush=True)
            rows.append(row)
            path.parent.mkdir(parents=True, exist_ok=True)
            meta = {"split": "eval", "seed": args.seed, "torch_threads": 1, "loadavg_1min": os.getloadavg()[0]}
            path.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))


if __name__ == "__main__":
    main()
