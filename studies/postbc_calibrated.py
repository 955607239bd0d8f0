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
with BC by seed and prints the differences with bootstrap 95% CIs, and the tuning phase's selection
(:func:`select`); for the reported phase (split "eval", :func:`reported`) it adds the declared table: pass@1 - BC
paired by seed, own@16 and ceiling@16 - BC paired by seed and by configuration within a seed
(:func:`hierarchical_paired_bootstrap`), the pre-registered targets' verdicts, and a plot of the share of
configurations solved within k tries (``reported_solved_within.png``). The coverage numbers are "solved within k
tries" (early-stopped), not the unbiased pass@k estimator.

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
from postbc.plots import markdown_table, plot_panels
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


def result_path(task: str, cell: str, name: str, seed: int, split: str) -> Path:
    """The result file of one unit: ``OUT/<task>_<cell>_<method>_seed<k>_<split>.json`` (the task's "/" as "_")."""
    return OUT / f"{task.replace('/', '_')}_{cell}_{name}_seed{seed}_{split}.json"


def unit(args, name: str, overrides: list[str], seed: int) -> dict:
    """One pretrained policy, measured (see the module docstring); written to its own result file."""
    cell = f"d{args.demos}_n{args.noise}"
    path = result_path(args.task, cell, name, seed, args.split)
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
    ci = [float(x) for x in stratified_bootstrap_ci({"all": d}, np.mean, seed=0)[1:]] if len(d) > 1 else None
    return {"mean": float(d.mean()), "ci": ci, "seeds": seeds}  # ci None: one seed says nothing of their spread


def interval_text(ci: list[float] | None) -> str:
    """``[lo, hi]`` of a paired difference, or "no interval" (one seed)."""
    return "no interval" if ci is None else f"[{ci[0]:+.3f}, {ci[1]:+.3f}]"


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
                    print(f"    {m} - BC: {v['mean']:+.3f} {interval_text(v['ci'])}")
    summary["selection"] = select(by)
    print(json.dumps(summary["selection"], indent=1))
    rep = reported(by)
    if rep is not None:  # the reported phase's units have landed (none: the summary holds the tuning phase only)
        rep["plot"] = getattr(plot_solved_within(by, OUT / "reported_solved_within.png"), "name", None)
        print_reported(rep)
        summary["reported"] = rep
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


# The reported phase, as declared in the protocol ("Reported phase, declared").
REPORTED_TASKS = {"push-v3": "d5_n0.3", "pick-place-v3": "d5_n0.1", "robosuite/lift": "d5_n0.1",
                  "robosuite/can": "d10_n0.1"}  # task -> its declared cell  # fmt: skip
REPORTED_METHODS = {"P3": "primary", "sigma_bc": "secondary", "sigma_matched": "secondary"}  # each paired with BC
REPORTED_SEEDS = (0, 1, 2, 3, 4)  # the declared seeds: a verdict with fewer paired seeds on a task is provisional
COVERAGE_K = 16  # every coverage measure of the reported phase is at k = 16 (``--tries 16``)
PASS1_MEAN, PASS1_LOWER = -0.03, -0.08  # pass@1 - BC: mean >= -0.03 and lower 95% bound >= -0.08, on every task
COVERAGE_GAIN, COVERAGE_TASKS = 0.10, 2  # own@16 - BC: mean >= +0.10 and lower bound > 0, on >= 2 of the 4 tasks
COVERAGE_NOTE = (
    f"own@{COVERAGE_K} / ceiling@{COVERAGE_K}: the share of configurations solved within {COVERAGE_K} tries"
    " (early-stopped at the first success), not the unbiased pass@k estimator"
)


def solved(res: dict, kind: str, k) -> np.ndarray:
    """Whether each configuration of ``res[kind]`` ("own" or "ceiling") had its first success within ``k`` tries.

    ``k``: a number, or an array of them. Returns bool, shape ``(*k.shape, C)`` (C: the unit's configurations,
    in the order of its ``config_ids``). Raises ValueError where the unit tried fewer than ``max(k)`` times.
    """
    cov = res[kind]
    if np.max(k) > cov["tries"]:
        raise ValueError(f"{result_path(res['task'], res['cell'], res['method'], res['seed'], res['split'])}: "
                         f"{kind} has {cov['tries']} tries, fewer than k = {np.max(k)}")  # fmt: skip
    first = np.array([np.inf if f is None else f for f in cov["first_success"]], dtype=float)  # (C,); never: inf
    return first < np.asarray(k)[..., None]


def config_differences(rows: dict, base: str, name: str, kind: str, k: int = COVERAGE_K) -> tuple[list, np.ndarray]:
    """``name``'s solved-within-``k`` indicator minus ``base``'s on the same configuration and seed, for ``kind``.

    ``rows``: method -> seed -> unit result. Only the seeds where both methods measured ``kind`` count. Returns
    ``(seeds, d)``, ``d`` of shape (seeds, C) with values in {-1, 0, 1}, configurations in ``base``'s order.
    Raises ValueError, naming both files, where a seed's two units tried different configurations.
    """
    seeds = sorted(s for s in set(rows.get(base, {})) & set(rows.get(name, {}))
                   if rows[base][s].get(kind) and rows[name][s].get(kind))  # fmt: skip
    d = []
    for s in seeds:
        a, b = rows[name][s], rows[base][s]
        ids_a, ids_b = a[kind]["config_ids"], b[kind]["config_ids"]
        if len(set(ids_a)) != len(ids_a) or sorted(ids_a) != sorted(ids_b):
            files = " and ".join(str(result_path(r["task"], r["cell"], r["method"], s, r["split"])) for r in (a, b))
            raise ValueError(f"{files}: their {kind} coverage tried different configurations (config_ids {ids_a} "
                             f"and {ids_b}); the pairing by configuration needs the same ones")  # fmt: skip
        order = [ids_a.index(c) for c in ids_b]  # a's configurations in b's order
        d.append(solved(a, kind, k)[order].astype(float) - solved(b, kind, k).astype(float))  # (C,)
    return seeds, np.stack(d) if d else np.zeros((0, 0))


def hierarchical_paired_bootstrap(d, *, reps: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, ...]:
    """Mean of paired per-configuration differences and its two-level bootstrap percentile CI.

    ``d``: (seeds, configurations) differences, e.g. a method's solved-within-k indicator minus BC's on the same
    configuration and seed (:func:`config_differences`). Each of ``reps`` replicates draws the seeds with
    replacement and then, within each drawn seed, its configurations with replacement; its statistic is the mean
    over the drawn cells. Returns ``(point, lo, hi)``: the mean over seeds and configurations and the interval;
    with fewer than two seeds the interval is NaN (as :func:`paired`'s: one seed says nothing of the seeds' spread).

    Example:
        >>> d = np.array([[1, 0, 1, 0], [1, 1, 0, 0], [1, 1, 1, 0]])  # 3 seeds x 4 configurations
        >>> point, lo, hi = hierarchical_paired_bootstrap(d)
        >>> round(point, 3), bool(0 < lo <= point <= hi <= 1)
        (0.583, True)
    """
    d = np.asarray(d, dtype=float)  # (S, C)
    point = float(d.mean())
    if d.shape[0] < 2:
        return point, float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    s, c = d.shape
    seeds = rng.integers(0, s, (reps, s))  # (reps, S): the drawn seeds
    configs = rng.integers(0, c, (reps, s, c))  # (reps, S, C): each drawn seed's drawn configurations
    boots = d[seeds[..., None], configs].mean((1, 2))  # (reps,)
    a = (1 - level) / 2
    return point, float(np.quantile(boots, a)), float(np.quantile(boots, 1 - a))


def _at_least(x: float, bound: float) -> bool:
    """``x >= bound`` up to float rounding (the shares are multiples of 1/episodes or 1/configurations); NaN: False."""
    return bool(x >= bound - 1e-9)


def reported(by: dict, split: str = "eval") -> dict | None:
    """The reported phase: every method of :data:`REPORTED_METHODS` paired with BC on every task of
    :data:`REPORTED_TASKS`, and the pre-registered targets' verdicts.

    ``by``: (task, cell, split) -> method -> seed -> unit result (as :func:`report` reads them). Per task and
    method: pass@1 - BC paired by seed (:func:`paired`), own@16 and ceiling@16 - BC paired by seed and by
    configuration within a seed (:func:`hierarchical_paired_bootstrap`); only the seeds that both units have
    count. Returns ``{"split", "k", "note", "lines": {"<task> <cell> <method>": ...}, "verdicts": {method: ...}}``,
    or None where ``by`` holds no unit of ``split``.
    """
    if not any(sp == split for _, _, sp in by):
        return None
    lines = {}
    for task, cell in REPORTED_TASKS.items():
        rows = by.get((task, cell, split), {})
        for name, role in REPORTED_METHODS.items():
            line = {"task": task, "cell": cell, "method": name, "role": role,
                    "pass@1-bc": paired(rows, "bc", name, lambda r: r["pass@1"]["success_rate"])}  # fmt: skip
            for kind in ("own", "ceiling"):
                seeds, d = config_differences(rows, "bc", name, kind)
                line[f"{kind}@{COVERAGE_K}-bc"] = None
                if seeds:
                    mean, lo, hi = hierarchical_paired_bootstrap(d)
                    line[f"{kind}@{COVERAGE_K}-bc"] = {"mean": mean, "ci": None if len(seeds) < 2 else [lo, hi],
                                                       "seeds": seeds, "configs": d.shape[1]}  # fmt: skip
            lines[f"{task} {cell} {name}"] = line
    verdicts = {name: verdict(lines, name) for name in REPORTED_METHODS}
    return {"split": split, "k": COVERAGE_K, "note": COVERAGE_NOTE, "lines": lines, "verdicts": verdicts}


def verdict(lines: dict, name: str) -> dict:
    """The pre-registered targets for ``name`` against BC over :data:`REPORTED_TASKS` (``lines``: as
    :func:`reported` builds them): pass@1 - BC mean >= -0.03 with the lower 95% bound >= -0.08 on every task;
    own@16 - BC mean >= +0.10 with the lower bound > 0 on at least two of the four tasks. A task without paired
    seeds (or with one: no interval) fails both. Returns per target ``met`` and the tasks that failed / passed, and
    ``pending``: the tasks with fewer paired seeds than :data:`REPORTED_SEEDS` (while any is, the verdict is
    provisional)."""
    p1, cov, pending = {}, {}, []
    for task, cell in REPORTED_TASKS.items():
        line = lines[f"{task} {cell} {name}"]
        v, c = line["pass@1-bc"], line[f"own@{COVERAGE_K}-bc"]
        if any(x is None or len(x["seeds"]) < len(REPORTED_SEEDS) for x in (v, c)):
            pending.append(task)
        p1[task] = bool(v and v["ci"]) and _at_least(v["mean"], PASS1_MEAN) and _at_least(v["ci"][0], PASS1_LOWER)
        cov[task] = bool(c and c["ci"]) and _at_least(c["mean"], COVERAGE_GAIN) and bool(c["ci"][0] > 0)
    pass1 = {"met": all(p1.values()), "failed": [t for t, ok in p1.items() if not ok]}
    coverage = {"met": sum(cov.values()) >= COVERAGE_TASKS, "passed": [t for t, ok in cov.items() if ok],
                "need": COVERAGE_TASKS}  # fmt: skip
    return {"role": REPORTED_METHODS[name], "pass@1": pass1, "coverage": coverage,
            "met": pass1["met"] and coverage["met"], "pending": pending}  # fmt: skip


def print_reported(rep: dict) -> None:
    """Print :func:`reported`'s table (differences from BC with their 95% CIs and seed counts) and verdicts."""

    def ci(v):
        if v is None:
            return "- (0 seeds)"
        n = f"{len(v['seeds'])} seeds" + (f" x {v['configs']} configs" if "configs" in v else "")
        return f"{v['mean']:+.3f} {interval_text(v['ci'])} ({n})"

    def provisional(pending):
        return f" (provisional: fewer than the declared seeds on {', '.join(pending)})" if pending else ""

    k = rep["k"]
    print(f"\nReported phase (split {rep['split']}), paired with BC, bootstrap 95% CIs; {rep['note']}.")
    table = [{"task": f"{ln['task']} {ln['cell']}", "method": f"{ln['method']} ({ln['role']})",
              "pass@1 - BC": ci(ln["pass@1-bc"]), f"own@{k} - BC": ci(ln[f"own@{k}-bc"]),
              f"ceiling@{k} - BC": ci(ln[f"ceiling@{k}-bc"])} for ln in rep["lines"].values()]  # fmt: skip
    print(markdown_table(table, list(table[0])))
    for name, v in rep["verdicts"].items():
        p1, cov = v["pass@1"], v["coverage"]
        print(f"{name} ({v['role']}): pass@1 target (mean >= {PASS1_MEAN:+.2f}, lower bound >= {PASS1_LOWER:+.2f}, "
              f"every task) {'met' if p1['met'] else 'NOT met: ' + ', '.join(p1['failed'])}; coverage target "
              f"(own@{k} mean >= {COVERAGE_GAIN:+.2f}, lower bound > 0, >= {cov['need']} of {len(REPORTED_TASKS)} "
              f"tasks) {'met' if cov['met'] else 'NOT met'} ({len(cov['passed'])} of {len(REPORTED_TASKS)}"
              f"{': ' + ', '.join(cov['passed']) if cov['passed'] else ''}); "
              f"both: {'MET' if v['met'] else 'NOT MET'}{provisional(v['pending'])}")  # fmt: skip


def plot_solved_within(by: dict, path: Path, split: str = "eval") -> Path | None:
    """The share of configurations solved within k tries against k (log2), one panel per task of
    :data:`REPORTED_TASKS` that has units: mean over each method's seeds, from ``first_success`` (every k from 1 to
    the tries); each method's own samples solid, BC's and P3's ceiling dashed; the legend gives the mean pass@1.
    Returns the PNG path (None without matplotlib or without units)."""
    panels = {f"{t} {c}": by[(t, c, split)] for t, c in REPORTED_TASKS.items() if by.get((t, c, split))}
    return plot_panels(panels, path, _draw_solved_within, width=5) if panels else None


def _draw_solved_within(ax, title: str, rows: dict) -> None:
    """One task's panel of :func:`plot_solved_within` (``rows``: method -> seed -> unit result)."""
    tries = 1
    for i, name in enumerate(["bc", *REPORTED_METHODS]):  # a method's colour: the same in every panel
        if name not in rows:
            continue
        units = list(rows[name].values())
        p1 = np.mean([r["pass@1"]["success_rate"] for r in units])
        for kind, style in (("own", "-"), ("ceiling", "--")):
            have = [r for r in units if r.get(kind)]
            if not have or (kind == "ceiling" and name not in ("bc", "P3")):
                continue
            ks = np.arange(1, min(r[kind]["tries"] for r in have) + 1)  # (K,)
            share = np.mean([solved(r, kind, ks).mean(-1) for r in have], 0)  # (units, K) -> (K,)
            label = f"{name} own (pass@1 {p1:.2f}, n={len(have)})" if kind == "own" else f"{name} ceiling"
            ax.plot(ks, share, style, color=f"C{i}", label=label)
            tries = max(tries, int(ks[-1]))
    ax.set_xscale("log", base=2)
    ticks = 2 ** np.arange(int(np.log2(tries)) + 1)
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.set_xlabel("k (tries per configuration)")
    ax.set_ylabel("share of configurations solved within k tries")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)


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
                   help="the methods whose uniform-noise ceiling is measured (default: every method)")  # fmt: skip
    r.add_argument("overrides", nargs="*", help="recipe overrides shared by every method")
    sub.add_parser("report")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    run(args) if args.phase == "run" else report(args)


if __name__ == "__main__":
    main()
