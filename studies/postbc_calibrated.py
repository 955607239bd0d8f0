"""PostBC that keeps BC's success and widens coverage: pretrained success and coverage per method (run by hand).

The protocol is pre-registered in ``docs/studies/postbc_calibrated.md``; this script executes it. One unit
of work is one pretrained policy (task, method, seed), built by the recipe's own cached stages, measured on
its config pool (``--split``: "finetune" for tuning seeds >= 100, "eval" for the reported seeds):

* ``pass@1``: ``--episodes`` sampled episodes (the same configurations and seeds for every method: paired);
* ``own``: each of ``--configs`` configurations tried with the policy's own samples until its first success
  or ``--tries`` failures (:func:`postbc.evaluate.solved_within`, batched): "solved within k tries";
* ``ceiling``: the same with the diffusion noise of every chunk uniform in DSRL's box ``[-b, b]``
  (``finetune.dsrl.noise_bound``): what a noise-space finetuner could reach (``--ceiling-methods``: the
  methods that measure it, default all; the tuning phase measures it for BC only, its selection rule
  reads pass@1 and own@16);
* the policy's action std at the demo states (normalized units) and, for PostBC, the ensemble's fit report
  (out-of-bag error / std, demo-state std, stopping steps).

A method is a name and its recipe overrides (``--method NAME[:key=value,key=value]``), e.g.
``postbc_oob_a0.5:pretrain.method=postbc,posterior.stopping=oob,posterior.num_members=64,posterior.alpha=0.5``;
the plain names ``bc``, ``sigma_bc`` and ``postbc`` take the recipe's settings. ``report`` pairs every method
with BC by seed (and by configuration within a seed) and prints the differences with bootstrap 95% CIs.

Run (one process per core; results under ``studies/results/postbc_calibrated/``)::

    .venv/bin/python -m studies.postbc_calibrated run --task push-v3 --demos 5 --noise 0.3 --seeds 100 101 \\
        --split finetune --method bc --method postbc_oob:pretrain.method=postbc,posterior.stopping=oob
    .venv/bin/python -m studies.postbc_calibrated report
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from postbc import keys, pipeline
from postbc.envs.configs import config_pool
from postbc.files import atomic_write_json
from postbc.metrics import stratified_bootstrap_ci
from postbc.pipeline import StageCache, stream_seed
from studies.sample_efficiency import RUNS, config

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "studies" / "results" / "postbc_calibrated"
log = logging.getLogger("postbc_calibrated")


def parse_method(spec: str, flag: str = "--method") -> tuple[str, list[str]]:
    """``"name:key=value,key=value"`` -> (name, overrides); a bare recipe method name sets ``pretrain.method``.
    ``flag``: the command-line option the spec came from (named in the error)."""
    name, _, rest = spec.partition(":")
    overrides = [o for o in rest.split(",") if o] if rest else [f"pretrain.method={name}"]
    if not any(o.startswith("pretrain.method=") for o in overrides):
        raise ValueError(f"{flag} {spec!r}: give pretrain.method=bc|sigma_bc|postbc among its overrides")
    return name, overrides


def action_std(policy, demos, num_samples: int = 16, max_states: int = 256) -> float:
    """Median over demo states of the policy's per-entry action std (flattened chunk, normalized units)."""
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(demos.shape[0], generator=g)[: min(demos.shape[0], max_states)]
    obs = demos[keys.OBSERVATION][idx]  # (B, D)
    torch.manual_seed(0)
    with torch.no_grad():
        chunks = policy.sample(TensorDict(observation=obs, batch_size=[obs.shape[0]]), num_samples)  # (N, B, H, A)
    return float(policy.normalize_action(chunks).flatten(-2).std(0).mean(-1).median())


def unit(args, name: str, overrides: list[str], seed: int) -> dict:
    """One pretrained policy, measured (see the module docstring); written to its own result file."""
    cell = f"d{args.demos}_n{args.noise}"
    path = OUT / f"{args.task.replace('/', '_')}_{cell}_{name}_seed{seed}_{args.split}.json"
    if path.exists():
        return json.loads(path.read_text())
    cfg = config(args.task, [f"demos.num={args.demos}", f"demos.noise_std={args.noise}", f"eval.split={args.split}",
                             f"eval.episodes={args.episodes}", *args.overrides, *overrides])  # fmt: skip
    method = str(cfg.pretrain.method if isinstance(cfg.pretrain.method, str) else cfg.pretrain.method[0])
    cache = StageCache(RUNS / "cache")
    t0 = time.perf_counter()
    demos = pipeline.demo_stage(cfg, seed, cache)
    normalizer = pipeline.fit_normalizer(cfg, demos)
    policy = pipeline.pretrain_stage(cfg, method, seed, demos, normalizer, cache)
    build_s = time.perf_counter() - t0
    ids = config_pool(pipeline.task_name(cfg), args.split, args.configs)
    cov_seed = stream_seed("pass_at_k", seed)
    res = {
        "task": args.task, "cell": cell, "method": name, "recipe_method": method, "seed": seed, "split": args.split,
        "overrides": [*args.overrides, *overrides], "build_s": build_s,
        "pass@1": pipeline.eval_point(cfg, policy, seed), "episodes": args.episodes,
        "own": pipeline.coverage_point(cfg, policy, ids, args.tries, cov_seed, "own"),
        "ceiling": (pipeline.coverage_point(cfg, policy, ids, args.tries, cov_seed, "ceiling")
                    if args.ceiling_methods is None or name in args.ceiling_methods else None),
        "noise_bound": float(cfg.finetune.dsrl.noise_bound),
        "policy_action_std": action_std(policy, demos),
        "fit_report": pipeline.ensemble_report(cfg, seed, cache) if method == "postbc" else None,
        "wall_s": time.perf_counter() - t0,
    }  # fmt: skip
    atomic_write_json(path, res)
    log.info("%s %s seed %d: pass@1 %.2f, own %.2f, ceiling %s (%.0f s)", args.task, name, seed,
             res["pass@1"]["success_rate"], res["own"]["ceiling"],
             "-" if res["ceiling"] is None else f"{res['ceiling']['ceiling']:.2f}",
             res["wall_s"])  # fmt: skip
    return res


def run(args) -> None:
    methods = [parse_method(m) for m in args.method]
    for seed in args.seeds:  # seeds outer: each seed's demo draw is shared by every method
        for name, overrides in methods:
            unit(args, name, overrides, seed)


def paired(rows: dict, base: str, name: str, measure) -> dict | None:
    """``name`` - ``base`` of ``measure(result)`` paired by seed: mean and a bootstrap 95% CI over seeds."""
    seeds = sorted(set(rows.get(base, {})) & set(rows.get(name, {})))
    if not seeds:
        return None
    d = np.array([measure(rows[name][s]) - measure(rows[base][s]) for s in seeds])
    _, lo, hi = stratified_bootstrap_ci({"all": d}, np.mean, seed=0) if len(d) > 1 else (0, float("nan"), float("nan"))
    return {"mean": float(d.mean()), "ci": [float(lo), float(hi)], "seeds": seeds}


def report(args) -> dict:
    by: dict[tuple, dict] = {}
    for p in sorted(OUT.glob("*.json")):
        r = json.loads(p.read_text())
        if "pass@1" in r:
            by.setdefault((r["task"], r["cell"], r["split"]), {}).setdefault(r["method"], {})[r["seed"]] = r
    measures = {"pass@1": lambda r: r["pass@1"]["success_rate"],
                **{f"own@{k}": (lambda r, k=k: r["own"]["solved_within"][str(k)]) for k in (1, 4, 16, 64)},
                "ceiling": lambda r: r["ceiling"]["ceiling"]}  # fmt: skip
    summary = {}
    for (task, cell, split), rows in by.items():
        for name in sorted(rows):
            line = {m: float(np.mean([f(r) for r in rows[name].values()])) for m, f in measures.items()
                    if all(_has(f, r) for r in rows[name].values())}  # fmt: skip
            vs = {m: paired(rows, "bc", name, f) for m, f in measures.items() if name != "bc" and m in line}
            summary[f"{task} {cell} {split} {name}"] = {"seeds": sorted(rows[name]), "mean": line, "minus_bc": vs}
            print(f"{task} {cell} {split} {name} (seeds {sorted(rows[name])}):",
                  ", ".join(f"{m} {v:.3f}" for m, v in line.items()))  # fmt: skip
            for m, v in vs.items():
                if v is not None:
                    print(f"    {m} - BC: {v['mean']:+.3f} [{v['ci'][0]:+.3f}, {v['ci'][1]:+.3f}]")
    summary["selection"] = select(by)
    print(json.dumps(summary["selection"], indent=1))
    atomic_write_json(OUT / "summary.json", summary)
    return summary


CANDIDATES = ("P1", "P2", "P3", "P4", "P5", "P6")  # the pre-registered PostBC variants (amendment 3 added P6)


def select(by: dict, split: str = "finetune", bound: float = -0.05, tie: float = 0.02) -> dict:
    """The pre-registered selection rule over the tuning units: pooled over every (task, seed) that BC has,
    paired with BC, keep the variants whose mean pass@1 - BC >= ``bound``; take the highest mean own@16 - BC,
    a tie (within ``tie``) going to the better pass@1. A variant missing a (task, seed) is not eligible; the
    candidates are :data:`CANDIDATES` (other methods, e.g. the sigma-BC calibration units, are not)."""
    cells = {(task, seed): rows for (task, _, sp), rows in by.items() if sp == split
             for seed in rows.get("bc", {})}  # fmt: skip
    variants = sorted({name for rows in cells.values() for name in rows if name in CANDIDATES})
    table = {}
    for name in variants:
        have = [(rows[name][seed], rows["bc"][seed]) for (_, seed), rows in cells.items() if seed in rows.get(name, {})]
        if not have:
            continue
        d1 = [v["pass@1"]["success_rate"] - b["pass@1"]["success_rate"] for v, b in have]
        d16 = [v["own"]["solved_within"]["16"] - b["own"]["solved_within"]["16"] for v, b in have]
        table[name] = {"units": len(have), "of": len(cells), "pass@1-bc": float(np.mean(d1)),
                       "own@16-bc": float(np.mean(d16)), "within_bound": bool(np.mean(d1) >= bound)}  # fmt: skip
    eligible = [n for n, t in table.items() if t["units"] == t["of"] and t["within_bound"]]
    chosen = None
    if eligible:
        top = max(table[n]["own@16-bc"] for n in eligible)
        near = [n for n in eligible if table[n]["own@16-bc"] >= top - tie]
        chosen = max(near, key=lambda n: table[n]["pass@1-bc"])
    return {"cells": len(cells), "variants": table, "eligible": eligible, "chosen": chosen}


def _has(f, r) -> bool:
    try:
        f(r)
        return True
    except (KeyError, TypeError):  # a measure the unit did not take (e.g. no ceiling: None)
        return False


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="phase", required=True)
    r = sub.add_parser("run")
    r.add_argument("--task", default="push-v3")
    r.add_argument("--demos", type=int, default=5)
    r.add_argument("--noise", type=float, default=0.3)
    r.add_argument("--seeds", type=int, nargs="+", default=[100])
    r.add_argument("--split", choices=("finetune", "eval"), default="finetune")
    r.add_argument("--method", action="append", required=True, help="NAME[:key=value,...] (repeat)")
    r.add_argument("--episodes", type=int, default=100, help="pass@1 episodes")
    r.add_argument("--configs", type=int, default=20, help="coverage configurations")
    r.add_argument("--tries", type=int, default=64, help="coverage tries per configuration")
    r.add_argument("--ceiling-methods", nargs="+", default=None,
                   help="the methods whose uniform-noise ceiling is measured (default: every method)")
    r.add_argument("overrides", nargs="*", help="recipe overrides shared by every method")
    sub.add_parser("report")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    run(args) if args.phase == "run" else report(args)


if __name__ == "__main__":
    main()
