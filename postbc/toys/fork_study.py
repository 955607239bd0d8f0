"""The toy/fork study: every policy family trained on the same expert demos, tested in closed and open loop.

The study of ``recipes/toy_fork.py`` (its docstring tells the protocol and the measured budgets):
:func:`parse_args` holds its settings, :func:`run_family` trains and evaluates one family,
:func:`run_expert` measures the expert itself, and :func:`run` does the whole study (resumable per family),
reported by :mod:`postbc.toys.fork_report`.

Example:
    >>> args = parse_args(["--families", "diffusion", "bet", "--steps", "10"])
    >>> args.families, args.steps, args.horizon
    (['diffusion', 'bet'], 10, 8)
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs import CatFrames, UnsqueezeTransform

from postbc import keys
from postbc.data import Normalizer, collect_demos, demo_buffer
from postbc.data.buffers import chunk_demos
from postbc.envs import config_pool, make_env, make_expert
from postbc.envs import fork as F
from postbc.evaluate import evaluate, wilson_interval
from postbc.files import atomic_write_json
from postbc.losses import BeTLoss, DiffusionLoss, FlowMatchingLoss, RegressionLoss, TokenLoss
from postbc.modules import BeTPolicy, ChunkQueueActor, DiffusionPolicy, FlowPolicy, RegressionPolicy, TokenPolicy
from postbc.toys.fork_report import plot_histogram, plot_trajectories, summary_rows, without_raw
from postbc.train import pretrain

ENV = "toy/fork"
FAMILIES = ("diffusion", "flow", "bet", "tokens", "regression")
DESCRIPTION = "toy/fork: which policy families keep both routes around the obstacle, and which average into it?"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=DESCRIPTION)
    # data
    p.add_argument("--demos", type=int, default=100, help="expert demo episodes (noise 0, 'demo' configs)")
    p.add_argument("--seed", type=int, default=0, help="seeds the demos, the training and the evaluation")
    # shared policy / training settings
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES, help="families to run")
    p.add_argument("--horizon", type=int, default=8, help="action chunk length H (docs/references.md, toy/fork)")
    p.add_argument("--action-steps", type=int, default=4, help="actions executed per chunk before re-querying")
    p.add_argument("--steps", type=int, default=4000, help="pretraining updates per family (to convergence)")
    p.add_argument(
        "--token-steps",
        type=int,
        default=3000,
        help="updates of the tokens family (one of its steps costs ~5x an MLP step on CPU)",
    )
    p.add_argument("--batch-size", type=int, default=256, help="chunks per update")
    p.add_argument("--width", type=int, default=256, help="hidden width of the MLP families (diffusion, flow, MSE)")
    p.add_argument("--num-blocks", type=int, default=3, help="residual blocks of the MLP families")
    p.add_argument("--lr-mlp", type=float, default=1e-3, help="AdamW lr of the MLP families")
    # transformer families (BeT, tokens)
    p.add_argument("--tf-width", type=int, default=64, help="transformer width (BeT, tokens)")
    p.add_argument("--tf-depth", type=int, default=2, help="transformer layers (BeT, tokens)")
    p.add_argument("--lr-tf", type=float, default=5e-4, help="AdamW lr of the transformer families")
    p.add_argument("--bet-bins", type=int, default=16, help="BeT k-means bins over the flattened chunk")
    p.add_argument("--bet-history", type=int, default=1, help="BeT observation history To")
    p.add_argument("--token-bins", type=int, default=32, help="uniform bins per action entry (tokens)")
    # samplers
    p.add_argument("--ddim-steps", type=int, default=8, help="DDIM steps of the diffusion policy (eta 0)")
    p.add_argument("--flow-steps", type=int, default=10, help="Euler steps of the flow policy")
    # evaluation
    p.add_argument("--eval-episodes", type=int, default=100, help="closed-loop episodes on 'eval' configs")
    p.add_argument("--fork-samples", type=int, default=400, help="open-loop action samples at the fork state")
    p.add_argument("--plot-trajectories", type=int, default=30, help="closed-loop trajectories drawn per family")
    # running
    p.add_argument("--workers", type=int, default=2, help="processes, one family each at a time, 1 torch thread")
    p.add_argument("--out", type=Path, default=Path("runs/toy_fork"), help="output directory")
    p.add_argument("--publish", action="store_true", help="copy the JSON and PNGs to recipes/results/")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    return p.parse_args(argv)


# ----------------------------------------------------------------------------------------------- data
def make_demos(args) -> TensorDict:
    """``args.demos`` noise-free expert episodes from the "demo" configuration pool (both routes, 50/50)."""
    env = make_env(ENV, seed=args.seed, configs=config_pool(ENV, "demo", args.demos))
    expert = make_expert(ENV, noise_std=0.0, seed=args.seed)
    return collect_demos(env, expert, args.demos, seed=args.seed, progress=not args.no_progress)


def fork_observations(demos: TensorDict, args, obs_history: int) -> torch.Tensor:
    """Observations at the fork state F, one per demo that passes F: ``[M, D]`` or ``[M, To, D]``.

    With a history, each is the expert's own approach to F (the trunk both routes share), so the
    open-loop test asks the question the closed loop asks.
    """
    rows = chunk_demos(demos, args.horizon, obs_history=obs_history)
    obs = rows[keys.OBSERVATION]  # (N, D) or (N, To, D)
    last = obs if obs.ndim == 2 else obs[:, -1]  # (N, D)
    at_fork = (last - torch.tensor(F.FORK_STATE)).norm(dim=-1) < 1e-6  # the expert lands exactly on F
    if not at_fork.any():
        raise RuntimeError("no demo transition lies at the fork state")
    return obs[at_fork]


# ----------------------------------------------------------------------------------------------- families
def build(name: str, args, normalizer: Normalizer, demos: TensorDict):
    """(policy, loss, lr, obs_history) of family ``name``; every policy gets the same H and normalizer."""
    common = dict(horizon=args.horizon, normalizer=normalizer)
    mlp = dict(width=args.width, num_blocks=args.num_blocks)
    tf = dict(width=args.tf_width, depth=args.tf_depth)
    if name == "diffusion":
        policy = DiffusionPolicy(2, 2, num_inference_steps=args.ddim_steps, **common, **mlp)
        return policy, DiffusionLoss(policy), args.lr_mlp, 1
    if name == "flow":
        policy = FlowPolicy(2, 2, num_steps=args.flow_steps, **common, **mlp)
        return policy, FlowMatchingLoss(policy), args.lr_mlp, 1
    if name == "regression":
        policy = RegressionPolicy(2, 2, **common, **mlp)
        return policy, RegressionLoss(policy), args.lr_mlp, 1
    if name == "tokens":
        policy = TokenPolicy(2, 2, num_bins=args.token_bins, **common, **tf)
        return policy, TokenLoss(policy), args.lr_tf, 1
    if name == "bet":
        policy = BeTPolicy(2, 2, obs_history=args.bet_history, num_bins=args.bet_bins, **common, **tf)
        rows = chunk_demos(demos, args.horizon)
        policy.fit_bins(rows[keys.ACTION], rows[keys.ACTION_IS_PAD], seed=args.seed)  # k-means, explicitly, once
        return policy, BeTLoss(policy), args.lr_tf, args.bet_history
    raise ValueError(f"unknown family {name!r}; known: {FAMILIES}")


# ----------------------------------------------------------------------------------------------- evaluation
def eval_env(args, obs_history: int):
    """The "eval" configurations; with ``obs_history`` To > 1, "observation" is the last To frames ``[To, D]``.

    TorchRL's ``CatFrames`` keeps the history (padded at reset by repeating the first observation, as the
    demo buffer pads), so the policy reads the layout it was trained on.
    """
    env = make_env(ENV, seed=args.seed, configs=config_pool(ENV, "eval", args.eval_episodes))
    if obs_history > 1:
        env.append_transform(UnsqueezeTransform(dim=-2, in_keys=[keys.OBSERVATION]))  # (1, D)
        env.append_transform(CatFrames(N=obs_history, dim=-2, in_keys=[keys.OBSERVATION]))  # (To, D)
    return env


def episode_summary(rollout) -> dict:
    """Positions visited (start included), success, collision and the route of one per-step episode."""
    obs, nxt = rollout.get(keys.OBSERVATION), rollout.get(keys.NEXT)
    first, after = obs[:1], nxt.get(keys.OBSERVATION)  # (1, ...), (T, ...)
    path = torch.cat([first, after], 0)  # (T+1, D) or (T+1, To, D)
    path = path[:, -1] if path.ndim == 3 else path  # (T+1, 2): the newest frame of a history
    return {"path": path, "success": bool(nxt.get(keys.SUCCESS).any()), "collision": bool(nxt.get("collision").any()),
            "route": F.route_of(path)}  # fmt: skip


def closed_loop(policy, args, *, obs_history: int, desc: str) -> dict:
    """Success (Wilson 95%), collision / timeout rates and the route split over the eval configurations.

    :func:`postbc.evaluate.evaluate` on the base env, one row per env step: a chunk policy is served by
    :class:`~postbc.modules.ChunkQueueActor` (``action_steps`` of every ``H``-step chunk, then a new query:
    receding horizon), so every position visited is in the episode's rollout.
    """
    env = eval_env(args, obs_history)
    if getattr(policy, "horizon", 1) > 1:
        policy = ChunkQueueActor(policy, n_steps=policy.horizon, replan_interval=args.action_steps,
                                 action_keys=[keys.ACTION])  # fmt: skip
    res = evaluate(policy, env, args.eval_episodes, seed=args.seed, progress=not args.no_progress,
                   episode_info=episode_summary)  # fmt: skip
    episodes = res["episode_info"]
    n = len(episodes)
    succ = [e for e in episodes if e["success"]]
    coll = sum(e["collision"] for e in episodes)
    left = sum(e["route"] == F.LEFT for e in succ)
    return {
        "episodes": n,
        "success": len(succ) / n,
        "success_ci": list(wilson_interval(len(succ), n)),
        "collision": coll / n,
        "timeout": (n - len(succ) - coll) / n,
        # share of the successful episodes that went left (None: no success at all)
        "left_share_of_successes": left / len(succ) if succ else None,
        "left_share_ci": list(wilson_interval(left, len(succ))),
        "mean_length": sum(len(e["path"]) - 1 for e in episodes) / n,
        "paths": [
            {"xy": e["path"].round(decimals=3).tolist(), "success": e["success"], "collision": e["collision"]}
            for e in episodes[: args.plot_trajectories]
        ],
    }


def fork_test(policy, fork_obs: torch.Tensor, num_samples: int) -> dict:
    """Open loop: the first action of ``num_samples`` sampled chunks at F, classified left / averaged / right."""
    reps = -(-num_samples // fork_obs.shape[0])  # ceil
    obs = fork_obs.repeat_interleave(reps, 0)[:num_samples]  # (N, D) or (N, To, D)
    with torch.no_grad():
        actions = policy(TensorDict({keys.OBSERVATION: obs}, batch_size=[num_samples]))[keys.ACTION][:, 0]  # (N, A)
    return {
        "samples": num_samples,
        **F.fork_action_histogram(actions),
        "a_x": actions[:, 0].round(decimals=3).tolist(),
    }


# ----------------------------------------------------------------------------------------------- one family
def run_family(job) -> dict:
    """Train family ``name`` on the shared demos, evaluate it, write ``<out>/<name>.json``; returns the result."""
    name, demos, args = job
    torch.set_num_threads(1)  # small nets: one thread per process, two processes on two cores
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    env = make_env(ENV, seed=args.seed, configs="demo")
    normalizer = Normalizer.fit(demos, action_spec=env.action_spec)
    policy, loss, lr, obs_history = build(name, args, normalizer, demos)
    buffer = demo_buffer(
        demos, batch_size=args.batch_size, horizon=args.horizon, obs_history=obs_history, seed=args.seed
    )
    steps = args.token_steps if name == "tokens" else args.steps
    stats = pretrain(loss, buffer, steps=steps, lr=lr, progress=not args.no_progress)
    train_s = time.perf_counter() - t0
    policy.eval()
    torch.manual_seed(args.seed + 1)
    result = {
        "family": name,
        "train": {
            "steps": steps,
            "lr": lr,
            "final_loss": {k: v for k, v in stats.items() if k.startswith("loss_")},
            "wall_s": round(train_s, 1),
        },
        "parameters": sum(p.numel() for p in policy.parameters()),
        "fork": fork_test(policy, fork_observations(demos, args, obs_history), args.fork_samples),
        "eval": closed_loop(policy, args, obs_history=obs_history, desc=name),
    }
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_json(args.out / f"{name}.json", result)  # a killed run leaves no half-written result
    return result


def run_expert(args, demos: TensorDict) -> dict:
    """The expert itself on the same eval configurations, and its demonstrated actions at F."""
    expert = make_expert(ENV, noise_std=0.0, seed=args.seed + 1000)
    rows = chunk_demos(demos, 1)
    at_fork = (rows[keys.OBSERVATION] - torch.tensor(F.FORK_STATE)).norm(dim=-1) < 1e-6
    actions = rows[keys.ACTION][at_fork][:, 0]  # (M, A)
    return {
        "family": "expert",
        "fork": {"samples": len(actions), **F.fork_action_histogram(actions), "a_x": actions[:, 0].tolist()},
        "eval": closed_loop(expert, args, obs_history=1, desc="expert"),  # one action per step
    }



# ----------------------------------------------------------------------------------------------- the study
def run(args) -> dict:
    """The whole study in ``args.out``: demos, every family not finished yet (in ``args.workers`` processes), the
    expert, then ``toy_fork.json`` and both plots; returns the summary (what ``toy_fork.json`` holds)."""
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "config.json").write_text(json.dumps({k: str(v) for k, v in vars(args).items()}, indent=1))
    start = time.perf_counter()
    demos = make_demos(args)
    todo = [n for n in args.families if not (args.out / f"{n}.json").exists()]
    todo.sort(key=lambda n: n != "tokens")  # the slowest family (L = H*A tokens per chunk) starts first
    jobs = [(n, demos, args) for n in todo]
    if args.workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for r in pool.imap_unordered(run_family, jobs):
                print(f"{r['family']} done in {r['wall_s']:.0f} s", flush=True)
    else:
        for job in jobs:
            r = run_family(job)
            print(f"{r['family']} done in {r['wall_s']:.0f} s", flush=True)
    results = {"expert": run_expert(args, demos)}
    results.update({n: json.loads((args.out / f"{n}.json").read_text()) for n in args.families})
    rows = summary_rows(results)
    summary = {
        "env": ENV,
        "demo_episodes": args.demos,
        "demo_transitions": demos.shape[0],
        "config": {k: str(v) for k, v in vars(args).items()},
        "table": rows,
        # the per-episode paths and per-sample a_x stay in <out>/<family>.json
        "results": {n: without_raw(r) for n, r in results.items()},
        "wall_s_this_call": round(time.perf_counter() - start, 1),
    }
    atomic_write_json(args.out / "toy_fork.json", summary)
    plot_histogram(results, args.out / "toy_fork_histogram.png")
    plot_trajectories(results, args.out / "toy_fork_trajectories.png")
    return summary
