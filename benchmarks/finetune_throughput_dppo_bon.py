"""Finetuning throughput of DPPO and Best-of-N on a Meta-World task (2 CPU cores), with profiles.

Setting: ``metaworld/button-press-topdown-v3`` ("finetune" configs), an *untrained*
:class:`~postbc.modules.diffusion.DiffusionPolicy` (residual MLP 256 x 3, H = 4, DDIM K = 8; throughput
does not depend on the policy's quality), chunks executed with ``ExecuteChunk(h=4)``, one env,
``torch.set_num_threads(1)`` (with 2 intra-op threads on the 2 shared cores an update was ~15x slower
here). Other work streams share the same 2 cores while this runs: absolute numbers are pessimistic
and noisy; compare rows of one run.

Measured per method (env steps = base Meta-World steps, 4 per chunk decision):

* collection: ``Collector`` batches with the finetuning actor -> env steps/s,
* updates: gradient steps/s of the method's own update on collected data (DPPO: one ``DPPOLoss``
  minibatch of 256 chunks, K' = 4 finetuned steps -> 1024 denoiser rows, actor + critic Adam step;
  Best-of-N: one IQL ``qvalue_loss + value_loss`` step on 256 transitions, Q/V MLPs 256 x 2 + target update),
* end to end: ``finetune_dppo`` / ``finetune_best_of_n`` for a few batches (env steps/s incl. updates),
* cProfile of one collection batch and of the update phase: the top functions by own time.

Run (about 5 minutes on 2 shared cores)::

    RL_LOGGING_LEVEL=WARNING .venv/bin/python -m benchmarks.finetune_throughput_dppo_bon

Writes benchmarks/results/finetune_throughput_dppo_bon.json.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import gc
import io
import json
import pstats
import statistics
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import SerialEnv
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import IQLLoss, SoftUpdate
from torchrl.objectives.utils import ValueEstimators

from postbc import keys
from postbc.envs import make_env
from postbc.losses.dppo import DPPOLoss
from postbc.modules import DiffusionPolicy
from postbc.modules.best_of_n import BestOfNActor
from postbc.modules.dppo import DiffusionChainActor
from postbc.train import FinetuneSchedule
from postbc.train.finetune_best_of_n import finetune_best_of_n
from postbc.train.finetune_dppo import finetune_dppo
from postbc.transforms import ExecuteChunk

RESULTS = Path(__file__).parent / "results"
TASK = "metaworld/button-press-topdown-v3"
H = h = 4
GAMMA = 0.99


def make_chunk_env(seed: int = 0, num_envs: int = 1):
    """The ExecuteChunk env; ``num_envs > 1``: a SerialEnv of them (ExecuteChunk on each, then batched)."""
    if num_envs > 1:
        return SerialEnv(num_envs, [functools.partial(make_chunk_env, seed + i) for i in range(num_envs)])
    env = make_env(TASK, seed=seed, configs="finetune")
    env.append_transform(ExecuteChunk(h, gamma=GAMMA))
    return env


def serial_collection_rate(actor, args) -> float:
    """Env steps/s of a Collector over ``SerialEnv(args.serial_envs)``: the policy runs on a batch of envs."""
    collector = Collector(make_chunk_env(10, args.serial_envs), actor, frames_per_batch=args.frames,
                          total_frames=-1, auto_register_policy_transforms=False)  # fmt: skip
    rate, _, _ = time_collection(collector, args.batches, profile=False)
    collector.shutdown()
    # closing a batched env sets torch's thread count to min(initial, current + num_workers) = 2 here:
    # restore it, or every later update oversubscribes the 2 shared cores (10x slower measured)
    torch.set_num_threads(args.threads)
    return rate


def make_policy(obs_dim: int, action_dim: int) -> DiffusionPolicy:
    torch.manual_seed(0)
    return DiffusionPolicy(obs_dim, action_dim, horizon=H, width=256, num_blocks=3, num_inference_steps=8)


def top_functions(profile: cProfile.Profile, n: int = 12) -> list[dict]:
    stats = pstats.Stats(profile, stream=io.StringIO())
    rows = []
    for (file, line, name), (_, ncalls, tottime, cumtime, _) in stats.stats.items():
        rows.append({"function": f"{Path(file).name}:{line}({name})", "calls": ncalls,
                     "tottime_s": round(tottime, 3), "cumtime_s": round(cumtime, 3)})  # fmt: skip
    return sorted(rows, key=lambda r: -r["tottime_s"])[:n]


def time_collection(collector, num_batches: int, profile: bool) -> tuple[dict, list[dict] | None, object]:
    """Env steps/s per collector batch (best and median over ``num_batches``), then one profiled batch.

    Best-of-k is reported because the cores are shared: the best batch is the least disturbed one.
    """
    it = iter(collector)
    next(it)  # warm-up (first reset, lazy init)
    rates, batch = [], None
    for _ in range(num_batches):
        t0 = time.perf_counter()
        batch = next(it)
        rates.append(int(batch[keys.NEXT, keys.EXECUTED_STEPS].sum()) / (time.perf_counter() - t0))
    top = None
    if profile:
        prof = cProfile.Profile()
        prof.enable()
        next(it)
        prof.disable()
        top = top_functions(prof)
    return {"best": round(max(rates), 1), "median": round(statistics.median(rates), 1)}, top, batch


def time_updates(update, num_updates: int, group: int = 10) -> tuple[dict, list[dict]]:
    """Gradient steps/s in groups of ``group`` steps (best and median), then ``group`` profiled steps."""
    for _ in range(3):
        update()
    rates = []
    for _ in range(max(1, num_updates // group)):
        t0 = time.perf_counter()
        for _ in range(group):
            update()
        rates.append(group / (time.perf_counter() - t0))
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(group):
        update()
    prof.disable()
    return {"best": round(max(rates), 2), "median": round(statistics.median(rates), 2)}, top_functions(prof)


def bench_dppo(args) -> dict:
    env = make_chunk_env()
    obs_dim, action_dim = env.observation_spec["observation"].shape[-1], env.base_env.action_spec.shape[-1]
    actor = DiffusionChainActor(make_policy(obs_dim, action_dim), finetune_steps=4, action_steps=h)
    critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[256, 256]), in_keys=["observation"])
    loss = DPPOLoss(actor, critic)
    loss.make_value_estimator(ValueEstimators.GAE, gamma=GAMMA, lmbda=0.95)
    collector = Collector(env, actor, frames_per_batch=args.frames, total_frames=-1,
                          auto_register_policy_transforms=False)  # fmt: skip
    coll_rate, coll_prof, batch = time_collection(collector, args.batches, profile=True)
    serial_rate = serial_collection_rate(actor, args)
    with torch.no_grad():
        loss.value_estimator(batch)
    batch = batch.reshape(-1)
    params = [p for p in loss.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=1e-4)

    def update(mb):
        out = loss(mb)
        optim.zero_grad(set_to_none=True)
        (out["loss_objective"] + out["loss_critic"]).backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optim.step()

    mb_size = min(256, batch.shape[0])
    upd_rate, upd_prof = time_updates(lambda: update(batch[torch.randperm(batch.shape[0])[:mb_size]]), args.updates)
    collector.shutdown()
    # end to end: the loop with 5 epochs of minibatch 256 per batch
    actor_e2e = DiffusionChainActor(make_policy(obs_dim, action_dim), finetune_steps=4, action_steps=h)
    critic_e2e = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[256, 256]), in_keys=["observation"])
    schedule = FinetuneSchedule(total_steps=args.e2e_batches * args.frames * h, progress=False)
    e2e = finetune_dppo(make_chunk_env(1), DPPOLoss(actor_e2e, critic_e2e), schedule, frames_per_batch=args.frames,
                        num_epochs=5, minibatch_size=256, gamma=GAMMA)  # fmt: skip
    return {
        "setting": f"DDIM K=8 (eta=1), K'=4 finetuned, critic 256x2, minibatch {mb_size} chunks "
        f"({mb_size * 4} denoiser rows), 5 epochs of one minibatch per batch end to end",
        "collection_env_steps_per_s": coll_rate,
        "collection_env_steps_per_s_serial_envs": serial_rate,
        "update_grad_steps_per_s": upd_rate,
        "end_to_end_env_steps_per_s": round(e2e["env_steps_per_s"], 1),
        "end_to_end_grad_steps_per_s": round(e2e["updates_per_s"], 2),
        "end_to_end": {
            "env_steps": e2e["env_steps"],
            "updates": e2e["updates"],
            "wall_time_s": round(e2e["wall_time_s"], 1),
        },
        "profile_collection": coll_prof,
        "profile_update": upd_prof,
    }


def bench_best_of_n(args) -> dict:
    env = make_chunk_env()
    obs_dim, action_dim = env.observation_spec["observation"].shape[-1], env.base_env.action_spec.shape[-1]
    policy = make_policy(obs_dim, action_dim)

    def critics():
        q = ValueOperator(MLP(in_features=obs_dim + h * action_dim, out_features=1, num_cells=[256, 256]),
                          in_keys=["observation", "action"])  # fmt: skip
        v = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[256, 256]), in_keys=["observation"])
        return q, v

    q, v = critics()
    actor = BestOfNActor(policy, q, num_samples=args.num_samples)
    collector = Collector(env, actor, frames_per_batch=args.frames, total_frames=-1,
                          auto_register_policy_transforms=False)  # fmt: skip
    coll_rate, coll_prof, batch = time_collection(collector, args.batches, profile=True)
    collector.shutdown()
    serial_rate = serial_collection_rate(actor, args)
    loss = IQLLoss(policy, q, v, num_qvalue_nets=1, expectile=0.7)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    loss.value_estimator.set_keys(steps_to_next_obs=(keys.NEXT, keys.EXECUTED_STEPS))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=256)
    rb.extend(batch.reshape(-1))
    params = list(q.parameters()) + list(v.parameters())
    optim = torch.optim.Adam(params, lr=3e-4)
    updater = SoftUpdate(loss, tau=0.005)

    def update():
        s = rb.sample()
        lq, _ = loss.qvalue_loss(s)
        lv, _ = loss.value_loss(s)
        optim.zero_grad(set_to_none=True)
        (lq + lv).backward()
        optim.step()
        updater.step()

    upd_rate, upd_prof = time_updates(update, args.updates)
    # end to end: base round + Best-of-N rounds, utd 1 per chunk transition
    q2, v2 = critics()
    actor_e2e = BestOfNActor(make_policy(obs_dim, action_dim), q2, num_samples=args.num_samples)
    loss_e2e = IQLLoss(actor_e2e.policy, q2, v2, num_qvalue_nets=1, expectile=0.7)
    schedule = FinetuneSchedule(total_steps=args.e2e_batches * args.frames * h, progress=False)
    e2e = finetune_best_of_n(make_chunk_env(1), actor_e2e, loss_e2e, schedule, frames_per_batch=args.frames,
                             buffer_size=10_000, batch_size=256, utd_ratio=1.0, gamma=GAMMA)
    return {
        "setting": f"N={args.num_samples} chunks per decision (one batched sample), IQL Q/V 256x2, batch 256, utd 1",
        "collection_env_steps_per_s": coll_rate,
        "collection_env_steps_per_s_serial_envs": serial_rate,
        "update_grad_steps_per_s": upd_rate,
        "end_to_end_env_steps_per_s": round(e2e["env_steps_per_s"], 1),
        "end_to_end_grad_steps_per_s": round(e2e["updates_per_s"], 2),
        "end_to_end": {
            "env_steps": e2e["env_steps"],
            "updates": e2e["updates"],
            "wall_time_s": round(e2e["wall_time_s"], 1),
            "note": "round 0 collects with the base policy (N=1)",
        },  # fmt: skip
        "profile_collection": coll_prof,
        "profile_update": upd_prof,
    }


def bench_env_only(args) -> dict:
    """Reference: the chunk env with a constant action (no policy), env steps/s."""
    env = make_chunk_env()
    td = env.reset()
    steps, t0 = 0, time.perf_counter()
    zero = torch.zeros(env.action_spec.shape)
    for _ in range(args.frames):
        td["action"] = zero
        td = env.step(td)
        steps += int(td["next", keys.EXECUTED_STEPS])
        td = env.step_mdp(td)
        if td["done"].any():
            td = env.reset()
    return {"env_steps_per_s": round(steps / (time.perf_counter() - t0), 1), "note": "env.step loop, no policy"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=256, help="chunk decisions per collector batch")
    parser.add_argument("--batches", type=int, default=3, help="timed collection batches per method")
    parser.add_argument("--updates", type=int, default=50, help="timed gradient steps per method")
    parser.add_argument("--e2e-batches", type=int, default=2, help="batches/rounds of the end-to-end loops")
    parser.add_argument("--num-samples", type=int, default=16, help="Best-of-N N")
    parser.add_argument("--serial-envs", type=int, default=4, help="envs of the SerialEnv collection variant")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=RESULTS / "finetune_throughput_dppo_bon.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with open("/proc/loadavg") as f:
        load_before = f.read().split()[:3]
    t0 = time.perf_counter()
    results = {
        "task": TASK,
        "policy": "DiffusionPolicy residual MLP 256x3, H=4, h=4, DDIM 8 steps, untrained",
        "torch_threads": args.threads,
        "machine": "2 CPU cores shared with other work streams (load average recorded); no GPU used",
        "load_average_before": load_before,
        "args": {k: str(v) for k, v in vars(args).items()},
        "env_only": bench_env_only(args),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name, fn in (("dppo", bench_dppo), ("best_of_n", bench_best_of_n)):
        results[name] = fn(args)
        gc.collect()
        args.out.write_text(json.dumps(results, indent=2))  # incremental
    with open("/proc/loadavg") as f:
        results["load_average_after"] = f.read().split()[:3]
    results["wall_time_s"] = round(time.perf_counter() - t0, 1)
    args.out.write_text(json.dumps(results, indent=2))
    summary = {k: {kk: vv for kk, vv in v.items() if "per_s" in kk} for k, v in results.items() if isinstance(v, dict)}
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
