"""Where BC fails on robosuite Lift: a reach -> close -> lift -> success funnel of held-out rollouts.

BC from 5 scripted-expert demos reaches about half the expert's held-out success on Lift. This asks
where its failed episodes stop, per seed and per pretraining setting (``--arm name=override,...``),
from the chunk-level rollouts (one row per decision of ``policy.action_steps`` actions):

* ``reached``: the gripper came within ``--reach`` (2 cm) of the cube (robomimic's ``gripper_to_cube_pos``);
* ``closed``: at such a decision the executed chunk closed the gripper (its mean gripper command > 0);
* ``lifted``: the cube rose more than 1 cm above its initial height;
* ``success``: the env's own success (the cube 4 cm up).

Every count is out of ``--episodes`` held-out "eval" episodes (the recipe's evaluation seeds, so the
success column is the recipe's pretrained point). Policies come from the recipe's cached stages.

Run (about 6 min per arm and seed on one core; needs ``postbc[robosuite]``)::

    .venv/bin/python -m studies.lift_bc_failures --seeds 0 1 2 --arm default= --arm steps12k=pretrain.steps=12000

Writes ``studies/results/lift_bc_failures.json`` (one entry per arm and seed, written as it lands).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import torch

from postbc import keys, pipeline
from postbc.evaluate import wilson_interval
from postbc.files import atomic_write_json
from postbc.pipeline import StageCache
from studies.sample_efficiency import config

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "studies" / "results" / "lift_bc_failures.json"
CACHE = ROOT / "runs" / "lift_bc_failures" / "cache"
CUBE_Z, GRIPPER_TO_CUBE = 11, slice(16, 19)  # in Lift's 19-dim observation (robomimic's object-state: cube pos,
# cube quat, gripper-to-cube vector)
GRIPPER = -1  # the gripper command, the last action dimension (-1 open, +1 close)
log = logging.getLogger("lift_bc_failures")


def funnel(rollout, reach: float, action_steps: int) -> dict:
    """The stages one chunk-level Lift rollout got through."""
    obs = torch.cat([rollout[keys.OBSERVATION], rollout["next", keys.OBSERVATION][-1:]])  # (T + 1, 19)
    gap = obs[:, GRIPPER_TO_CUBE].norm(dim=-1)  # (T + 1,) gripper-to-cube distance at each decision
    near = gap[:-1] < reach  # (T,)
    chunk = rollout[keys.ACTION].unflatten(-1, (action_steps, -1))  # (T, h, A)
    closing = chunk[..., GRIPPER].mean(-1) > 0  # (T,)
    return {"min_gap_cm": round(100 * float(gap.min()), 2), "final_gap_cm": round(100 * float(gap[-1]), 2),
            "reached": bool(near.any()), "closed": bool((near & closing).any()),
            "lifted": bool((obs[:, CUBE_Z] - obs[0, CUBE_Z]).max() > 0.01),
            "success": bool(rollout["next", keys.SUCCESS].any())}  # fmt: skip


def run_arm(task: str, overrides: list[str], seed: int, episodes: int, reach: float, cache_dir: Path = CACHE) -> dict:
    cfg = config(task, [f"cache_dir={cache_dir}", "demos.num=5", "demos.noise_std=0.1", "env.max_episode_steps=200",
                        f"eval.episodes={episodes}", *overrides])  # fmt: skip
    cache = StageCache(cache_dir)
    demos = pipeline.demo_stage(cfg, seed, cache)
    policy = pipeline.pretrain_stage(cfg, "bc", seed, demos, pipeline.fit_normalizer(cfg, demos), cache)
    h = int(cfg.policy.action_steps)

    def episode(rollout) -> dict:
        return {**funnel(rollout, reach, h), "config_id": int(rollout["config_id"][0]), "decisions": rollout.shape[0]}

    # the pretrained point's episodes
    rows = pipeline.eval_point(cfg, policy, seed, episode_info=episode)["episode_info"]
    counts = {k: sum(r[k] for r in rows) for k in ("reached", "closed", "lifted", "success")}
    return {"seed": seed, "overrides": overrides, "episodes": episodes, "counts": counts,
            "success_ci": list(wilson_interval(counts["success"], episodes)), "demo_transitions": int(demos.shape[0]),
            "episodes_detail": rows}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="robosuite/lift")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument(
        "--arm",
        action="append",
        default=None,
        help="name=override[,override...] (an empty override list: the recipe's defaults)",
    )
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--reach", type=float, default=0.02)
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument(
        "--cache", type=Path, default=CACHE, help="the recipe's stage cache (another benchmark's reuses its policies)"
    )
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(1)
    arms = {}
    for spec in args.arm or ["default="]:
        name, _, rest = spec.partition("=")
        arms[name] = [o for o in rest.split(",") if o]
    res = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name, overrides in arms.items():
        for seed in args.seeds:
            key = f"{name}/seed{seed}"
            if key in res:
                continue
            res[key] = run_arm(args.task, overrides, seed, args.episodes, args.reach, args.cache)
            log.info("%s: %s", key, res[key]["counts"])
            atomic_write_json(args.out, res)


if __name__ == "__main__":
    main()
