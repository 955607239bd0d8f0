"""Executing a pretrained diffusion policy on toy/fork: open loop, temporal ensembling, SGAC and GPC (run by hand).

The protocol (fixed before the run) is in ``docs/studies/execution.md``, "On toy/fork, with GPC". Per seed: the
``toy_fork`` recipe's diffusion policy (its defaults; cached under ``runs/deployment_fork/``), a world
model (:class:`~postbc.modules.ChunkWorldModel`) on the demos plus exploration rollouts and one on the
demos alone, then every method of :data:`METHODS` on the same 50 held-out "eval" episodes. ``smoothing`` is a
second policy of the seed pretrained with observation noise :data:`SMOOTHING_STD` and executed open loop with the
same noise on every observation (:func:`postbc.transforms.smoothing_pair`). GPC-RANK is
:class:`~postbc.modules.best_of_n.BestOfNActor` scored by :class:`~postbc.modules.WorldModelScore`, GPC-OPT
is :class:`~postbc.modules.WorldModelOptActor`; ``gpc_rank_true`` scores with the true simulator
(:class:`postbc.envs.fork.ChunkModel`). Writes ``studies/results/deployment/toy_fork.json`` (resumable
per (method, seed)) and ``deployment_toy_fork.png``, with the same summary as ``studies/deployment.py``.

Run (one core, ~30 min)::

    .venv/bin/python -m studies.deployment_fork --seeds 0 1 2 --episodes 50
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch

from postbc.data import Normalizer, demo_buffer
from postbc.envs import config_pool, make_env
from postbc.envs import fork as F
from postbc.evaluate import evaluate
from postbc.files import atomic_save, atomic_write_json
from postbc.pipeline import stream_seed
from postbc.toys import fork_study
from postbc.train import pretrain
from postbc.transforms import smoothing_pair
from studies.deployment import (
    EXPLORATION_EPISODES,
    EXPLORATION_NOISE,
    GPC_OPT_LR,
    GPC_OPT_STEPS,
    GPC_SAMPLES,
    OUT,
    WM_STEPS,
    gpc_world_models,
    make_actor,
    make_gpc_actor,
    plot,
    summarize,
)

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "runs" / "deployment_fork"
METHODS = ("open_loop", "temporal_ensemble", "sgac", "gpc_rank", "gpc_rank_noexplore", "gpc_opt", "gpc_rank_opt",
           "gpc_rank_true", "smoothing")  # fmt: skip
SMOOTHING_STD = 0.02  # Gaussian smoothing's observation noise, training and execution (fork units; a step is ~0.05)
log = logging.getLogger("deployment_fork")


def fork_policy(seed: int, args, obs_noise=None):
    """The recipe's diffusion policy of ``seed`` (trained once, then loaded from its cache) and its demos.

    ``obs_noise`` (a buffer transform, e.g. smoothing's :class:`~postbc.transforms.ObservationNoise`) noises
    the conditioning observation of every pretraining sample; that policy has its own cache file.
    """
    demos = fork_study.make_demos(args)
    env = make_env(fork_study.ENV, seed=seed, configs="demo")
    normalizer = Normalizer.fit(demos, action_spec=env.action_spec)
    policy, loss, lr, obs_history = fork_study.build("diffusion", args, normalizer, demos)
    path = RUNS / (f"policy_seed{seed}.pt" if obs_noise is None else f"policy_smoothed{obs_noise.std}_seed{seed}.pt")
    if path.exists():
        policy.load_state_dict(torch.load(path, weights_only=True))
    else:
        torch.manual_seed(seed)  # as the recipe's run_family
        buffer = demo_buffer(demos, batch_size=args.batch_size, horizon=args.horizon, obs_history=obs_history,
                             transform=obs_noise, seed=seed)  # fmt: skip
        pretrain(loss, buffer, steps=args.steps, lr=lr, progress=True)
        atomic_save(policy.state_dict(), path)
    return policy.eval(), demos


def world_models(seed: int, policy, demos, args) -> dict:
    """GPC's two world models of the seed (``studies.deployment.gpc_world_models``), explored on "finetune"."""
    env = make_env(fork_study.ENV, seed=seed, configs=config_pool(fork_study.ENV, "finetune", 100))
    return gpc_world_models(RUNS, "", seed, policy, demos, env, horizon=args.horizon, action_steps=args.action_steps)


def make_method(method: str, policy, models: dict, args):
    """``(actor, action_steps for evaluate, denoiser passes so far, world-model rollouts so far)``."""
    h, horizon = args.action_steps, args.horizon
    if method in ("open_loop", "temporal_ensemble", "sgac", "smoothing"):  # smoothing: its policy, open loop
        actor, steps, calls = make_actor(method, policy, horizon, h)
        return actor, steps, calls, lambda: 0
    return make_gpc_actor(method, policy, {**models, "true": F.ChunkModel()}, h, action_dim=2)


def run_cell(policy, models: dict, method: str, seed: int, args, env_noise=None) -> dict:
    """One (method, seed) on the held-out episodes; ``env_noise`` (smoothing's env transform) noises observations."""
    eval_seed = stream_seed("eval", seed)
    env = make_env(fork_study.ENV, seed=eval_seed, configs=config_pool(fork_study.ENV, "eval", args.eval_episodes))
    if env_noise is not None:
        env.append_transform(env_noise)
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
        "settings": {"num_samples": GPC_SAMPLES, "opt_steps": GPC_OPT_STEPS, "opt_lr": GPC_OPT_LR,
                     "exploration_episodes": EXPLORATION_EPISODES, "exploration_noise": EXPLORATION_NOISE,
                     "world_model_steps": WM_STEPS, "smoothing_std": SMOOTHING_STD}, "runs": {}}  # fmt: skip
    res["methods"] = list(dict.fromkeys([*res["methods"], *args.methods]))
    if "smoothing" in args.methods:
        res["settings"]["smoothing_std"] = SMOOTHING_STD
    for seed in args.seeds:
        recipe_args = fork_study.parse_args(["--seed", str(seed), "--eval-episodes", str(args.episodes),
                                             "--no-progress"])  # fmt: skip
        policy, demos = fork_policy(seed, recipe_args)
        models = world_models(seed, policy, demos, recipe_args)
        for method in args.methods:
            runs = res["runs"].setdefault(f"{method}/0.0", {})
            if str(seed) in runs:
                continue  # resumed
            cell_policy, env_noise = policy, None
            if method == "smoothing":  # the pair: one std at training and at execution
                train_noise, env_noise = smoothing_pair(SMOOTHING_STD, seed=stream_seed("obs_noise", seed))
                cell_policy = fork_policy(seed, recipe_args, obs_noise=train_noise)[0]
            with torch.no_grad():
                runs[str(seed)] = run_cell(cell_policy, models, method, seed, recipe_args, env_noise)
            r = runs[str(seed)]
            log.info("seed %d %s: %.2f (%d collisions; %.1f passes, %.1f model rollouts / step; %.0f s)", seed, method,
                     r["success_rate"], r["collisions"], r["network_passes_per_step"],
                     r["world_model_rollouts_per_step"], r["wall_s"])  # fmt: skip
            atomic_write_json(path, res)
    res["summary"] = summarize(res)
    for row in res["summary"]:
        runs = res["runs"][f"{row['method']}/0.0"]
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
