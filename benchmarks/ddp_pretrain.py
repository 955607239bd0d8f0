"""Data-parallel pretraining and the sharded ensemble against one process (run by torchrun; checked by the tests).

Every rank builds the same bandit demos (:func:`postbc.examples.bandit_demos`), fits the
posterior ensemble with its members split across the ranks (:func:`~postbc.distributed.fit_ensemble_sharded`)
and pretrains a diffusion policy on the posterior-noised targets with ``pretrain(..., data_parallel=True)``:
each rank takes ``B / W`` rows of every batch. Rank 0 writes ``<out>/world<W>.pt`` (the ensemble's
Cov(s) at the demo states, the policy's raw and EMA weights, the wall times). ``--world 1`` runs the same
thing in one process without DDP (the reference).

Run (2 gloo processes, then the reference and the comparison)::

    .venv/bin/python -m torch.distributed.run --standalone --nproc_per_node 2 -m benchmarks.ddp_pretrain --out runs/ddp
    .venv/bin/python -m benchmarks.ddp_pretrain --out runs/ddp --world 1 --compare runs/ddp/world2.pt
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from postbc.distributed.ddp import fit_ensemble_sharded, init_from_env
from postbc.examples import bandit_demos
from postbc.losses import DiffusionLoss
from postbc.modules import DiffusionPolicy
from postbc.posterior import PosteriorEnsemble
from postbc.train import pretrain
from postbc.transforms import PosteriorNoise


def run(out: Path, *, steps: int = 50, batch_size: int = 64, members: int = 8, demos: int = 64, seed: int = 0,
        width: int = 64) -> dict:  # fmt: skip
    """One run on the current process group (world 1: no DDP); rank 0 writes and returns the result."""
    torch.set_num_threads(1)
    rank, world = dist.get_rank(), dist.get_world_size()
    data = bandit_demos(demos, seed=seed)
    ensemble = PosteriorEnsemble(2, 2, num_members=members, hidden_sizes=(64, 64))
    t0 = time.perf_counter()
    fit = {"steps": 100, "batch_size": 32, "lr": 1e-2, "seed": seed, "progress": False}
    if world > 1:
        fit_ensemble_sharded(ensemble, data, **fit)
    else:
        ensemble.fit(data, **fit)
    ensemble_s = time.perf_counter() - t0
    annotated = ensemble.annotate(data, store_cov=True)
    rows = annotated.set("action", annotated["action"].unsqueeze(1))  # (N, 1, A): chunks of one action, no padding
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(demos), batch_size=batch_size,
                                    generator=torch.Generator().manual_seed(seed),
                                    transform=PosteriorNoise(alpha=1.0, seed=seed))  # fmt: skip
    buffer.extend(rows)
    torch.manual_seed(seed)  # the policy's init and the losses' noise: the same stream on every rank
    policy = DiffusionPolicy(2, 2, horizon=1, width=width, num_blocks=2)
    loss = DiffusionLoss(policy)
    loss.set_keys(action="action_target")
    t0 = time.perf_counter()
    stats = pretrain(loss, buffer, steps=steps, lr=1e-3, ema=True, progress=False, log_every=10,
                     checkpoint=out / f"world{world}_ckpt.pt", data_parallel=world > 1)  # fmt: skip
    pretrain_s = time.perf_counter() - t0
    if rank != 0:  # rank 0 alone writes the checkpoint (the raw weights) and the result
        return {}
    raw = torch.load(out / f"world{world}_ckpt.pt", weights_only=True)["model"]
    result = {"world": world, "cov": annotated["action_cov"], "ema": policy.state_dict(), "raw": raw,
              "loss": stats["loss_diffusion"], "ensemble_s": ensemble_s, "pretrain_s": pretrain_s,
              "steps": steps, "batch_size": batch_size, "members": members}  # fmt: skip
    torch.save(result, out / f"world{world}.pt")
    return result


def max_abs_diff(a: dict, b: dict) -> dict:
    """Largest absolute difference of the Cov, the raw and the EMA weights between two results."""
    def diff(x, y):  # noqa: E306
        return max(float((x[k] - y[k]).abs().max()) for k in x if torch.is_floating_point(x[k]))

    cov = float((a["cov"] - b["cov"]).abs().max())
    return {"cov": cov, "raw": diff(a["raw"], b["raw"]), "ema": diff(a["ema"], b["ema"])}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--world", type=int, default=None, help="1: the one-process reference (no torchrun)")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--compare", type=Path, default=None, help="a torchrun result to compare the reference with")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    init = f"file://{tempfile.mkdtemp()}/rendezvous" if args.world == 1 else None
    init_from_env(init_method=init)
    result = run(args.out, steps=args.steps)
    if args.compare is not None and dist.get_rank() == 0:
        other = torch.load(args.compare, weights_only=True)
        report = {"worlds": [result["world"], other["world"]], "max_abs_diff": max_abs_diff(result, other),
                  "ensemble_s": [result["ensemble_s"], other["ensemble_s"]],
                  "pretrain_s": [result["pretrain_s"], other["pretrain_s"]]}  # fmt: skip
        print(json.dumps(report))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
