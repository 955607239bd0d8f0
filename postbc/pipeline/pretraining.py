"""Stage 3, pretraining: one generative policy per method on the seed's demos, cached.

BC (clean targets), sigma-BC (:class:`~postbc.transforms.IsotropicNoise`) and PostBC
(:class:`~postbc.transforms.PosteriorNoise` on the ensemble's annotations) share the normalizer, the policy
and the optimizer: the only difference between methods is the replay buffer's transform.
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl.envs import Compose

from postbc import keys
from postbc.data import Normalizer, demo_buffer
from postbc.files import atomic_save
from postbc.losses.diffusion import DiffusionLoss
from postbc.losses.flow import FlowMatchingLoss
from postbc.modules.diffusion import DiffusionPolicy
from postbc.modules.flow import FlowPolicy
from postbc.pipeline.cache import StageCache
from postbc.pipeline.config_checks import obs_noise_std, run_device
from postbc.pipeline.demos import demo_inputs
from postbc.pipeline.ensemble import ensemble_inputs, ensemble_stage
from postbc.pipeline.seeds import stream_seed
from postbc.train import pretrain
from postbc.transforms import IsotropicNoise, ObservationNoise, PosteriorNoise

# part of every pretraining stage's cache key: 2 since the policies' activations and linear layers run faster
# kernels (float rounding differs) and the ensemble's fitting rule gained out-of-bag stopping
PRETRAIN_FORMAT = 2


def make_policy(cfg, obs_dim: int, act_dim: int, normalizer: Normalizer):
    p = cfg.policy
    if p.family == "diffusion":
        return DiffusionPolicy(obs_dim, act_dim, horizon=int(p.horizon), normalizer=normalizer,
                               width=int(p.width), num_blocks=int(p.num_blocks),
                               num_inference_steps=int(p.num_inference_steps))  # fmt: skip
    return FlowPolicy(obs_dim, act_dim, horizon=int(p.horizon), normalizer=normalizer, width=int(p.width),
                      num_blocks=int(p.num_blocks), num_steps=int(p.num_inference_steps))  # fmt: skip


def pretrain_inputs(cfg, method: str, seed: int) -> dict:
    t = cfg.pretrain
    inputs = {"demos": demo_inputs(cfg, seed), "method": method, "policy": OmegaConf.to_container(cfg.policy),
              "steps": int(t.steps), "batch_size": int(t.batch_size), "lr": float(t.lr), "seed": int(seed),
              "format": PRETRAIN_FORMAT}  # fmt: skip
    inputs["policy"].pop("action_steps", None)  # execution only, not a pretraining input
    if method == "sigma_bc":
        inputs["sigma"] = float(t.sigma)
    if method == "postbc":
        inputs["posterior"] = ensemble_inputs(cfg, seed)
        inputs["alpha"] = float(cfg.posterior.alpha)
        inputs["beta"] = float(cfg.posterior.beta)
    std = obs_noise_std(cfg)
    if std is not None:  # only when set, so the caches of runs without it stay valid
        inputs["obs_noise_std"] = list(std) if isinstance(std, tuple) else std
    device = run_device(cfg)
    if device is not None:  # another device rounds differently; the CPU's keys stay those of runs before the key
        inputs["device"] = str(device)
    return inputs



def pretrain_stage(cfg, method: str, seed: int, demos, normalizer, cache: StageCache, annotated=None):
    """Pretrain one method on the seed's demos; the only difference between methods is the buffer transform.

    Trains on ``device`` (:func:`~postbc.pipeline.config_checks.run_device`); the policy returned is on the CPU.
    """
    obs_dim, act_dim = demos[keys.OBSERVATION].shape[-1], demos[keys.ACTION].shape[-1]
    torch.manual_seed(seed)
    policy = make_policy(cfg, obs_dim, act_dim, normalizer)
    inputs, device = pretrain_inputs(cfg, method, seed), run_device(cfg)

    def build():
        data, transform = demos, None
        # the buffer's transforms run on the CPU's samples: on another device they keep a CPU copy of the normalizer
        # (the policy's moves with it)
        norm = normalizer if device is None else copy.deepcopy(normalizer).cpu()
        if method == "sigma_bc":
            transform = IsotropicNoise(float(cfg.pretrain.sigma), normalizer=norm, seed=seed)
        elif method == "postbc":
            data = annotated if annotated is not None else ensemble_stage(cfg, seed, demos, normalizer, cache)
            transform = PosteriorNoise(float(cfg.posterior.alpha), normalizer=norm, seed=seed,
                                       beta=float(cfg.posterior.beta))  # fmt: skip
        noised_targets = transform is not None
        smoothing_std = obs_noise_std(cfg)
        if smoothing_std is not None:  # Gaussian smoothing: the conditioning observation, noised per sample
            smoothing = ObservationNoise(smoothing_std, seed=stream_seed("obs_noise", seed))
            transform = smoothing if transform is None else Compose(transform, smoothing)
        buffer = demo_buffer(data, batch_size=int(cfg.pretrain.batch_size), horizon=int(cfg.policy.horizon),
                             transform=transform, seed=seed)  # fmt: skip
        loss = DiffusionLoss(policy) if cfg.policy.family == "diffusion" else FlowMatchingLoss(policy)
        if noised_targets:
            loss.set_keys(action=keys.ACTION_TARGET)
        stats = pretrain(loss, buffer, steps=int(cfg.pretrain.steps), lr=float(cfg.pretrain.lr),
                         checkpoint=cache.dir("pretrain", inputs) / "pretrain_ckpt.pt",
                         checkpoint_every=int(cfg.pretrain.checkpoint_every), progress=bool(cfg.progress),
                         device=device)  # fmt: skip
        weights = policy.state_dict()
        if device is not None:
            weights = {k: v.cpu() for k, v in weights.items()}
        return {"policy": weights, "stats": stats}

    def save(obj, d: Path):
        atomic_save(obj, d / "policy.pt")
        (d / "pretrain_ckpt.pt").unlink(missing_ok=True)  # the final weights are in policy.pt

    obj, _ = cache.get("pretrain", inputs, build, save, lambda d: torch.load(d / "policy.pt", weights_only=True))
    if device is not None:
        policy.cpu()
    policy.load_state_dict(obj["policy"])
    policy.eval()
    return policy
