"""The whole recipe: for each seed and pretraining method, demos -> (ensemble) -> pretrain -> finetune.

For each seed (a new demo subset per seed, shared by every pretraining method):

1. demos: ``demos.num`` successful episodes of the noisy scripted expert on the "demo" config pool;
2. (postbc) a bootstrapped :class:`~postbc.posterior.PosteriorEnsemble` and its per-state noise factors;
3. pretrain each method in ``pretrain.method`` (bc: clean targets; sigma_bc: IsotropicNoise;
   postbc: PosteriorNoise) with the identical normalizer, policy and optimizer;
4. finetune with ``finetune.method`` on the "finetune" config pool, evaluating on the disjoint "eval"
   pool (``eval.episodes`` per point); the pretrained policy is the curve's first point.

Stages 1-3 are cached under ``cache_dir`` keyed by a hash of their inputs; finetuning loops checkpoint
into ``run_dir``. ``resume=true`` continues a killed run. Outputs in ``run_dir``: ``config.yaml``,
``commit.txt``, ``seeds.json``, ``results.json`` (written after every (method, seed)), ``curves.png``,
``logs/`` (CSV or offline wandb) and the printed summary table.

Example:
    >>> print(summarize({"runs": {"bc": {"0": {"pretrained_success": 0.5, "final_success": 0.75, "auc": None}}}})[0])
    | method | seeds | pretrained | final | AUC IQM [95% CI] |
    |---|---|---|---|---|
    | bc | 1 | 0.500 | 0.750 |  |
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from postbc import keys
from postbc.files import atomic_write_json
from postbc.metrics import curve_auc, iqm, stratified_bootstrap_ci
from postbc.pipeline.cache import StageCache
from postbc.pipeline.config_checks import as_list, check_config, task_name
from postbc.pipeline.demos import demo_stage, fit_normalizer
from postbc.pipeline.evaluation import make_logger
from postbc.pipeline.finetuning import finetune_stage
from postbc.pipeline.pretraining import pretrain_stage
from postbc.pipeline.run_dir import make_run_dir
from postbc.pipeline.schema import upgrade
from postbc.plots import markdown_table, plot_curves

log = logging.getLogger("postbc.pipeline")


def run_one(cfg, method: str, seed: int, cache: StageCache, run_dir: Path) -> dict:
    """Demos -> (ensemble) -> pretrain -> finetune for one (method, seed); returns its result row."""
    if method == "scratch":  # SAC from scratch: no demos, no policy
        demos, policy = None, None
    else:
        demos = demo_stage(cfg, seed, cache)
        normalizer = fit_normalizer(cfg, demos)
        policy = pretrain_stage(cfg, method, seed, demos, normalizer, cache)
    ckpt = run_dir / "checkpoints" / f"{method}_seed{seed}.pt"
    out = finetune_stage(cfg, policy, seed, ckpt, make_logger(cfg, run_dir, f"{method}_seed{seed}"), demos=demos)
    curve = [{"env_steps": int(p["env_steps"]), "success_rate": float(p["success_rate"])} for p in out["curve"]]
    budget = max(int(cfg.finetune.env_steps), curve[-1]["env_steps"])
    num_demos = 0 if demos is None else int(demos[keys.EPISODE].max()) + 1
    return {"method": method, "seed": seed, "num_demos": num_demos,
            "demo_transitions": 0 if demos is None else int(demos.shape[0]),
            "pretrained_success": curve[0]["success_rate"],
            "final_success": curve[-1]["success_rate"], "auc": curve_auc(curve, budget) if len(curve) > 1 else None,
            "curve": curve}  # fmt: skip


def summarize(results: dict[str, Any]) -> tuple[str, list[dict]]:
    """One row per pretraining method: seeds, pretrained / final success (mean), AUC IQM [95% stratified CI]."""
    rows = []
    for method, runs in results["runs"].items():
        done = list(runs.values())
        if not done:
            continue
        row = {"method": method, "seeds": len(done),
               "pretrained": float(np.mean([r["pretrained_success"] for r in done])),
               "final": float(np.mean([r["final_success"] for r in done]))}  # fmt: skip
        aucs = [r["auc"] for r in done if r["auc"] is not None]
        if aucs:
            point, lo, hi = stratified_bootstrap_ci({"cell": aucs}, iqm)
            row["AUC IQM [95% CI]"] = f"{point:.3f} [{lo:.3f}, {hi:.3f}]"
        rows.append(row)
    return markdown_table(rows, ["method", "seeds", "pretrained", "final", "AUC IQM [95% CI]"]), rows


def run(cfg: DictConfig, *, hydra_output: str | None = None) -> dict[str, Any]:
    """The whole recipe for an already composed config; returns (and writes) ``results.json``.

    The whole config is checked first (:func:`~postbc.pipeline.config_checks.check_config`): a config that
    fails leaves nothing on disk (no run dir, no cache entry). ``hydra_output``: the folder a Hydra entry point
    made for this run; removed on such a failure when it is inside a ``run_dir`` that holds nothing else.
    """
    try:
        cfg = check_config(cfg)
    except ValueError:
        if hydra_output is not None:
            _remove_new_run_dir(Path(str(cfg.run_dir)), Path(hydra_output))
        raise
    torch.set_num_threads(int(cfg.threads))
    methods, seeds = as_list(cfg.pretrain.method), [int(s) for s in as_list(cfg.seeds)]
    run_dir = make_run_dir(cfg.run_dir, config_yaml=OmegaConf.to_yaml(cfg, resolve=True), seeds=seeds,
                           resume=bool(cfg.resume), extra={"methods": methods},
                           force=bool(cfg.resume_force), upgrade=upgrade)  # fmt: skip
    cache = StageCache(cfg.cache_dir)
    results_path = run_dir / "results.json"
    results = {
        "task": task_name(cfg),
        "finetune": cfg.finetune.method,
        "budget": int(cfg.finetune.env_steps),
        "runs": {m: {} for m in methods},
    }
    if cfg.resume and results_path.exists():
        import json

        old = json.loads(results_path.read_text())
        for m in methods:
            results["runs"][m].update(old.get("runs", {}).get(m, {}))
    for seed in seeds:  # paired: every method of a seed sees the same demos
        for method in methods:
            if str(seed) in results["runs"][method]:
                continue  # done before a resume
            log.info("seed %d, %s: pretrain + %s", seed, method, cfg.finetune.method)
            results["runs"][method][str(seed)] = run_one(cfg, method, seed, cache, run_dir)
            atomic_write_json(results_path, results)
    curves = {m: [r["curve"] for r in runs.values()] for m, runs in results["runs"].items()}
    plot_curves(curves, run_dir / "curves.png",
                title=f"{task_name(cfg)}, {cfg.demos.num} demos (noise {cfg.demos.noise_std}), "
                      f"{cfg.finetune.method}, {len(seeds)} seeds")  # fmt: skip
    table, rows = summarize(results)
    results["summary"] = rows
    atomic_write_json(results_path, results)
    print(table)
    print(f"results: {results_path}; curves: {run_dir / 'curves.png'}")
    return results


def _remove_new_run_dir(run_dir: Path, hydra_output: Path) -> None:
    """Remove ``hydra_output`` and the ``run_dir`` it made, if ``run_dir`` holds nothing but it (no run yet)."""
    import shutil

    run_dir, hydra_output = run_dir.resolve(), hydra_output.resolve()
    if run_dir not in hydra_output.parents or not run_dir.is_dir():
        return
    if [p.name for p in run_dir.iterdir()] != [hydra_output.relative_to(run_dir).parts[0]]:
        return  # something else is there (an earlier run): leave it all
    shutil.rmtree(run_dir, ignore_errors=True)
