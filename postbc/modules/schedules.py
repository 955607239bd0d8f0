"""Discrete diffusion noise schedules and the DDPM / DDIM reverse steps.

With ``T`` training steps, betas ``beta_t`` and ``alpha_bar_t = prod_{s <= t} (1 - beta_s)``,
the forward process is ``x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps``.
A reverse step from ``t`` to ``t_prev < t`` (``t_prev = -1`` means "to the clean sample",
``alpha_bar_{-1} = 1``) first predicts ``x0_hat = (x_t - sqrt(1 - alpha_bar_t) eps_hat) / sqrt(alpha_bar_t)``,
clipped to ``[-clip, clip]`` (Chi et al.), and recomputes ``eps_hat`` from the clipped ``x0_hat``
(as DPPO does), then

- DDIM (Song et al. 2021): ``sigma = eta sqrt((1 - ab_prev) / (1 - ab_t)) sqrt(1 - ab_t / ab_prev)``,
  ``mean = sqrt(ab_prev) x0_hat + sqrt(1 - ab_prev - sigma^2) eps_hat``;
- DDPM posterior q(x_prev | x_t, x0_hat) with ``alpha = ab_t / ab_prev``, ``beta = 1 - alpha``:
  ``mean = sqrt(ab_prev) beta / (1 - ab_t) x0_hat + sqrt(alpha) (1 - ab_prev) / (1 - ab_t) x_t``,
  ``sigma^2 = beta (1 - ab_prev) / (1 - ab_t)`` ("fixed small").

and ``x_prev = mean + sigma z``. Each step returns ``(x_prev, mean, std)`` so that a chain
log-likelihood ``sum_k log N(x_prev; mean, std^2)`` can be built (DPPO).

Example:
    >>> import torch
    >>> sched = DiffusionSchedule.cosine(100)
    >>> sched.timesteps(8).tolist()
    [99, 87, 74, 61, 49, 37, 24, 11]
    >>> x_t = torch.randn(2, 4, 3)
    >>> x_prev, mean, std = sched.ddim_step(x_t, 99, 86, torch.zeros_like(x_t), eta=0.0)
    >>> bool((std == 0).all()), torch.equal(x_prev, mean)
    (True, True)
"""

from __future__ import annotations

import math

import torch
from torch import nn


def squaredcos_cap_v2_betas(num_train_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Cosine schedule of Nichol & Dhariwal (diffusers' ``squaredcos_cap_v2``).

    ``alpha_bar(s) = cos^2((s + 0.008) / 1.008 * pi / 2)``,
    ``beta_i = min(1 - alpha_bar((i+1)/T) / alpha_bar(i/T), max_beta)``.

    >>> squaredcos_cap_v2_betas(10).shape
    torch.Size([10])
    """

    def alpha_bar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1 - alpha_bar((i + 1) / num_train_steps) / alpha_bar(i / num_train_steps), max_beta)
        for i in range(num_train_steps)
    ]
    return torch.tensor(betas, dtype=torch.float64)


class DiffusionSchedule(nn.Module):
    """A discrete noise schedule (betas as buffers) with DDPM and DDIM reverse steps.

    Build with :meth:`cosine` (squaredcos_cap_v2, the Diffusion Policy default) or :meth:`linear`,
    or pass any ``betas`` ``[T]``.

    Attributes (buffers, float32): ``betas``, ``alphas``, ``alphas_cumprod`` ``[T]``.

    Args:
        betas: ``[T]`` in (0, 1).
        clip_sample: clip ``x0_hat`` to ``[-clip_sample, clip_sample]`` during sampling (``None``: no clip).
    """

    def __init__(self, betas: torch.Tensor, *, clip_sample: float | None = 1.0) -> None:
        super().__init__()
        betas = torch.as_tensor(betas, dtype=torch.float64).reshape(-1)
        if betas.numel() < 1 or (betas <= 0).any() or (betas >= 1).any():
            raise ValueError("DiffusionSchedule: betas must be a non-empty 1-D tensor with values in (0, 1)")
        alphas = 1.0 - betas
        self.register_buffer("betas", betas.float())
        self.register_buffer("alphas", alphas.float())
        self.register_buffer("alphas_cumprod", torch.cumprod(alphas, 0).float())
        self.clip_sample = clip_sample
        self._refresh_floats()

    def _refresh_floats(self) -> None:
        # python-float copy of alpha_bar for the scalar-t sampling path (no tensor ops per coefficient)
        self._alphas_cumprod_list = self.alphas_cumprod.tolist()

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self._refresh_floats()

    @classmethod
    def cosine(cls, num_train_steps: int = 100, *, clip_sample: float | None = 1.0) -> DiffusionSchedule:
        """The squaredcos_cap_v2 schedule (Chi et al.; DPPO), ``num_train_steps`` = 100 by default."""
        return cls(squaredcos_cap_v2_betas(num_train_steps), clip_sample=clip_sample)

    @classmethod
    def linear(
        cls, num_train_steps: int = 100, beta_start: float = 1e-4, beta_end: float = 0.02, *, clip_sample=1.0
    ) -> DiffusionSchedule:
        """Linear betas (DDPM; TorchRL's ``DiffusionActor``)."""
        return cls(torch.linspace(beta_start, beta_end, num_train_steps, dtype=torch.float64), clip_sample=clip_sample)

    @property
    def num_train_steps(self) -> int:
        return self.betas.shape[0]

    def timesteps(self, num_steps: int | None = None) -> torch.Tensor:
        """Descending inference timesteps ``[K]`` ("trailing" spacing: starts at ``T - 1``).

        ``round(T - i T / K) - 1`` for ``i = 0..K-1``; ``K = T`` gives the full DDPM chain ``T-1, ..., 0``.
        """
        T = self.num_train_steps
        num_steps = T if num_steps is None else int(num_steps)
        if not 1 <= num_steps <= T:
            raise ValueError(f"num_steps must be in [1, {T}] (the training steps), got {num_steps}")
        steps = torch.round(T - torch.arange(num_steps, dtype=torch.float64) * T / num_steps).long() - 1
        return steps

    def _at(self, values: torch.Tensor, t, like: torch.Tensor, *, prev: bool = False):
        """``values[t]``: a python float for an int ``t`` (the sampling fast path), else a tensor
        ``[*B, 1, ..., 1]`` broadcastable to ``like``; with ``prev`` a negative ``t`` gives 1 (alpha_bar_{-1})."""
        if not torch.is_tensor(t) or t.ndim == 0:
            t = int(t)
            if prev and t < 0:
                return 1.0
            return self._alphas_cumprod_list[t] if values is self.alphas_cumprod else float(values[t])
        t = t.to(values.device).long()
        out = values[t.clamp_min(0)].to(like.dtype)
        if prev:
            out = torch.where(t < 0, torch.ones_like(out), out)
        return out.reshape(*t.shape, *([1] * (like.ndim - t.ndim)))  # (*B, 1, ..., 1)

    @staticmethod
    def _sqrt(x):
        return math.sqrt(max(x, 0.0)) if isinstance(x, float) else x.clamp_min(0).sqrt()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t) -> torch.Tensor:
        """Forward process ``x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) noise``; ``t`` int or ``[*B]`` (x0's leading dims)."""
        ab = self._at(self.alphas_cumprod, t, x0)
        return self._sqrt(ab) * x0 + self._sqrt(1 - ab) * noise

    def predict_x0(self, x_t: torch.Tensor, t, eps: torch.Tensor) -> torch.Tensor:
        """``x0_hat = (x_t - sqrt(1 - ab_t) eps) / sqrt(ab_t)``, clipped if ``clip_sample`` is set."""
        ab = self._at(self.alphas_cumprod, t, x_t)
        x0 = (x_t - self._sqrt(1 - ab) * eps) / self._sqrt(ab)
        if self.clip_sample is not None:
            x0 = x0.clamp(-self.clip_sample, self.clip_sample)
        return x0

    def _x0_eps(self, x_t, t, eps):
        ab = self._at(self.alphas_cumprod, t, x_t)
        if isinstance(ab, float):  # fast path (one t for the batch): fused scalar ops
            s0, s1 = math.sqrt(ab), math.sqrt(1 - ab)
            x0 = torch.add(x_t, eps, alpha=-s1) / s0
            if self.clip_sample is not None:
                x0 = x0.clamp(-self.clip_sample, self.clip_sample)
            return ab, x0, torch.add(x_t, x0, alpha=-s0) / s1  # eps consistent with the clipped x0
        x0 = self.predict_x0(x_t, t, eps)
        eps = (x_t - self._sqrt(ab) * x0) / self._sqrt(1 - ab)  # consistent with the clipped x0
        return ab, x0, eps

    def _finish(self, mean, std, noise):
        """``(mean + std * noise, mean, std as a tensor like mean)``; no draw when ``std`` is exactly 0."""
        if isinstance(std, float):
            std_t = torch.full_like(mean, std)
            if std == 0.0:
                return mean, mean, std_t
        else:
            std_t = std.expand_as(mean)
        if noise is None:
            noise = torch.randn_like(mean)
        return mean + std_t * noise, mean, std_t

    def ddim_step(self, x_t, t, t_prev, eps, eta: float = 0.0, noise=None):
        """One DDIM step ``t -> t_prev``; returns ``(x_prev, mean, std)`` (``std`` shaped like ``x_t``).

        ``t``/``t_prev`` are ints (one step for the whole batch) or ``[*B]`` tensors. ``eta = 0`` is
        deterministic (``std = 0``); ``noise`` (like ``x_t``) replaces the fresh Gaussian draw.
        """
        ab, x0, eps = self._x0_eps(x_t, t, eps)
        ab_prev = self._at(self.alphas_cumprod, t_prev, x_t, prev=True)
        var = (1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)
        std = eta * self._sqrt(var)
        if isinstance(std, float):
            mean = torch.add(x0 * math.sqrt(ab_prev), eps, alpha=math.sqrt(max(1 - ab_prev - std**2, 0.0)))
        else:
            mean = self._sqrt(ab_prev) * x0 + self._sqrt(1 - ab_prev - std**2) * eps
        return self._finish(mean, std, noise)

    def ddpm_step(self, x_t, t, t_prev, eps, noise=None):
        """One ancestral DDPM step ``t -> t_prev`` (posterior of the strided chain); ``(x_prev, mean, std)``."""
        ab, x0, _ = self._x0_eps(x_t, t, eps)
        ab_prev = self._at(self.alphas_cumprod, t_prev, x_t, prev=True)
        alpha = ab / ab_prev
        beta = 1 - alpha
        mean = self._sqrt(ab_prev) * beta / (1 - ab) * x0 + self._sqrt(alpha) * (1 - ab_prev) / (1 - ab) * x_t
        std = self._sqrt(beta * (1 - ab_prev) / (1 - ab))
        return self._finish(mean, std, noise)

    def extra_repr(self) -> str:
        return f"num_train_steps={self.num_train_steps}, clip_sample={self.clip_sample}"
