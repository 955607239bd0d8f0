"""A complete PostBC run small enough to be one cell of a test grid (a few seconds on one core).

:func:`bandit_run` goes through the whole chain on :class:`~postbc.envs.bandit.ContextualBandit`: noisy
expert demos, the bootstrap ensemble and its posterior noise, a diffusion policy pretrained on the
noised (or, for BC, the clean) targets, and held-out success with :func:`~postbc.evaluate.evaluate`.
Every draw is seeded from ``seed``, so the same call gives the same numbers in any process: the
scale-out tests use it to check that a study on Ray reproduces the in-process one, and the
documentation to show a grid.

Example:
    >>> out = bandit_run(0, demos=16, ensemble_steps=20, pretrain_steps=20, eval_episodes=4)
    >>> sorted(out)
    ['cov_trace', 'loss', 'method', 'seed', 'success_rate']
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from postbc.envs.bandit import ContextualBandit
from postbc.evaluate import evaluate
from postbc.losses import DiffusionLoss
from postbc.modules import DiffusionPolicy
from postbc.posterior import PosteriorEnsemble
from postbc.train import pretrain
from postbc.transforms import PosteriorNoise


def bandit_demos(num: int, *, noise_std: float = 0.05, seed: int = 0) -> TensorDict:
    """``num`` one-step expert episodes of the bandit: ``action = target(obs) + N(0, noise_std^2)``, clipped."""
    gen = torch.Generator().manual_seed(int(seed))
    env = ContextualBandit()
    theta = torch.rand(num, generator=gen) * 2 * torch.pi  # (N,)
    obs = torch.stack([theta.cos(), theta.sin()], -1)  # (N, 2)
    action = (env.target(obs) + noise_std * torch.randn(num, 2, generator=gen)).clamp(-1, 1)  # (N, 2)
    return TensorDict(observation=obs, action=action, episode=torch.arange(num), batch_size=[num])


def bandit_run(
    seed: int,
    *,
    method: str = "postbc",
    demos: int = 32,
    members: int = 4,
    ensemble_steps: int = 200,
    pretrain_steps: int = 200,
    eval_episodes: int = 20,
    alpha: float = 1.0,
) -> dict:
    """Demos -> ensemble -> (posterior-noised) diffusion pretraining -> held-out success, all from ``seed``.

    Returns "seed", "method", "success_rate" (``eval_episodes`` held-out episodes), "loss" (the last
    pretraining window's diffusion loss) and "cov_trace" (the mean trace of Cov(s) over the demos).
    """
    if method not in ("bc", "postbc"):
        raise ValueError(f"bandit_run: method must be 'bc' or 'postbc', got {method!r}")
    torch.manual_seed(seed)
    data = bandit_demos(demos, seed=seed)
    ensemble = PosteriorEnsemble(2, 2, num_members=members, hidden_sizes=(32, 32))
    ensemble.fit(data, steps=ensemble_steps, batch_size=16, lr=1e-2, seed=seed, progress=False)
    annotated = ensemble.annotate(data, store_cov=True)
    rows = annotated.set("action", annotated["action"].unsqueeze(1))  # (N, 1, A): chunks of one action
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(demos),
        batch_size=16,
        generator=torch.Generator().manual_seed(seed),
        transform=PosteriorNoise(alpha=alpha if method == "postbc" else 0.0, seed=seed),
    )
    buffer.extend(rows)
    policy = DiffusionPolicy(2, 2, horizon=1, width=32, num_blocks=1, num_inference_steps=4)
    loss = DiffusionLoss(policy)
    loss.set_keys(action="action_target")
    stats = pretrain(loss, buffer, steps=pretrain_steps, lr=3e-3, progress=False)
    policy.eval()
    result = evaluate(policy, ContextualBandit(configs=range(10_000, 10_000 + eval_episodes), seed=seed),
                      eval_episodes, seed=seed, progress=False)  # fmt: skip
    cov_trace = annotated["action_cov"].diagonal(dim1=-2, dim2=-1).sum(-1)  # (N,) from Cov (N, D, D)
    return {
        "seed": int(seed),
        "method": method,
        "success_rate": result["success_rate"],
        "loss": stats["loss_diffusion"],
        "cov_trace": float(cov_trace.mean()),
    }
