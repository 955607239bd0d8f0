"""DSRL finetuning throughput on Meta-World (CPU): env steps/s and gradient steps/s, with a profile.

Setting: ``metaworld/button-press-topdown-v3``, an *untrained* DiffusionPolicy (width 256 x 3 residual
blocks, H = 4, DDIM-8; throughput does not depend on its quality), h = 4 executed actions per
decision, actor and critics 256 x 3 (LayerNorm + Tanh), batch 256, UTD 1.25 per env step (the
paper's 20 updates per 16 env steps; the paper's critics are 2048 wide, scaled down here), reward
and success from the env. For each of DSRL-SAC and DSRL-NA it measures

* ``collect``: env steps/s of the collector alone (utd 0),
* ``update``: gradient steps/s on a full replay buffer (no collection),
* ``loop``: the whole :func:`postbc.train.finetune_dsrl` loop (collection + updates at UTD 1.25),

and a cProfile of the loop (top functions by own time). It also times the noise->action decode
batched over 4 envs (NoiseToAction outside a SerialEnv) against 4 single-env decodes.

Run (about 3 minutes; ``--steps 200 --updates 20 --threads 1`` are the defaults)::

    RL_WARNINGS=0 RL_LOGGING_LEVEL=WARNING .venv/bin/python -m benchmarks.finetune_throughput_dsrl

Writes ``benchmarks/results/finetune_throughput_dsrl.json`` and one cProfile text per algorithm.

Measured here (2 shared cores, load average 5.5-6.2 from other work, 1 torch thread):

| | update only | collect only | full loop (UTD 1.25) |
|---|---|---|---|
| DSRL-SAC | 14.0 grad steps/s | 234 env steps/s (59 decisions/s) | 16.2 env steps/s, 15.6 grad steps/s |
| DSRL-NA | 4.9 grad steps/s | 268 env steps/s (67 decisions/s) | 5.1 env steps/s, 4.9 grad steps/s |

The loop is update-bound. In DSRL-NA two thirds of an update is the frozen policy's DDIM-8 decode
of ``2B`` chunks (the TD target's next chunk and the distillation chunk; fused into one batched call).
In collection, the decode of one decision costs 4.6 ms alone but 1.3 ms per env when batched over 4
envs (NoiseToAction appended outside a SerialEnv). With 2 torch threads on the same busy box every
number was 20-60x lower (thread oversubscription); use 1 thread per process on a shared machine.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import time

import torch

from postbc.envs import make_env
from postbc.losses.dsrl import make_dsrl_na, make_dsrl_sac
from postbc.modules.diffusion import DiffusionPolicy
from postbc.train import FinetuneSchedule
from postbc.train.dsrl_replay import make_replay_buffer
from postbc.train.dsrl_updater import DSRLUpdater
from postbc.train.finetune_dsrl import finetune_dsrl
from postbc.transforms.execute_chunk import ExecuteChunk
from postbc.transforms.noise_to_action import NoiseToAction

TASK = "metaworld/button-press-topdown-v3"
RESULTS = os.path.join(os.path.dirname(__file__), "results", "finetune_throughput_dsrl.json")


def build_env(policy, h: int, gamma: float, seed: int):
    env = make_env(TASK, seed=seed, configs="finetune")
    env.append_transform(ExecuteChunk(h, gamma))
    env.append_transform(NoiseToAction(policy))
    return env


def build(kind: str, env, width: int):
    if kind == "sac":
        actor, _, loss = make_dsrl_sac(env, hidden=width, num_layers=3, gamma=0.99)
    else:
        actor, _, _, loss = make_dsrl_na(env, hidden=width, num_layers=3, gamma=0.99)
    return actor, loss


def time_updates(loss, env, actor, n: int, batch_size: int) -> float:
    """Gradient steps/s on a buffer filled by a short rollout."""
    buffer = make_replay_buffer(10_000, batch_size)
    with torch.no_grad():
        buffer.extend(env.rollout(300, actor, break_when_any_done=False))
    updater = DSRLUpdater(loss)
    for _ in range(5):
        updater.update(buffer.sample())
    t = time.perf_counter()
    for _ in range(n):
        updater.update(buffer.sample())
    return n / (time.perf_counter() - t)


def profile_loop(env, actor, loss, steps: int, batch_size: int, top: int = 15):
    prof = cProfile.Profile()
    prof.enable()
    out = finetune_dsrl(
        env,
        None,
        actor,
        loss,
        FinetuneSchedule(total_steps=steps, progress=False),
        warmup_steps=steps // 4,
        utd_ratio=1.25,
        batch_size=batch_size,
        frames_per_batch=4,
    )
    prof.disable()
    stats = pstats.Stats(prof)
    rows = []
    for (file, line, fn), (_, ncalls, tottime, cumtime, _) in sorted(
        stats.stats.items(), key=lambda kv: kv[1][2], reverse=True
    )[:top]:
        rows.append(
            {
                "function": f"{os.path.basename(file)}:{line}({fn})",
                "ncalls": ncalls,
                "tottime_s": round(tottime, 3),
                "cumtime_s": round(cumtime, 3),
            }
        )
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(25)
    return out, rows, buf.getvalue()


def time_batched_decode(policy, obs_dim: int, n_env: int = 4, reps: int = 50) -> dict[str, float]:
    """Per-decision decode cost: n single-env decodes vs one decode batched over n envs (ms)."""
    obs = torch.randn(n_env, obs_dim)
    noise = torch.randn(n_env, policy.horizon, policy.action_dim)
    with torch.no_grad():
        t = time.perf_counter()
        for _ in range(reps):
            for i in range(n_env):
                policy.decode(obs[i], noise[i])
        single = (time.perf_counter() - t) / (reps * n_env) * 1e3
        t = time.perf_counter()
        for _ in range(reps):
            policy.decode(obs, noise)
        batched = (time.perf_counter() - t) / (reps * n_env) * 1e3
    return {"n_env": n_env, "single_ms_per_decision": single, "batched_ms_per_decision": batched}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="env steps of each timed loop")
    parser.add_argument("--updates", type=int, default=20, help="gradient steps of each update timing")
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1, help="1: no oversubscription on a shared box")
    parser.add_argument("--out", default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    h = 4
    policy = DiffusionPolicy(39, 4, horizon=4, width=256, num_blocks=3)
    env = build_env(policy, h, 0.99, seed=0)
    results = {
        "task": TASK,
        "setting": {
            "policy": "DiffusionPolicy 256x3, H=4, DDIM-8, untrained",
            "h": h,
            "critic_width": args.width,
            "layers": 3,
            "batch_size": args.batch_size,
            "utd_per_env_step": 1.25,
            "frames_per_batch": 4,
            "torch_threads": args.threads,
            "steps": args.steps,
        },
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "load_avg_start": os.getloadavg(),
        },
        "runs": {},
    }
    results["decode"] = time_batched_decode(policy, 39)
    for kind in ("sac", "na"):
        torch.manual_seed(0)
        actor, loss = build(kind, env, args.width)
        row = {}
        row["update_grad_steps_per_s"] = time_updates(loss, env, actor, args.updates, args.batch_size)
        collect = finetune_dsrl(
            env, None, actor, loss, FinetuneSchedule(total_steps=args.steps // 2, progress=False), utd_ratio=0.0,
            frames_per_batch=4,
        )
        row["collect_env_steps_per_s"] = collect["env_steps_per_s"]
        row["collect_decisions_per_s"] = collect["decisions"] / collect["wall_time_s"]
        torch.manual_seed(0)
        actor, loss = build(kind, env, args.width)
        loop = finetune_dsrl(
            env,
            None,
            actor,
            loss,
            FinetuneSchedule(total_steps=args.steps, progress=False),
            warmup_steps=args.steps // 4,
            utd_ratio=1.25,
            batch_size=args.batch_size,
            frames_per_batch=4,
        )
        torch.manual_seed(0)
        actor, loss = build(kind, env, args.width)
        _, top, text = profile_loop(env, actor, loss, args.steps // 2, args.batch_size)
        row["loop_env_steps_per_s"] = loop["env_steps_per_s"]
        row["loop_grad_steps_per_s"] = loop["updates_per_s"]
        row["loop_env_steps"], row["loop_grad_steps"] = loop["env_steps"], loop["updates"]
        row["loop_wall_time_s"] = loop["wall_time_s"]
        row["profile_top_tottime"] = top
        results["runs"][kind] = row
        with open(os.path.join(os.path.dirname(args.out), f"finetune_throughput_dsrl_profile_{kind}.txt"), "w") as f:
            f.write(text)
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out, "w") as f:  # incremental: a stopped run keeps what it measured
            json.dump(results, f, indent=2)
    results["machine"]["load_avg_end"] = os.getloadavg()
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)
    env.close()


if __name__ == "__main__":
    main()
