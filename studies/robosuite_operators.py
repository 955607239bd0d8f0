"""robomimic-MH-like demonstrators on robosuite Lift and Can: each operator measured, and BC vs PostBC on their demos.

Three steps per task, each resumable (a finished entry is skipped) and written as it lands to
``studies/results/robosuite_operators/<task>.json``:

1. ``operators``: every operator of :func:`postbc.envs.operators.mh_operators` on ``--episodes`` held-out
   "eval" configurations: success (Wilson 95% CI), mean episode length, env steps/s.
2. ``modes``: ``--per-operator`` successful demos of each operator on the "demo" pool, written to
   ``runs/robosuite_operators/<task>_mh.hdf5`` in robomimic's layout with MH's filter keys (``better``,
   ``okay``, ``worse``, one per operator name, ``train`` = all); per demo, the approach: the mean sideways
   action per unit of downward action over the open-gripper descent onto the object (the last 8 cm), whose
   clusters are the approach modes (plot ``<task>_modes.png``).
3. ``pretrain``: through the recipe's stages on that file, per seed (``demos.num`` episodes drawn by the
   seed): BC and PostBC on the operator mixture (filter key ``train``) and BC on the best operator alone
   (``better_top``, the same number of demos); held-out success of each and, at the mixture's demo states,
   the PostBC noise std / BC policy std ratio (median, normalized action units).

Run (Lift ~40 min, Can ~2 h on one core; needs ``postbc[robosuite]``); the steps may run in parallel
processes (``--steps operators`` beside ``--steps modes pretrain``), each writing only its own entries::

    .venv/bin/python -m studies.robosuite_operators --task lift
    .venv/bin/python -m studies.robosuite_operators --task can --num 10
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from postbc import keys, pipeline
from postbc.data.formats import write_robomimic
from postbc.envs import config_pool, make_env
from postbc.envs.operators import (
    OperatorExpert,
    approach_slopes,
    collect_operator_demos,
    episode_operators,
    mh_operators,
    mode_of,
    operator_filter_keys,
)
from postbc.envs.robosuite import TASKS as ROBOSUITE_ENV_NAMES
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.pipeline import StageCache
from studies.sample_efficiency import UNCALIBRATED_POSTBC, noise_std_ratios

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "studies" / "results" / "robosuite_operators"
RUNS = ROOT / "runs" / "robosuite_operators"
SPLIT_KEYS = {
    "lift": {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10},
    "can": {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 14},
}  # robomimic's low-dim keys, in the env's observation order

EPISODE_STEPS = {"lift": 200, "can": 400}
ARMS = {"bc_mix": ("bc", "train"), "postbc_mix": ("postbc", "train"), "bc_best": ("bc", "better_top")}


def load(path: Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def save(path: Path, res: dict, *names: str) -> None:
    """Write the entries ``names`` of ``res`` into the result file, keeping what another step's process wrote."""
    on_disk = load(path)
    on_disk.update({k: res[k] for k in names})
    atomic_write_json(path, on_disk)


def operator_success(task: str, episodes: int, res: dict, path: Path) -> None:
    name = f"robosuite/{task}"
    rows = res.setdefault("operators", {})
    for i, op in enumerate(mh_operators(task)):
        if op.name in rows:
            continue
        env = make_env(name, configs=config_pool(name, "eval", episodes), seed=0)
        t0 = time.perf_counter()
        r = evaluate(OperatorExpert(task, op, seed=1000 + i), env, episodes, seed=0, progress=True)
        wall = time.perf_counter() - t0
        rows[op.name] = {"quality": op.quality, "success": r["success_rate"], "success_ci": list(r["success_ci"]),
                         "episodes": episodes, "mean_length": r["mean_length"],
                         "steps_per_s": round(sum(r["lengths"]) / wall, 1)}  # fmt: skip
        print(task, op.name, rows[op.name], flush=True)
        save(path, res, "operators")


def operator_demos(task: str, per_operator: int, res: dict, path: Path) -> Path:
    file = RUNS / f"{task}_mh{per_operator}.hdf5"
    if file.exists() and res.get("modes", {}).get("per_operator") == per_operator:
        return file
    RUNS.mkdir(parents=True, exist_ok=True)
    env = make_env(f"robosuite/{task}", configs="demo", seed=0)
    t0 = time.perf_counter()
    demos = collect_operator_demos(env, task, per_operator, seed=0, max_attempts=40 * per_operator)
    wall = time.perf_counter() - t0
    filters = operator_filter_keys(demos, mh_operators(task))
    filters["train"] = sorted(torch.unique(demos[keys.EPISODE]).tolist())
    write_robomimic(demos, file, observation_keys=SPLIT_KEYS[task], overwrite=True, filter_keys=filters,
                    env_args={"env_name": ROBOSUITE_ENV_NAMES[task], "type": 1,
                              "env_kwargs": {"robots": ["Panda"]}})  # fmt: skip
    slopes = approach_slopes(demos, task)  # (E, 2)
    ops = episode_operators(demos)  # (E,)
    lengths = torch.bincount(demos[keys.EPISODE]).tolist()
    names = [op.name for op in mh_operators(task)]
    res["modes"] = {
        "per_operator": per_operator, "transitions": int(demos.shape[0]), "collect_s": round(wall, 1),
        "episodes": [{"operator": names[int(o)], "length": n, "slope": [round(v, 3) for v in s.tolist()],
                      "mode": mode_of(s) if not s.isnan().any() else "none"}
                     for o, n, s in zip(ops.tolist(), lengths, slopes)],
    }  # fmt: skip
    counts: dict[str, dict[str, int]] = {}
    for e in res["modes"]["episodes"]:
        counts.setdefault(e["operator"], {}).setdefault(e["mode"], 0)
        counts[e["operator"]][e["mode"]] += 1
    res["modes"]["counts"] = counts
    print(task, "modes", json.dumps(counts), flush=True)
    save(path, res, "modes")
    plot_modes(task, res)
    return file


def plot_modes(task: str, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    for op in mh_operators(task):
        pts = [e["slope"] for e in res["modes"]["episodes"] if e["operator"] == op.name]
        ax.scatter([p[0] for p in pts], [p[1] for p in pts], label=f"{op.name} ({op.quality})", s=22, alpha=0.8)
    ax.axhline(0, color="0.8", lw=0.8), ax.axvline(0, color="0.8", lw=0.8)
    ax.set_xlabel("x action per unit down (descent onto the object)")
    ax.set_ylabel("y action per unit down")
    ax.set_title(f"robosuite/{task}: approach of each MH-like demo")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(OUT / f"{task}_modes.png", dpi=110)
    plt.close(fig)


def pretrain_config(task: str, file: Path, filter_key: str, num: int, episodes: int):
    overrides = [f"demos.source={file}", f"demos.observation_keys=[{','.join(SPLIT_KEYS[task])}]",
                 f"demos.filter_key={filter_key}", f"demos.num={num}", f"env.task=robosuite/{task}",
                 f"env.max_episode_steps={EPISODE_STEPS[task]}", "finetune.method=none", f"eval.episodes={episodes}",
                 f"cache_dir={RUNS / 'cache'}", "progress=false", *UNCALIBRATED_POSTBC]  # fmt: skip
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "configs"), version_base=None):
        return compose(config_name="metaworld", overrides=overrides), overrides


def pretrain_arms(task: str, file: Path, num: int, seeds: list[int], episodes: int, res: dict, path: Path,
                  arms=tuple(ARMS), entry: str = "pretrain") -> None:  # fmt: skip
    """Run ``arms`` x ``seeds``, each row written to ``res[entry]`` as it lands, then ``res[entry + "_summary"]``."""
    rows = res.setdefault(entry, {})
    cache = StageCache(RUNS / "cache")
    for seed in seeds:
        for arm in arms:
            method, filter_key = ARMS[arm]
            key = f"{arm}_seed{seed}"
            if key in rows:
                continue
            cfg, overrides = pretrain_config(task, file, filter_key, num, episodes)
            t0 = time.perf_counter()
            demos = pipeline.demo_stage(cfg, seed, cache)
            normalizer = pipeline.fit_normalizer(cfg, demos)
            mixture = filter_key == "train"  # the ensemble annotates the mixture: PostBC's targets, the std ratio
            annotated = pipeline.ensemble_stage(cfg, seed, demos, normalizer, cache) if mixture else None
            policy = pipeline.pretrain_stage(cfg, method, seed, demos, normalizer, cache, annotated=annotated)
            point = pipeline.eval_point(cfg, policy, seed)
            row = {"arm": arm, "method": method, "filter_key": filter_key, "seed": seed, "num_demos": num,
                   "demo_transitions": int(demos.shape[0]), "success": point["success_rate"],
                   "success_ci": point["success_ci"], "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
            if arm == "bc_mix":  # the ratio at the mixture's demo states, against this seed's BC policy
                row.update(noise_std_ratios(policy, annotated, float(cfg.posterior.alpha), float(cfg.pretrain.sigma)))
            rows[key] = row
            res["pretrain_overrides"] = overrides
            print(task, key, {k: row[k] for k in ("success", "demo_transitions", "wall_s")}, flush=True)
            save(path, res, entry, "pretrain_overrides")
    summary = {}
    for arm in arms:
        vals = [r["success"] for r in rows.values() if r["arm"] == arm]
        summary[arm] = {"seeds": len(vals), "mean_success": sum(vals) / len(vals) if vals else None}
    ratios = [r["ratio_postbc_median"] for r in rows.values() if "ratio_postbc_median" in r]
    summary["ratio_postbc_median_mean"] = sum(ratios) / len(ratios) if ratios else None
    res[entry + "_summary"] = summary
    save(path, res, entry + "_summary")
    print(task, json.dumps(summary), flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=["lift", "can"], required=True)
    parser.add_argument("--episodes", type=int, default=20, help="held-out episodes per operator and per policy")
    parser.add_argument("--per-operator", type=int, default=10, help="demos of each operator in the MH-like file")
    parser.add_argument("--num", type=int, default=5, help="demos.num: demos each seed draws (paper: Lift 5, Can 10)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", nargs="+", default=["operators", "modes", "pretrain"])
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    parser.add_argument("--entry", default="pretrain", help="result entry of the pretrain step (extra runs: another)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{args.task}.json"
    res = load(path) or {"task": args.task}
    save(path, res, "task")
    if "operators" in args.steps:
        operator_success(args.task, args.episodes, res, path)
    if "modes" in args.steps or "pretrain" in args.steps:
        file = operator_demos(args.task, args.per_operator, res, path)
    if "pretrain" in args.steps:
        pretrain_arms(args.task, file, args.num, args.seeds, args.episodes, res, path, args.arms, args.entry)


if __name__ == "__main__":
    main()
