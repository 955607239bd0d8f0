"""Where a DSRL env step's wall time goes: the loop against its parts, measured side by side in one run.

Builds the recipe's DSRL-SAC pieces (``--method na``: DSRL-NA's) on Meta-World push-v3 (a DDIM-8
residual-MLP diffusion policy 256 x 3, H = h = 4; LayerNorm-Tanh actor and critics ``--hidden`` x 3,
batch 256) and times, in this order and in one process:

* ``update``: one ``DSRLUpdater.update`` (TorchRL ``SACLoss`` forward + backward + Adam + Polyak) on a
  filled replay buffer;
* ``decode``: one ``NoiseToAction`` decode (DDIM-8 of the frozen policy, batch 1);
* ``env_step``: one base Meta-World step (sparse reward, step counter), random actions;
* ``loop``: :func:`~postbc.train.finetune_dsrl.finetune_dsrl` for ``--decisions`` decisions after its
  warm-up, i.e. what the benchmark runs cost per env step.

It prints ``wall per env step / (UTD x update + env step + decode / h)``; 1 means the loop adds
nothing to its parts. The policy is untrained (timings do not depend on its weights). With ``--compile``
it also times the same update (loss, backward, Adam) under ``torch.compile``, between two eager timings.

Run::

    .venv/bin/python -m benchmarks.dsrl_loop_overhead --out benchmarks/results/dsrl_loop_overhead.json
    .venv/bin/python -m benchmarks.dsrl_loop_overhead --method na --utd 0.1 \
        --out benchmarks/results/dsrl_loop_overhead_na.json
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import torch

from postbc import pipeline
from postbc.data import Normalizer
from postbc.losses.dsrl import make_dsrl_na, make_dsrl_sac
from postbc.modules.diffusion import DiffusionPolicy
from postbc.train import FinetuneSchedule
from postbc.train.dsrl_replay import make_replay_buffer
from postbc.train.dsrl_updater import DSRLUpdater
from postbc.train.finetune_dsrl import finetune_dsrl
from postbc.transforms.noise_to_action import NoiseToAction
from studies.sample_efficiency import config

ROOT = Path(__file__).resolve().parent.parent


def per_call(fn, n: int) -> float:
    """Seconds per call of ``fn`` over ``n`` calls (after 3 untimed ones)."""
    for _ in range(3):
        fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def sac_step(updater: DSRLUpdater, batch):
    """``DSRLUpdater.update`` without gradient clipping and statistics: loss, backward, Adam (compilable)."""
    out = updater.loss(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    for opt in updater.optimizers.values():
        opt.zero_grad(set_to_none=True)
    total.backward()
    for opt in updater.optimizers.values():
        opt.step()
    return out.detach()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=("sac", "na"), default="sac", help="DSRL-SAC or DSRL-NA")
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--decisions", type=int, default=300)
    parser.add_argument("--utd", type=float, default=0.25, help="updates per env step")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--compile", action="store_true",
                        help="also time the same update under torch.compile (loss, backward and Adam in one graph)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = config("push-v3", ["finetune.method=dsrl"])
    h = int(cfg.policy.action_steps)
    base = pipeline.make_base_env(cfg, "finetune", 0)
    obs_dim, act_dim = base.observation_spec["observation"].shape[-1], base.action_spec.shape[-1]
    normalizer = Normalizer(-torch.ones(obs_dim), torch.ones(obs_dim), base.action_spec.space.low,
                            base.action_spec.space.high)  # fmt: skip
    policy = pipeline.make_policy(cfg, obs_dim, act_dim, normalizer).eval()
    assert isinstance(policy, DiffusionPolicy)

    def noise_env(split, seed):
        env = pipeline.make_chunk_env(cfg, split, seed)
        env.append_transform(NoiseToAction(policy, noise_bound=1.5, action_steps=h))
        return env

    env = noise_env("finetune", 0)
    build = make_dsrl_sac if args.method == "sac" else make_dsrl_na
    parts = build(env, hidden=args.hidden, num_layers=3, gamma=float(cfg.env.gamma))  # (actor, critics..., loss)
    actor, loss = parts[0], parts[-1]
    updater = DSRLUpdater(loss)
    buffer = make_replay_buffer(10_000, 256)
    with torch.no_grad():
        buffer.extend(env.rollout(600, actor, break_when_any_done=False).reshape(-1))
    update_s = per_call(lambda: updater.update(buffer.sample()), 40)
    compiled = {}
    if args.compile:
        step = torch.compile(functools.partial(sac_step, updater))
        t = time.perf_counter()
        step(buffer.sample())
        compiled["compile_s"] = time.perf_counter() - t
        compiled_s = per_call(lambda: (step(buffer.sample()), updater.target_updater.step()), 40)
        eager_again_s = per_call(lambda: updater.update(buffer.sample()), 40)
        compiled.update(update_compiled_ms=1e3 * compiled_s, update_eager_again_ms=1e3 * eager_again_s,
                        compiled_speedup=0.5 * (update_s + eager_again_s) / compiled_s)  # fmt: skip

    n2a = env.transform[-1]
    obs, w = torch.randn(1, obs_dim), torch.randn(1, n2a.noise_dim)
    decode_s = per_call(lambda: n2a.decode(obs, w), 100)

    td = base.reset()

    def step():
        nonlocal td
        td["action"] = base.action_spec.rand()
        td = base.step_and_maybe_reset(td)[1]

    env_step_s = per_call(step, 400)

    warmup = 200
    loop_env = noise_env("finetune", 1)
    parts = build(loop_env, hidden=args.hidden, num_layers=3, gamma=float(cfg.env.gamma))
    actor, loss = parts[0], parts[-1]
    t = time.perf_counter()
    schedule = FinetuneSchedule(total_steps=warmup + args.decisions * h, progress=False)
    out = finetune_dsrl(loop_env, None, actor, loss, schedule, warmup_steps=warmup, utd_ratio=args.utd, batch_size=256,
                        frames_per_batch=1)  # fmt: skip
    loop_s = time.perf_counter() - t
    parts_per_env_step = args.utd * update_s + env_step_s + decode_s / h
    # the loop's wall per env step, the warm-up's updates (paid at its end) included in the UTD term
    loop_per_env_step = loop_s / out["env_steps"]
    res = {
        "method": args.method, "hidden": args.hidden, "utd_per_env_step": args.utd, "action_steps": h,
        "update_ms": 1e3 * update_s, "decode_ms": 1e3 * decode_s, "env_step_ms": 1e3 * env_step_s,
        "loop_ms_per_env_step": 1e3 * loop_per_env_step, "parts_ms_per_env_step": 1e3 * parts_per_env_step,
        "overhead_ratio": loop_per_env_step / parts_per_env_step,
        "loop_env_steps": out["env_steps"], "loop_grad_steps": out["updates"], **compiled,
    }  # fmt: skip
    for k, v in res.items():
        print(f"{k:24s} {v:.3f}" if isinstance(v, float) else f"{k:24s} {v}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
