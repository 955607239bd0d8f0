"""Sample efficiency of finetuning after BC, sigma-BC and PostBC pretraining on Meta-World (run by hand).

The design is pre-registered in ``docs/studies/sample_efficiency_v1.md`` and ``sample_efficiency_v2.md``; this script
only executes it. Five phases, all resumable (results are written after every unit of work):

* ``pilot``: for one task and every cell (``--demos``, default {3, 5, 10}) x (``--noises``, default
  {0, 0.1}), seed 0:
  collect successful demos, pretrain BC, evaluate it on the held-out "eval" pool, fit the ensemble and
  log, at the demo states, the ratio of PostBC's noise std (``alpha * sqrt(diag Cov(s))``) and of
  sigma-BC's (``sigma``) to the BC policy's own action std (N sampled chunks, normalized units). Cells
  whose BC success lies in [0.10, 0.40] are kept for the main phase (if none, the one closest to the
  band, stated as such). Wall times per stage give the cost model for sizing the main phase.
* ``tune``: alpha (PostBC) and sigma (sigma-BC) on their small grids (:data:`ALPHAS`, :data:`SIGMAS`),
  on tuning seeds disjoint from the main seeds, each pretrained and finetuned with the first finetuner;
  the value with the highest AUC is written to ``tune_<task>.json`` and used by ``main`` and ``coverage``.
* ``main``: for the kept cells (or ``--cells``), seeds outer (each seed a new demo subset, shared by
  all methods): BC, sigma-BC and PostBC finetuned with each of ``--finetuners`` (Best-of-N, DSRL-SAC),
  plus SAC from scratch with ``--scratch`` (``recipes/metaworld_recipe.py``'s own stages, cached).
* ``coverage``: k rollouts of each main-run pretrained policy per held-out config: success@1 and the
  unbiased pass@j (does the policy's distribution hold a success for a config at all?).
* ``report``: per finetuner, the normalized area under the success curve (AUC) and env steps to reach
  ``threshold_frac`` x the expert's success (censored "> budget"); IQM with stratified bootstrap 95% CIs
  (strata = cells) and the PostBC / BC ratio of IQM AUC (paired bootstrap); the pilot, tuning and
  coverage tables; one learning-curve panel per finetuner.

Run (2 CPU cores, one thread per process; each study's page under ``docs/studies/`` has its exact commands)::

    .venv/bin/python -m studies.sample_efficiency pilot --task push-v3
    .venv/bin/python -m studies.sample_efficiency tune finetune.env_steps=4000 --task push-v3 --cells d5_n0.3
    .venv/bin/python -m studies.sample_efficiency main finetune.env_steps=4000 --task push-v3 --seeds 0 1 2 --scratch
    .venv/bin/python -m studies.sample_efficiency main ... --backend ray   # that grid on a local Ray, 1 CPU a run
    .venv/bin/python -m studies.sample_efficiency main ... --backend ray --ray-address auto   # on a running cluster
    .venv/bin/python -m studies.sample_efficiency coverage --task push-v3 --seeds 0 1 2
    .venv/bin/python -m studies.sample_efficiency report --task push-v3

Recipe overrides (``key=value``) go right after the phase name (the list options would swallow them).
Writes ``studies/results/sample_efficiency/{pilot,tune,coverage,main}_<task>.json``, the recipe runs
under ``runs/sample_efficiency/<task>/<finetuner>/<cell>/seed<k>/`` and ``curves_<task>.png``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from postbc import keys, pipeline
from postbc.distributed import Run, run_study
from postbc.envs import config_pool, make_expert
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.metrics import iqm, pass_at, ratio_ci, steps_to_threshold, stratified_bootstrap_ci
from postbc.pipeline import StageCache, stream_seed
from postbc.plots import markdown_table, plot_curve_panels

ROOT = Path(__file__).resolve().parent.parent

OUT = ROOT / "studies" / "results" / "sample_efficiency"
RUNS = ROOT / "runs" / "sample_efficiency"
DEMO_COUNTS = (3, 5, 10)  # pilot grid: number of successful demos
NOISES = (0.0, 0.1)  # pilot grid: expert action-noise std
BAND = (0.10, 0.40)  # keep cells whose pretrained BC success lies in this band
METHODS = ("bc", "sigma_bc", "postbc")
ALPHAS = (0.25, 0.5, 1.0)  # tuning grid of PostBC's noise scale (paper: 0.25-1 on Robomimic)
SIGMAS = (0.025, 0.05, 0.1)  # tuning grid of sigma-BC's noise std (paper sweeps 0.025-0.1)
FINETUNERS = ("best_of_n", "dsrl")
log = logging.getLogger("sample_efficiency")


PRESETS = {"robosuite/lift": "robosuite_lift"}
"""The recipe's preset of a task (``recipes/configs/<name>.yaml``); a task without one uses ``metaworld``."""


UNCALIBRATED_POSTBC = ("posterior.num_members=16", "posterior.stopping=steps", "posterior.beta=1.0")
"""The recipe's PostBC settings before the PostBC-calibrated study changed its defaults (to out-of-bag stopping,
K 64, beta 0.5): the studies committed before that change compose their configs with these first, so that
their commands still reproduce their numbers; a study's own overrides (e.g. a PostBC arm's) come after them."""


def config(task: str, overrides: list[str]):
    """The recipe's own config of ``task`` (its preset, if it has one), composed with Hydra's API (no run
    directory side effects), typed and checked; PostBC's settings start from :data:`UNCALIBRATED_POSTBC`."""
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "configs"), version_base=None):
        fixed = [f"env.task={task}", f"cache_dir={RUNS / 'cache'}", "progress=false", *UNCALIBRATED_POSTBC]
        cfg = compose(config_name=PRESETS.get(task, "metaworld"), overrides=[*fixed, *overrides])
    return pipeline.check_config(cfg)


def study_policy(cfg, method: str, seed: int):
    """``(demos, policy)`` of one (cell, method, seed) of the study, from its stage cache (built on first use)."""
    cache = StageCache(RUNS / "cache")
    demos = pipeline.demo_stage(cfg, seed, cache)
    return demos, pipeline.pretrain_stage(cfg, method, seed, demos, pipeline.fit_normalizer(cfg, demos), cache)


def load(path: Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


@torch.no_grad()
def noise_std_ratios(policy, annotated, alpha: float, sigma: float, num_samples: int = 16, max_states: int = 256):
    """Median over demo states of (PostBC noise std) / (BC policy std) and (sigma) / (BC policy std).

    Stds are per flattened chunk dimension in normalized units, averaged over dimensions.
    """
    g = torch.Generator().manual_seed(0)
    n = annotated.shape[0]
    idx = torch.randperm(n, generator=g)[: min(n, max_states)]
    obs = annotated[keys.OBSERVATION][idx]
    chunks = policy.sample(TensorDict(observation=obs, batch_size=[obs.shape[0]]), num_samples)  # (N, B, H, A)
    pol_std = policy.normalize_action(chunks).flatten(-2).std(0).mean(-1)  # (B,)
    chol = annotated[keys.ACTION_CHOL][idx]
    post_std = chol.norm(dim=-1) if chol.dim() == 3 else chol  # (B, D): sqrt(diag L L^T)
    post_std = alpha * post_std.mean(-1)  # (B,)
    return {
        "policy_std_median": float(pol_std.median()),
        "postbc_std_median": float(post_std.median()),
        "ratio_postbc_median": float((post_std / pol_std).median()),
        "ratio_sigma_median": float((sigma / pol_std).median()),
    }


# ------------------------------------------------------------------------------ pilot


def pilot(args) -> dict:
    path = OUT / f"pilot_{args.task}.json"
    res = load(path) or {"task": args.task, "cells": {}, "overrides": args.overrides}
    cfg0 = config(args.task, args.overrides)
    if "expert" not in res:
        t0 = time.perf_counter()
        env = pipeline.make_base_env(cfg0, "eval", 10_000)
        ex = evaluate(make_expert(pipeline.task_name(cfg0), noise_std=0.0, seed=0), env, int(cfg0.eval.episodes),
                      seed=10_000, progress=False)  # fmt: skip
        res["expert"] = {"success_rate": ex["success_rate"], "success_ci": list(ex["success_ci"]),
                         "mean_length": ex["mean_length"], "seconds": time.perf_counter() - t0}  # fmt: skip
        atomic_write_json(path, res)
    cells = [(n, s) for n in args.demos for s in args.noises]
    if args.shard is not None:
        k, m = args.shard
        cells = cells[k::m]
    for num, noise in cells:
        key = f"d{num}_n{noise}"
        if key in res["cells"]:
            continue
        cfg = config(args.task, [*args.overrides, f"demos.num={num}", f"demos.noise_std={noise}"])
        torch.set_num_threads(1)
        cache = StageCache(cfg.cache_dir)
        row, t = {"num_demos": num, "noise": noise}, time.perf_counter()
        demos = pipeline.demo_stage(cfg, 0, cache)
        normalizer = pipeline.fit_normalizer(cfg, demos)
        row["demo_transitions"], row["t_demos_s"] = int(demos.shape[0]), time.perf_counter() - t
        t = time.perf_counter()
        policy = pipeline.pretrain_stage(cfg, "bc", 0, demos, normalizer, cache)
        row["t_pretrain_s"] = time.perf_counter() - t
        t = time.perf_counter()
        point = pipeline.eval_point(cfg, policy, 0)
        row["bc_success"], row["bc_ci"], row["t_eval_s"] = (
            point["success_rate"],
            point["success_ci"],
            time.perf_counter() - t,
        )
        t = time.perf_counter()
        annotated = pipeline.ensemble_stage(cfg, 0, demos, normalizer, cache)
        row["t_ensemble_s"] = time.perf_counter() - t
        row.update(noise_std_ratios(policy, annotated, float(cfg.posterior.alpha), float(cfg.pretrain.sigma)))
        log.info("pilot %s: %s", key, row)
        res = load(path) or res  # another shard may have written meanwhile
        res["cells"][key] = row
        atomic_write_json(path, res)
    return res


def kept_cells(pilot_res: dict) -> list[str]:
    cells = pilot_res["cells"]
    keep = [k for k, r in cells.items() if BAND[0] <= r["bc_success"] <= BAND[1]]
    if keep or not cells:
        return sorted(keep)
    mid = sum(BAND) / 2
    return [min(cells, key=lambda k: abs(cells[k]["bc_success"] - mid))]


# ------------------------------------------------------------------------------ tuning


def cell_overrides(pilot_res: dict, key: str) -> list[str]:
    r = pilot_res["cells"][key]
    return [f"demos.num={r['num_demos']}", f"demos.noise_std={r['noise']}"]


def tune(args) -> dict:
    """alpha (PostBC) and sigma (sigma-BC) on their grids, on tuning seeds disjoint from the main seeds.

    Every grid value is pretrained on the tuning seeds' demos and finetuned with the study's first
    finetuner; the value with the highest mean AUC is kept (ties: the smaller noise).
    """
    pilot_res = load(OUT / f"pilot_{args.task}.json")
    path = OUT / f"tune_{args.task}.json"
    res = load(path) or {"task": args.task, "finetune": args.finetuners[0], "runs": {}}
    cells = args.cells or kept_cells(pilot_res)
    grid = [("bc", None)] + [("postbc", a) for a in ALPHAS] + [("sigma_bc", s) for s in SIGMAS]
    for seed in args.tune_seeds:
        for key in cells:
            for method, value in grid:
                name = method if value is None else f"{method}_{value}"
                if str(seed) in res["runs"].get(key, {}).get(name, {}):
                    continue
                param = {"postbc": [f"posterior.alpha={value}"], "sigma_bc": [f"pretrain.sigma={value}"]}
                param = param.get(method, [])
                cfg = config(args.task, [*args.overrides, *cell_overrides(pilot_res, key), *param,
                                         f"run_dir={RUNS / args.task / 'tune' / key / name / f'seed{seed}'}",
                                         f"seeds=[{seed}]", "resume=true", f"pretrain.method=[{method}]",
                                         f"finetune.method={args.finetuners[0]}"])  # fmt: skip
                log.info("tune: cell %s seed %d %s", key, seed, name)
                row = pipeline.run(cfg)["runs"][method][str(seed)]
                res = load(path) or res
                res["runs"].setdefault(key, {}).setdefault(name, {})[str(seed)] = row["auc"]
                atomic_write_json(path, res)
    res["selected"] = select(res)
    atomic_write_json(path, res)
    log.info("tune: selected %s", res["selected"])
    return res


def select(res: dict) -> dict:
    """The grid value of each method with the highest mean AUC over all tuned (cell, seed) runs."""

    def mean_auc(name):
        aucs = [a for cell in res["runs"].values() for a in cell.get(name, {}).values()]
        return float(np.mean(aucs)) if aucs else -1.0

    alpha = max(sorted(ALPHAS), key=lambda a: mean_auc(f"postbc_{a}"))  # max keeps the first (smaller) on ties
    sigma = max(sorted(SIGMAS), key=lambda v: mean_auc(f"sigma_bc_{v}"))
    return {"alpha": alpha, "sigma": sigma, "mean_auc": {n: mean_auc(n) for c in res["runs"].values() for n in c}}


# ------------------------------------------------------------------------------ main


def tuned_overrides(task: str) -> list[str]:
    """The tuning phase's selected alpha and sigma as recipe overrides (none before tuning)."""
    selected = load(OUT / f"tune_{task}.json").get("selected", {})
    tuned = [f"posterior.alpha={selected['alpha']}"] if "alpha" in selected else []
    return tuned + ([f"pretrain.sigma={selected['sigma']}"] if "sigma" in selected else [])


def recipe_run(task: str, overrides: list[str]) -> dict:
    """One recipe run of the study's grid (in this process or as a Ray task): its per-method, per-seed results."""
    results = pipeline.run(config(task, overrides))
    finals = {m: {s: r["final_success"] for s, r in runs.items()} for m, runs in results["runs"].items()}
    return {"task": task, "overrides": overrides, "final_success": finals}


def main_runs(args) -> list[Run]:
    """The main phase's grid: one :class:`~postbc.distributed.Run` per (seed, cell, finetuner), seeds outer."""
    pilot_res = load(OUT / f"pilot_{args.task}.json")
    tuned = tuned_overrides(args.task)
    cells = args.cells or kept_cells(pilot_res)
    runs = []
    for seed in args.seeds:
        for key in cells:
            grid = [(ft, args.methods) for ft in args.finetuners] + ([("sac", ["scratch"])] if args.scratch else [])
            for finetuner, methods in grid:
                overrides = [*args.overrides, *cell_overrides(pilot_res, key), *tuned,
                             f"run_dir={RUNS / args.task / finetuner / key / f'seed{seed}'}",
                             f"seeds=[{seed}]", "resume=true", f"finetune.method={finetuner}",
                             f"pretrain.method=[{','.join(methods)}]"]  # fmt: skip
                runs.append(Run(f"{args.task}/{finetuner}/{key}/seed{seed}", recipe_run,
                                {"task": args.task, "overrides": overrides}))  # fmt: skip
    return runs


def main_phase(args) -> None:
    """The grid through :func:`~postbc.distributed.run_study`: in this process (default) or on Ray (``--backend ray``).

    Each finished run leaves ``runs/sample_efficiency/study/<task>/<finetuner>/<cell>/seed<k>.json`` (the recipe
    writes its own results in its run directory as before); a restarted command skips those runs, and a run
    cut short resumes from its recipe checkpoints.
    """
    run_study(main_runs(args), RUNS / "study", backend=args.backend, address=args.ray_address, num_cpus=args.ray_cpus)


def coverage(args) -> dict:
    """Critic-free view of what pretraining changed: k rollouts of each pretrained policy per held-out config.

    success@1 is the mean over all rollouts; pass@j the chance that j rollouts of a config hold at least
    one success (unbiased estimate from the k). PostBC is meant to widen the policy where demos are thin,
    which shows as a higher pass@j at equal success@1. Uses the main run's cached pretrained weights.
    """
    pilot_res = load(OUT / f"pilot_{args.task}.json")
    path = OUT / f"coverage_{args.task}.json"
    res = load(path) or {"task": args.task, "configs": args.configs, "rollouts": args.rollouts, "runs": {}}
    cells = args.cells or kept_cells(pilot_res)
    for seed in args.seeds:
        for key in cells:
            for method in args.methods:
                if str(seed) in res["runs"].get(key, {}).get(method, {}):
                    continue
                cfg = config(args.task, [*args.overrides, *cell_overrides(pilot_res, key), *tuned_overrides(args.task)])
                torch.set_num_threads(1)
                cache = StageCache(cfg.cache_dir)
                demos = pipeline.demo_stage(cfg, seed, cache)
                policy = pipeline.pretrain_stage(cfg, method, seed, demos, pipeline.fit_normalizer(cfg, demos), cache)
                ids = config_pool(pipeline.task_name(cfg), "eval", args.configs)
                # every id visited once per cycle
                env = pipeline.make_base_env(cfg, ids, stream_seed("pass_at_k", seed))
                torch.manual_seed(stream_seed("pass_at_k", seed))
                out = evaluate(policy, env, args.configs * args.rollouts, seed=stream_seed("pass_at_k", seed),
                               action_steps=int(cfg.policy.action_steps), progress=False)  # fmt: skip
                per_config: dict[int, list[bool]] = {}
                for c, ok in zip(out["config_ids"], out["successes"], strict=True):
                    per_config.setdefault(c, []).append(bool(ok))
                # env.set_seed's own reset uses up one id of the first cycle, so one config gets k - 1
                # rollouts and another k + 1; the pass@j estimate is unbiased for any n >= j per config
                counts = [len(v) for v in per_config.values()]
                if len(per_config) != args.configs or min(counts) < args.rollouts - 1:
                    raise RuntimeError(f"coverage: configs visited {sorted(counts)} times, expected ~{args.rollouts}")
                row = {"success@1": out["success_rate"], "solved_configs": sum(any(v) for v in per_config.values())}
                for j in sorted({1, 2, args.rollouts - 1}):
                    row[f"pass@{j}"] = float(np.mean([pass_at(len(v), sum(v), j) for v in per_config.values()]))
                log.info("coverage: %s seed %d %s %s", key, seed, method, row)
                res = load(path) or res
                res["runs"].setdefault(key, {}).setdefault(method, {})[str(seed)] = row
                atomic_write_json(path, res)
    return res


def collect(tasks: list[str], finetuner: str) -> dict:
    """method -> cell -> seed -> result row, from the run directories of one finetuner.

    With several tasks the cells are named "<task>/<cell>" (each one a stratum of the bootstrap).
    """
    out: dict = {}
    for task in tasks:
        for res_path in sorted((RUNS / task / finetuner).glob("d*_n*/seed*/results.json")):  # one per (cell, seed)
            res, cell = load(res_path), res_path.parent.parent.name
            cell = cell if len(tasks) == 1 else f"{task}/{cell}"
            for m, runs in res.get("runs", {}).items():
                for seed, r in runs.items():
                    out.setdefault(m, {}).setdefault(cell, {})[seed] = {**r, "budget": res["budget"]}
    return out


def summary_rows(by: dict, threshold: float) -> list[dict]:
    """IQM of AUC / final success with stratified bootstrap CIs, steps to threshold, paired ratio vs BC."""
    rows = []
    for m in [m for m in (*METHODS, "scratch") if m in by]:
        cells = by[m]
        auc = {c: [r["auc"] for r in v.values()] for c, v in cells.items()}
        final = {c: [r["final_success"] for r in v.values()] for c, v in cells.items()}
        steps = [steps_to_threshold(r["curve"], threshold) for v in cells.values() for r in v.values()]
        budget = max(r["curve"][-1]["env_steps"] for v in cells.values() for r in v.values())  # steps run
        a, f = stratified_bootstrap_ci(auc, iqm), stratified_bootstrap_ci(final, iqm)
        reached = [x for x in steps if np.isfinite(x)]
        med = np.median(steps)
        pre = [r["pretrained_success"] for v in cells.values() for r in v.values()]
        row = {"method": "SAC from scratch" if m == "scratch" else m, "runs": len(steps), "cells": len(cells),
               "pretrained (mean)": float(np.mean(pre)),
               "final IQM [95% CI]": f"{f[0]:.3f} [{f[1]:.3f}, {f[2]:.3f}]",
               "AUC IQM [95% CI]": f"{a[0]:.3f} [{a[1]:.3f}, {a[2]:.3f}]",
               f"steps to {threshold:.2f} (median)": f"{med:.0f}" if np.isfinite(med) else f"> {budget}",
               "reached": f"{len(reached)}/{len(steps)}"}  # fmt: skip
        if m != "bc" and "bc" in by:  # paired: the (cell, seed) runs both methods completed
            common = {c: sorted(set(v) & set(by["bc"].get(c, {}))) for c, v in cells.items()}
            num = {c: [cells[c][k]["auc"] for k in ks] for c, ks in common.items() if ks}
            den = {c: [by["bc"][c][k]["auc"] for k in ks] for c, ks in common.items() if ks}
            if num:
                r = ratio_ci(num, den)
                n_pairs = sum(len(v) for v in num.values())
                row["AUC ratio vs BC [95% CI]"] = f"{r[0]:.2f} [{r[1]:.2f}, {r[2]:.2f}] ({n_pairs} pairs)"
        rows.append(row)
    return rows


def coverage_table(cov: dict) -> str:
    """Mean over (cell, seed) per method, and the paired difference to BC with a stratified bootstrap CI."""
    runs = cov["runs"]  # cell -> method -> seed -> row
    metrics = list(next(r for c in runs.values() for by_seed in c.values() for r in by_seed.values()))
    rows = []
    for method in [m for m in METHODS if any(m in c for c in runs.values())]:
        row = {"method": method, "runs": sum(len(c.get(method, {})) for c in runs.values())}
        for metric in metrics:
            vals = [r[metric] for c in runs.values() for r in c.get(method, {}).values()]
            row[metric] = f"{np.mean(vals):.3f}"
            if method != "bc":
                diffs = {}  # cell -> paired differences over the seeds both methods have
                for k, c in runs.items():
                    paired = [sd for sd in c.get(method, {}) if sd in c.get("bc", {})]
                    if paired:
                        diffs[k] = [c[method][sd][metric] - c["bc"][sd][metric] for sd in paired]
                if diffs:
                    d, lo, hi = stratified_bootstrap_ci(diffs, np.mean)
                    row[metric] += f" ({d:+.3f} [{lo:+.3f}, {hi:+.3f}])"
        rows.append(row)
    return markdown_table(rows, ["method", "runs", *metrics]) + "\n(in parentheses: paired difference to BC, 95% CI)"


def report(args) -> dict:
    pilot_res = load(OUT / f"pilot_{args.task}.json")
    expert = pilot_res.get("expert", {}).get("success_rate", 1.0)
    threshold = args.threshold_frac * expert
    tasks = [args.task, *args.pool]
    name = args.task if not args.pool else "pooled"  # pooled: the tasks' cells are the strata
    tables, panels = {}, {}
    out = {"tasks": tasks, "threshold": threshold, "expert": pilot_res.get("expert"), "finetuners": {}}
    scratch = collect(tasks, "sac").get("scratch", {})
    for ft in args.finetuners:
        by = collect(tasks, ft)
        if scratch and ft.startswith("dsrl"):
            by["scratch"] = scratch  # the same SAC and budget, without a pretrained policy
        if not by:
            continue
        rows = summary_rows(by, threshold)
        cols = ["method", "runs", "cells", "pretrained (mean)", "final IQM [95% CI]", "AUC IQM [95% CI]",
                f"steps to {threshold:.2f} (median)", "reached", "AUC ratio vs BC [95% CI]"]  # fmt: skip
        tables[ft] = markdown_table(rows, cols)
        per_seed = [{"cell": c, "seed": k, "method": m, "AUC": f"{r['auc']:.3f}",
                     "success curve": " -> ".join(f"{p['success_rate']:.2f}" for p in r["curve"])}
                    for m, cells in by.items() for c, v in sorted(cells.items())
                    for k, r in sorted(v.items())]  # fmt: skip
        tables[f"{ft} per seed"] = markdown_table(sorted(per_seed, key=lambda r: (r["cell"], int(r["seed"]))),
                                                  ["cell", "seed", "method", "AUC", "success curve"])  # fmt: skip
        label = {"scratch": "SAC from scratch"}
        panels[f"metaworld/{' + '.join(tasks)}: {ft} ({', '.join(sorted({c for v in by.values() for c in v}))})"] = {
            label.get(m, m): [r["curve"] for v in cells.values() for r in v.values()] for m, cells in by.items()
        }
        aucs = {m: {c: {k: r["auc"] for k, r in v.items()} for c, v in cells.items()} for m, cells in by.items()}
        curves = {m: {c: {k: r["curve"] for k, r in v.items()} for c, v in cells.items()} for m, cells in by.items()}
        out["finetuners"][ft] = {"rows": rows, "auc": aucs, "curves": curves}
    pcols = ["cell", "demo_transitions", "bc_success", "bc_ci", "policy_std_median", "postbc_std_median",
             "ratio_postbc_median", "ratio_sigma_median", "t_pretrain_s", "t_ensemble_s", "t_eval_s"]  # fmt: skip
    prow = [{"cell": k, **{c: (f"[{v['bc_ci'][0]:.2f}, {v['bc_ci'][1]:.2f}]" if c == "bc_ci" else v.get(c, ""))
                           for c in pcols[1:]}} for k, v in sorted(pilot_res.get("cells", {}).items())]  # fmt: skip
    text = "" if args.pool else "pilot (seed 0):\n" + markdown_table(prow, pcols)
    tuned = {} if args.pool else load(OUT / f"tune_{args.task}.json")
    if tuned.get("selected"):
        trow = [{"value": n, "mean AUC": f"{a:.3f}"} for n, a in sorted(tuned["selected"]["mean_auc"].items())]
        sel = tuned["selected"]
        text += f"\n\ntuning ({tuned['finetune']}, AUC per grid value; selected alpha {sel['alpha']}, "
        text += f"sigma {sel['sigma']}):\n"
        text += markdown_table(trow, ["value", "mean AUC"])
        out["tuning"] = tuned["selected"]
    covs = {t: load(OUT / f"coverage_{t}.json") for t in tasks}
    covs = {t: c for t, c in covs.items() if c.get("runs")}
    if covs:
        cov = next(iter(covs.values()))
        runs = {(c if len(tasks) == 1 else f"{t}/{c}"): v for t, cv in covs.items() for c, v in cv["runs"].items()}
        text += f"\n\ncoverage ({cov['configs']} held-out configs x {cov['rollouts']} rollouts per pretrained policy):"
        text += "\n" + coverage_table({"runs": runs})
        out["coverage"] = runs
    for title, t in tables.items():
        text += f"\n\n{title}:\n{t}"
    if panels:
        out["plot"] = str(plot_curve_panels(panels, OUT / f"curves_{name}.png"))
        text += f"\n\nplot: {out['plot']}"
    atomic_write_json(OUT / f"main_{name}.json", out)
    print(text)
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("phase", choices=["pilot", "tune", "main", "coverage", "report"])
    parser.add_argument("--task", default="push-v3", help="Meta-World v3 task")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="main: seeds (demo subsets)")
    parser.add_argument("--cells", nargs="*", default=None, help="main: cells to run (default: kept by the pilot)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), help="main: pretraining methods")
    parser.add_argument("--finetuners", nargs="+", default=list(FINETUNERS), help="tune (first) / main / report")
    parser.add_argument("--scratch", action="store_true", help="main: also SAC from scratch per (cell, seed)")
    parser.add_argument("--pool", nargs="*", default=[], help="report: more tasks, pooled with --task (cells = strata)")
    parser.add_argument("--configs", type=int, default=20, help="coverage: held-out configs")
    parser.add_argument("--rollouts", type=int, default=5, help="coverage: rollouts per config (pass@k-1 reported)")
    parser.add_argument("--tune-seeds", type=int, nargs="+", default=[100], help="tune: seeds (disjoint from main)")
    parser.add_argument("--demos", type=int, nargs="+", default=list(DEMO_COUNTS), help="pilot: demo counts")
    parser.add_argument("--noises", type=float, nargs="+", default=list(NOISES), help="pilot: expert noise stds")
    parser.add_argument("--shard", type=int, nargs=2, default=None, help="pilot: K M runs cells K, K+M, ...")
    parser.add_argument("--threshold-frac", type=float, default=0.5, help="threshold = frac x expert success")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="main: run the grid in this process or as Ray tasks (one CPU each)")
    parser.add_argument("--ray-address", default=None, help="main, Ray: an existing cluster (default: a local Ray)")
    parser.add_argument("--ray-cpus", type=int, default=None, help="main, local Ray: its CPUs (default: all)")
    parser.add_argument("overrides", nargs="*", default=[], help="recipe config overrides (key=value)")
    args = parser.parse_intermixed_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    phases = {"pilot": pilot, "tune": tune, "main": main_phase, "coverage": coverage, "report": report}
    phases[args.phase](args)
