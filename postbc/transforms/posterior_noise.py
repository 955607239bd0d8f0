"""Replay-buffer transforms that noise the action targets: PostBC (posterior covariance) and sigma-BC (isotropic).

Both write, at every ``sample()``, a fresh target in normalized action space and leave "action" and the
storage untouched:

    target = denorm(norm(action) + alpha * L(s) w),   w ~ N(0, I),   L L^T = Cov(s)      (PosteriorNoise)
    target = denorm(norm(action) + sigma * w),        w ~ N(0, I)                        (IsotropicNoise)

so BC (no transform), sigma-BC and PostBC differ only in the transform; the loss reads the target via
``loss.set_keys(action="action_target")``. A sample whose noise is off (``alpha = 0``, ``sigma = 0``, or
not drawn by :class:`PosteriorNoise`'s mixture ``beta``) gets the stored action itself, bit for bit, as
its target: BC's target, not ``denorm(norm(action))``. Chunks ``[*B, H, A]`` are flattened time-major
(:mod:`postbc.data.chunks`), noised with the chunk covariance ``[D, D]``, ``D = H * A``, and unflattened.
Padded chunk entries ("action_is_pad" True) keep the original action in the target (the losses mask
them anyway, so no noise is wasted on them and they never carry garbage).

Each transform owns a seeded ``torch.Generator``; its state is saved in the ``state_dict`` (key
``generator_state``), so a run resumed from a replay-buffer checkpoint draws the same noise. Attached to
an env (``TransformedEnv``) they raise: they are replay-buffer transforms only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs import Transform
from torchrl.envs.common import EnvBase

from postbc import keys
from postbc.data.chunks import flatten_chunk, unflatten_chunk
from postbc.data.normalizer import Normalizer
from postbc.posterior.stacked import psd_factor

_ENV_ERR = (
    "{name} is a replay-buffer transform (it noises training targets at sample time) and cannot be "
    "attached to an environment; pass it as `transform=` of a ReplayBuffer instead."
)


class _TargetNoise(Transform):
    """Shared plumbing: generator ownership and checkpointing, env guard, normalize -> add -> denormalize.

    Subclasses implement ``_noise(td, flat) -> [*B, D]``: normalized-space noise for the flat normalized
    action ``flat [*B, D]``, already scaled by alpha or sigma.
    """

    def __init__(
        self,
        *,
        action_key: NestedKey = keys.ACTION,
        out_key: NestedKey = keys.ACTION_TARGET,
        pad_key: NestedKey = keys.ACTION_IS_PAD,
        normalizer: Normalizer | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        # TorchRL's spelling: in_keys=[the clean action], out_keys=[the noised target] (one key each)
        for name, given in (("in_keys", in_keys), ("out_keys", out_keys)):
            if given is not None and (isinstance(given, (str, tuple)) or len(list(given)) != 1):
                raise ValueError(f"{type(self).__name__}: {name} takes a list of one key, got {given!r}")
        action_key = action_key if in_keys is None else list(in_keys)[0]
        out_key = out_key if out_keys is None else list(out_keys)[0]
        super().__init__(in_keys=[action_key], out_keys=[out_key])
        self.action_key, self.out_key, self.pad_key = action_key, out_key, pad_key
        self.normalizer = normalizer  # None: identity (no nn.Module needed)
        if generator is None:
            if seed is None:  # follow the global torch seed, so torch.manual_seed makes runs repeatable
                seed = int(torch.randint(0, 2**62, (1,)).item())
            generator = torch.Generator().manual_seed(int(seed))
        elif seed is not None:
            generator.manual_seed(int(seed))
        self.__dict__["generator"] = generator
        self.register_buffer("generator_state", generator.get_state().clone(), persistent=True)

    # ----------------------------------------------------------- generator checkpointing
    def _save_to_state_dict(self, destination, prefix, keep_vars):
        self.generator_state = self.generator.get_state().clone().to(self.generator_state.device)
        super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errs):
        key = prefix + "generator_state"
        if key in state_dict:  # the state's size depends on the generator's device: adopt it as saved
            self.generator_state = state_dict[key].detach().clone().to(self.generator_state.device)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errs)
        if key in state_dict:
            self.generator.set_state(self.generator_state.detach().cpu().clone())

    def clone(self):
        copy_ = super().clone()
        gen = torch.Generator(device=self.generator.device)
        gen.set_state(self.generator.get_state())
        copy_.__dict__["generator"] = gen  # a clone draws the same stream, but independently
        return copy_

    def __getstate__(self):
        state = super().__getstate__()
        gen = state.pop("generator")
        state["_generator_device_state"] = (str(gen.device), gen.get_state())
        return state

    def __setstate__(self, state):
        device, gen_state = state.pop("_generator_device_state")
        gen = torch.Generator(device=device)
        gen.set_state(gen_state)
        state["generator"] = gen
        super().__setstate__(state)

    # ----------------------------------------------------------- env guard
    def _env_error(self) -> RuntimeError:
        return RuntimeError(_ENV_ERR.format(name=type(self).__name__))

    def set_container(self, container) -> None:
        super().set_container(container)
        node = container
        while node is not None:  # walk Compose -> ... -> env
            if isinstance(node, EnvBase):
                self.reset_parent()
                raise self._env_error()
            ref = node.__dict__.get("_container") if isinstance(node, Transform) else None
            node = ref() if ref is not None else None

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise self._env_error()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        raise self._env_error()

    def transform_observation_spec(self, observation_spec):
        raise self._env_error()

    # ----------------------------------------------------------- the transform
    def _randn(self, shape, like: torch.Tensor) -> torch.Tensor:
        gen = self.generator
        return torch.randn(shape, generator=gen, device=gen.device, dtype=like.dtype).to(like.device)

    def _noise(self, tensordict: TensorDictBase, flat: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _get_normalizer(self) -> Normalizer | None:
        return self.normalizer

    def _clean(self, batch: torch.Size, like: torch.Tensor) -> torch.Tensor | None:
        """``[*B]`` True where the sample keeps its clean action as target; ``None``: every sample is noised.

        Called after ``_noise``, so a draw made here comes after that sample's noise draws.
        """
        return None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            raise KeyError(
                f"{type(self).__name__}: no {self.action_key!r} in the sample; keys are {list(tensordict.keys())}"
            )
        with torch.no_grad():  # prefetch threads do not inherit no_grad
            extra = action.ndim - tensordict.batch_dims
            if extra not in (1, 2):
                raise ValueError(
                    f"{type(self).__name__}: {self.action_key!r} of shape {tuple(action.shape)} must be "
                    f"[*B, A] or a chunk [*B, H, A] for batch size {tuple(tensordict.batch_size)}"
                )
            norm = self._get_normalizer()
            a_n = norm.normalize_action(action) if norm is not None else action  # (*B, [H,] A)
            flat = flatten_chunk(a_n) if extra == 2 else a_n  # (*B, D)
            noisy = flat + self._noise(tensordict, flat).to(flat.dtype)  # (*B, D)
            noisy = unflatten_chunk(noisy, action.shape[-1]) if extra == 2 else noisy  # (*B, [H,] A)
            target = norm.denormalize_action(noisy) if norm is not None else noisy
            is_pad = tensordict.get(self.pad_key, None) if extra == 2 else None
            if is_pad is not None:
                target = torch.where(is_pad.unsqueeze(-1), action, target)  # padded entries: original action
            clean = self._clean(flat.shape[:-1], flat)  # (*B,) or None
            if clean is not None:  # those samples: the stored action itself (BC's target, bit for bit)
                target = torch.where(clean.view(*clean.shape, *[1] * extra).to(target.device), action, target)
        tensordict.set(self.out_key, target)
        return tensordict


class IsotropicNoise(_TargetNoise):
    """sigma-BC: ``target = denorm(norm(action) + sigma * w)``, ``w ~ N(0, I)`` (``sigma^2 I``, normalized units).

    Args:
        sigma: noise std in normalized units (the paper sweeps 0.025-0.1).
        action_key: the clean action read (default "action").
        out_key: where the noised target is written (default "action_target").
        pad_key: the pad mask read, optional (default "action_is_pad"): padded chunk entries keep the action.
        normalizer: the shared :class:`~postbc.data.normalizer.Normalizer` (``None``: identity).
        generator: the ``torch.Generator`` to own; else a new one seeded with ``seed``.
        seed: seeds the new generator (or reseeds a given one); ``None``: a seed drawn from the global torch RNG.
        in_keys: TorchRL's spelling of ``action_key``: a list of one key.
        out_keys: TorchRL's spelling of ``out_key``: a list of one key.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4,
    ...                             transform=IsotropicNoise(0.1, seed=0))
    >>> _ = rb.extend(TensorDict(action=torch.zeros(10, 2), batch_size=[10]))
    >>> batch = rb.sample()
    >>> batch["action_target"].shape, bool((batch["action"] == 0).all())
    (torch.Size([4, 2]), True)
    """

    def __init__(
        self,
        sigma: float,
        *,
        action_key: NestedKey = keys.ACTION,
        out_key: NestedKey = keys.ACTION_TARGET,
        pad_key: NestedKey = keys.ACTION_IS_PAD,
        normalizer: Normalizer | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        if not 0 <= sigma < math.inf:  # NaN fails too
            raise ValueError(f"IsotropicNoise: sigma must be a finite number >= 0, got {sigma}")
        super().__init__(
            action_key=action_key,
            out_key=out_key,
            pad_key=pad_key,
            normalizer=normalizer,
            generator=generator,
            seed=seed,
            in_keys=in_keys,
            out_keys=out_keys,
        )
        self.sigma = float(sigma)

    def _noise(self, tensordict: TensorDictBase, flat: torch.Tensor) -> torch.Tensor:
        return self.sigma * self._randn(flat.shape, flat)  # (*B, D)

    def _clean(self, batch: torch.Size, like: torch.Tensor) -> torch.Tensor | None:
        return torch.ones(batch, dtype=torch.bool, device=like.device) if self.sigma == 0 else None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(sigma={self.sigma}, action_key={self.action_key!r}, out_key={self.out_key!r})"


class PosteriorNoise(_TargetNoise):
    """PostBC: ``target = denorm(norm(action) + alpha * L(s) w)``, ``w ~ N(0, I)``, ``L L^T = Cov(s)`` (normalized).

    The noise factor is taken from the sample, in this order:

    1. "action_deviations" ``[*B, K, D]`` (``Cov = dev^T dev``): noise ``dev^T z``, ``z ~ N(0, I_K)``,
       exact, no jitter (written by :meth:`PosteriorEnsemble.annotate` when ``K <= D``);
    2. "action_chol": ``[*B, D, D]`` (full, ``L w``) or ``[*B, D]`` (diag std, ``std * w``);
    3. ``cov_key`` ("action_cov"): ``[*B, D, D]`` (factored on the fly by
       :func:`~postbc.posterior.stacked.psd_factor`) or ``[*B, D]`` (diag variances);
    4. else, if ``ensemble=`` is given, the ensemble's deviations (full) or variances (diag) at the
       sample's observation (its last frame if the sample holds an observation history), under
       ``torch.no_grad``.

    Anything else raises a ValueError naming the key and its shape.

    The mixture ``beta``: each sample is noised with probability ``beta`` and otherwise keeps its clean
    action as target (one uniform draw per sample, after its noise draws, from the same generator).
    ``beta = 1`` (the default) makes no such draw, so its targets and generator stream are those of a
    transform without the option; ``alpha = 0`` or ``beta = 0`` gives BC's targets bit for bit.

    Args:
        alpha: noise scale (the paper uses 0.25-1 on Robomimic).
        beta: probability that a sample's target is noised (``0 <= beta <= 1``).
        action_key: the clean action read (default "action").
        cov_key: the covariance read (default "action_cov"), the third source above.
        out_key: where the noised target is written (default "action_target").
        ensemble: a fitted :class:`~postbc.posterior.PosteriorEnsemble` for on-the-fly covariances
            (a submodule: its weights travel with the replay buffer's state dict).
        normalizer: the shared normalizer; ``None``: the ensemble's if given, else identity.
        generator: as in :class:`IsotropicNoise`.
        seed: as in :class:`IsotropicNoise`.
        chol_key: the Cholesky factor (or diagonal std) read (default "action_chol"), the second source.
        deviations_key: the ensemble deviations read (default "action_deviations"), the first source.
        obs_key: the observation the ensemble reads (default "observation"), the fourth source.
        pad_key: as in :class:`IsotropicNoise`.
        in_keys: as in :class:`IsotropicNoise`.
        out_keys: as in :class:`IsotropicNoise`.

    Keys read: "action" ``[*B, A]`` or ``[*B, H, A]``, "action_is_pad" (optional), one noise factor as above;
    written: "action_target" like "action".

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> chol = torch.tensor([[1.0, 0.0], [0.5, 0.1]]).expand(10, 2, 2)      # (N, D, D)
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4,
    ...                             transform=PosteriorNoise(alpha=0.5, seed=0))
    >>> _ = rb.extend(TensorDict(action=torch.zeros(10, 2), action_chol=chol, batch_size=[10]))
    >>> rb.sample()["action_target"].shape
    torch.Size([4, 2])
    >>> half = PosteriorNoise(alpha=0.5, beta=0.5, seed=0)        # about half the samples stay clean
    >>> out = half(TensorDict(action=torch.zeros(1000, 2), action_chol=chol[:1].expand(1000, 2, 2),
    ...                       batch_size=[1000]))
    >>> noised = (out["action_target"] != 0).any(-1).float().mean().item()
    >>> 0.45 < noised < 0.55
    True
    """

    def __init__(
        self,
        alpha: float = 1.0,
        *,
        beta: float = 1.0,
        action_key: NestedKey = keys.ACTION,
        cov_key: NestedKey = keys.ACTION_COV,
        out_key: NestedKey = keys.ACTION_TARGET,
        ensemble=None,
        normalizer: Normalizer | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        chol_key: NestedKey = keys.ACTION_CHOL,
        deviations_key: NestedKey = keys.ACTION_DEVIATIONS,
        obs_key: NestedKey = keys.OBSERVATION,
        pad_key: NestedKey = keys.ACTION_IS_PAD,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        if not 0 <= alpha < math.inf:  # NaN fails too
            raise ValueError(f"PosteriorNoise: alpha must be a finite number >= 0, got {alpha}")
        if not 0 <= beta <= 1:
            raise ValueError(f"beta (the probability that a target is noised) must be in [0, 1], got {beta}")
        super().__init__(
            action_key=action_key,
            out_key=out_key,
            pad_key=pad_key,
            normalizer=normalizer,
            generator=generator,
            seed=seed,
            in_keys=in_keys,
            out_keys=out_keys,
        )
        self.alpha, self.beta = float(alpha), float(beta)
        self.cov_key, self.chol_key, self.deviations_key, self.obs_key = cov_key, chol_key, deviations_key, obs_key
        self.ensemble = ensemble

    def _get_normalizer(self) -> Normalizer | None:
        if self.normalizer is None and self.ensemble is not None:
            return self.ensemble.action_normalizer
        return self.normalizer

    def _check(self, key: NestedKey, value: torch.Tensor, batch_dims: int, dim: int, allowed: dict[int, str]) -> int:
        extra = value.ndim - batch_dims
        square_ok = extra != 2 or key == self.deviations_key or value.shape[-2] == dim
        shape_ok = extra in allowed and value.shape[-1] == dim and square_ok
        if not shape_ok:
            forms = " or ".join(f"[*B, {v}]" for v in allowed.values())
            raise ValueError(
                f"PosteriorNoise: {key!r} has shape {tuple(value.shape)}; expected {forms} with batch dims "
                f"{batch_dims} and D={dim} (the flattened action chunk)"
            )
        return extra

    def _noise(self, tensordict: TensorDictBase, flat: torch.Tensor) -> torch.Tensor:
        bd, dim, batch = tensordict.batch_dims, flat.shape[-1], flat.shape[:-1]
        dev = tensordict.get(self.deviations_key, None)
        if dev is not None:
            self._check(self.deviations_key, dev, bd, dim, {2: "K, D"})
            z = self._randn((*batch, dev.shape[-2]), flat)  # (*B, K)
            return self.alpha * (z.unsqueeze(-2) @ dev.to(flat.dtype)).squeeze(-2)  # (*B, D)
        chol = tensordict.get(self.chol_key, None)
        cov = None
        if chol is None:
            cov = tensordict.get(self.cov_key, None)
            if cov is None and self.ensemble is not None:
                obs = tensordict.get(self.obs_key)
                if obs.ndim - bd == 2:
                    obs = obs[..., -1, :]  # (*B, D_obs): the current frame of an observation history
                post = {k: v.to(flat.device) for k, v in self.ensemble.posterior(obs).items()}
                if self.ensemble.covariance == "full":
                    dev = post["deviations"]  # (*B, K, D)
                    z = self._randn((*batch, dev.shape[-2]), flat)  # (*B, K)
                    return self.alpha * (z.unsqueeze(-2) @ dev.to(flat.dtype)).squeeze(-2)  # (*B, D)
                cov = post["cov"]  # (*B, D)
            if cov is None:
                raise KeyError(
                    f"PosteriorNoise: the sample has none of {self.deviations_key!r}, {self.chol_key!r}, "
                    f"{self.cov_key!r} and no ensemble was given; keys are {list(tensordict.keys())}. "
                    "Annotate the demos with PosteriorEnsemble.annotate or pass ensemble=."
                )
            extra = self._check(self.cov_key, cov, bd, dim, {1: "D", 2: "D, D"})
            variances = cov if extra == 1 else cov.diagonal(dim1=-2, dim2=-1)  # (*B, D)
            if bool((variances < -1e-6).any()):
                row = int((variances < -1e-6).reshape(-1, dim).any(-1).nonzero()[0])
                raise ValueError(f"PosteriorNoise: {self.cov_key!r} is not a covariance: negative variances "
                                 f"(first at row {row}, min {float(variances.min()):.3g})")  # fmt: skip
            chol = psd_factor(cov) if extra == 2 else cov.clamp_min(0).sqrt()
        else:
            self._check(self.chol_key, chol, bd, dim, {1: "D", 2: "D, D"})
        w = self._randn(flat.shape, flat)  # (*B, D)
        chol = chol.to(flat.dtype)
        if chol.ndim - bd == 2:
            return self.alpha * (chol @ w.unsqueeze(-1)).squeeze(-1)  # (*B, D, D) @ (*B, D, 1) -> (*B, D)
        return self.alpha * chol * w  # diag std (*B, D)

    def _clean(self, batch: torch.Size, like: torch.Tensor) -> torch.Tensor | None:
        if self.alpha == 0:
            return torch.ones(batch, dtype=torch.bool, device=like.device)
        if self.beta == 1:
            return None  # no draw: the stream of a transform without the mixture
        gen = self.generator
        return torch.rand(batch, generator=gen, device=gen.device).to(like.device) >= self.beta  # (*B,)

    def __repr__(self) -> str:
        src = "ensemble" if self.ensemble is not None else "stored"
        beta = f", beta={self.beta}" if self.beta != 1 else ""
        return f"{type(self).__name__}(alpha={self.alpha}{beta}, source={src}, out_key={self.out_key!r})"
