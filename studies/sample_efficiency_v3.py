"""Study v3: does PostBC reach 75% success sooner than BC under DSRL on robosuite Lift? (run by hand).

The protocol (arms, seeds, budget, the primary measure and its interval, the stopping rule) is pre-registered in
``docs/studies/sample_efficiency_v3.md``; this script executes it. One run is one (arm, seed): the recipe's
``robosuite_lift`` preset (DSRL-NA, as committed) on 5 scripted demos at expert noise 0.1, the arm's
pretraining (an arm is a name and its recipe overrides, ``--arm NAME[:key=value,...]``; the same demo draw per
seed for every arm), 50k env steps counting the warm-up, 40 held-out episodes per point every 5k on the "eval"
pool with fixed seeds. A killed run resumes from its checkpoint under ``runs/sample_efficiency_v3/`` (the
same command again); a finished run writes ``studies/results/sample_efficiency_v3/<arm>_seed<k>.json``.

``report`` regenerates the table (per arm and seed: env steps to 0.75 held for two points, final success, AUC)
and the primary interval (the paired log-ratio of steps to 0.75, ``--arm`` against ``--base`` over the seeds both
have, a t-interval with censored runs set to the budget) and plots the mean curves with 95% intervals per arm.

Run (one process per core)::

    .venv/bin/python -m studies.sample_efficiency_v3 run --arm bc --seed 0
    .venv/bin/python -m studies.sample_efficiency_v3 run --arm postbc:pretrain.method=postbc,posterior.beta=0.5 --seed 0
    .venv/bin/python -m studies.sample_efficiency_v3 report --base bc --arm postbc
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from postbc import pipeline
from postbc.files import atomic_write_json
from postbc.metrics import curve_auc, steps_to_sustained, stratified_bootstrap_ci
from postbc.plots import markdown_table, plot_curves
from studies.postbc_calibrated import parse_method
from studies.sample_efficiency import config, study_policy

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "studies" / "results" / "sample_efficiency_v3"
RUNS = ROOT / "runs" / "sample_efficiency_v3"
TASK, THRESHOLD = "robosuite/lift", 0.75
log = logging.getLogger("sample_efficiency_v3")


def parse_arm(spec: str) -> tuple[str, list[str]]:
    """``"name:key=value,key=value"`` -> (name, overrides); a bare name is a recipe pretraining method."""
    return parse_method(spec, flag="--arm")


def run_config(args, overrides: list[str]):
    return config(TASK, [f"demos.num={args.demos}", f"demos.noise_std={args.noise}", "finetune.method=dsrl_na",
                         f"finetune.env_steps={args.env_steps}", f"eval.episodes={args.episodes}",
                         f"eval.points={args.points}", "eval.split=eval", *overrides, *args.overrides])  # fmt: skip


def run(args) -> dict:
    name, overrides = parse_arm(args.arm)
    path = OUT / f"{name}_seed{args.seed}.json"
    if path.exists():
        log.info("%s exists; nothing to do", path)
        return json.loads(path.read_text())
    cfg = run_config(args, overrides)
    cfg.progress = bool(args.progress)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    demos, policy = study_policy(cfg, str(cfg.pretrain.method), args.seed)
    build_s = time.perf_counter() - t0
    ckpt = RUNS / f"{name}_seed{args.seed}" / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    out = pipeline.finetune_stage(cfg, policy, args.seed, ckpt, logger=None, demos=demos)
    result = {"task": TASK, "arm": name, "overrides": [*overrides, *args.overrides], "seed": args.seed,
              "demos": args.demos, "noise": args.noise, "budget": args.env_steps, "episodes_per_point": args.episodes,
              "curve": out["curve"], "env_steps": out["env_steps"], "grad_steps": out["updates"],
              "finetune_wall_s": out["total_wall_time_s"], "build_wall_s": build_s,
              "resumed_from": out["resumed_from"]}  # fmt: skip
    if not out["stopped"]:
        atomic_write_json(path, result)
    return result


def measures(result: dict) -> dict:
    """Steps to 0.75 held two points (``inf``: censored at the budget), final success (last two points), AUC."""
    curve, budget = result["curve"], int(result["budget"])
    final = float(np.mean([p["success_rate"] for p in curve[-2:]]))
    return {"steps": steps_to_sustained(curve, THRESHOLD), "final": final, "auc": curve_auc(curve, budget),
            "budget": budget}  # fmt: skip


def paired_log_ratio(base: dict[int, dict], arm: dict[int, dict]) -> dict | None:
    """log(arm steps / base steps) paired by seed, censored runs at the budget: mean, 95% t-interval, ratio."""
    seeds = sorted(set(base) & set(arm))
    if len(seeds) < 2:
        return None
    def steps(runs):  # (seeds,); a censored run counts as the budget: conservative
        return np.array([min(runs[s]["steps"], runs[s]["budget"]) for s in seeds])

    d = np.log(steps(arm) / steps(base))  # (seeds,) paired log-ratios
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))
    lo, hi = d.mean() - half, d.mean() + half
    return {"seeds": seeds, "mean_log_ratio": float(d.mean()), "t_interval": [float(lo), float(hi)],
            "ratio": float(math.exp(d.mean())),
            "ratio_interval": [float(math.exp(lo)), float(math.exp(hi))]}  # fmt: skip


def report(args) -> dict:
    results: dict[str, dict[int, dict]] = {}
    for p in sorted(OUT.glob("*_seed*.json")):
        r = json.loads(p.read_text())
        results.setdefault(r["arm"], {})[int(r["seed"])] = r
    rows, per = [], {a: {s: measures(r) for s, r in runs.items()} for a, runs in results.items()}
    for arm, runs in per.items():
        for seed, m in sorted(runs.items()):
            rows.append({"arm": arm, "seed": seed, "steps to 0.75": "censored" if math.isinf(m["steps"])
                         else f"{m['steps']:.0f}", "final": f"{m['final']:.3f}", "AUC": f"{m['auc']:.3f}"})  # fmt: skip
    print(markdown_table(rows, ["arm", "seed", "steps to 0.75", "final", "AUC"]))
    summary = {"rows": rows, "primary": None, "auc_ratio": None}
    if args.arm in per and args.base in per:
        summary["primary"] = paired_log_ratio(per[args.base], per[args.arm])
        seeds = sorted(set(per[args.base]) & set(per[args.arm]))
        if seeds:
            ratios = [per[args.arm][s]["auc"] / max(per[args.base][s]["auc"], 1e-9) for s in seeds]
            point, lo, hi = stratified_bootstrap_ci({"all": ratios}, np.mean, seed=0)
            summary["auc_ratio"] = {"seeds": seeds, "mean": point, "ci": [lo, hi]}
        print(f"primary ({args.arm} vs {args.base}): {json.dumps(summary['primary'])}")
    curves = {a: [r["curve"] for r in runs.values()] for a, runs in results.items()}
    if curves:
        plot_curves(curves, OUT / "curves.png", title=f"DSRL-NA on {TASK}, 5 demos (noise 0.1): mean and 95% CI")
    atomic_write_json(OUT / "summary.json", summary)
    return summary


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="phase", required=True)
    r = sub.add_parser("run")
    r.add_argument("--arm", required=True, help="NAME[:key=value,...]")
    r.add_argument("--seed", type=int, required=True)
    r.add_argument("--demos", type=int, default=5)
    r.add_argument("--noise", type=float, default=0.1)
    r.add_argument("--env-steps", type=int, default=50_000)
    r.add_argument("--episodes", type=int, default=40, help="held-out episodes per point")
    r.add_argument("--points", type=int, default=10, help="evaluation points after the pretrained one")
    r.add_argument("--progress", action="store_true")
    r.add_argument("overrides", nargs="*", help="recipe overrides shared by every arm (none in the study)")
    p = sub.add_parser("report")
    p.add_argument("--base", default="bc")
    p.add_argument("--arm", default="postbc")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    run(args) if args.phase == "run" else report(args)


if __name__ == "__main__":
    main()
