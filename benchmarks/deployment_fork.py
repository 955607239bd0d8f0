"""Executing a pretrained diffusion policy on toy/fork: open loop, temporal ensembling, SGAC and GPC (run by hand).

The protocol (fixed before the run) is in ``recipes/README.md``, "On toy/fork, with GPC". Per seed: the
``toy_fork`` recipe's diffusion policy (its defaults; cached under ``runs/deployment_fork/``), a world
model (:class:`~postbc.modules.ChunkWorldModel`) on the demos plus exploration rollouts and one on the
demos alone, then every method of :data:`METHODS` on the same 50 held-out "eval" episodes. GPC-RANK is
:class:`~postbc.modules.best_of_n.BestOfNActor` scored by :class:`~postbc.modules.WorldModelScore`, GPC-OPT
is :class:`~postbc.modules.WorldModelOptActor`; ``gpc_rank_true`` scores with the true simulator
(:class:`postbc.envs.fork.ChunkModel`). Writes ``benchmarks/results/deployment/toy_fork.json`` (resumable
per (method, seed)) and ``deployment_toy_fork.png``, with the same summary as ``benchmarks/deployment.py``.

Run (one core, ~30 min)::

    .venv/bin/python -m benchmarks.deployment_fork --seeds 0 1 2 --episodes 50
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch

from benchmarks.deployment import OUT, CountingPolicy, make_actor, plot, summarize
from postbc.data import Normalizer, demo_buffer
from postbc.envs import config_pool, make_env
from postbc.envs import fork as F
from postbc.evaluate import evaluate
from postbc.modules import ChunkQueueActor, ChunkWorldModel, WorldModelOptActor, WorldModelScore
from postbc.modules.best_of_n import BestOfNActor
from postbc.modules.world_model import exploration_transitions, fit_world_model
from postbc.train import pretrain
from recipes import toy_fork
from recipes.common import atomic_save, atomic_write_json, stream_seed

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "runs" / "deployment_fork"
METHODS = ("open_loop", "temporal_ensemble", "sgac", "gpc_rank", "gpc_rank_noexplore", "gpc_opt", "gpc_rank_opt",
           "gpc_rank_true")  # fmt: skip
NUM_SAMPLES, OPT_STEPS, OPT_LR = 16, 10, 0.05
EXPLORATION_EPISODES, EXPLORATION_NOISE = 100, 0.3
WM_STEPS = 5000
log = logging.getLogger("deployment_fork")


class CountingModel:
    """Counts the chunk rollouts (rows) a world model makes."""

    def __init__(self, model) -> None:
        self.model, self.rows = model, 0

    def rollout(self, observation, actions):
        self.rows += max(1, observation.shape[:-1].numel())
        return self.model.rollout(observation, actions)


class CountingSampler(CountingPolicy):
    """:class:`CountingPolicy` that also counts ``sample(td, N)`` (N chunks per row) and exposes ``horizon``."""

    @property
    def horizon(self) -> int:
        return self.policy.horizon

    def sample(self, tensordict, num_samples: int):
        self.calls += self.passes * num_samples * max(1, tensordict.batch_size.numel())
        return self.policy.sample(tensordict, num_samples)


def fork_policy(seed: int, args):
    """The recipe's diffusion policy of ``seed`` (trained once, then loaded from its cache) and its demos."""
    demos = toy_fork.make_demos(args)
    env = make_env(toy_fork.ENV, seed=seed, configs="demo")
    normalizer = Normalizer.fit(demos, action_spec=env.action_spec)
    policy, loss, lr, obs_history = toy_fork.build("diffusion", args, normalizer, demos)
    path = RUNS / f"policy_seed{seed}.pt"
    if path.exists():
        policy.load_state_dict(torch.load(path, weights_only=True))
    else:
        torch.manual_seed(seed)  # as the recipe's run_family
        buffer = demo_buffer(demos, batch_size=args.batch_size, horizon=args.horizon, obs_history=obs_history,
                             seed=seed)  # fmt: skip
        pretrain(loss, buffer, steps=args.steps, lr=lr, progress=True)
        atomic_save(policy.state_dict(), path)
    return policy.eval(), demos


def world_models(seed: int, policy, demos, args) -> dict:
    """``{"explore": model on demos + exploration, "demos": model on the demos alone}`` (cached)."""
    keep = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "terminated"),
            ("next", "success")]  # fmt: skip
    models = {}
    data = {"demos": demos.select(*keep)}
    for name in ("explore", "demos"):
        path = RUNS / f"world_model_{name}_seed{seed}.pt"
        model = ChunkWorldModel(2, 2, hidden=256, num_layers=3)
        if path.exists():
            model.load_state_dict(torch.load(path, weights_only=True))
        else:
            if name == "explore" and "explore" not in data:
                env = make_env(toy_fork.ENV, seed=seed, configs=config_pool(toy_fork.ENV, "finetune", 100))
                actor = ChunkQueueActor(policy, n_steps=args.horizon, replan_interval=args.action_steps,
                                        action_keys=["action"])  # fmt: skip
                torch.manual_seed(stream_seed("exploration", seed))
                explore = exploration_transitions(env, actor, EXPLORATION_EPISODES, noise_std=EXPLORATION_NOISE,
                                                  seed=stream_seed("exploration", seed))  # fmt: skip
                log.info("seed %d: %d exploration transitions, %d failures", seed, explore.shape[0],
                         int((explore["next", "terminated"] & ~explore["next", "success"]).sum()))  # fmt: skip
                data["explore"] = torch.cat([data["demos"], explore], 0)
            torch.manual_seed(seed)
            stats = fit_world_model(model, data[name], steps=WM_STEPS, batch_size=256, lr=1e-3, seed=seed)
            log.info("seed %d world model %s: %s", seed, name, stats)
            atomic_save(model.state_dict(), path)
        models[name] = model.eval()
    return models


def make_method(method: str, policy, models: dict, args):
    """``(actor, action_steps for evaluate, denoiser passes so far, world-model rollouts so far)``."""
    h, horizon = args.action_steps, args.horizon
    if method in ("open_loop", "temporal_ensemble", "sgac"):
        actor, steps, calls = make_actor(method, policy, horizon, h)
        return actor, steps, calls, lambda: 0
    passes = int(policy.num_inference_steps)
    counted = CountingSampler(policy, passes)
    model = CountingModel(F.ChunkModel() if method == "gpc_rank_true" else
                          models["demos" if method == "gpc_rank_noexplore" else "explore"])  # fmt: skip
    score = WorldModelScore(model, action_dim=2, gamma=1.0, failure_cost=1.0)
    proposal = counted
    if method.startswith("gpc_rank"):
        proposal = BestOfNActor(counted, score, num_samples=NUM_SAMPLES, action_steps=h).chunk_policy()
    if method in ("gpc_opt", "gpc_rank_opt"):
        proposal = WorldModelOptActor(proposal, score, steps=OPT_STEPS, lr=OPT_LR, action_steps=h, low=-1.0, high=1.0)
    return proposal, h, lambda: counted.calls, lambda: model.rows


def run_cell(policy, models: dict, method: str, seed: int, args) -> dict:
    eval_seed = stream_seed("eval", seed)
    env = make_env(toy_fork.ENV, seed=eval_seed, configs=config_pool(toy_fork.ENV, "eval", args.eval_episodes))
    actor, steps, passes, rollouts = make_method(method, policy, models, args)
    torch.manual_seed(eval_seed)
    t0 = time.perf_counter()
    res = evaluate(actor, env, args.eval_episodes, seed=eval_seed, action_steps=steps, progress=False,
                   episode_info=lambda r: bool(r["next", "collision"].any()))  # fmt: skip
    env_steps = sum(res["lengths"])
    return {"successes": res["successes"], "success_rate": res["success_rate"], "env_steps": env_steps,
            "collisions": sum(res["episode_info"]), "network_passes_per_step": passes() / max(1, env_steps),
            "world_model_rollouts_per_step": rollouts() / max(1, env_steps),
            "wall_s": time.perf_counter() - t0}  # fmt: skip


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(1)
    RUNS.mkdir(parents=True, exist_ok=True)
    path = OUT / "toy_fork.json"
    res = json.loads(path.read_text()) if path.exists() else {
        "task": "toy/fork", "episodes": args.episodes, "methods": list(args.methods), "obs_noises": [0.0],
        "settings": {"num_samples": NUM_SAMPLES, "opt_steps": OPT_STEPS, "opt_lr": OPT_LR,
                     "exploration_episodes": EXPLORATION_EPISODES, "exploration_noise": EXPLORATION_NOISE,
                     "world_model_steps": WM_STEPS}, "runs": {}}  # fmt: skip
    res["methods"] = list(dict.fromkeys([*res["methods"], *args.methods]))
    for seed in args.seeds:
        recipe_args = toy_fork.parse_args(["--seed", str(seed), "--eval-episodes", str(args.episodes), "--no-progress"])
        policy, demos = fork_policy(seed, recipe_args)
        models = world_models(seed, policy, demos, recipe_args)
        for method in args.methods:
            runs = res["runs"].setdefault(f"{method}/0.0", {})
            if str(seed) in runs:
                continue  # resumed
            with torch.no_grad():
                runs[str(seed)] = run_cell(policy, models, method, seed, recipe_args)
            r = runs[str(seed)]
            log.info("seed %d %s: %.2f (%d collisions; %.1f passes, %.1f model rollouts / step; %.0f s)", seed, method,
                     r["success_rate"], r["collisions"], r["network_passes_per_step"],
                     r["world_model_rollouts_per_step"], r["wall_s"])  # fmt: skip
            atomic_write_json(path, res)
    res["summary"] = summarize(res)
    for row in res["summary"]:
        runs = res["runs"][f"{row['method']}/0.0"]
        row["world_model_rollouts_per_step"] = sum(runs[k]["world_model_rollouts_per_step"] for k in runs) / len(runs)
        row["collision_rate"] = sum(runs[k]["collisions"] for k in runs) / sum(len(runs[k]["successes"]) for k in runs)
    atomic_write_json(path, res)
    plot(res["summary"], OUT / "deployment_toy_fork.png")
    for r in res["summary"]:
        print(f"{r['method']:<20} {r['success']:.3f} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}] "
              f"diff {r['diff_vs_open_loop']:+.3f} [{r['diff_ci'][0]:+.2f}, {r['diff_ci'][1]:+.2f}] "
              f"collisions {r['collision_rate']:.2f}, {r['passes_per_step']:.1f} passes, "
              f"{r['world_model_rollouts_per_step']:.1f} model rollouts / step")  # fmt: skip


if __name__ == "__main__":
    main()
