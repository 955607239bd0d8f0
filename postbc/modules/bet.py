"""Behavior Transformer (BeT, Shafiullah et al. 2022): k-means action bins + per-bin residual offsets.

Math. Let ``x = flatten_chunk(norm(a_{t:t+H}))`` in ``R^{H*A}`` (the whole normalized chunk, time-major).
K bin centres ``c_1..c_K`` are fitted once by k-means on the demo chunks (:meth:`BeTPolicy.fit_bins`).
A causal transformer over the observation history ``o_{t-To+1:t}`` outputs, at the last position,
bin logits ``l in R^K`` and residual offsets ``r_k in R^{H*A}`` for every bin. Sampling:

    k ~ Categorical(softmax(l / T)),   x = c_k + r_k,   a = clip_box(denorm(clamp(x, -1, 1)))

(argmax bin when T = 0). Training (:class:`~postbc.losses.bet.BeTLoss`): focal loss on the nearest bin
of the target, MSE on the offset of that bin only.

Design choice: bins are over the *flattened chunk* ``[H*A]`` (not per step), so one categorical draw
picks one coherent chunk: the modes of a chunk never mix across time steps. For H = 1 this is BeT's
k-means over whole action vectors. Padded chunk entries are left out of the nearest-bin distance.

>>> import torch
>>> from tensordict import TensorDict
>>> policy = BeTPolicy(3, 2, horizon=2, obs_history=4, num_bins=4, width=16, depth=1, num_heads=2)
>>> _ = policy.fit_bins(torch.rand(32, 2, 2) * 2 - 1)          # demo chunks [N, H, A], env units
>>> td = TensorDict(observation=torch.randn(5, 4, 3), batch_size=[5])   # history [B, To, D]
>>> policy(td)["action"].shape
torch.Size([5, 2, 2])
>>> policy.sample(td, num_samples=7).shape
torch.Size([7, 5, 2, 2])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from postbc import keys
from postbc.data.chunks import flatten_chunk, unflatten_chunk
from postbc.data.normalizer import Normalizer
from postbc.modules.base import GBCPolicy
from postbc.modules.kmeans import kmeans
from postbc.modules.transformer import CausalTransformer, gpt_init_, sample_categorical


class BeTPolicy(GBCPolicy):
    """BeT policy: observation history -> k-means bin + residual offset -> action chunk.

    Call :meth:`fit_bins` on the demo action chunks before training or acting (never done lazily);
    the centres are buffers (saved in the state dict, never trained). Built on
    :class:`~postbc.modules.base.GBCPolicy` (normalizer, clipping, keys); ``supports_noise = False``.

    Args:
        obs_dim: D. action_dim: A. horizon: chunk length H.
        normalizer: :class:`~postbc.data.normalizer.Normalizer` (``None`` = identity).
        obs_history: To, number of observation frames read (1: ``"observation"`` is ``[*B, D]``;
            To > 1: ``[*B, To, D]`` as written by ``demo_buffer(obs_history=To)``).
        num_bins: K (BeT: 24 BlockPush, 64 Kitchen).
        width: the :class:`~postbc.modules.transformer.CausalTransformer` trunk's embedding width (default
            64; the trunk is minGPT-style, and BeT uses history 10).
        depth: the trunk's number of blocks (default 2).
        num_heads: the trunk's attention heads per block (default 4).
        dropout: the trunk's dropout (default 0.1).
        temperature: sampling temperature of the bin categorical (0 = argmax bin); a plain attribute,
            change it at will for evaluation.
        observation_key: the observation read (default "observation").
        action_key: where the chunk is written (default "action").

    Keys: reads ``"observation"``; writes ``"action"`` ``[*B, H, A]`` (env units, inside the box).

    BeT's own settings (docs/references.md): K = 24 (BlockPush) / 64 (Kitchen), history 10, focal gamma 2,
    Adam lr 1e-4, weight decay 0.1, grad-norm clip 1; the optimizer belongs to the training loop.
    """

    supports_noise = False

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        horizon: int = 1,
        normalizer: Normalizer | None = None,
        obs_history: int = 1,
        num_bins: int = 16,
        width: int = 64,
        depth: int = 2,
        num_heads: int = 4,
        dropout: float = 0.1,
        temperature: float = 1.0,
        observation_key: NestedKey = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
    ) -> None:
        super().__init__(
            obs_dim,
            action_dim,
            horizon=horizon,
            normalizer=normalizer,
            observation_key=observation_key,
            action_key=action_key,
        )
        if int(obs_history) < 1:
            raise ValueError(f"BeTPolicy: obs_history must be >= 1, got {obs_history}")
        if num_bins < 1:
            raise ValueError(f"BeTPolicy: num_bins must be >= 1, got {num_bins}")
        if temperature < 0:
            raise ValueError(f"BeTPolicy: temperature must be >= 0, got {temperature}")
        self.obs_history = int(obs_history)
        self.num_bins, self.temperature = int(num_bins), float(temperature)
        self.flat_dim = self.horizon * self.action_dim
        self.obs_embed = nn.Linear(self.obs_dim, width)
        self.trunk = CausalTransformer(width, depth, num_heads, max_len=self.obs_history, dropout=dropout)
        self.head = nn.Linear(width, self.num_bins * (1 + self.flat_dim))
        gpt_init_(self)  # minGPT init (the trunk's position table keeps its own N(0, 0.02))
        # k-means state: buffers (in the state dict, no gradient), filled in place by fit_bins so that
        # any copy of the module's tensors taken earlier (e.g. functional parameters) sees the fit.
        self.register_buffer("bin_centers", torch.zeros(self.num_bins, self.flat_dim))
        self.register_buffer("bins_fitted", torch.zeros((), dtype=torch.bool))

    # -- bins ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def fit_bins(
        self,
        actions: torch.Tensor,
        is_pad: torch.Tensor | None = None,
        *,
        num_iters: int = 100,
        seed: int = 0,
    ) -> BeTPolicy:
        """Fit the K bin centres by k-means on normalized, flattened demo chunks (in place); returns self.

        Args:
            actions: env-unit chunks ``[N, H, A]`` (e.g. the "action" of a large ``demo_buffer``
                sample), or ``[N, A]`` when H = 1.
            is_pad: optional ``[N, H]`` pad mask; chunks with any padded step are left out.
            num_iters: passed to :func:`~postbc.modules.kmeans.kmeans`.
            seed: passed to :func:`~postbc.modules.kmeans.kmeans` (seeded, deterministic).
        """
        if actions.ndim == 2 and self.horizon == 1:
            actions = actions.unsqueeze(-2)  # (N, 1, A)
        if actions.ndim != 3 or tuple(actions.shape[-2:]) != (self.horizon, self.action_dim):
            raise ValueError(
                f"BeTPolicy.fit_bins: actions must be [N, H={self.horizon}, A={self.action_dim}], "
                f"got shape {tuple(actions.shape)}"
            )
        actions = actions.to(self.bin_centers)
        flat = flatten_chunk(self.normalize_action(actions))  # (N, H*A)
        if is_pad is not None:
            if tuple(is_pad.shape) != tuple(actions.shape[:2]):
                raise ValueError(
                    f"BeTPolicy.fit_bins: is_pad must be [N, H] = {tuple(actions.shape[:2])}, got {tuple(is_pad.shape)}"
                )
            flat = flat[~is_pad.to(flat.device).bool().any(-1)]  # (N', H*A)
        if flat.shape[0] < self.num_bins:
            raise ValueError(
                f"BeTPolicy.fit_bins: {flat.shape[0]} unpadded chunks are fewer than num_bins={self.num_bins}"
            )
        centers, _ = kmeans(flat, self.num_bins, num_iters=num_iters, seed=seed)
        self.bin_centers.copy_(centers)
        self.bins_fitted.fill_(True)
        return self

    def _check_fitted(self) -> None:
        if not bool(self.bins_fitted):
            raise RuntimeError(
                "BeTPolicy: the action bins are not fitted; call policy.fit_bins(demo_action_chunks) "
                "once before training or acting (k-means is never run lazily)"
            )

    def nearest_bin(self, flat_action_normalized: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Index of the nearest bin centre, ``[*B, H*A] -> [*B]`` (long), normalized units.

        ``valid`` (bool ``[*B, H*A]``, e.g. ``~flatten_pad_mask(is_pad, A)``) restricts the squared
        distance ``sum_j valid_j (x_j - c_kj)^2`` to the unpadded entries.
        """
        self._check_fitted()
        x = flat_action_normalized
        if x.shape[-1] != self.flat_dim:
            raise ValueError(f"BeTPolicy.nearest_bin: last dim must be H*A={self.flat_dim}, got {tuple(x.shape)}")
        d2 = (x.unsqueeze(-2) - self.bin_centers).pow(2)  # (*B, K, H*A)
        if valid is not None:
            d2 = d2 * valid.unsqueeze(-2).to(d2.dtype)  # (*B, K, H*A)
        return d2.sum(-1).argmin(-1)  # (*B,)

    # -- network ------------------------------------------------------------------------------------
    def _check_obs(self, observation: torch.Tensor) -> None:
        """``[*B, D]`` when ``obs_history == 1``, ``[*B, To, D]`` otherwise."""
        want = (self.obs_history, self.obs_dim) if self.obs_history > 1 else (self.obs_dim,)
        if observation.ndim < len(want) or tuple(observation.shape[-len(want) :]) != want:
            layout = "[*B, To, D]" if self.obs_history > 1 else "[*B, D]"
            raise ValueError(
                f"BeTPolicy: {self.observation_key!r} must be {layout} with trailing dims {want}, "
                f"got shape {tuple(observation.shape)}"
            )

    def bin_logits_and_offsets(self, obs_normalized: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bin logits ``[*B, K]`` and per-bin offsets ``[*B, K, H*A]`` (normalized units).

        Args:
            obs_normalized: normalized observation (``policy.normalize_obs(obs)``), ``[*B, To, D]``
                (or ``[*B, D]`` when ``obs_history == 1``).
        """
        self._check_fitted()
        self._check_obs(obs_normalized)
        obs = obs_normalized.unsqueeze(-2) if self.obs_history == 1 else obs_normalized  # (*B, To, D)
        h = self.trunk(self.obs_embed(obs))[..., -1, :]  # (*B, W): the last position sees the whole history
        out = self.head(h)  # (*B, K * (1 + H*A))
        logits = out[..., : self.num_bins]  # (*B, K)
        offsets = out[..., self.num_bins :].unflatten(-1, (self.num_bins, self.flat_dim))  # (*B, K, H*A)
        return logits, offsets

    def _sample_normalized(self, obs_normalized: torch.Tensor, num_samples: int | None) -> torch.Tensor:
        """One trunk pass, then ``num_samples`` bin draws: ``[(N,) *B, H, A]`` normalized, unclipped."""
        logits, offsets = self.bin_logits_and_offsets(obs_normalized)  # (*B, K), (*B, K, H*A)
        k = sample_categorical(logits, self.temperature, num_samples)  # ((N,) *B)
        if num_samples is not None:
            offsets = offsets.expand(num_samples, *offsets.shape)  # (N, *B, K, H*A)
        idx = k[..., None, None].expand(*k.shape, 1, self.flat_dim)  # ((N,) *B, 1, H*A)
        offset = offsets.gather(-2, idx).squeeze(-2)  # ((N,) *B, H*A)
        flat = self.bin_centers[k] + offset  # ((N,) *B, H*A)
        return unflatten_chunk(flat, self.action_dim)  # ((N,) *B, H, A)

    def act_normalized(self, obs_normalized: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized observation (history) -> one sampled normalized chunk ``[*B, H, A]`` (``noise`` unused)."""
        return self._sample_normalized(obs_normalized, None)

    def sample(self, tensordict: TensorDictBase, num_samples: int) -> torch.Tensor:
        """``num_samples`` chunks per observation, ``[N, *B, H, A]`` env units: one trunk pass, N bin draws.

        Reads ``observation_key``; ``tensordict`` is not modified.
        """
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        observation = tensordict.get(self.observation_key, None)
        if observation is None:
            raise KeyError(f"BeTPolicy: the input has no {self.observation_key!r} entry")
        self._check_obs(observation)
        chunk = self._sample_normalized(self.normalize_obs(observation), int(num_samples))  # (N, *B, H, A)
        return self.to_env_action(chunk)

    def extra_repr(self) -> str:
        return (
            f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, horizon={self.horizon}, "
            f"obs_history={self.obs_history}, num_bins={self.num_bins}, temperature={self.temperature}"
        )


__all__ = ["BeTPolicy"]
