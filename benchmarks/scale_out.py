"""What scaling out costs on one machine: a study in-process vs on a local Ray, collection with 0, 1, 2 Ray collectors.

Two measurements, side by side in one run (run it on a quiet machine; it uses both cores):

* **study**: the same grid of ``--runs`` complete PostBC runs (:func:`postbc.examples.bandit_run`)
  through :func:`postbc.distributed.run_study`, in this process and then on a local Ray with 2 CPUs.
  Reported: runs per hour (Ray's start and stop included, and without them), Ray's start + stop (a fixed
  cost per study), the mean wall of one run inside each backend, and the overhead per run,
  ``(wall x slots - sum of the runs' own walls) / runs`` with the start excluded; the per-run numbers of
  the two backends must be equal (checked).
* **collection**: DSRL's collection on Meta-World push-v3 (the chunk env with ``NoiseToAction`` on a
  diffusion policy of the recipe's size, ``H = 4``, 8 DDIM steps), the behaviour policy a DSRL-SAC noise
  actor with its weights sent after every batch (as the finetuner does): a local ``Collector``, then
  TorchRL's ``RayCollector`` with 1 and 2 remote collectors (one CPU each). Reported: env steps per second
  after one warm-up batch, and the overhead of a remote collector against the local one.

Run::

    .venv/bin/python -m benchmarks.scale_out            # -> benchmarks/results/scale_out.json
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import tempfile
import time
from pathlib import Path

import torch

from postbc import keys
from postbc.distributed import Run, run_study
from postbc.distributed.collectors import make_collector
from postbc.examples import bandit_run
from postbc.files import atomic_write_json

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "scale_out.json"
log = logging.getLogger("scale_out")


def study(num_runs: int, cpus: int) -> dict:
    runs = [Run(f"seed{s}", bandit_run, {"seed": s}) for s in range(num_runs)]
    out = {}
    results = {}
    import ray

    for backend in ("local", "ray"):
        start = 0.0
        if backend == "ray":
            t0 = time.perf_counter()
            ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
            start = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = run_study(runs, d, backend=backend, progress=False)
            wall = time.perf_counter() - t0
        if backend == "ray":
            t0 = time.perf_counter()
            ray.shutdown()
            start += time.perf_counter() - t0
        results[backend] = res
        run_walls = [r["wall_s"] for r in res.values()]
        slots = 1 if backend == "local" else cpus
        out[backend] = {"wall_s": wall, "start_stop_s": start, "runs_per_hour": 3600 * num_runs / (wall + start),
                        "runs_per_hour_without_start": 3600 * num_runs / wall,
                        "mean_run_wall_s": sum(run_walls) / num_runs,
                        "overhead_per_run_s": (wall * slots - sum(run_walls)) / num_runs}  # fmt: skip
        log.info("study %s: %.1f s for %d runs (+ %.1f s start/stop)", backend, wall, num_runs, start)
    fields = ("success_rate", "loss", "cov_trace")
    out["same_numbers"] = all(results["local"][k][f] == results["ray"][k][f] for k in results["local"] for f in fields)
    out["runs"], out["cpus"] = num_runs, cpus
    return out


def noise_env(task: str, seed: int):
    """Meta-World's chunk env with DSRL's noise action on a (random-weight) diffusion policy of the recipe's size."""
    from postbc.envs import make_env
    from postbc.modules import DiffusionPolicy
    from postbc.transforms import ExecuteChunk
    from postbc.transforms.noise_to_action import NoiseToAction

    torch.set_num_threads(1)
    env = make_env(task, seed=seed, configs="finetune")
    obs_dim, act_dim = env.observation_spec[keys.OBSERVATION].shape[-1], env.action_spec.shape[-1]
    torch.manual_seed(0)  # the same frozen policy in every process
    policy = DiffusionPolicy(obs_dim, act_dim, horizon=4, width=256, num_blocks=3, num_inference_steps=8).eval()
    env.append_transform(ExecuteChunk(4))
    env.append_transform(NoiseToAction(policy, noise_bound=1.5, action_steps=4))
    return env


def collection(task: str, frames: int, batches: int) -> dict:
    from postbc.losses.dsrl import make_dsrl_sac
    from postbc.train.dsrl_policies import GaussianNoisePolicy, _BehaviourPolicy

    env_fn = functools.partial(noise_env, task, 0)
    env = env_fn()
    actor, _, _ = make_dsrl_sac(env, hidden=256, num_layers=3)
    behaviour = _BehaviourPolicy(actor, GaussianNoisePolicy(actor.spec[keys.ACTION].shape[-1]))
    behaviour.warmup = False
    out = {}
    for name, backend, n in (("local", "local", 1), ("ray_1", "ray", 1), ("ray_2", "ray", 2)):
        collector = make_collector(env_fn if backend == "ray" else env, behaviour, frames_per_batch=frames * n,
                                   backend=backend, num_collectors=n)  # fmt: skip
        it = iter(collector)
        next(it)  # warm-up: remote workers start, envs reset
        steps, t0 = 0, time.perf_counter()
        for _ in range(batches):
            batch = next(it)
            steps += int(batch.get((keys.NEXT, keys.EXECUTED_STEPS)).sum())
            if backend == "ray":
                collector.update_policy_weights_()
        wall = time.perf_counter() - t0
        collector.shutdown()
        out[name] = {"collectors": n, "env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall}
        log.info("collection %s: %.0f env steps/s", name, steps / wall)
    out["remote_overhead_per_collector"] = out["local"]["env_steps_per_s"] / out["ray_1"]["env_steps_per_s"]
    out["speedup_2_vs_1"] = out["ray_2"]["env_steps_per_s"] / out["ray_1"]["env_steps_per_s"]
    out.update(task=task, frames_per_batch_per_collector=frames, batches=batches)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=16)
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument("--task", default="metaworld/push-v3")
    parser.add_argument("--frames", type=int, default=50, help="chunk decisions per batch per collector")
    parser.add_argument("--batches", type=int, default=8)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(1)
    import ray

    ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
    try:
        coll = collection(args.task, args.frames, args.batches)
    finally:
        ray.shutdown()
    result = {"study": study(args.runs, args.cpus), "collection": coll}
    atomic_write_json(OUT, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
