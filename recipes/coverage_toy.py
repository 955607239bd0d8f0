"""Coverage toy: does PostBC keep BC's precision where demos are dense and its coverage where they are sparse?

A contextual bandit (:class:`postbc.envs.bandit.ContextualBandit`): the context is an angle theta, the
rewarding actions a small disc around ``target(theta)``. The demonstrator is precise on the *dense*
half of the circle (many contexts, action noise ``--dense-noise``) and imprecise on the *sparse*
half (few contexts, one demo each, noise ``--sparse-noise``), so its own demos rarely land in the disc
there: the rewarding actions are rare in the demos, as in the paper's bandit (seed 000, appendix B).

For each seed a new demo set is drawn, shared by every method, and three diffusion policies are
pretrained with the same network, steps and normalizer:

* **BC** on the demo actions,
* **sigma-BC** on targets + isotropic noise ``sigma`` (normalized units),
* **PostBC** on targets + ``alpha * L(s) w``, ``L L^T`` the bootstrap-ensemble covariance.

Metrics on held-out contexts (never a demo context), per half of the circle:

* **pretrained success**: the probability that one sampled action lands in the disc;
* **Best-of-N success** with the true reward as the critic (``pass@N``): the probability that at
  least one of N samples does, i.e. what an ideal Q-ranked Best-of-N can reach, the coverage RL needs;
* with ``--finetune-rounds R > 0``, **Best-of-N finetuning with a learned critic**: an IQL-style Q is fit
  on rollouts from the "finetune" contexts (first round with the pretrained policy, later rounds with
  Best-of-N), and the Q-ranked Best-of-N policy is evaluated on the held-out contexts after each round
  (success vs env steps, and its area under the curve).

Run ``python -m recipes.coverage_toy --help`` from the repo root. Results are written per seed (a stopped
run resumes) and summarised as mean with a 95% bootstrap interval over seeds, plus the paired
PostBC - BC difference.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, ValueOperator

from postbc.data import Normalizer, demo_buffer
from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.losses.diffusion import DiffusionLoss
from postbc.metrics import stratified_bootstrap_ci
from postbc.modules.diffusion import DiffusionPolicy
from postbc.posterior import PosteriorEnsemble
from postbc.train import finetune_best_of_n, make_best_of_n, pretrain
from postbc.transforms import ExecuteChunk
from postbc.transforms.posterior_noise import IsotropicNoise, PosteriorNoise

METHODS = ("bc", "sigma_bc", "postbc")
HALVES = ("dense", "sparse")
FINETUNE_IDS = 1_000_000  # config ids of finetuning contexts start here; evaluation ids at EVAL_IDS
EVAL_IDS = 2_000_000


def contexts(n: int, half: str, generator: torch.Generator) -> torch.Tensor:
    """``n`` angles uniform on the dense half [0, pi) or the sparse half [pi, 2 pi)."""
    offset = 0.0 if half == "dense" else math.pi
    return offset + math.pi * torch.rand(n, generator=generator)


def observe(theta: torch.Tensor) -> torch.Tensor:
    return torch.stack([theta.cos(), theta.sin()], -1)  # (N, 2)


def make_demos(env: ContextualBandit, args, seed: int) -> TensorDict:
    """One-step demos: ``num_dense`` precise ones on the dense half, ``num_sparse`` noisy ones on the other."""
    gen = torch.Generator().manual_seed(seed)
    parts = []
    for half, n, noise in (("dense", args.num_dense, args.dense_noise), ("sparse", args.num_sparse, args.sparse_noise)):
        obs = observe(contexts(n, half, gen))
        action = (env.target(obs) + noise * torch.randn(n, 2, generator=gen)).clamp(-1, 1)
        parts.append(TensorDict(observation=obs, action=action, batch_size=[n]))
    demos = torch.cat(parts)
    demos.set("episode", torch.arange(demos.shape[0]))  # one-step episodes
    return demos


def evaluate_coverage(policy, env: ContextualBandit, obs: torch.Tensor, num_samples: int, best_of: int) -> dict:
    with torch.no_grad():
        samples = policy.sample(TensorDict(observation=obs, batch_size=[obs.shape[0]]), num_samples)[..., 0, :]
    hits = env.is_success(obs.expand(num_samples, -1, -1), samples).squeeze(-1).float()  # (S, B)
    per_context = hits.mean(0)  # (B,)
    return {
        "success": per_context.mean().item(),
        f"best_of_{best_of}": (1 - (1 - per_context) ** best_of).mean().item(),
        "action_std": samples.std(0).mean().item(),
    }


def half_config_ids(half: str, start: int, n: int) -> list[int]:
    """The first ``n`` config ids from ``start`` whose context lies on ``half`` of the circle."""
    ids, i = [], start
    while len(ids) < n:
        theta = ContextualBandit.context_of(i)
        if (theta < math.pi) == (half == "dense"):
            ids.append(i)
        i += 1
    return ids


def finetune_with_learned_critic(policy, args, seed: int) -> dict:
    """Q-ranked Best-of-N with an IQL critic fit on rollouts; evaluated on held-out contexts per half."""
    torch.manual_seed(seed)
    qvalue = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[128, 128]), in_keys=["observation", "action"])
    value = ValueOperator(MLP(in_features=2, out_features=1, num_cells=[128, 128]), in_keys=["observation"])
    actor, loss = make_best_of_n(policy, qvalue, value, args.best_of, num_qvalue_nets=1, expectile=0.7)
    finetune_ids = half_config_ids("dense", FINETUNE_IDS, 500) + half_config_ids("sparse", FINETUNE_IDS, 500)
    train_env = TransformedEnv(
        ContextualBandit(radius=args.radius, configs=finetune_ids, seed=seed), ExecuteChunk(1, gamma=0.9)
    )
    eval_envs = {
        half: ContextualBandit(radius=args.radius, configs=half_config_ids(half, EVAL_IDS, 200), seed=seed)
        for half in HALVES
    }
    collector = Collector(
        train_env, actor, frames_per_batch=args.finetune_batch, total_frames=-1, auto_register_policy_transforms=False
    )
    capacity = args.finetune_batch * args.finetune_rounds
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=256)
    out = finetune_best_of_n(
        actor, loss, collector, buffer, total_steps=capacity, eval_every=args.finetune_batch, utd_ratio=2.0,
        lr=1e-3, gamma=0.9, eval_env=eval_envs["sparse"], eval_episodes=args.eval_episodes, eval_seed=seed,
        progress=False,
    )  # fmt: skip
    curve = [{"env_steps": p["env_steps"], "success": p["success_rate"]} for p in out["curve"]]
    steps = [p["env_steps"] for p in curve]
    area = sum((b - a) * (p + q) / 2 for a, b, p, q in zip(steps, steps[1:], *(2 * [[c["success"] for c in curve]])))
    final = {
        half: evaluate(actor.chunk_policy(), env, args.eval_episodes, seed=seed, progress=False)["success_rate"]
        for half, env in eval_envs.items()
    }
    return {"sparse_curve": curve, "sparse_auc": area / max(steps[-1], 1), "final_success": final}


def run_seed(seed: int, args) -> dict:
    torch.set_num_threads(1)
    start = time.perf_counter()
    env = ContextualBandit(radius=args.radius)
    demos = make_demos(env, args, seed)
    norm = Normalizer.fit(demos, action_low=-torch.ones(2), action_high=torch.ones(2))
    ensemble = PosteriorEnsemble(2, 2, num_members=args.members, hidden_sizes=(args.width,) * 2, normalizer=norm)
    ensemble.fit(demos, steps=args.ensemble_steps, batch_size=32, lr=3e-3, seed=seed, progress=False,
                 stopping="steps")  # the fixed step count its committed 20-seed results were measured with
    annotated = ensemble.annotate(demos)
    gen = torch.Generator().manual_seed(10_000 + seed)  # held-out contexts, never a demo context
    eval_obs = {half: observe(contexts(args.eval_contexts, half, gen)) for half in HALVES}
    post_std = {
        half: ensemble.posterior(obs)["cov"].diagonal(dim1=-2, dim2=-1).sqrt().mean().item()
        for half, obs in eval_obs.items()
    }
    result = {"seed": seed, "posterior_std": post_std, "methods": {}}
    for method in METHODS:
        transform = {
            "bc": None,
            "sigma_bc": IsotropicNoise(args.sigma, normalizer=norm, seed=seed),
            "postbc": PosteriorNoise(args.alpha, normalizer=norm, seed=seed),
        }[method]
        torch.manual_seed(seed)  # same initial weights for every method
        policy = DiffusionPolicy(2, 2, horizon=1, normalizer=norm, width=args.width, num_blocks=2)
        loss = DiffusionLoss(policy)
        if transform is not None:
            loss.set_keys(action="action_target")
        buffer = demo_buffer(annotated, batch_size=128, transform=transform, seed=seed)
        pretrain(loss, buffer, steps=args.steps, lr=args.lr, progress=False)
        policy.eval()
        result["methods"][method] = {
            half: evaluate_coverage(policy, env, obs, args.samples, args.best_of) for half, obs in eval_obs.items()
        }
        if args.finetune_rounds > 0:
            result["methods"][method]["finetune"] = finetune_with_learned_critic(policy, args, seed)
    result["seconds"] = time.perf_counter() - start
    return result


def _worker(job):
    seed, args, out = job
    result = run_seed(seed, args)
    atomic_write_json(out / f"seed_{seed:03d}.json", result)  # a killed run leaves no half-written result
    return seed, result["seconds"]


def bootstrap_ci(values: torch.Tensor, *, reps: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean over seeds (the library's bootstrap, one stratum)."""
    _, lo, hi = stratified_bootstrap_ci({"seeds": values.tolist()}, np.mean, reps=reps, seed=seed)
    return lo, hi


def summarize(results: list[dict], best_of: int) -> dict:
    metrics = ("success", f"best_of_{best_of}", "action_std")
    summary = {"num_seeds": len(results), "table": {}, "paired_postbc_minus_bc": {}, "per_seed": {}}
    for method in METHODS:
        for half in HALVES:
            for metric in metrics:
                v = torch.tensor([r["methods"][method][half][metric] for r in results])
                lo, hi = bootstrap_ci(v)
                summary["table"][f"{method}/{half}/{metric}"] = {"mean": v.mean().item(), "ci95": [lo, hi]}
                summary["per_seed"][f"{method}/{half}/{metric}"] = v.tolist()  # a later summary needs no rerun
    finetuned = all("finetune" in r["methods"][m] for r in results for m in METHODS)
    getters = {f"{half}/{metric}": (lambda r, m, h=half, k=metric: r["methods"][m][h][k])
               for half in HALVES for metric in metrics[:2]}  # fmt: skip
    if finetuned:
        for method in METHODS:
            for name, get in (
                ("finetuned/sparse_auc", lambda r, m: r["methods"][m]["finetune"]["sparse_auc"]),
                *((f"finetuned/{h}/success", lambda r, m, h=h: r["methods"][m]["finetune"]["final_success"][h])
                  for h in HALVES),
            ):  # fmt: skip
                v = torch.tensor([get(r, method) for r in results])
                lo, hi = bootstrap_ci(v)
                summary["table"][f"{method}/{name}"] = {"mean": v.mean().item(), "ci95": [lo, hi]}
                summary["per_seed"][f"{method}/{name}"] = v.tolist()
        getters["finetuned/sparse_auc"] = lambda r, m: r["methods"][m]["finetune"]["sparse_auc"]
        for h in HALVES:
            getters[f"finetuned/{h}/success"] = lambda r, m, h=h: r["methods"][m]["finetune"]["final_success"][h]
    for name, get in getters.items():
        d = torch.tensor([get(r, "postbc") - get(r, "bc") for r in results])
        lo, hi = bootstrap_ci(d)
        summary["paired_postbc_minus_bc"][name] = {"mean": d.mean().item(), "ci95": [lo, hi]}
    return summary


def format_summary(summary: dict, best_of: int) -> str:
    t = summary["table"]
    lines = [f"coverage toy: {summary['num_seeds']} seeds, mean [95% bootstrap CI] on held-out contexts"]
    best = f"best-of-{best_of} (true reward)"
    head = f"{'method':<9} {'half':<7} {'pretrained success':>22} {best:>26} {'action std':>11}"
    lines += [head, "-" * len(head)]
    for method in METHODS:
        for half in HALVES:
            cells = []
            for metric in ("success", f"best_of_{best_of}"):
                e = t[f"{method}/{half}/{metric}"]
                cells.append(f"{e['mean']:.3f} [{e['ci95'][0]:.3f}, {e['ci95'][1]:.3f}]")
            std = t[f"{method}/{half}/action_std"]["mean"]
            lines.append(f"{method:<9} {half:<7} {cells[0]:>22} {cells[1]:>26} {std:>11.3f}")
    if "bc/finetuned/sparse_auc" in t:
        lines.append("")
        lines.append(f"Best-of-{best_of} with a learned IQL critic (finetuning), held-out contexts:")
        head = f"{'method':<9} {'success dense':>22} {'success sparse':>22} {'AUC sparse':>22}"
        lines += [head, "-" * len(head)]
        for method in METHODS:
            cells = []
            for name in ("finetuned/dense/success", "finetuned/sparse/success", "finetuned/sparse_auc"):
                e = t[f"{method}/{name}"]
                cells.append(f"{e['mean']:.3f} [{e['ci95'][0]:.3f}, {e['ci95'][1]:.3f}]")
            lines.append(f"{method:<9} {cells[0]:>22} {cells[1]:>22} {cells[2]:>22}")
        lines.append("")
    for key, e in summary["paired_postbc_minus_bc"].items():
        lines.append(f"PostBC - BC, {key}: {e['mean']:+.3f} [{e['ci95'][0]:+.3f}, {e['ci95'][1]:+.3f}]")
    return "\n".join(lines)


def plot(summary: dict, best_of: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), sharey=True)
    width = 0.26
    for ax, metric, title in zip(
        axes, ("success", f"best_of_{best_of}"), ("pretrained success", f"best-of-{best_of} success (true reward)")
    ):
        for i, method in enumerate(METHODS):
            means = [summary["table"][f"{method}/{h}/{metric}"]["mean"] for h in HALVES]
            cis = [summary["table"][f"{method}/{h}/{metric}"]["ci95"] for h in HALVES]
            err = [[m - c[0] for m, c in zip(means, cis)], [c[1] - m for m, c in zip(means, cis)]]
            ax.bar([x + (i - 1) * width for x in range(2)], means, width, yerr=err, capsize=3, label=method)
        ax.set_xticks(range(2), [f"{h} demos" for h in HALVES])
        ax.set_title(title)
        ax.set_ylim(0, 1)
    axes[0].set_ylabel(f"held-out contexts, {summary['num_seeds']} seeds")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(METHODS), frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=120)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20, help="independent demo draws (one per seed)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--num-dense", type=int, default=64, help="demos on the dense half")
    p.add_argument("--num-sparse", type=int, default=12, help="demos on the sparse half")
    p.add_argument("--dense-noise", type=float, default=0.02, help="demonstrator action noise, dense half")
    p.add_argument("--sparse-noise", type=float, default=0.2, help="demonstrator action noise, sparse half")
    p.add_argument("--radius", type=float, default=0.12, help="radius of the rewarding disc")
    p.add_argument("--alpha", type=float, default=1.0, help="PostBC noise scale")
    p.add_argument("--sigma", type=float, default=0.1, help="sigma-BC noise std (normalized units)")
    p.add_argument("--members", type=int, default=32, help="ensemble size K")
    p.add_argument("--ensemble-steps", type=int, default=2000)
    p.add_argument("--width", type=int, default=64, help="hidden width of the ensemble members and the denoiser")
    p.add_argument("--steps", type=int, default=6000, help="pretraining steps per policy (train to convergence)")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--eval-contexts", type=int, default=64, help="held-out contexts per half")
    p.add_argument("--samples", type=int, default=64, help="policy samples per context")
    p.add_argument("--best-of", type=int, default=16)
    p.add_argument("--finetune-rounds", type=int, default=0, help="Best-of-N rounds with a learned critic (0: off)")
    p.add_argument("--finetune-batch", type=int, default=256, help="env steps (chunks) collected per round")
    p.add_argument("--eval-episodes", type=int, default=200, help="episodes per evaluation of the finetuned policy")
    p.add_argument("--workers", type=int, default=2, help="processes (one torch thread each)")
    p.add_argument("--out", type=Path, default=Path("runs/coverage_toy"))
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "config.json", {k: str(v) for k, v in vars(args).items()})
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    todo = [s for s in seeds if not (args.out / f"seed_{s:03d}.json").exists()]
    start = time.perf_counter()
    jobs = [(s, args, args.out) for s in todo]
    if args.workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for seed, secs in pool.imap_unordered(_worker, jobs):
                print(f"seed {seed} done in {secs:.0f} s", flush=True)
    else:
        for job in jobs:
            seed, secs = _worker(job)
            print(f"seed {seed} done in {secs:.0f} s", flush=True)
    results = [json.loads((args.out / f"seed_{s:03d}.json").read_text()) for s in seeds]
    summary = summarize(results, args.best_of)
    summary["config"] = {k: str(v) for k, v in vars(args).items()}
    summary["wall_seconds_this_call"] = time.perf_counter() - start
    atomic_write_json(args.out / "results.json", summary)
    plot(summary, args.best_of, args.out / "coverage.png")
    print(format_summary(summary, args.best_of))
    print(f"results: {args.out / 'results.json'}, plot: {args.out / 'coverage.png'}")
    return summary


if __name__ == "__main__":
    main()
