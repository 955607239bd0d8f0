"""Cost of one DSRL-NA update on one CPU thread: the old code path against the fast one, at robosuite-Lift shapes.

Setting (the recipe's DSRL-NA runs on Lift, ``recipes/configs/metaworld.yaml`` with
``env.task=robosuite/lift``): observation 19 (Lift's low-dimensional state) for the frozen policy and
19 + 1 (normalized, plus the elapsed share of the episode: ``time_limit: terminal``) for the actor and
the critics, action 7, chunk ``H = 4`` of which ``h = 4`` execute, a DiffusionPolicy 256 x 3 residual
blocks with DDIM-8, actor and critics 256 x 3 (LayerNorm + Tanh), two ``Q^A`` heads, batch 256. The
networks are untrained (the cost does not depend on their weights); every variant starts from the same
weights. One update is :meth:`DSRLUpdater.update` on a replay-buffer sample (loss, backward, three Adam
steps, the Polyak step). The variants, timed in interleaved rounds in one process:

* ``before``: the old code path (``nn.Mish`` / ``nn.Linear`` in the policy, ``nn.Tanh`` / ``nn.Linear``
  in the critics, ``DSRLNALoss(fused=False)``: ``vmap`` over the ``Q^A`` heads, TensorDicts per call);
* ``+mish``: :class:`~postbc.modules.backbones.Mish` in the policy, the rest as before;
* ``+tanh+fused``: also :class:`~postbc.modules.backbones.Tanh` in the critics and the fused loss path;
* ``after``: also :class:`~postbc.modules.backbones.Linear` everywhere (oneDNN's GEMM): the default now,
  the same mathematics (values and gradients within float rounding; checked in the run);
* ``after+cache``: ``distill_cache=True``, the distillation pairs decoded once per row when it enters the
  buffer. Not the same estimator (one fixed noise per stored state instead of a fresh one per update),
  so it is off by default; its per-row decode at insertion is timed and amortized per update
  (``--decisions-per-update``, 1 / (UTD x h) = 0.83 at the Lift runs' UTD 0.3 per env step).

The GEMM rate of this machine is measured in the same rounds: a 256 x 256 x 256 ``torch.matmul`` loop
(MKL, what ``nn.Linear`` runs) and the same product through oneDNN. Each variant's matmul FLOPs are
counted by a dispatch mode over one update (``mm``/``addmm``/``bmm``/``baddbmm`` and oneDNN's linear,
forward and backward), and its wall is set against ``FLOPs / rate``. An op profile of ``before``,
``after`` and ``after+cache`` says where the time goes. ``--compile`` also times ``torch.compile`` of the
512-row decode against the eager one.

Run (about 2 minutes)::

    .venv/bin/python -m benchmarks.na_update_cost --rounds 11 --compile

Writes ``benchmarks/results/na_update_cost.json``. Measured here (2 shared cores, load average 5.8-5.9
from other work, one torch thread; CPU time of the thread, medians of 11 rounds of 5 updates; GEMM
256^3: MKL 89 GFLOP/s, oneDNN 174 GFLOP/s):

| variant | CPU ms / update | speed-up | GFLOP (matmul) | CPU / (FLOP at MKL) | CPU / (FLOP at oneDNN) |
|---|---|---|---|---|---|
| before | 107.6 | 1.00 | 4.91 | 1.94 | 3.82 |
| +mish | 103.9 | 1.04 | 4.91 | 1.87 | 3.69 |
| +tanh+fused | 92.9 | 1.16 | 4.84 | 1.70 | 3.35 |
| after (same mathematics) | 68.3 | 1.58 | 4.84 | 1.25 | 2.46 |
| after+cache (+1.8 ms insertion) | 50.3 + 1.8 | 2.07 | 3.11 | 1.48 | 2.92 |

(Other runs under the same load: ``after`` 1.64-1.69x, ``after+cache`` 2.08-2.18x.) The 512-row decode
went from 61.7 to 34.9 ms. Before vs after on one batch with the same seed: loss outputs within 4e-6,
gradients within 1e-5 (relative). The 3x is out of reach with the same mathematics: ``after`` spends
half its op time in oneDNN's GEMMs (at ~80% of the 256^3 rate), the rest in the elementwise tail
(Mish's passes, LayerNorm, the residual adds, the DDIM step, TanhNormal's log-probability, Adam) and
dispatch; its matmul FLOPs alone take 27.7 ms at oneDNN's rate (3.9x under ``before``). ``torch.compile``
of the 512-row decode: 9-55 s of warm-up for 46 ms against the eager 38 ms (does not pay).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from postbc.losses.dsrl_na import DSRLNALoss
from postbc.modules import backbones
from postbc.modules.backbones import DenoisingMLP, Linear, Mish, Tanh
from postbc.modules.diffusion import DiffusionPolicy
from postbc.modules.mlp import MLP
from postbc.train.dsrl_replay import make_replay_buffer
from postbc.train.dsrl_updater import DSRLUpdater
from postbc.transforms.noise_to_action import decode_executed

RESULTS = os.path.join(os.path.dirname(__file__), "results", "na_update_cost.json")
CONFIG = os.path.join(os.path.dirname(__file__), os.pardir, "recipes", "configs", "metaworld.yaml")
LIFT_OBS_DIM, LIFT_ACTION_DIM = 19, 7  # robomimic Lift's low-dimensional observation and its OSC action
NET_KEY = "observation_timed"  # what the actor and the critics read: normalized observation + elapsed share

# name -> (policy activation, policy linear, critic activation, critic linear, fused loss, distill cache)
VARIANTS = {
    "before": (nn.Mish, nn.Linear, nn.Tanh, nn.Linear, False, False),
    "+mish": (Mish, nn.Linear, nn.Tanh, nn.Linear, False, False),
    "+tanh+fused": (Mish, nn.Linear, Tanh, nn.Linear, True, False),
    "after": (Mish, Linear, Tanh, Linear, True, False),
    "after+cache": (Mish, Linear, Tanh, Linear, True, True),
}


def lift_shapes() -> dict:
    """The recipe's policy and DSRL settings (its YAML) with Lift's dimensions."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(CONFIG)
    p, d = cfg.policy, cfg.finetune.dsrl
    return {
        "obs_dim": LIFT_OBS_DIM, "net_obs_dim": LIFT_OBS_DIM + int(d.time_limit == "terminal"),
        "action_dim": LIFT_ACTION_DIM, "horizon": int(p.horizon), "action_steps": int(p.action_steps),
        "width": int(p.width), "num_blocks": int(p.num_blocks), "num_inference_steps": int(p.num_inference_steps),
        "hidden": int(d.hidden), "num_layers": int(d.num_layers), "batch_size": int(cfg.replay_buffer.batch_size),
        "noise_bound": float(d.noise_bound), "gamma": float(cfg.env.gamma),
    }  # fmt: skip


def build(variant: str, s: dict) -> DSRLNALoss:
    """The DSRL-NA loss of one variant (networks as :func:`postbc.losses.dsrl.make_dsrl_na` builds them)."""
    p_act, p_lin, c_act, c_lin, fused, cache = VARIANTS[variant]
    torch.manual_seed(0)
    noise_dim, exec_dim = s["horizon"] * s["action_dim"], s["action_steps"] * s["action_dim"]
    backbone = DenoisingMLP(noise_dim, s["obs_dim"], width=s["width"], num_blocks=s["num_blocks"], activation=p_act,
                            linear=p_lin)  # fmt: skip
    policy = DiffusionPolicy(s["obs_dim"], s["action_dim"], horizon=s["horizon"], backbone=backbone,
                             num_inference_steps=s["num_inference_steps"])  # fmt: skip
    mlp = dict(hidden=s["hidden"], num_layers=s["num_layers"], activation=c_act, linear=c_lin)
    body = MLP(s["net_obs_dim"], 2 * noise_dim, **mlp)
    with torch.no_grad():  # make_noise_actor's start: loc = 0
        body.net[-1].weight[:noise_dim].zero_()
        body.net[-1].bias[:noise_dim].zero_()
    net = nn.Sequential(body, NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4))
    b = s["noise_bound"]
    actor = ProbabilisticActor(TensorDictModule(net, [NET_KEY], ["loc", "scale"]), in_keys=["loc", "scale"],
                               out_keys=["action"], distribution_class=TanhNormal,
                               distribution_kwargs={"low": -b, "high": b}, return_log_prob=True)  # fmt: skip
    qa = ValueOperator(MLP(s["net_obs_dim"] + exec_dim, 1, **mlp), in_keys=[NET_KEY, "executed_chunk"],
                       out_keys=["state_action_value"])  # fmt: skip
    qw = ValueOperator(MLP(s["net_obs_dim"] + noise_dim, 1, **mlp), in_keys=[NET_KEY, "action"],
                       out_keys=["state_action_value"])  # fmt: skip
    loss = DSRLNALoss(actor, qa, qw, policy, action_steps=s["action_steps"], noise_bound=b, gamma=s["gamma"],
                      alpha_init=0.005, fused=fused, distill_cache=cache)  # fmt: skip
    loss.set_keys(observation=NET_KEY)
    return loss


def transitions(n: int, s: dict, seed: int = 1) -> TensorDict:
    """``n`` chunk transitions with the Lift layout (random values: the cost does not depend on them)."""
    g = torch.Generator().manual_seed(seed)
    noise_dim, exec_dim = s["horizon"] * s["action_dim"], s["action_steps"] * s["action_dim"]

    def obs():
        return {"observation": torch.randn(n, s["obs_dim"], generator=g),
                NET_KEY: torch.rand(n, s["net_obs_dim"], generator=g) * 2 - 1}  # fmt: skip

    return TensorDict(
        {**obs(), "action": (torch.randn(n, noise_dim, generator=g)).clamp(-s["noise_bound"], s["noise_bound"]),
         "next": {**obs(), "executed_chunk": torch.rand(n, exec_dim, generator=g) * 2 - 1,
                  "reward": -torch.ones(n, 1), "terminated": torch.rand(n, 1, generator=g) < 0.01,
                  "executed_steps": torch.full((n, 1), s["action_steps"])}},
        batch_size=[n],
    )  # fmt: skip


class GemmFlops(TorchDispatchMode):
    """Counts the matmul FLOPs (``2 M N K``) of everything run under it, forward and backward."""

    def __init__(self) -> None:
        super().__init__()
        self.flops: dict[str, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        name, aten = str(func.overloadpacket), torch.ops.aten
        packet, count = func.overloadpacket, None
        if packet is aten.mm:
            count = 2 * args[0].shape[0] * args[0].shape[1] * args[1].shape[1]
        elif packet is aten.addmm:
            count = 2 * args[1].shape[0] * args[1].shape[1] * args[2].shape[1]
        elif packet is aten.bmm:
            count = 2 * args[0].shape[0] * args[0].shape[1] * args[0].shape[2] * args[1].shape[2]
        elif packet is aten.baddbmm:
            count = 2 * args[1].shape[0] * args[1].shape[1] * args[1].shape[2] * args[2].shape[2]
        elif "linear_pointwise" in name:
            x, w = args[0], args[1]
            count = 2 * x.numel() * w.shape[0]
        if count is not None:
            self.flops[name] = self.flops.get(name, 0) + int(count)
        return out


def per_call_ms(fn, n: int, clock=time.thread_time) -> float:
    """Milliseconds per call of ``fn`` over ``n`` calls: CPU time of this thread (default) or ``time.perf_counter``.

    CPU time, because the machine is shared: a process waiting for a core adds to its wall time, not to
    the work an update costs (one torch thread: every kernel runs on this thread).
    """
    t = clock()
    for _ in range(n):
        fn()
    return 1e3 * (clock() - t) / n


def gemm_rates(n: int = 200) -> dict:
    """GFLOP/s of a 256 x 256 x 256 product: ``torch.matmul`` (MKL) and :func:`~postbc.modules.backbones.linear`."""
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    flops = 2 * 256**3
    with torch.no_grad():
        for _ in range(10):
            a @ b, backbones.linear(a, b)
        mkl = per_call_ms(lambda: a @ b, n)
        onednn = per_call_ms(lambda: backbones.linear(a, b), n)
    return {"matmul_mkl": flops / mkl / 1e6, "onednn": flops / onednn / 1e6}


def op_profile(updater, buffer, n: int, top: int = 14) -> list[dict]:
    """The ops with the most self CPU time over ``n`` updates: ``[{op, ms_per_update, calls_per_update}]``."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(n):
            updater.update(buffer.sample())
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows)
    out = [{"op": e.key, "ms_per_update": e.self_cpu_time_total / 1e3 / n, "share": e.self_cpu_time_total / total,
            "calls_per_update": e.count / n} for e in rows[:top]]  # fmt: skip
    return out


def same_mathematics(before: DSRLNALoss, after: DSRLNALoss, batch: TensorDict) -> dict:
    """Largest differences of the loss outputs, and of the gradients relative to each one's max, of two paths."""
    outs, grads = [], []
    for loss in (before, after):
        torch.manual_seed(5)
        loss.zero_grad(set_to_none=True)
        out = loss(batch.clone())
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        outs.append(out)
        grads.append({n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None})
        loss.zero_grad(set_to_none=True)
    rel = {n: float((grads[0][n] - grads[1][n]).abs().max() / grads[0][n].abs().max().clamp_min(1e-12))
           for n in grads[0]}  # fmt: skip
    return {
        "outputs_abs": {k: abs(float(outs[0][k].detach()) - float(outs[1][k].detach())) for k in outs[0].keys()},
        "grads_max_rel": max(rel.values()),
        "same_grad_set": set(grads[0]) == set(grads[1]),
    }


def compile_decode(policy, s: dict, rows: int, rounds: int) -> dict:
    """``torch.compile`` of the ``rows``-row decode against the eager one (warm-up seconds, ms per call)."""
    obs, noise = torch.randn(rows, s["obs_dim"]), torch.randn(rows, s["horizon"] * s["action_dim"])

    def decode(o, w):
        return decode_executed(policy, o, w, s["action_steps"])

    compiled = torch.compile(decode, dynamic=False)
    t = time.perf_counter()
    with torch.no_grad():
        compiled(obs, noise)
    warm = time.perf_counter() - t
    eager_ms, compiled_ms = [], []
    with torch.no_grad():
        for _ in range(rounds):
            eager_ms.append(per_call_ms(lambda: decode(obs, noise), 5))
            compiled_ms.append(per_call_ms(lambda: compiled(obs, noise), 5))
    return {"rows": rows, "warmup_s": warm, "eager_ms": statistics.median(eager_ms),
            "compiled_ms": statistics.median(compiled_ms)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved timing rounds (median over them)")
    parser.add_argument("--updates", type=int, default=5, help="updates per variant per round")
    parser.add_argument("--rows", type=int, default=4096, help="transitions in each replay buffer")
    parser.add_argument("--decisions-per-update", type=float, default=1 / (0.3 * 4),
                        help="rows entering the buffer per update (1 / (UTD x h)); prices the cache's insertion")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of the 512-row decode")
    parser.add_argument("--out", default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_start = os.getloadavg()  # the machine is shared: CPU time is the measure, the load says how shared
    s = lift_shapes()

    losses = {name: build(name, s) for name in VARIANTS}
    reference = losses["after"].state_dict()
    policy_state = losses["after"].policy.state_dict()
    for loss in losses.values():  # the same weights everywhere (the layer classes keep the parameter names)
        loss.load_state_dict(reference)
        loss.policy.load_state_dict(policy_state)
    data = transitions(args.rows, s)
    # the same mathematics: before and after on one batch, the same weights and seed (before any update)
    check = same_mathematics(losses["before"], losses["after"], data[: s["batch_size"]])
    buffers, updaters = {}, {}
    for name, loss in losses.items():
        rows = data.clone()
        if loss.distill_cache:
            loss.distill_pairs(rows, generator=torch.Generator().manual_seed(2))
        buffers[name] = make_replay_buffer(args.rows, s["batch_size"], seed=0)
        buffers[name].extend(rows)
        updaters[name] = DSRLUpdater(loss, alpha_lr=3e-3, tau=0.01)
        for _ in range(2):  # warm-up (allocator, oneDNN primitive caches)
            updaters[name].update(buffers[name].sample())

    # the cache's price: the decode of one row as it enters the buffer (frames_per_batch = 1)
    one = data[:1].clone()
    insert_ms = statistics.median(
        per_call_ms(lambda: losses["after+cache"].distill_pairs(one.clone()), 20) for _ in range(3)
    )

    times = {name: [] for name in VARIANTS}
    walls = {name: [] for name in VARIANTS}
    rates = {"matmul_mkl": [], "onednn": []}
    for _ in range(args.rounds):
        for key, value in gemm_rates().items():
            rates[key].append(value)
        for name in VARIANTS:
            u, rb = updaters[name], buffers[name]
            wall, cpu = time.perf_counter(), time.thread_time()
            for _ in range(args.updates):
                u.update(rb.sample())
            times[name].append(1e3 * (time.thread_time() - cpu) / args.updates)
            walls[name].append(1e3 * (time.perf_counter() - wall) / args.updates)
    rate = {k: statistics.median(v) for k, v in rates.items()}

    flops = {}
    for name in VARIANTS:
        with GemmFlops() as counter:
            updaters[name].update(buffers[name].sample())
        flops[name] = counter.flops

    obs, noise = data["observation"][:256].repeat(2, 1), data["action"][:256].repeat(2, 1)  # (512, D), (512, H*A)
    decode_ms = {}
    for name in ("before", "after"):
        policy = losses[name].policy
        decode_ms[name] = statistics.median(
            per_call_ms(lambda p=policy: decode_executed(p, obs, noise, s["action_steps"]), 3) for _ in range(3)
        )

    base = statistics.median(times["before"])
    results = {}
    for name in VARIANTS:
        ms = statistics.median(times[name])
        total = sum(flops[name].values())
        extra = insert_ms * args.decisions_per_update if losses[name].distill_cache else 0.0
        results[name] = {
            "ms_per_update": ms, "ms_per_update_min": min(times[name]), "ms_rounds": times[name],
            "wall_ms_per_update": statistics.median(walls[name]), "wall_ms_rounds": walls[name],
            "insert_ms_per_update": extra, "ms_per_update_with_insert": ms + extra,
            "speedup_vs_before": base / (ms + extra),
            "gflop_per_update": total / 1e9, "gflop_by_op": {k: v / 1e9 for k, v in flops[name].items()},
            "gemm_bound_ms_mkl": total / rate["matmul_mkl"] / 1e6, "gemm_bound_ms_onednn": total / rate["onednn"] / 1e6,
        }  # fmt: skip
        # CPU time per update over the time its matmul FLOPs take at each GEMM rate (1: GEMM-bound)
        results[name]["cpu_over_gemm_bound_mkl"] = (ms + extra) / results[name]["gemm_bound_ms_mkl"]
        results[name]["cpu_over_gemm_bound_onednn"] = (ms + extra) / results[name]["gemm_bound_ms_onednn"]

    print(f"one thread, {platform.processor() or platform.machine()}; GEMM 256^3: MKL {rate['matmul_mkl']:.0f} "
          f"GFLOP/s, oneDNN {rate['onednn']:.0f} GFLOP/s (medians of {args.rounds} rounds)")  # fmt: skip
    print("CPU ms per update (this thread's CPU time; median, min over rounds), the cache's insertion per update,")
    print("the speed-up over before, the matmul GFLOP of one update and CPU time / (GFLOP at each GEMM rate):")
    print(f"{'variant':<13} {'CPU ms':>7} {'min':>6} {'wall ms':>7} {'+insert':>7} {'speedup':>7} {'GFLOP':>6} "
          f"{'t/(FLOP@MKL)':>12} {'t/(FLOP@oneDNN)':>15}")  # fmt: skip
    for name, r in results.items():
        print(f"{name:<13} {r['ms_per_update']:7.1f} {r['ms_per_update_min']:6.1f} {r['wall_ms_per_update']:7.1f} "
              f"{r['insert_ms_per_update']:7.2f} {r['speedup_vs_before']:7.2f} {r['gflop_per_update']:6.2f} "
              f"{r['cpu_over_gemm_bound_mkl']:12.2f} {r['cpu_over_gemm_bound_onednn']:15.2f}")  # fmt: skip
    print(f"512-row decode: before {decode_ms['before']:.1f} ms, after {decode_ms['after']:.1f} ms; "
          f"one row into the cache: {insert_ms:.2f} ms")  # fmt: skip

    print(f"same mathematics (before vs after, one batch, same seed): outputs within "
          f"{max(check['outputs_abs'].values()):.2e}, gradients within {check['grads_max_rel']:.2e} (relative)")
    profiles = {name: op_profile(updaters[name], buffers[name], 3) for name in ("before", "after", "after+cache")}
    for name, rows in profiles.items():
        print(f"{name}: " + ", ".join(f"{r['op']} {r['ms_per_update']:.1f} ms" for r in rows[:6]))
    out = {
        "shapes": s, "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
        "load_average": {"start": load_start, "end": os.getloadavg()},
        "torch": torch.__version__, "rounds": args.rounds, "updates_per_round": args.updates,
        "decisions_per_update": args.decisions_per_update, "gemm_gflops": rate, "gemm_gflops_rounds": rates,
        "insert_ms_per_row": insert_ms, "decode_512_ms": decode_ms, "variants": results,
        "same_mathematics": check, "op_profile": profiles,
    }  # fmt: skip
    if args.compile:
        out["compile"] = compile_decode(losses["after"].policy, s, 512, 3)
        c = out["compile"]
        print(f"torch.compile, 512-row decode: warm-up {c['warmup_s']:.0f} s, {c['compiled_ms']:.1f} ms "
              f"against eager {c['eager_ms']:.1f} ms")  # fmt: skip
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
