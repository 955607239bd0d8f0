"""The spread of one pretrained policy's 40-episode success estimate: the noise floor of a curve point.

Evaluates the BC policy of one (task, cell, seed) of ``studies/dsrl_lift.py`` three times on the same
configurations with the same env seeds, through the three views a DPPO run uses: the policy itself
(sampled), and the DPPO chain actor before any update, deterministic (DDIM eta 0) and stochastic (eta 1
with the std floor). Only the policies' sampling noise differs between the three. Writes
``studies/results/dppo_lift/pretrained_spread_<task>_<cell>_seed<k>_<split>.json``.

Run::

    .venv/bin/python -m studies.dppo_pretrained_spread --task push-v3 --noise 0.3 --seed 100 --split finetune
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from postbc import pipeline
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.losses.dppo import make_dppo
from postbc.pipeline import stream_seed
from studies import dsrl_lift as lift
from studies.sample_efficiency import study_policy

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--noise", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--split", choices=("finetune", "eval"), default="finetune")
    parser.add_argument("--episodes", type=int, default=40)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cfg = lift.config(args.task, [f"demos.num={args.demos}", f"demos.noise_std={args.noise}",
                                  "finetune.method=dppo", f"eval.split={args.split}"])  # fmt: skip
    _, policy = study_policy(cfg, "bc", args.seed)
    p = cfg.finetune.dppo
    actor, _, _ = make_dppo(policy, finetune_steps=int(p.finetune_steps), action_steps=int(cfg.policy.action_steps))
    eval_seed = stream_seed("eval", args.seed)  # the finetuning stage's evaluation seed
    views = {"policy_sampled": actor.policy, "chain_deterministic": actor.chunk_policy(deterministic=True),
             "chain_stochastic": actor.chunk_policy(deterministic=False)}  # fmt: skip
    out = {"task": args.task, "cell": f"d{args.demos}_n{args.noise}", "seed": args.seed, "split": args.split,
           "episodes": args.episodes, "eval_seed": eval_seed, "success_rate": {}}  # fmt: skip
    for name, view in views.items():
        env = pipeline.make_base_env(cfg, args.split, eval_seed)
        result = evaluate(view, env, args.episodes, seed=eval_seed, action_steps=int(cfg.policy.action_steps),
                          progress=False)  # fmt: skip
        out["success_rate"][name] = result["success_rate"]
        print(f"{name:20s} {result['success_rate']:.3f}", flush=True)
    path = lift.out_dirs("dppo")[0] / f"pretrained_spread_{args.task}_{out['cell']}_seed{args.seed}_{args.split}.json"
    atomic_write_json(path, out)
    return out


if __name__ == "__main__":
    main()
