"""Added time of PosteriorNoise per pretraining step: rb.sample() + one DiffusionPolicy/DiffusionLoss step.

Setup: 5k demo rows (obs 39, A = 4), chunk H = 4 (D = 16), batch 256, full covariance: per-row
Cholesky factors ``[N, 16, 16]`` (as written by ``PosteriorEnsemble.annotate``), or K = 16 member
deviations ``[N, 16, 16]`` (the K <= D form), in the lead's ``demo_buffer``. The step is
``postbc.modules.DiffusionPolicy`` (default 256 x 3 denoiser) + ``postbc.losses.DiffusionLoss`` + Adam
(falls back to an MLP 256x3 regression step if those are not importable; the JSON says which).

Variants are interleaved in rounds (BC, PostBC-chol, PostBC-deviations, sigma-BC, repeated) and the
per-step time is the median over rounds. Also reported: ``rb.sample()`` alone, with and without the
transform, which isolates the transform's own cost from the (noisy, shared-machine) training step.

Run:  .venv/bin/python -m benchmarks.noise_overhead [--threads 1] [--rounds 15] [--steps 20]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import torch
from tensordict import TensorDict

from postbc.data.buffers import demo_buffer
from postbc.data.normalizer import Normalizer
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise

N, OBS, A, H, BATCH = 5000, 39, 4, 4, 256
D = H * A


def make_demos(seed=0):
    gen = torch.Generator().manual_seed(seed)
    demos = TensorDict(
        observation=torch.randn(N, OBS, generator=gen),
        action=torch.rand(N, A, generator=gen) * 2 - 1,
        episode=torch.arange(N) // 100,
        batch_size=[N],
    )
    chol = torch.randn(N, D, D, generator=gen).tril() * 0.05  # (N, D, D) lower-triangular factors
    dev = torch.randn(N, D, D, generator=gen) * 0.05  # (N, K=16, D) member deviations
    return demos, chol, dev


def make_step(norm, key):
    try:
        from postbc.losses import DiffusionLoss
        from postbc.modules import DiffusionPolicy

        policy = DiffusionPolicy(OBS, A, horizon=H, normalizer=norm)
        loss = DiffusionLoss(policy)
        loss.set_keys(action=key)
        opt = torch.optim.Adam(policy.parameters(), lr=1e-4)

        def step(batch):
            out = loss(batch)
            opt.zero_grad(set_to_none=True)
            out["loss_diffusion"].backward()
            opt.step()

        return step, "postbc.modules.DiffusionPolicy (DenoisingMLP 256x3) + postbc.losses.DiffusionLoss + Adam"
    except ImportError:
        net = torch.nn.Sequential(
            torch.nn.Linear(OBS, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
            torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, D),
        )  # fmt: skip
        opt = torch.optim.Adam(net.parameters(), lr=1e-4)

        def step(batch):
            pred = net(batch["observation"])
            loss = (pred - batch[key].flatten(-2)).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        return step, "fallback: MLP 256x3 regression step + Adam"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", default="benchmarks/results/noise_overhead.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    demos, chol, dev = make_demos()
    norm = Normalizer.fit(demos, action_low=-torch.ones(A), action_high=torch.ones(A))
    buffers = {
        "bc": (demo_buffer(demos, batch_size=BATCH, horizon=H, seed=0), "action"),
        "postbc_chol": (
            demo_buffer(demos.clone().set("action_chol", chol), batch_size=BATCH, horizon=H, seed=0,
                        transform=PosteriorNoise(1.0, normalizer=norm, seed=0)),
            "action_target",
        ),
        "postbc_deviations": (
            demo_buffer(demos.clone().set("action_deviations", dev), batch_size=BATCH, horizon=H, seed=0,
                        transform=PosteriorNoise(1.0, normalizer=norm, seed=0)),
            "action_target",
        ),
        "sigma_bc": (
            demo_buffer(demos, batch_size=BATCH, horizon=H, seed=0,
                        transform=IsotropicNoise(0.1, normalizer=norm, seed=0)),
            "action_target",
        ),
    }  # fmt: skip
    steps, what = {}, None
    for name, (_rb, key) in buffers.items():
        steps[name], what = make_step(norm, key)
    # warm-up
    for name, (rb, _) in buffers.items():
        for _ in range(5):
            steps[name](rb.sample())
    step_ms = {n: [] for n in buffers}
    sample_ms = {n: [] for n in buffers}
    load_before = os.getloadavg()
    for _ in range(args.rounds):
        for name, (rb, _) in buffers.items():
            t0 = time.perf_counter()
            for _ in range(args.steps):
                rb.sample()
            sample_ms[name].append((time.perf_counter() - t0) / args.steps * 1e3)
            t0 = time.perf_counter()
            for _ in range(args.steps):
                steps[name](rb.sample())
            step_ms[name].append((time.perf_counter() - t0) / args.steps * 1e3)
    med_step = {n: statistics.median(v) for n, v in step_ms.items()}
    med_sample = {n: statistics.median(v) for n, v in sample_ms.items()}
    base_step, base_sample = med_step["bc"], med_sample["bc"]
    rows = []
    for n in buffers:
        rows.append(
            {
                "variant": n,
                "sample_plus_step_ms_median": med_step[n],
                "added_vs_bc_percent": 100 * (med_step[n] - base_step) / base_step,
                "sample_only_ms_median": med_sample[n],
                "transform_ms_per_sample": med_sample[n] - base_sample,
                "transform_share_of_step_percent": 100 * (med_sample[n] - base_sample) / base_step,
                "step_ms_min_max": [min(step_ms[n]), max(step_ms[n])],
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    result = {
        "benchmark": "noise_overhead",
        "command": " ".join(["python -m benchmarks.noise_overhead", *sys.argv[1:]]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, shared with other jobs",
        "loadavg_before_after": [load_before, os.getloadavg()],
        "torch": torch.__version__,
        "threads": args.threads,
        "training_step": what,
        "batch": BATCH,
        "chunk": [H, A],
        "rows_in_buffer": N,
        "rounds": args.rounds,
        "steps_per_round": args.steps,
        "rows": rows,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
