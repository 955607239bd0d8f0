"""Does the ensemble's noise scale depend on the step count? Fixed steps vs out-of-bag early stopping.

On a real 5-demo set (the noisy scripted Meta-World expert, the recipe's defaults: ``push-v3``, expert
noise 0.1, chunks of H=4 of A=4 actions, obs dim 39) the bootstrap ensemble (K=16, the recipe's 128x128
members, batch 256, lr 1e-3) is fitted with a step count of S, 2S, 4S and 8S under each rule:

- ``stopping="steps"``: exactly that many Adam steps (the rule before ``FIT_FORMAT_VERSION`` 2);
- ``stopping="oob"``: that many steps at most; each member keeps its parameters at its lowest loss on the
  episodes its bootstrap left out (evaluated every 25 steps, patience 20 evaluations).

Printed per fit: the demo-state median std (``FitReport.demo_std_median``, normalized units, the PostBC
noise scale at alpha=1), the out-of-bag error/std ratio of the fit, and the held-out ratio on 20 fresh
episodes of the same expert from the disjoint "eval" configuration pool (used for nothing else), both
with the expert's noise removed in quadrature (1: calibrated; > 1: over-confident). Then the out-of-bag
fit at 8S with K=16 and K=64 (wall time, steps run, time per step), and the time per step of each K from
interleaved short fixed-step fits (median over rounds, so that a load change on the shared machine hits
both alike).

Run:  .venv/bin/python -m studies.ensemble_calibration [--task metaworld/push-v3] [--base-steps 1000]
      [--threads 1]     (several minutes on 2 shared CPU cores; writes studies/results/ensemble_calibration.json)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
import warnings
from pathlib import Path

import torch

from postbc.data import Normalizer, collect_demos
from postbc.envs import config_pool, make_env, make_expert
from postbc.posterior import FIT_FORMAT_VERSION, PosteriorEnsemble

HORIZON, HIDDEN, BATCH, LR = 4, (128, 128), 256, 1e-3


def demos_for(task: str, pool: str, episodes: int, noise: float, seed: int):
    env = make_env(task, seed=seed, configs=config_pool(task, pool, episodes))
    return collect_demos(env, make_expert(task, noise_std=noise, seed=seed), episodes, seed=seed,
                         only_success=True, progress=False)  # fmt: skip


def fit_once(demos, held_out, normalizer, *, members: int, steps: int, stopping: str, scatter: float) -> dict:
    obs_dim, act_dim = demos["observation"].shape[-1], demos["action"].shape[-1]
    ens = PosteriorEnsemble(obs_dim, HORIZON * act_dim, num_members=members, hidden_sizes=HIDDEN,
                            normalizer=normalizer)  # fmt: skip
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the band warnings: the numbers are printed anyway
        ens.fit(demos, horizon=HORIZON, steps=steps, batch_size=BATCH, lr=LR, seed=0, progress=False,
                stopping=stopping, scatter=scatter)  # fmt: skip
        seconds = time.perf_counter() - start
        held = ens.calibration(held_out, horizon=HORIZON, scatter=scatter, band=None)
    report = ens.fit_report
    stops = report.stop_steps
    return {
        "stopping": stopping, "members": members, "max_steps": steps, "steps_run": report.steps_run,
        "stop_step_median": statistics.median(stops), "stop_step_min": min(stops), "stop_step_max": max(stops),
        "no_oob_members": len(report.no_oob_members), "demo_std_median": report.demo_std_median,
        "oob_ratio": report.oob_ratio, "held_out_ratio": held["ratio"], "held_out_std_median": held["median_std"],
        "fit_s": seconds, "ms_per_step": 1e3 * seconds / report.steps_run,
    }  # fmt: skip


def step_time(demos, normalizer, members: int, steps: int) -> float:
    """Milliseconds per Adam step of a ``steps``-step fixed fit."""
    obs_dim, act_dim = demos["observation"].shape[-1], demos["action"].shape[-1]
    ens = PosteriorEnsemble(obs_dim, HORIZON * act_dim, num_members=members, hidden_sizes=HIDDEN,
                            normalizer=normalizer)  # fmt: skip
    start = time.perf_counter()
    ens.fit(demos, horizon=HORIZON, steps=steps, batch_size=BATCH, lr=LR, seed=0, progress=False,
            stopping="steps", band=None)  # fmt: skip
    return 1e3 * (time.perf_counter() - start) / steps


def show(row: dict) -> None:
    print(f"  {row['stopping']:5s} K={row['members']:3d} max {row['max_steps']:5d}  ran {row['steps_run']:5d}  "
          f"stop med {row['stop_step_median']:6.0f} [{row['stop_step_min']}, {row['stop_step_max']}]  "
          f"demo std {row['demo_std_median']:.3f}  oob ratio {row['oob_ratio']:.2f}  "
          f"held-out ratio {row['held_out_ratio']:.2f} (std {row['held_out_std_median']:.3f})  "
          f"{row['fit_s']:6.1f} s ({row['ms_per_step']:.1f} ms/step)", flush=True)  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="metaworld/push-v3")
    p.add_argument("--demos", type=int, default=5)
    p.add_argument("--noise", type=float, default=0.1, help="the expert's action noise (normalized units here)")
    p.add_argument("--held-out", type=int, default=20)
    p.add_argument("--base-steps", type=int, default=1000, help="S: fits at S, 2S, 4S, 8S")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the per-step timing")
    p.add_argument("--out", default="studies/results/ensemble_calibration.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    demos = demos_for(args.task, "demo", args.demos, args.noise, seed=0)
    held_out = demos_for(args.task, "eval", args.held_out, args.noise, seed=1)
    normalizer = Normalizer.fit(demos, action_spec=make_env(args.task, seed=0).action_spec)
    print(f"{args.task}: {args.demos} demos, {demos.shape[0]} rows; {args.held_out} held-out episodes, "
          f"{held_out.shape[0]} rows; chunks {HORIZON} x {demos['action'].shape[-1]}", flush=True)  # fmt: skip
    caps = [args.base_steps * m for m in (1, 2, 4, 8)]
    sweep = []
    for stopping in ("steps", "oob"):
        print(f"K=16, stopping={stopping!r}:")
        for cap in caps:
            sweep.append(fit_once(demos, held_out, normalizer, members=16, steps=cap, stopping=stopping,
                                  scatter=args.noise))  # fmt: skip
            show(sweep[-1])
    print(f"fit time, stopping='oob', max {caps[-1]} steps:")
    timing = [next(r for r in sweep if r["stopping"] == "oob" and r["max_steps"] == caps[-1])]
    timing.append(fit_once(demos, held_out, normalizer, members=64, steps=caps[-1], stopping="oob",
                           scatter=args.noise))  # fmt: skip
    for row in timing:
        show(row)
    k16, k64 = timing
    per_step = k64["ms_per_step"] / k16["ms_per_step"]
    print(f"K=64 / K=16: {k64['fit_s'] / k16['fit_s']:.2f}x the fit time, {per_step:.2f}x per step, "
          f"{k64['steps_run'] / k16['steps_run']:.2f}x the steps")  # fmt: skip
    rounds = {16: [], 64: []}
    for _ in range(args.rounds):
        for members in rounds:
            rounds[members].append(step_time(demos, normalizer, members, steps=200))
    ms = {members: statistics.median(times) for members, times in rounds.items()}
    interleaved = {
        "ms_per_step_median": {str(m): v for m, v in ms.items()},
        "ms_per_step_rounds": {str(m): v for m, v in rounds.items()},
        "k64_over_k16_per_step": ms[64] / ms[16],
        "fit_s_estimate": {"16": ms[16] * k16["steps_run"] / 1e3, "64": ms[64] * k64["steps_run"] / 1e3},
    }  # fmt: skip
    print(f"interleaved ({args.rounds} rounds of 200 steps): K=16 {ms[16]:.1f} ms/step, K=64 {ms[64]:.1f} ms/step "
          f"({ms[64] / ms[16]:.2f}x); oob fit estimate {interleaved['fit_s_estimate']['16']:.0f} s vs "
          f"{interleaved['fit_s_estimate']['64']:.0f} s")  # fmt: skip
    std = {(r["stopping"], r["max_steps"]): r["demo_std_median"] for r in sweep}
    for rule in ("steps", "oob"):
        print(f"{rule:5s}: demo std at 8S / S = {std[rule, caps[-1]] / std[rule, caps[0]]:.2f}")
    result = {
        "benchmark": "ensemble_calibration",
        "fit_format_version": FIT_FORMAT_VERSION,
        "task": args.task, "demos": args.demos, "rows": demos.shape[0], "held_out_episodes": args.held_out,
        "held_out_rows": held_out.shape[0], "expert_noise": args.noise, "horizon": HORIZON,
        "hidden_sizes": list(HIDDEN), "batch_size": BATCH, "lr": LR, "threads": args.threads,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, shared with other jobs",
        "torch": torch.__version__, "sweep": sweep, "fit_time": timing,
        "k64_over_k16_fit_time": k64["fit_s"] / k16["fit_s"], "step_timing": interleaved,
    }  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
