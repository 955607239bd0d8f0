"""``make demo``: the PostBC chain end to end on small settings, in under 10 minutes on 2 CPU cores.

1. Noisy scripted experts on Meta-World push-v3 and toy/fork: demos collected from the "demo"
   configuration pool, saved memory-mapped, and the experts evaluated on the disjoint "eval" pool.
2. BC vs sigma-BC vs PostBC on the coverage toy (``recipes/coverage_toy.py``): per seed a new demo
   draw, a bootstrap ensemble, three diffusion policies pretrained identically but for the target
   noise, then Q-ranked Best-of-N finetuning with a learned IQL critic. Printed: pretrained success,
   Best-of-N coverage, finetuned success and area under the success curve, mean and 95% bootstrap CI
   over the seeds (the number of seeds is printed with the table).

``python -m recipes.demo --help`` lists the knobs; ``--quick`` is the smoke-test size.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from recipes import coverage_toy, expert_demos


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--seeds", type=int, default=4, help="coverage-toy seeds (independent demo draws)")
    parser.add_argument("--quick", action="store_true", help="tiny budgets (smoke test, numbers meaningless)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)

    print("== 1. scripted experts: demos and held-out evaluation ==", flush=True)
    rows = expert_demos.run(
        ["metaworld/push-v3", "toy/fork"],
        num_demos=2 if args.quick else 10,
        demo_noise=0.1,
        eval_episodes=2 if args.quick else 20,
        out=args.out / "demos",
        seed=0,
    )
    (args.out / "experts.json").write_text(json.dumps(rows, indent=1))
    print(expert_demos.format_table(rows, 0.1, 2 if args.quick else 20), flush=True)

    print("\n== 2. BC vs sigma-BC vs PostBC, pretraining then Best-of-N finetuning (coverage toy) ==", flush=True)
    budget = (
        ["--steps", "100", "--ensemble-steps", "20", "--finetune-batch", "32", "--eval-episodes", "10",
         "--eval-contexts", "8", "--samples", "8"]
        if args.quick
        else ["--steps", "4000", "--ensemble-steps", "1500", "--finetune-batch", "256", "--eval-episodes", "200"]
    )  # fmt: skip
    coverage_toy.main(
        ["--seeds", str(1 if args.quick else args.seeds), "--finetune-rounds", "2", "--out", str(args.out / "coverage")]
        + budget
    )
    print(f"\nmake demo finished in {time.perf_counter() - start:.0f} s; outputs under {args.out}/")


if __name__ == "__main__":
    main()
