"""``make demo``: the PostBC chain on a real benchmark, in under 10 minutes on 2 CPU cores.

1. The scripted experts: demos from the "demo" configuration pool, success on the disjoint "eval" pool.
2. BC vs PostBC on Fetch PickAndPlace (``recipes/demo_chain.py``): 10 noisy scripted demos, each method
   pretrained by the recipe's stages, its held-out success (100 episodes) and coverage (20 held-out
   configurations, each solved within k of the policy's own samples), then success-filtered BC for 6000 env
   steps; and the control that filtered BC needs, per method (the same clean BC updates on the demos alone).
3. The headline table of the project's committed sample-efficiency study, with its file, commit and seeds.

Every run starts from scratch under ``--out`` (its stage cache and checkpoints are removed first).
``python -m recipes.demo --help`` lists the knobs; ``--quick`` is the smoke-test size (numbers meaningless).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from recipes import demo_chain, expert_demos

ROOT = Path(__file__).resolve().parent.parent
STUDY = ROOT / "studies" / "results" / "sample_efficiency" / "main_pooled.json"
RISE = 0.10  # the finetuning rise the demo is to show, on >= 20 held-out episodes


def chain(out: Path, seed: int, quick: bool) -> dict:
    """Both arms side by side (one process each), then each arm's control once its update count is known."""
    for stale in ("cache", "chain"):
        shutil.rmtree(out / stale, ignore_errors=True)
    cfg = demo_chain.demo_config(out, quick)
    configs, tries = (2, 2) if quick else (20, 16)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        running = {m: pool.submit(demo_chain.arm, cfg, m, seed, configs, tries) for m in ("postbc", "bc")}
        arms, controls = {}, {}
        for method, future in running.items():
            arms[method] = future.result()
            controls[method] = pool.submit(demo_chain.clean_updates_control, cfg, method, seed,
                                           arms[method]["updates"])  # fmt: skip
        return {"arms": arms, "controls": {m: c.result() for m, c in controls.items()}}


def _rise(arm: dict) -> float:
    """Held-out success after finetuning minus before (the curve's last point minus its first)."""
    return arm["curve"][-1]["success_rate"] - arm["curve"][0]["success_rate"]


def format_chain(result: dict, episodes: int) -> str:
    lines = [f"{'method':<8} {'pretrained [95% CI]':>22} {'solved within 1/2/4/8/16 tries':>32} "
             f"{'after filtered BC':>22} {'rise':>6}"]  # fmt: skip
    for name, a in result["arms"].items():
        p0, p1 = a["curve"][0], a["curve"][-1]
        within = " ".join(f"{a['solved_within'][k]:.2f}" for k in sorted(a["solved_within"], key=int))
        ci = p0["success_ci"]
        lines.append(f"{name:<8} {p0['success_rate']:>7.2f} [{ci[0]:.2f}, {ci[1]:.2f}] {within:>32} "
                     f"{p1['success_rate']:>9.2f} @{p1['env_steps']:>5} st {_rise(a):>+6.2f}")
    for name, c in result["controls"].items():
        lines.append(f"control: {name} + the same {c['updates']} clean BC updates on the demos alone -> "
                     f"{c['success_rate']:.2f} [{c['success_ci'][0]:.2f}, {c['success_ci'][1]:.2f}]")
    best = max(result["arms"].values(), key=_rise)
    rise = _rise(best)
    lines.append(f"finetuning rise ({best['method']}): {rise:+.2f} on {episodes} held-out episodes "
                 f"(the demo's target: >= {RISE:+.2f}: {'met' if round(rise, 9) >= RISE else 'NOT met'})")
    return "\n".join(lines)


def headline(path: Path = STUDY) -> str:
    """The committed sample-efficiency study's table per finetuner, with the file, its commit and the seeds."""
    study = json.loads(path.read_text())
    rel = path.relative_to(ROOT)
    git = subprocess.run(["git", "log", "--follow", "--format=%h %cs", "--", str(rel)], cwd=ROOT, capture_output=True,
                         text=True).stdout.split("\n")  # fmt: skip
    commits = [c for c in git if c] or ["unknown"]  # newest first
    aucs = next(iter(study["finetuners"].values()))["auc"]["bc"]
    seeds = "; ".join(f"{cell}: seeds {', '.join(sorted(s, key=int))}" for cell, s in aucs.items())
    lines = [f"source: {rel} (written in commit {commits[-1]}, last moved or changed in {commits[0]}); {seeds}",
             "measured before the chunk-reward fix (see docs/results.md); the study's page: "
             "docs/studies/sample_efficiency_v2.md"]  # fmt: skip
    cols = ("method", "runs", "pretrained (mean)", "AUC IQM [95% CI]", "AUC ratio vs BC [95% CI]")
    for finetuner, block in study["finetuners"].items():
        lines.append(f"\n{finetuner}:\n" + " | ".join(cols))
        lines += [" | ".join(f"{r[c]:.3f}" if isinstance(r.get(c), float) else str(r.get(c, "-")) for c in cols)
                  for r in block["rows"]]  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--seed", type=int, default=0, help="the chain's seed (its demo draw and every stream)")
    parser.add_argument("--quick", action="store_true", help="tiny budgets (smoke test, numbers meaningless)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    episodes = 2 if args.quick else 20
    print("== 1. scripted experts: demos and held-out evaluation ==", flush=True)
    rows = expert_demos.run([demo_chain.TASK, "metaworld/push-v3"], num_demos=2 if args.quick else 10,
                            demo_noise=0.1, eval_episodes=episodes, out=args.out / "demos", seed=0)  # fmt: skip
    (args.out / "experts.json").write_text(json.dumps(rows, indent=1))
    print(expert_demos.format_table(rows, 0.1, episodes), flush=True)

    full = demo_chain.QUICK if args.quick else demo_chain.FULL
    print(f"\n== 2. BC vs PostBC on {demo_chain.TASK}: {full['demos.num']} scripted demos (noise "
          f"{full['demos.noise_std']}), seed {args.seed}; success-filtered BC for {full['finetune.env_steps']} env "
          f"steps ==", flush=True)  # fmt: skip
    result = chain(args.out, args.seed, args.quick)
    (args.out / "chain.json").write_text(json.dumps(result, indent=1))
    print(format_chain(result, full["eval.episodes"]), flush=True)

    print("\n== 3. the committed study: sample efficiency v2 (Meta-World push-v3 and pick-place-v3) ==")
    print(headline())
    print(f"\nmake demo finished in {time.perf_counter() - start:.0f} s; outputs under {args.out}/")


if __name__ == "__main__":
    main()
