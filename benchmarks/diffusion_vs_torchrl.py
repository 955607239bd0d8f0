"""postbc's DiffusionPolicy (DDIM, 8 steps) vs TorchRL's DiffusionActor (DDPM, 100 steps), side by side.

Same Meta-World expert demos, same normalizer, same denoiser capacity (a residual MLP 256 x 3; TorchRL's
actor gets it as ``score_network`` on ``cat([x_t, obs, t])``, postbc's adds a sinusoidal time
embedding), same optimizer, LR schedule, EMA and number of updates (``postbc.train.pretrain`` for
both; TorchRL's side is trained with its own ``DiffusionBCLoss``). Differences that are the point:
postbc uses the cosine schedule and DDIM-8 sampling with x0 clipping; TorchRL uses linear betas
and the full 100-step DDPM chain. Both run one action per env step (horizon 1, as TorchRL's
actor has no chunks).

Measured: sampling latency (wall-clock median and min, and thread-CPU-time median, of repeated
forward calls, all policies interleaved, torch.no_grad, one thread) at batch 1 and 256, and BC
success rate on held-out Meta-World configurations (``configs="eval"``, Wilson 95% CI), episodes
cut at ``--max-episode-steps``.

Usage (about 10-15 minutes on a loaded 2-core CPU):

    .venv/bin/python -m benchmarks.diffusion_vs_torchrl \
        --out benchmarks/results/diffusion_vs_torchrl.json

Results are written after each stage, so a stopped run keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import time

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import DiffusionActor
from torchrl.objectives import DiffusionBCLoss

from postbc import keys
from postbc.data import Normalizer
from postbc.data.buffers import demo_buffer
from postbc.data.demos import collect_demos
from postbc.envs import config_pool, make_env, make_expert
from postbc.evaluate import evaluate
from postbc.files import atomic_write
from postbc.losses import DiffusionLoss
from postbc.modules import DiffusionPolicy, ResidualMLP
from postbc.train import pretrain

log = logging.getLogger("diffusion_vs_torchrl")


class NormalizedActor(TensorDictModuleBase):
    """Wrap TorchRL's DiffusionActor with the shared normalizer: norm obs -> actor -> clip to [-1,1] -> denorm."""

    def __init__(self, actor: DiffusionActor, normalizer: Normalizer) -> None:
        super().__init__()
        self.actor, self.normalizer = actor, normalizer
        self.in_keys, self.out_keys = [keys.OBSERVATION], [keys.ACTION]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = self.normalizer.normalize_obs(td.get(keys.OBSERVATION))
        out = self.actor(TensorDict({keys.OBSERVATION: obs}, batch_size=obs.shape[:-1]))
        action = self.normalizer.denormalize_action(out.get(keys.ACTION).clamp(-1, 1))
        return td.set(keys.ACTION, self.normalizer.clip_action(action))


def latencies_ms(policies: dict, obs_dim: int, batch: int, repeats: int) -> dict[str, dict[str, float]]:
    """Per policy: wall-clock median/min and thread-CPU-time median of one forward, calls interleaved.

    On a shared, oversubscribed CPU a short call is often preempted for a whole scheduler slice, which
    inflates its wall-clock median more than a long call's; the thread CPU time (one torch thread)
    measures the compute itself and is the fair number there.
    """
    td = TensorDict({keys.OBSERVATION: torch.randn(batch, obs_dim)}, batch_size=[batch])
    wall: dict[str, list[float]] = {name: [] for name in policies}
    cpu: dict[str, list[float]] = {name: [] for name in policies}
    with torch.no_grad():
        for policy in policies.values():
            policy(td.clone())  # warm-up
        for _ in range(repeats):
            for name, policy in policies.items():
                c0, t0 = time.thread_time(), time.perf_counter()
                policy(td.clone())
                wall[name].append((time.perf_counter() - t0) * 1e3)
                cpu[name].append((time.thread_time() - c0) * 1e3)
    return {
        name: {
            "median": statistics.median(wall[name]),
            "min": min(wall[name]),
            "cpu_median": statistics.median(cpu[name]),
        }
        for name in policies
    }


class DDPMView(TensorDictModuleBase):
    """The same postbc network sampled with its full 100-step DDPM chain (isolates the step count)."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = [keys.OBSERVATION], [keys.ACTION]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(keys.OBSERVATION)
        noise = torch.randn(*obs.shape[:-1], *self.policy.chunk_shape)
        return td.set(keys.ACTION, self.policy.decode(obs, noise, sampler="ddpm"))


def num_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="metaworld/button-press-topdown-v3")
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--steps", type=int, default=3000, help="gradient updates per method")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--blocks", type=int, default=3)
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per method")
    p.add_argument(
        "--max-episode-steps",
        type=int,
        default=200,
        help="cut evaluation episodes here (expert demos take ~70 steps; bounds the DDPM-100 cost)",
    )
    p.add_argument("--latency-repeats", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="benchmarks/results/diffusion_vs_torchrl.json")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    results: dict = {
        "benchmark": "diffusion_vs_torchrl",
        "command": "python -m benchmarks.diffusion_vs_torchrl "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()),
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "torch_threads": args.threads,
            "torch": torch.__version__,
        },
        "settings": vars(args),
        "methods": {},
    }

    def save() -> None:
        atomic_write(args.out, lambda f: json.dump(results, f, indent=2), binary=False)

    # ---------------------------------------------------------------- demos (held-out eval configs later)
    t0 = time.perf_counter()
    demo_env = make_env(args.task, configs=config_pool(args.task, "demo", args.demos), seed=args.seed)
    demos = collect_demos(
        demo_env, make_expert(args.task, seed=args.seed), args.demos, seed=args.seed, only_success=True, progress=False
    )
    obs_dim, action_dim = demos[keys.OBSERVATION].shape[-1], demos[keys.ACTION].shape[-1]
    normalizer = Normalizer.fit(demos, action_spec=demo_env.action_spec)
    results["demos"] = {
        "episodes": args.demos,
        "transitions": int(demos.shape[0]),
        "collect_s": time.perf_counter() - t0,
    }
    log.info("demos: %d transitions", demos.shape[0])
    save()

    # ---------------------------------------------------------------- the two policies, equal capacity
    ours = DiffusionPolicy(
        obs_dim,
        action_dim,
        horizon=1,
        normalizer=normalizer,
        width=args.width,
        num_blocks=args.blocks,
        num_inference_steps=8,
    )
    score = ResidualMLP(action_dim + obs_dim + 1, action_dim, width=args.width, num_blocks=args.blocks)
    theirs_actor = DiffusionActor(action_dim, obs_dim, score_network=score, num_steps=100)
    theirs = NormalizedActor(theirs_actor, normalizer)

    ours_buffer = demo_buffer(demos, batch_size=args.batch_size, horizon=1, seed=args.seed)
    flat = TensorDict(
        {
            keys.OBSERVATION: normalizer.normalize_obs(demos[keys.OBSERVATION]),
            keys.ACTION: normalizer.normalize_action(demos[keys.ACTION]),
        },
        batch_size=demos.batch_size,
    )
    theirs_buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(flat.shape[0]),
        sampler=RandomSampler(),
        batch_size=args.batch_size,
        generator=torch.Generator().manual_seed(args.seed),
    )
    theirs_buffer.extend(flat)

    methods = {
        "postbc DiffusionPolicy (cosine, DDIM-8)": (ours, DiffusionLoss(ours), ours_buffer),
        "torchrl DiffusionActor (linear, DDPM-100)": (theirs, DiffusionBCLoss(theirs_actor), theirs_buffer),
    }
    for name, (policy, loss, buffer) in methods.items():
        entry = results["methods"].setdefault(name, {"params": num_params(policy)})
        torch.manual_seed(args.seed)
        stats = pretrain(loss, buffer, steps=args.steps, lr=args.lr, progress=False, log_every=max(1, args.steps // 10))
        entry["train"] = {k: v for k, v in stats.items() if isinstance(v, (int, float, bool)) or v is None}
        log.info("%s: trained %.0fs", name, stats["wall_time_s"])
        policy.eval()
        save()
        eval_env = make_env(args.task, configs="eval", seed=args.seed + 1000)
        t0 = time.perf_counter()
        res = evaluate(
            policy, eval_env, args.episodes, seed=args.seed + 1000, max_steps=args.max_episode_steps, progress=False
        )
        entry["eval"] = {k: res[k] for k in ("success_rate", "success_ci", "num_episodes", "mean_length", "config_ids")}
        entry["eval"]["wall_s"] = time.perf_counter() - t0
        log.info("%s: success %.2f %s", name, res["success_rate"], res["success_ci"])
        save()

    # latency, all policies interleaved in the same process after training
    names = list(methods)
    timed = {name: methods[name][0] for name in names}
    timed["postbc DiffusionPolicy, same net, DDPM-100 (reference)"] = DDPMView(ours)
    results["latency_ms"] = {}
    for b in (1, 256):
        reps = args.latency_repeats if b == 1 else max(5, args.latency_repeats // 4)
        results["latency_ms"][str(b)] = latencies_ms(timed, obs_dim, b, reps)
        log.info("latency batch %d: %s", b, results["latency_ms"][str(b)])
        save()
    lat = results["latency_ms"]
    results["summary"] = {
        f"speedup_batch{b}_{stat}": lat[str(b)][names[1]][stat] / lat[str(b)][names[0]][stat]
        for b in (1, 256)
        for stat in ("median", "min", "cpu_median")
    }
    results["summary"]["success"] = {n: results["methods"][n]["eval"]["success_rate"] for n in names}
    save()
    log.info("summary: %s", results["summary"])


if __name__ == "__main__":
    main()
