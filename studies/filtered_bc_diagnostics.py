"""Why filtered BC does not lift (probe K, ``docs/studies/dsrl_lift.md``): diagnostics of one finished run (by hand).

* ``pools``: the run's pretrained and final policies, sampled, for 100 episodes on the "finetune" pool (where its
  data came from) and 100 on the "eval" pool;
* ``refit``: a fresh BC policy (the recipe's pretraining at ``pretrain.lr``, ``--refit-steps`` updates) on the
  demos plus the run's kept episodes, evaluated as the run's curve points are;
* ``smoothness``: the mean step-to-step action change ``|a_t - a_{t-1}|`` (per dimension) of the demos and of
  the kept episodes, overall and at the steps where a new chunk starts (every ``policy.action_steps`` steps);
* ``more_demos``: BC on more *expert* demos (``--demos-list``, seed ``--bc-seed``), evaluated on the "eval" pool as
  a reported run's first point: what more successful data of the expert's kind gives.

Writes ``studies/results/filtered_bc_lift/diagnostics_<run>.json`` (each part added as it finishes).

Run::

    .venv/bin/python -m studies.filtered_bc_diagnostics --task robosuite/lift --noise 0.1 --seed 100 --tag A \\
        env.max_episode_steps=200 --parts more_demos refit      # recipe overrides before the list options
    .venv/bin/python -m studies.filtered_bc_diagnostics --task push-v3 --noise 0.3 --seed 100 --tag A --parts pools
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from postbc import keys, pipeline
from postbc.data import demo_buffer
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.losses import DiffusionLoss, FlowMatchingLoss
from postbc.pipeline import stream_seed
from postbc.train import load_checkpoint, pretrain
from studies.dsrl_lift import out_dirs, result_path
from studies.sample_efficiency import config, study_policy


def pools(cfg, policy, final_state: dict, seed: int, episodes: int = 100) -> dict:
    out = {}
    for label in ("pretrained", "final"):
        if label == "final":
            policy.load_state_dict(final_state)
        for split in ("finetune", "eval"):
            s = stream_seed("finetune_env" if split == "finetune" else "eval", seed)
            torch.manual_seed(0)
            with set_exploration_type(ExplorationType.RANDOM):
                r = evaluate(policy, pipeline.make_base_env(cfg, split, s), episodes, seed=s,
                             action_steps=int(cfg.policy.action_steps), progress=False)  # fmt: skip
            out[f"{label}/{split}"] = r["success_rate"]
    return out


def refit(cfg, demos, policy, kept, seed: int, steps: int) -> dict:
    data = torch.cat([demos.select(keys.OBSERVATION, keys.ACTION, keys.EPISODE), kept])
    torch.manual_seed(seed)
    fresh = pipeline.make_policy(cfg, policy.obs_dim, policy.action_dim, policy.normalizer)
    loss = DiffusionLoss(fresh) if cfg.policy.family == "diffusion" else FlowMatchingLoss(fresh)
    buffer = demo_buffer(data, batch_size=int(cfg.pretrain.batch_size), horizon=int(cfg.policy.horizon), seed=seed)
    pretrain(loss, buffer, steps=steps, lr=float(cfg.pretrain.lr), progress=False)
    fresh.eval()
    return {"success_rate": pipeline.eval_point(cfg, fresh, seed)["success_rate"], "rows": int(data.shape[0])}


def smoothness(data, action_steps: int) -> dict:
    """Mean ``|a_t - a_{t-1}|`` within episodes, overall / where a chunk starts / inside chunks, and mean ``|a|``."""
    action, episode = data.get(keys.ACTION), data.get(keys.EPISODE)
    same = episode[1:] == episode[:-1]  # (N-1,) consecutive rows of one episode
    lengths = torch.unique_consecutive(episode, return_counts=True)[1]  # (episodes,)
    t = torch.cat([torch.arange(n) for n in lengths.tolist()])  # (N,) step within its episode
    jump = (action[1:] - action[:-1]).abs().mean(-1)[same]  # (pairs,)
    starts = (t[1:] % action_steps == 0)[same]
    return {"episodes": int(episode.unique().numel()), "mean_change": float(jump.mean()),
            "at_chunk_starts": float(jump[starts].mean()), "inside_chunks": float(jump[~starts].mean()),
            "mean_abs_action": float(action.abs().mean())}  # fmt: skip


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--noise", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--split", default="finetune", help="the run's evaluation pool")
    parser.add_argument("--tag", default="A")
    parser.add_argument("--parts", nargs="+", default=["pools", "refit", "smoothness", "more_demos"],
                        choices=["pools", "refit", "smoothness", "more_demos"])  # fmt: skip
    parser.add_argument("--demos-list", type=int, nargs="+", default=[20, 50])
    parser.add_argument("--refit-steps", type=int, nargs="+", default=[3000, 10000], help="updates of the refit")
    parser.add_argument("--bc-seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cell = f"d{args.demos}_n{args.noise}"
    run = result_path(args.task, cell, args.seed, args.tag, "filtered_bc").stem
    path = out_dirs("filtered_bc")[0] / f"diagnostics_{run}.json"
    res = json.loads(path.read_text()) if path.exists() else {"run": run, "overrides": args.overrides}
    base = [f"demos.noise_std={args.noise}", "finetune.method=filtered_bc", f"eval.episodes={args.episodes}",
            "progress=false", *args.overrides]  # fmt: skip
    cfg = config(args.task, [f"demos.num={args.demos}", f"eval.split={args.split}", *base])
    demos, policy = study_policy(cfg, "bc", args.seed)
    state = load_checkpoint(out_dirs("filtered_bc")[1] / run / "checkpoint.pt")["finetuner"]
    for part in args.parts:
        t = time.perf_counter()
        if part == "pools":
            out = pools(cfg, policy, state["policy"], args.seed)
        elif part == "smoothness":
            h = int(cfg.policy.action_steps)
            out = {"demos": smoothness(demos, h), "kept": smoothness(state["kept"], h)}
        elif part == "refit":
            out = {str(n): refit(cfg, demos, policy, state["kept"], args.seed, n) for n in args.refit_steps}
        else:
            out = {}
            for n in args.demos_list:
                more = config(args.task, [f"demos.num={n}", "eval.split=eval", *base])
                _, bc = study_policy(more, "bc", args.bc_seed)
                point = pipeline.eval_point(more, bc, args.bc_seed)
                out[str(n)] = {"success_rate": point["success_rate"], "ci": point["success_ci"]}
        res[part] = {**out, "wall_s": time.perf_counter() - t}
        print(part, res[part], flush=True)
        atomic_write_json(path, res)


if __name__ == "__main__":
    main()
