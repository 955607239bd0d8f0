"""The coverage toy: BC, sigma-BC and PostBC on a contextual bandit whose demonstrator is precise on one half of
the circle and imprecise on the other, measured before and after Best-of-N finetuning.

The study of ``recipes/coverage_toy.py`` (its docstring tells the protocol): :func:`run_seed` draws one
seed's demos and pretrains, evaluates (and with ``finetune_rounds > 0`` finetunes) every method on them;
:mod:`postbc.toys.coverage_report` summarizes the seeds.

Example:
    >>> half_config_ids("sparse", EVAL_IDS, 3) == sorted(half_config_ids("sparse", EVAL_IDS, 3))
    True
    >>> observe(torch.zeros(1))
    tensor([[1., 0.]])
"""

from __future__ import annotations

import math
import time

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, ValueOperator

from postbc.data import Normalizer, demo_buffer
from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.files import atomic_write_json
from postbc.losses.best_of_n import make_best_of_n
from postbc.losses.diffusion import DiffusionLoss
from postbc.modules.diffusion import DiffusionPolicy
from postbc.posterior import PosteriorEnsemble
from postbc.train import FinetuneSchedule, finetune_best_of_n, pretrain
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
    capacity = args.finetune_batch * args.finetune_rounds
    schedule = FinetuneSchedule(total_steps=capacity, eval_every=args.finetune_batch, eval_episodes=args.eval_episodes,
                                eval_seed=seed, progress=False)  # fmt: skip
    out = finetune_best_of_n(train_env, actor, loss, schedule, frames_per_batch=args.finetune_batch,
                             buffer_size=capacity, batch_size=256, utd_ratio=2.0, lr=1e-3, gamma=0.9,
                             eval_env=eval_envs["sparse"])  # fmt: skip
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


def run_seed_to_file(job):
    """``run_seed`` of ``job = (seed, args, out)`` written to ``out/seed_<seed>.json``; returns (seed, seconds)."""
    seed, args, out = job
    result = run_seed(seed, args)
    atomic_write_json(out / f"seed_{seed:03d}.json", result)  # a killed run leaves no half-written result
    return seed, result["seconds"]
