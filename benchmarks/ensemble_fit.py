"""Ensemble training throughput: stacked (baddbmm) vs torch.func vmap vs a loop of K nn.Modules.

Every variant does the same step: per-member minibatch gather ``[K, B]`` from a 50k-row dataset, a
3-hidden-layer ReLU MLP (obs 39 -> width x3 -> 16), MSE, backward, one fused Adam step (the same
optimizer for every variant). The loop
variant sums the K losses and takes one backward and one Adam step over all K modules' parameters
(the most favourable loop). Variants are interleaved in rounds and the per-step time is the median
over rounds, so a load change on the (shared) machine hits all of them alike.

Peak memory: each (variant, K, width) runs 3 steps in a fresh subprocess; reported is the peak RSS
(VmHWM) minus the RSS just before the model is built (tensor allocations are invisible to
tracemalloc, so RSS is the honest measure; ru_maxrss is not, it is inherited from the parent).
``--memory-only`` re-measures memory for the rows already in the JSON.

Also times the library defaults (PosteriorEnsemble K=32, 256x3, chunk 4x4, trajectory bootstrap,
batch 256) on 50k transitions, from two short fits, extrapolated to ``fit``'s default 10k steps.

Run:  .venv/bin/python -m benchmarks.ensemble_fit [--threads 1] [--steps 50] [--rounds 10]
      (writes benchmarks/results/ensemble_fit.json)
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import torch
from torch import nn

from postbc.posterior.stacked import StackedMLP

OBS, ACT, BATCH, N_DATA = 39, 16, 256, 50_000


def make_data(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(N_DATA, OBS, generator=gen), torch.randn(N_DATA, ACT, generator=gen)


class Stacked:
    name = "stacked_bmm"

    def __init__(self, k, width):
        self.net = StackedMLP(OBS, ACT, num_members=k, hidden_sizes=(width,) * 3)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=1e-3, fused=True)

    def step(self, x, y):  # x (K, B, OBS), y (K, B, ACT)
        loss = (self.net(x) - y).square().mean((1, 2)).sum()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()


def mlp(width):
    return nn.Sequential(
        nn.Linear(OBS, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
        nn.Linear(width, width), nn.ReLU(), nn.Linear(width, ACT),
    )  # fmt: skip


class Loop:
    name = "loop"

    def __init__(self, k, width):
        self.models = nn.ModuleList(mlp(width) for _ in range(k))
        self.opt = torch.optim.Adam(self.models.parameters(), lr=1e-3, fused=True)

    def step(self, x, y):
        loss = sum((m(x[i]) - y[i]).square().mean() for i, m in enumerate(self.models))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()


class Vmap:
    name = "vmap"

    def __init__(self, k, width):
        models = [mlp(width) for _ in range(k)]
        params, buffers = torch.func.stack_module_state(models)
        self.params = {n: p.detach().requires_grad_() for n, p in params.items()}
        self.buffers = buffers
        base = copy.deepcopy(models[0]).to("meta")

        def f(p, b, x):
            return torch.func.functional_call(base, (p, b), (x,))

        self.fn = torch.vmap(f, in_dims=(0, 0, 0))
        self.opt = torch.optim.Adam(self.params.values(), lr=1e-3, fused=True)

    def step(self, x, y):
        loss = (self.fn(self.params, self.buffers, x) - y).square().mean((1, 2)).sum()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()


VARIANTS = {c.name: c for c in (Stacked, Vmap, Loop)}


def batch(obs, act, k, gen):
    idx = torch.randint(N_DATA, (k, BATCH), generator=gen)  # (K, B)
    return obs[idx], act[idx]  # (K, B, OBS), (K, B, ACT)


def proc_status_mb(field: str) -> float:
    """VmRSS (current) or VmHWM (peak) of this process in MiB. VmHWM is per address space, so unlike
    ru_maxrss it is not inherited from the (large) parent that spawned this process."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024  # kB -> MiB
    raise RuntimeError(f"no {field} in /proc/self/status")


def memory_child(variant: str, k: int, width: int, threads: int) -> None:
    """Runs in a subprocess: prints the peak-RSS increase (MiB) of building + 3 training steps."""
    torch.set_num_threads(threads)
    obs, act = make_data()
    gen = torch.Generator().manual_seed(0)
    xs = [batch(obs, act, k, gen) for _ in range(3)]
    before = proc_status_mb("VmRSS")
    model = VARIANTS[variant](k, width)
    for x, y in xs:
        model.step(x, y)
    print(json.dumps({"peak_mb": proc_status_mb("VmHWM") - before}))


def measure_memory(variant, k, width, threads) -> float:
    cmd = [sys.executable, __file__, "--memory-child", variant, str(k), str(width), "--threads", str(threads)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
    return json.loads(out)["peak_mb"]


def time_config(k, width, steps, rounds, obs, act):
    gen = torch.Generator().manual_seed(0)
    models = {name: cls(k, width) for name, cls in VARIANTS.items()}
    per_round = max(1, steps // rounds)
    xs = [batch(obs, act, k, gen) for _ in range(per_round)]
    for m in models.values():  # warm-up
        for x, y in xs[:3]:
            m.step(x, y)
    times = {name: [] for name in models}
    for _ in range(rounds):
        for name, m in models.items():
            t0 = time.perf_counter()
            for x, y in xs:
                m.step(x, y)
            times[name].append((time.perf_counter() - t0) / per_round * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def time_defaults(threads: int) -> dict:
    from tensordict import TensorDict

    from postbc.data.normalizer import Normalizer
    from postbc.posterior import PosteriorEnsemble

    gen = torch.Generator().manual_seed(0)
    n, ep_len, a_dim, horizon = N_DATA, 100, 4, 4
    demos = TensorDict(
        observation=torch.randn(n, OBS, generator=gen),
        action=torch.rand(n, a_dim, generator=gen) * 2 - 1,
        episode=torch.arange(n) // ep_len,
        batch_size=[n],
    )
    norm = Normalizer.fit(demos, action_low=-torch.ones(a_dim), action_high=torch.ones(a_dim))
    ens = PosteriorEnsemble(OBS, horizon * a_dim, normalizer=norm)  # defaults: K=32, 256x3, full
    s1, s2 = 10, 60
    t = {}
    for s in (s1, s2):
        t0 = time.perf_counter()
        ens.fit(demos, horizon=horizon, steps=s, progress=False, stopping="steps")  # times a fixed step count
        t[s] = time.perf_counter() - t0
    per_step = (t[s2] - t[s1]) / (s2 - s1)
    setup = t[s1] - s1 * per_step
    t0 = time.perf_counter()
    ens.annotate(demos, horizon=horizon)
    annotate_s = time.perf_counter() - t0
    return {
        "config": "K=32, hidden 256x3, D=16 (chunk 4x4), trajectory bootstrap over 500 episodes, batch 256",
        "measured": f"fit(steps={s1}) {t[s1]:.2f} s and fit(steps={s2}) {t[s2]:.2f} s",
        "per_step_ms": per_step * 1e3,
        "setup_s": setup,
        "extrapolated_fit_10k_steps_s": setup + 10_000 * per_step,
        "annotate_50k_rows_s": annotate_s,
        "threads": threads,
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--members", type=int, nargs="+", default=[16, 100])
    p.add_argument("--widths", type=int, nargs="+", default=[64, 128, 256, 512])
    p.add_argument("--no-memory", action="store_true")
    p.add_argument("--memory-only", action="store_true", help="(re)measure peak memory for the rows in --out")
    p.add_argument("--no-defaults", action="store_true", help="skip timing the library defaults on 50k rows")
    p.add_argument("--out", default="benchmarks/results/ensemble_fit.json")
    p.add_argument("--memory-child", nargs=3, metavar=("VARIANT", "K", "WIDTH"))
    args = p.parse_args()
    if args.memory_child:
        v, k, w = args.memory_child
        memory_child(v, int(k), int(w), args.threads)
        return
    if args.memory_only:
        with open(args.out) as f:
            saved = json.load(f)
        run = saved["runs"][f"threads={args.threads}"]
        for row in run["rows"]:
            for n in VARIANTS:
                row[f"{n}_peak_mb"] = measure_memory(n, row["K"], row["width"], args.threads)
            print(json.dumps(row), flush=True)
        run["memory"] = "peak RSS (VmHWM) minus RSS before building the model, fresh subprocess, 3 steps"
        with open(args.out, "w") as f:
            json.dump(saved, f, indent=2)
        return
    torch.set_num_threads(args.threads)
    obs, act = make_data()
    load_before = os.getloadavg()
    rows = []
    for k in args.members:
        for width in args.widths:
            ms = time_config(k, width, args.steps, args.rounds, obs, act)
            row = {"K": k, "width": width, **{f"{n}_ms_per_step": v for n, v in ms.items()}}
            row["speedup_stacked_vs_loop"] = ms["loop"] / ms["stacked_bmm"]
            row["speedup_vmap_vs_loop"] = ms["loop"] / ms["vmap"]
            if not args.no_memory:
                for n in VARIANTS:
                    row[f"{n}_peak_mb"] = measure_memory(n, k, width, args.threads)
            rows.append(row)
            print(json.dumps(row), flush=True)
    defaults = None if args.no_defaults else time_defaults(args.threads)
    print(json.dumps(defaults), flush=True)
    result = {
        "benchmark": "ensemble_fit",
        "command": " ".join(["python -m benchmarks.ensemble_fit", *sys.argv[1:]]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, shared with other jobs",
        "loadavg_before_after": [load_before, os.getloadavg()],
        "torch": torch.__version__,
        "threads": args.threads,
        "batch": BATCH,
        "obs_dim": OBS,
        "action_dim": ACT,
        "hidden_layers": 3,
        "timed_steps": args.steps,
        "rounds": args.rounds,
        "rows": rows,
        "defaults_fit_50k": defaults,
    }
    # one file, one entry per thread count: re-running with --threads 2 adds to the threads=1 results
    runs = {}
    if os.path.exists(args.out):
        with open(args.out) as f:
            old = json.load(f)
        runs = old.get("runs", {f"threads={old.get('threads')}": old})
    runs[f"threads={args.threads}"] = result
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"benchmark": "ensemble_fit", "runs": runs}, f, indent=2)


if __name__ == "__main__":
    main()
