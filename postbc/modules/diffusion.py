"""Diffusion policy over action chunks (Chi et al. 2023, the state-based setting of DPPO / DSRL).

A denoiser ``eps_theta(x_t, t, s)`` predicts the noise of a noised, normalized action chunk
``x_t = sqrt(ab_t) x_0 + sqrt(1 - ab_t) eps`` given the normalized observation ``s``
(epsilon prediction, squaredcos_cap_v2 schedule, T = 100 training steps). Sampling starts from
``x_T = w ~ N(0, I)`` (the "noise" key, ``[*B, H, A]``) and runs K reverse steps: DDIM with
``eta = 0`` by default (deterministic, K = 8: the same noise gives the same action, which DSRL
needs) or ancestral DDPM (``sampler="ddpm"``, K = T by default). ``x0_hat`` is clipped to [-1, 1]
at every step.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> policy = DiffusionPolicy(obs_dim=3, action_dim=2, horizon=4, width=32, num_blocks=1)
    >>> td = TensorDict(observation=torch.randn(5, 3), noise=torch.randn(5, 4, 2), batch_size=[5])
    >>> policy(td)["action"].shape
    torch.Size([5, 4, 2])
    >>> torch.equal(policy.decode(td["observation"], td["noise"]), td["action"])
    True
    >>> policy.sample(td, num_samples=10).shape
    torch.Size([10, 5, 4, 2])
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torch import nn

from postbc.data.normalizer import Normalizer
from postbc.modules.backbones import DenoisingMLP
from postbc.modules.base import GBCPolicy, self_guided
from postbc.modules.schedules import DiffusionSchedule

SAMPLERS = ("ddim", "ddpm")


class DiffusionPolicy(GBCPolicy):
    """Epsilon-prediction diffusion policy with DDIM (default, eta = 0) and DDPM sampling.

    Args:
        obs_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        action_dim: see :class:`~postbc.modules.base.GBCPolicy`.
        horizon: see :class:`~postbc.modules.base.GBCPolicy`.
        normalizer: see :class:`~postbc.modules.base.GBCPolicy`.
        backbone: a built denoiser ``(x [*B, H*A], t [*B] (float diffusion step), obs [*B, D]) -> [*B, H*A]``;
            default :class:`~postbc.modules.backbones.DenoisingMLP` of ``width`` x ``num_blocks``.
        schedule: a :class:`~postbc.modules.schedules.DiffusionSchedule`; default cosine, ``num_train_steps``.
        num_train_steps: T for the default schedule (100).
        num_inference_steps: K of the default DDIM sampler (8).
        eta: DDIM eta used by ``forward``/``sample``/``decode`` (0: deterministic).
        width: the default backbone's width (256).
        num_blocks: the default backbone's number of residual blocks (3).
        **keys: ``observation_key``, ``action_key``, ``noise_key``.

    Keys read: "observation" ``[*B, D]``, optional "noise" ``[*B, H, A]`` (x_T, normalized units).
    Keys written: "action" ``[*B, H, A]`` (env units, inside the action box).
    """

    supports_noise = True

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        horizon: int = 1,
        normalizer: Normalizer | None = None,
        backbone: nn.Module | None = None,
        schedule: DiffusionSchedule | None = None,
        num_train_steps: int = 100,
        num_inference_steps: int = 8,
        eta: float = 0.0,
        width: int = 256,
        num_blocks: int = 3,
        **keys: NestedKey,
    ) -> None:
        super().__init__(obs_dim, action_dim, horizon=horizon, normalizer=normalizer, **keys)
        self.schedule = schedule if schedule is not None else DiffusionSchedule.cosine(num_train_steps)
        if not 1 <= num_inference_steps <= self.schedule.num_train_steps:
            raise ValueError(
                f"num_inference_steps={num_inference_steps} must be in [1, {self.schedule.num_train_steps}]"
            )
        self.num_inference_steps = int(num_inference_steps)
        self.eta = float(eta)
        if backbone is None:
            backbone = DenoisingMLP(horizon * action_dim, obs_dim, width=width, num_blocks=num_blocks)
        self.backbone = backbone

    @property
    def num_train_steps(self) -> int:
        return self.schedule.num_train_steps

    def denoising_timesteps(self, num_steps: int | None = None) -> torch.Tensor:
        """Descending timesteps ``[K]`` of a K-step chain (default ``num_inference_steps``); see the schedule."""
        return self.schedule.timesteps(self.num_inference_steps if num_steps is None else num_steps)

    def predict_epsilon(
        self, x_t: torch.Tensor, t, obs_normalized: torch.Tensor, *, time_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``eps_theta(x_t, t, s)``: ``x_t`` ``[*B, H, A]``, ``t`` int or ``[*B]``, obs ``[*B, D]`` -> ``[*B, H, A]``.

        ``obs_normalized`` is the normalized observation (``policy.normalize_obs``). ``time_features``:
        optional precomputed ``backbone.embed_time(t)`` (a speed-up used by :meth:`denoise`; same result).
        """
        batch = x_t.shape[:-2]
        t = torch.as_tensor(t, device=x_t.device, dtype=x_t.dtype)  # () shared by the batch, or (*B,)
        obs = obs_normalized.expand(*batch, obs_normalized.shape[-1])  # (*B, D)
        if time_features is None:
            eps = self.backbone(x_t.flatten(-2), t, obs)
        else:
            eps = self.backbone(x_t.flatten(-2), t, obs, time_features=time_features)
        return eps.unflatten(-1, self.chunk_shape)  # (*B, H, A)

    def _time_table(self, timesteps: list, like: torch.Tensor) -> torch.Tensor | None:
        """Time features of all K steps in one pass (``[K, time_dim]``) if the backbone offers ``embed_time``."""
        if not hasattr(self.backbone, "embed_time"):
            return None
        return self.backbone.embed_time(torch.tensor(timesteps, dtype=like.dtype, device=like.device))

    def ddim_step(self, x_t, t, t_prev, eps, eta: float = 0.0, noise=None):
        """``schedule.ddim_step``: one DDIM step ``t -> t_prev`` (``-1`` = clean); returns ``(x_prev, mean, std)``."""
        return self.schedule.ddim_step(x_t, t, t_prev, eps, eta=eta, noise=noise)

    def ddpm_step(self, x_t, t, t_prev, eps, noise=None):
        """``schedule.ddpm_step``: one ancestral step ``t -> t_prev``; returns ``(x_prev, mean, std)``."""
        return self.schedule.ddpm_step(x_t, t, t_prev, eps, noise=noise)

    def denoise(
        self,
        obs_normalized: torch.Tensor,
        noise: torch.Tensor,
        *,
        sampler: str = "ddim",
        num_steps: int | None = None,
        eta: float | None = None,
        return_chain: bool = False,
        guidance: float = 0.0,
        stale_obs: torch.Tensor | None = None,
    ):
        """Run the reverse chain in normalized space from ``x_T = noise`` ``[*B, H, A]``.

        Args:
            sampler: "ddim" (default K = ``num_inference_steps``) or "ddpm" (default K = T).
            eta: DDIM eta (default ``self.eta``); ignored by "ddpm".
            return_chain: also return ``chain`` ``[*B, K+1, H, A]`` (x_T .. x_0), and the per-step
                ``means``/``stds`` ``[*B, K, H, A]`` for a chain log-probability.
            guidance: self-guidance's weight ``w`` (So et al. 2025): every step denoises along
                ``(1 + w) eps(x_k, k, o_t) - w eps(x_k, k, o_stale)`` (both passes in one batched
                network call). ``w = 0`` (or no ``stale_obs``) is the plain chain, computed exactly as
                without these arguments.
            stale_obs: the normalized stale observation ``o_stale`` ``[*B, D]`` of self-guidance.

        Returns:
            ``x_0`` ``[*B, H, A]`` (in [-1, 1]), or ``(x_0, chain, means, stds)``.
        """
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        if num_steps is None:
            num_steps = self.num_inference_steps if sampler == "ddim" else self.num_train_steps
        eta = self.eta if eta is None else eta
        steps = self.schedule.timesteps(num_steps).tolist()
        x = noise
        chain, means, stds = [x], [], []
        table = self._time_table(steps, noise)  # (K, time_dim) or None
        guided = guidance != 0 and stale_obs is not None
        for i, t in enumerate(steps):
            t_prev = steps[i + 1] if i + 1 < len(steps) else -1
            features = None if table is None else table[i]
            if guided:
                eps = self_guided(lambda x_, o_, t=t, f=features: self.predict_epsilon(x_, t, o_, time_features=f),
                                  x, obs_normalized, stale_obs, guidance)  # fmt: skip
            else:
                eps = self.predict_epsilon(x, t, obs_normalized, time_features=features)
            if sampler == "ddim":
                x, mean, std = self.ddim_step(x, t, t_prev, eps, eta=eta)
            else:
                x, mean, std = self.ddpm_step(x, t, t_prev, eps)
            if return_chain:
                chain.append(x)
                means.append(mean)
                stds.append(std)
        if return_chain:
            # (*B, K+1, H, A) and (*B, K, H, A)
            return x, torch.stack(chain, -3), torch.stack(means, -3), torch.stack(stds, -3)
        return x

    def act_normalized(self, obs_normalized: torch.Tensor, noise: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        """The DDIM chain from ``noise`` (default: a fresh ``N(0, I)`` draw); ``kwargs`` go to :meth:`denoise`."""
        if noise is None:
            noise = torch.randn(*obs_normalized.shape[:-1], *self.chunk_shape, device=obs_normalized.device)
        return self.denoise(obs_normalized, noise, **kwargs)

    def decode(self, observation: torch.Tensor, noise: torch.Tensor, *, sampler: str = "ddim", **kwargs):
        """Env-unit action ``[*B, H, A]`` from observation ``[*B, D]`` and ``x_T`` = ``noise`` ``[*B, H, A]``.

        Deterministic for ``sampler="ddim"`` with eta = 0 (what ``forward`` computes with "noise" given).
        ``kwargs`` go to :meth:`denoise` (``num_steps``, ``eta``).
        """
        self._check_obs(observation)
        self._check_noise(noise, observation)
        x0 = self.denoise(self.normalize_obs(observation), noise, sampler=sampler, **kwargs)
        return self.to_env_action(x0)

    def extra_repr(self) -> str:
        return (
            f"{super().extra_repr()}, num_train_steps={self.num_train_steps}, "
            f"num_inference_steps={self.num_inference_steps}, eta={self.eta}"
        )
