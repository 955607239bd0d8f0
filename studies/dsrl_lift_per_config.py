"""Which configurations a finetuned DSRL-NA actor solves, against the steerability test's first success (run by hand).

For each of the 20 "eval" configurations of ``studies/steerability.py`` (same ids, same env seed
``30_000 + seed``), the run's final noise actor (its last checkpoint, ``runs/dsrl_lift/<run>/checkpoint.pt``)
plays one deterministic episode (``w = b tanh(loc)``, as the curve's points) and 4 sampled ones; the row
also holds the index of the first of 64 uniform-noise rollouts that succeeded there (None: none did).
Asks whether the configurations the actor misses are the ones that random noise solves late (hard for
any noise choice) or easy ones (the actor's choice is the limit).

Writes ``studies/results/dsrl_lift/per_config/<run>.json``. With ``--episodes N`` it instead evaluates
the same actor as the run's curve points do (``evaluate`` on the "eval" pool from the run's eval seed, the
deterministic actor), over N episodes, into ``<run>_eval<N>.json``: the final point with a tighter interval.
``--rank K`` deploys the same actor as :class:`~postbc.modules.best_of_n.RankedNoiseActor` (at each decision the
mode and K - 1 draws of the actor, decoded and ranked by the run's own ``min_j Q^A_j``; no training, no env step)
on the same episodes, into ``<run>_eval<N>_rank<K>.json``; each file keeps its per-episode successes for pairing.
Run::

    .venv/bin/python -m studies.dsrl_lift_per_config --seed 1 --tag NA_utd0.3_100k
    .venv/bin/python -m studies.dsrl_lift_per_config --seed 1 --tag NA_utd0.3_100k --episodes 200
    .venv/bin/python -m studies.dsrl_lift_per_config --seed 1 --tag NA_utd0.3 --episodes 120 --rank 16
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from postbc import keys, pipeline
from postbc.envs.configs import config_pool
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.losses.dsrl import make_dsrl_na
from postbc.modules.best_of_n import RankedNoiseActor
from postbc.pipeline import stream_seed
from postbc.train.dsrl_policies import GaussianNoisePolicy
from postbc.transforms.noise_to_action import NoiseToAction
from studies.dsrl_lift import run_state
from studies.sample_efficiency import config, study_policy

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--tag", default="NA_utd0.3_100k")
    parser.add_argument("--episodes", type=int, default=None, help="evaluate the actor as the curve does, N episodes")
    parser.add_argument("--rank", type=int, default=None, help="with --episodes: Q-ranked best of K actor draws")
    parser.add_argument("--proposal", choices=["actor", "base"], default="actor",
                        help="with --rank: candidates from the finetuned actor, or K draws of the base noise N(0, I)")
    args = parser.parse_args(argv)
    seed, run = args.seed, f"robosuite_lift_d5_n0.1_seed{args.seed}_{args.tag}"
    torch.set_num_threads(1)
    cfg = config("robosuite/lift", ["demos.num=5", "demos.noise_std=0.1", "finetune.method=dsrl_na",
                                    "finetune.dsrl.utd_ratio=0.3", "env.max_episode_steps=200"])  # the run's settings
    _, policy = study_policy(cfg, "bc", seed)
    policy.eval()
    steer_path = ROOT / "studies" / "results" / "steerability" / f"robosuite_lift_d5_n0.1_seed{seed}_eval.json"
    steer = json.loads(steer_path.read_text())
    state = run_state(ROOT / "runs" / "dsrl_lift" / run / "checkpoint.pt")
    if args.episodes:
        return evaluate_final(cfg, policy, state, seed, run, int(args.episodes), args.rank, args.proposal)
    rows, actor, t0 = {}, None, time.perf_counter()
    for cid in config_pool("robosuite/lift", "eval", 20):
        env = pipeline.make_chunk_env(cfg, [cid], 30_000 + seed)
        env.append_transform(NoiseToAction(policy, noise_bound=1.5, action_steps=4))
        env.append_transform(pipeline.normalized_observation(policy.normalizer))
        obs_key = pipeline.append_finetune_tail(cfg, env, pipeline.NORMALIZED_OBSERVATION)
        if actor is None:
            actor, _, _, loss = make_dsrl_na(env, hidden=256, num_layers=3, gamma=float(cfg.env.gamma),
                                             alpha_init=0.005, target_entropy=None, bootstrap_truncated=False,
                                             observation_key=obs_key)  # fmt: skip
            loss.load_state_dict(state["loss"])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            deterministic = bool(env.rollout(50, actor, break_when_any_done=True).get((keys.NEXT, keys.SUCCESS)).any())
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            sampled = sum(bool(env.rollout(50, actor, break_when_any_done=True).get((keys.NEXT, keys.SUCCESS)).any())
                          for _ in range(4))  # fmt: skip
        rows[str(cid)] = {"first_uniform_success": steer["first_success"][str(cid)],
                          "actor_deterministic": deterministic, "actor_sampled_4": sampled}  # fmt: skip
        print(cid, rows[str(cid)], flush=True)
    det = [r["actor_deterministic"] for r in rows.values()]
    out = {"run": run, "configs": rows, "deterministic_success": sum(det) / len(det),
           "solved_beyond_64_uniform": sum(r["actor_deterministic"] and r["first_uniform_success"] is None
                                           for r in rows.values()),
           "missed_with_uniform_first_success_below_16": sum(not r["actor_deterministic"] and
                                                             r["first_uniform_success"] is not None and
                                                             r["first_uniform_success"] < 16 for r in rows.values()),
           "wall_s": time.perf_counter() - t0}  # fmt: skip
    atomic_write_json(ROOT / "studies" / "results" / "dsrl_lift" / "per_config" / f"{run}.json", out)
    print(json.dumps({k: v for k, v in out.items() if k != "configs"}))


def noise_env(cfg, policy, configs, env_seed):
    """The run's noise-action env (recipe construction) on ``configs``; returns ``(env, observation key)``."""
    env = pipeline.make_chunk_env(cfg, configs, env_seed)
    env.append_transform(NoiseToAction(policy, noise_bound=1.5, action_steps=4))
    env.append_transform(pipeline.normalized_observation(policy.normalizer))
    return env, pipeline.append_finetune_tail(cfg, env, pipeline.NORMALIZED_OBSERVATION)


def evaluate_final(cfg, policy, state, seed: int, run: str, episodes: int, rank: int | None = None,
                   proposal: str = "actor") -> dict:
    eval_seed = stream_seed("eval", seed)
    env, obs_key = noise_env(cfg, policy, "eval", eval_seed)
    actor, _, _, loss = make_dsrl_na(env, hidden=256, num_layers=3, gamma=float(cfg.env.gamma),
                                     alpha_init=0.005, target_entropy=None, bootstrap_truncated=False,
                                     observation_key=obs_key)  # fmt: skip
    loss.load_state_dict(state["loss"])
    if rank:  # the base proposal ranks the pretrained policy's own noise with the run's critic (Best-of-N)
        source = actor if proposal == "actor" else GaussianNoisePolicy(env.action_spec.shape[-1], noise_bound=1.5)
        actor = RankedNoiseActor(source, loss.noise_value, num_samples=rank)
    t0 = time.perf_counter()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        res = evaluate(actor, env, episodes, seed=eval_seed, progress=True)
    out = {"run": run, "episodes": episodes, "rank": rank, "proposal": proposal if rank else None,
           "success_rate": res["success_rate"],
           "success_ci": list(res["success_ci"]), "first_40": sum(res["successes"][:40]) / min(40, episodes),
           "successes": [bool(x) for x in res["successes"]], "config_ids": list(res.get("config_ids", [])),
           "wall_s": time.perf_counter() - t0}  # fmt: skip
    name = f"{run}_eval{episodes}{f'_rank{rank}' if rank else ''}{'_base' if rank and proposal == 'base' else ''}.json"
    atomic_write_json(ROOT / "studies" / "results" / "dsrl_lift" / "per_config" / name, out)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
