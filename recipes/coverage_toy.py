"""Coverage toy: does PostBC keep BC's precision where demos are dense and its coverage where they are sparse?

A contextual bandit (:class:`postbc.envs.bandit.ContextualBandit`): the context is an angle theta, the
rewarding actions a small disc around ``target(theta)``. The demonstrator is precise on the *dense*
half of the circle (many contexts, action noise ``--dense-noise``) and imprecise on the *sparse*
half (few contexts, one demo each, noise ``--sparse-noise``), so its own demos rarely land in the disc
there: the rewarding actions are rare in the demos, as in the paper's bandit (seed 000, appendix B).

For each seed a new demo set is drawn, shared by every method, and three diffusion policies are
pretrained with the same network, steps and normalizer:

* **BC** on the demo actions,
* **sigma-BC** on targets + isotropic noise ``sigma`` (normalized units),
* **PostBC** on targets + ``alpha * L(s) w``, ``L L^T`` the bootstrap-ensemble covariance.

Metrics on held-out contexts (never a demo context), per half of the circle:

* **pretrained success**: the probability that one sampled action lands in the disc;
* **Best-of-N success** with the true reward as the critic (``pass@N``): the probability that at
  least one of N samples does, i.e. what an ideal Q-ranked Best-of-N can reach, the coverage RL needs;
* with ``--finetune-rounds R > 0``, **Best-of-N finetuning with a learned critic**: an IQL-style Q is fit
  on rollouts from the "finetune" contexts (first round with the pretrained policy, later rounds with
  Best-of-N), and the Q-ranked Best-of-N policy is evaluated on the held-out contexts after each round
  (success vs env steps, and its area under the curve).

Run ``python -m recipes.coverage_toy --help`` from the repo root. Results are written per seed (a stopped
run resumes) and summarised as mean with a 95% bootstrap interval over seeds, plus the paired
PostBC - BC difference. The study itself is library code: :mod:`postbc.toys.coverage` (demos, methods,
finetuning) and :mod:`postbc.toys.coverage_report` (summary, table, plot).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

from postbc._moved import moved_names
from postbc.files import atomic_write_json
from postbc.toys.coverage import run_seed_to_file
from postbc.toys.coverage_report import format_summary, plot, summarize

MOVED = {"postbc.toys.coverage": ("METHODS", "HALVES", "FINETUNE_IDS", "EVAL_IDS", "contexts", "observe", "make_demos",
                                  "evaluate_coverage", "half_config_ids", "finetune_with_learned_critic", "run_seed"),
         "postbc.toys.coverage_report": ("bootstrap_ci", "summarize", "format_summary", "plot")}  # fmt: skip

__getattr__ = moved_names(__name__, {name: module for module, names in MOVED.items() for name in names})


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20, help="independent demo draws (one per seed)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--num-dense", type=int, default=64, help="demos on the dense half")
    p.add_argument("--num-sparse", type=int, default=12, help="demos on the sparse half")
    p.add_argument("--dense-noise", type=float, default=0.02, help="demonstrator action noise, dense half")
    p.add_argument("--sparse-noise", type=float, default=0.2, help="demonstrator action noise, sparse half")
    p.add_argument("--radius", type=float, default=0.12, help="radius of the rewarding disc")
    p.add_argument("--alpha", type=float, default=1.0, help="PostBC noise scale")
    p.add_argument("--sigma", type=float, default=0.1, help="sigma-BC noise std (normalized units)")
    p.add_argument("--members", type=int, default=32, help="ensemble size K")
    p.add_argument("--ensemble-steps", type=int, default=2000)
    p.add_argument("--width", type=int, default=64, help="hidden width of the ensemble members and the denoiser")
    p.add_argument("--steps", type=int, default=6000, help="pretraining steps per policy (train to convergence)")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--eval-contexts", type=int, default=64, help="held-out contexts per half")
    p.add_argument("--samples", type=int, default=64, help="policy samples per context")
    p.add_argument("--best-of", type=int, default=16)
    p.add_argument("--finetune-rounds", type=int, default=0, help="Best-of-N rounds with a learned critic (0: off)")
    p.add_argument("--finetune-batch", type=int, default=256, help="env steps (chunks) collected per round")
    p.add_argument("--eval-episodes", type=int, default=200, help="episodes per evaluation of the finetuned policy")
    p.add_argument("--workers", type=int, default=2, help="processes (one torch thread each)")
    p.add_argument("--out", type=Path, default=Path("runs/coverage_toy"))
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "config.json", {k: str(v) for k, v in vars(args).items()})
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    todo = [s for s in seeds if not (args.out / f"seed_{s:03d}.json").exists()]
    start = time.perf_counter()
    jobs = [(s, args, args.out) for s in todo]
    if args.workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for seed, secs in pool.imap_unordered(run_seed_to_file, jobs):
                print(f"seed {seed} done in {secs:.0f} s", flush=True)
    else:
        for job in jobs:
            seed, secs = run_seed_to_file(job)
            print(f"seed {seed} done in {secs:.0f} s", flush=True)
    results = [json.loads((args.out / f"seed_{s:03d}.json").read_text()) for s in seeds]
    summary = summarize(results, args.best_of)
    summary["config"] = {k: str(v) for k, v in vars(args).items()}
    summary["wall_seconds_this_call"] = time.perf_counter() - start
    atomic_write_json(args.out / "results.json", summary)
    plot(summary, args.best_of, args.out / "coverage.png")
    print(format_summary(summary, args.best_of))
    print(f"results: {args.out / 'results.json'}, plot: {args.out / 'coverage.png'}")
    return summary


if __name__ == "__main__":
    main()
