"""A deployment wrapper inside a finetuning loop: filtered BC on toy/fork, learning from GPC-RANK's successes (by hand).

The protocol (fixed before the run) is in ``docs/studies/execution.md``, "A deployment wrapper inside a finetuning
loop". Per seed: the diffusion policy and the exploration world model of ``studies/deployment_fork.py``
(its caches under ``runs/deployment_fork/``); then, from two copies of that policy, success-filtered BC
(:func:`postbc.train.finetune_filtered_bc`, 100 expert demos kept in every round) whose rounds roll out

* ``plain``: the policy itself (sampled), or
* ``gpc_rank``: GPC-RANK around the same policy (:class:`~postbc.modules.best_of_n.BestOfNActor`, N = 16,
  scored by :class:`~postbc.modules.WorldModelScore` on the fixed exploration world model), so the policy
  learns from what the wrapper solves,

on the "finetune" pool for :data:`BUDGET` env steps. Every point evaluates the plain policy (open loop,
sampled) on the same held-out "eval" episodes; at the end the finetuned policy is also evaluated through
GPC-RANK. Writes ``studies/results/deployment/fork_filtered_bc.json`` (resumable per (arm, seed)) and
``fork_filtered_bc.png``.

Run (one core, ~20 min)::

    .venv/bin/python -m studies.fork_filtered_bc --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import matplotlib
import numpy as np
import torch

from postbc.envs import config_pool, make_env
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.losses import DiffusionLoss
from postbc.modules import WorldModelScore
from postbc.modules.best_of_n import BestOfNActor
from postbc.pipeline import stream_seed
from postbc.toys import fork_study
from postbc.train import FinetuneSchedule, finetune_filtered_bc
from studies.deployment import GPC_SAMPLES, OUT, paired_t
from studies.deployment_fork import RUNS, fork_policy, world_models

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

BUDGET = 10_000  # env steps of finetuning (~150 fork episodes)
POINTS = 5  # evaluation points after the pretrained one
EPISODES_PER_ROUND, UPDATES_PER_ROUND, LR = 20, 500, 1e-4  # the Meta-World recipe's filtered-BC defaults
ARMS = ("plain", "gpc_rank")


def rank_actor(policy, model, args) -> BestOfNActor:
    score = WorldModelScore(model, action_dim=2, gamma=1.0, failure_cost=1.0)
    return BestOfNActor(policy, score, num_samples=GPC_SAMPLES, action_steps=args.action_steps)


def eval_env(seed: int, episodes: int):
    env = fork_study.ENV
    return make_env(env, seed=stream_seed("eval", seed), configs=config_pool(env, "eval", episodes))


def run_arm(arm: str, seed: int, episodes: int) -> dict:
    args = fork_study.parse_args(["--seed", str(seed), "--no-progress"])
    base, demos = fork_policy(seed, args)
    model = world_models(seed, base, demos, args)["explore"]
    policy = copy.deepcopy(base)
    rollout = rank_actor(policy, model, args).chunk_policy() if arm == "gpc_rank" else None
    pool = config_pool(fork_study.ENV, "finetune", 100)
    env = make_env(fork_study.ENV, seed=stream_seed("finetune_env", seed), configs=pool)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    schedule = FinetuneSchedule(total_steps=BUDGET, eval_every=BUDGET // POINTS, eval_episodes=episodes,
                                eval_seed=stream_seed("eval", seed), checkpoint_every=1, progress=False,
                                checkpoint=RUNS / f"filtered_bc_{arm}_seed{seed}.pt")  # fmt: skip
    out = finetune_filtered_bc(
        env, DiffusionLoss(policy), schedule, demos=demos, episodes_per_round=EPISODES_PER_ROUND,
        updates_per_round=UPDATES_PER_ROUND, lr=LR, action_steps=args.action_steps, rollout_policy=rollout, seed=seed,
        eval_env=eval_env(seed, episodes),
    )  # fmt: skip
    es = stream_seed("eval", seed)
    torch.manual_seed(es)
    with torch.no_grad():
        ranked = evaluate(rank_actor(policy, model, args).chunk_policy(), eval_env(seed, episodes), episodes, seed=es,
                          action_steps=args.action_steps, progress=False)  # fmt: skip
    return {"curve": [{k: p[k] for k in ("env_steps", "success_rate", "successes", "train_success_rate")
                       if k in p} for p in out["curve"]],
            "final_ranked": {"success_rate": ranked["success_rate"], "successes": ranked["successes"]},
            "updates": out["updates"], "wall_s": time.perf_counter() - t0}  # fmt: skip


def summary(res: dict) -> dict:
    """Seed means per arm and the paired (by episode) difference gpc_rank - plain at each point's index."""
    out = {}
    for arm in ARMS:
        runs = [res["runs"][arm][s] for s in sorted(res["runs"].get(arm, {}))]
        if not runs:
            continue
        out[arm] = {"seeds": len(runs),
                    "curve": np.mean([[p["success_rate"] for p in r["curve"]] for r in runs], 0).round(4).tolist(),
                    "env_steps": np.mean([[p["env_steps"] for p in r["curve"]] for r in runs], 0).round().tolist(),
                    "final_ranked": float(np.mean([r["final_ranked"]["success_rate"] for r in runs]))}  # fmt: skip
    both = sorted(set(res["runs"].get("plain", {})) & set(res["runs"].get("gpc_rank", {})))
    if both:
        last = {arm: [res["runs"][arm][s]["curve"][-1]["successes"] for s in both] for arm in ARMS}  # paired by episode
        diffs = [float(a) - float(b) for r, p in zip(last["gpc_rank"], last["plain"]) for a, b in zip(r, p)]
        mean, low, high = paired_t(diffs)
        out["final_diff_gpc_rank_minus_plain"] = {"mean": mean, "ci": [low, high], "pairs": len(diffs)}
    return out


def plot(res: dict, path) -> None:
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for arm, color in zip(ARMS, ("tab:blue", "tab:orange")):
        for i, s in enumerate(sorted(res["runs"].get(arm, {}))):
            c = res["runs"][arm][s]["curve"]
            ax.plot([p["env_steps"] for p in c], [p["success_rate"] for p in c], color=color, alpha=0.8,
                    marker="o", ms=3, label=f"rounds roll out: {arm}" if i == 0 else None)  # fmt: skip
    ax.set_xlabel("env steps of finetuning")
    ax.set_ylabel("held-out success (policy alone)")
    ax.set_title("toy/fork: filtered BC, 3 seeds")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    path = OUT / "fork_filtered_bc.json"
    res = json.loads(path.read_text()) if path.exists() else {
        "task": "toy/fork", "budget": BUDGET, "episodes": args.episodes, "arms": list(ARMS),
        "settings": {"episodes_per_round": EPISODES_PER_ROUND, "updates_per_round": UPDATES_PER_ROUND, "lr": LR,
                     "num_samples": GPC_SAMPLES}, "runs": {}}  # fmt: skip
    for seed in args.seeds:
        for arm in ARMS:
            runs = res["runs"].setdefault(arm, {})
            if str(seed) not in runs:
                runs[str(seed)] = run_arm(arm, seed, args.episodes)
                r = runs[str(seed)]
                print(f"seed {seed} {arm}: {[p['success_rate'] for p in r['curve']]}, through GPC-RANK "
                      f"{r['final_ranked']['success_rate']:.2f} ({r['wall_s']:.0f} s)", flush=True)  # fmt: skip
                atomic_write_json(path, res)
    res["summary"] = summary(res)
    atomic_write_json(path, res)
    plot(res, OUT / "fork_filtered_bc.png")
    print(json.dumps(res["summary"], indent=1))


if __name__ == "__main__":
    main()
