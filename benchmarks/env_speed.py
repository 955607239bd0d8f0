"""Env steps/s through postbc's torchrl env against the raw simulator it wraps, side by side in one run.

For each env: ``--rounds`` alternating rounds of ``--steps`` random-action steps, (a) on the raw simulator
(robosuite's own env with numpy actions; Meta-World's MuJoCo env), resetting at the episode limit, and
(b) through ``make_env(name)`` (torchrl ``rollout`` of a ``RandomPolicy``, auto-reset, every postbc
transform: config ids, success, step counter, float32). Reports the median steps/s of each and their
ratio; the ratio is postbc's overhead (the raw loop leaves out only what the wrapper adds).

Run (~2 min per env, one thread)::

    .venv/bin/python -m benchmarks.env_speed --envs robosuite/lift robosuite/can metaworld/push-v3

Writes ``benchmarks/results/env_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import RandomPolicy

from postbc.envs import make_env

OUT = Path(__file__).parent / "results" / "env_speed.json"


def raw_simulator(env):
    """The simulator under a postbc env, stepped with numpy actions."""
    gym_env = env.base_env._env.unwrapped  # GymWrapper -> ConfiguredEnv -> the gymnasium env
    return getattr(gym_env, "env", gym_env)  # robosuite: RobosuiteGym holds robosuite's own env as .env


def raw_steps_per_s(env, steps: int, limit: int, rng: np.random.Generator) -> float:
    sim = raw_simulator(env)
    low, high = env.action_spec.space.low.numpy(), env.action_spec.space.high.numpy()
    sim.reset()
    t0 = time.perf_counter()
    for i in range(steps):
        sim.step(rng.uniform(low, high).astype(np.float64))
        if (i + 1) % limit == 0:
            sim.reset()
    return steps / (time.perf_counter() - t0)


def postbc_steps_per_s(env, steps: int) -> float:
    policy = RandomPolicy(env.action_spec)
    env.reset()
    t0 = time.perf_counter()
    env.rollout(steps, policy, break_when_any_done=False)
    return steps / (time.perf_counter() - t0)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["robosuite/lift", "robosuite/can", "metaworld/push-v3"])
    parser.add_argument("--steps", type=int, default=400, help="steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name in args.envs:
        env = make_env(name, configs="eval", seed=0)
        limit = int(env.transform[-2].max_steps)  # StepCounter, before InitTracker
        rng = np.random.default_rng(0)
        raw, wrapped = [], []
        for _ in range(args.rounds):
            raw.append(raw_steps_per_s(env, args.steps, limit, rng))
            wrapped.append(postbc_steps_per_s(env, args.steps))
        raw_rate, postbc_rate = statistics.median(raw), statistics.median(wrapped)
        row = {"raw_steps_per_s": round(raw_rate, 1), "postbc_steps_per_s": round(postbc_rate, 1),
               "ratio_postbc_over_raw": round(postbc_rate / raw_rate, 3),
               "rounds": args.rounds, "steps_per_round": args.steps, "episode_limit": limit,
               "loadavg_1min": round(os.getloadavg()[0], 2)}  # fmt: skip
        results[name] = row
        print(name, row, flush=True)
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
