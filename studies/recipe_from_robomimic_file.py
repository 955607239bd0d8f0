"""The recipe from a robomimic HDF5 file: robosuite Lift demos in robomimic's layout -> BC and PostBC -> the env.

1. ``--demos`` successful episodes of the noisy scripted Lift expert on the "demo" configuration pool are
   written to ``runs/robomimic_file/lift.hdf5`` in robomimic's layout (obs split into robomimic's keys
   ``robot0_eef_pos``, ``robot0_eef_quat``, ``robot0_gripper_qpos``, ``object``; ``env_args`` naming the env;
   a ``train`` filter key).
2. ``recipes.metaworld_recipe`` runs with ``demos.source`` pointing at that file (``demos.num`` of its
   episodes per seed), ``env.task=robosuite/lift``, ``pretrain.method=[bc,postbc]`` and no finetuning:
   each policy is evaluated on held-out "eval" configurations of the env.

Writes ``studies/results/recipe_from_robomimic_file.json``. Needs ``postbc[robosuite]``. Run::

    .venv/bin/python -m studies.recipe_from_robomimic_file
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from postbc import pipeline
from postbc.data import collect_demos
from postbc.data.formats import read_robomimic, robomimic_env_args, write_robomimic
from postbc.envs import make_env, make_expert
from studies.sample_efficiency import UNCALIBRATED_POSTBC

ROOT = Path(__file__).resolve().parent.parent
KEYS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}  # robomimic Lift


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=int, default=20, help="episodes in the file")
    parser.add_argument("--noise", type=float, default=0.3, help="expert action noise of the file's demos")
    parser.add_argument("--num", type=int, default=5, help="demos.num: episodes each seed draws from the file")
    parser.add_argument("--seeds", default="[0,1,2]")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per policy")
    parser.add_argument("--out", type=Path, default=ROOT / "studies" / "results" / "recipe_from_robomimic_file.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = ROOT / "runs" / "robomimic_file"
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    env = make_env("robosuite/lift", configs="demo", seed=0)
    demos = collect_demos(env, make_expert("robosuite/lift", noise_std=args.noise, seed=0), args.demos,
                          only_success=True, progress=True)  # fmt: skip
    path = write_robomimic(demos, work / "lift.hdf5", observation_keys=KEYS, overwrite=True,
                           env_args={"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"]}},
                           filter_keys={"train": list(range(args.demos))})  # fmt: skip
    assert torch.equal(read_robomimic(path, observation_keys=list(KEYS))["action"], demos["action"])
    overrides = [f"demos.source={path}", f"demos.observation_keys=[{','.join(KEYS)}]", "demos.filter_key=train",
                 f"demos.num={args.num}", f"demos.noise_std={args.noise}", "env.task=robosuite/lift",
                 "env.max_episode_steps=150", "pretrain.method=[bc,postbc]", "finetune.method=none",
                 f"eval.episodes={args.episodes}", f"seeds={args.seeds}", f"run_dir={work / 'run'}",
                 f"cache_dir={work / 'cache'}", "resume=true", "resume_force=true", *UNCALIBRATED_POSTBC]  # fmt: skip
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "configs"), version_base=None):
        cfg = compose(config_name="metaworld", overrides=overrides)
    results = pipeline.run(cfg)
    out = {
        "file": str(path.relative_to(ROOT)), "file_env_args": robomimic_env_args(path),
        "file_episodes": args.demos, "file_transitions": int(demos.shape[0]), "expert_noise": args.noise,
        "overrides": overrides, "summary": results["summary"],
        "runs": {m: {s: {k: r[k] for k in ("num_demos", "demo_transitions", "pretrained_success")}
                     for s, r in runs.items()} for m, runs in results["runs"].items()},
        "wall_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    args.out.write_text(json.dumps(out, indent=1))
    print(json.dumps(out["summary"], indent=1))


if __name__ == "__main__":
    main()
